"""MAVLink 2 message signing, written once for both ends of the link.

The onboard link (:mod:`services.onboard.mavlink_link`) and the simulated autopilot
(:mod:`services.vehicle`, used by ``world`` and ``labsim``) sign every message they send with a
shared 32-byte secret key and accept only messages signed with it, as ArduPilot does with
signing on (PX4 and ArduPilot follow the same MAVLink 2 signing specification: a 13-byte
trailer of link id, 48-bit timestamp in 10 microsecond units since 2015-01-01 and the first
6 bytes of ``SHA-256(key + header + payload + crc + link id + timestamp)``).

The key material: one file per profile, ``$XDG_CONFIG_HOME/flexhil/security/<profile>/
mavlink.key`` (``~/.config/...`` without ``XDG_CONFIG_HOME``) unless the profile's
``mavlink_signing.key_file`` names another, holding the key as 64 hex digits, mode 0600.
:func:`ensure_key` creates it on first use (``flexhil up``, ``flexhil demo``, ``flexhil deploy
onboard``); services only :func:`read_key` it, and refuse a key readable by group or others.

:class:`SignedMAVLink` is pymavlink's ``MAVLink`` with the signature checked before the replay
window is touched: pymavlink's own check records a stream's timestamp before it verifies the
signature, so one forged message with a far-future timestamp would make every genuine message
after it look replayed (a denial of service by anyone who can reach the port).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import stat
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mav

from common.errors import ConfigError

__all__ = [
    "KEY_BYTES",
    "SignedMAVLink",
    "default_key_path",
    "enable_signing",
    "ensure_key",
    "is_signature_reject",
    "key_path",
    "profile_key",
    "read_key",
    "refresh_timestamp",
    "signing_timestamp",
    "write_key",
]

log = logging.getLogger(__name__)

KEY_BYTES = 32
#: 2015-01-01T00:00:00Z, the epoch of MAVLink signing timestamps (s since the Unix epoch).
SIGNING_EPOCH_S = 1420070400
#: A new stream's first timestamp may lag our clock by this much (10 us units: 60 s, the spec's).
NEW_STREAM_WINDOW = 6_000_000
#: Messages accepted unsigned with signing on (ArduPilot's exception: radio modems cannot sign).
ALLOWED_UNSIGNED = frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS})
#: The ``reason`` pymavlink puts in the BAD_DATA of a message refused by the signing check.
_REJECT_REASON = "Invalid signature"


def signing_timestamp(now_s: float | None = None) -> int:
    """The MAVLink signing timestamp of wall time ``now_s`` (default: now), 10 us units."""
    t = time.time() if now_s is None else now_s
    return max(0, int((t - SIGNING_EPOCH_S) * 100_000))


# --------------------------------------------------------------------------- key files


def default_key_path(profile_name: str) -> Path:
    """``$XDG_CONFIG_HOME/flexhil/security/<profile>/mavlink.key`` (``~/.config`` by default)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "flexhil" / "security" / profile_name / "mavlink.key"


def key_path(profile: Any) -> Path:
    """The key file of a profile: ``mavlink_signing.key_file``, else :func:`default_key_path`."""
    cfg = getattr(profile, "mavlink_signing", None)
    explicit = getattr(cfg, "key_file", None)
    if explicit:
        return Path(explicit).expanduser()
    return default_key_path(str(profile.name))


def profile_key(profile: Any) -> bytes | None:
    """The signing key a service of ``profile`` uses: None when ``mavlink_signing`` is off.

    Raises
    ------
    ConfigError
        Signing is on and the key file is unusable (see :func:`read_key`).
    """
    cfg = getattr(profile, "mavlink_signing", None)
    if cfg is None or not cfg.enabled:
        return None
    return read_key(key_path(profile))


def _parse_key(data: bytes, path: Path) -> bytes:
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == KEY_BYTES:
        return bytes(data)  # a raw 32-byte key (e.g. copied from a flight controller's store)
    raise ConfigError(f"MAVLink signing key {path} must hold {KEY_BYTES} bytes as "
                      f"{2 * KEY_BYTES} hex digits (got {len(data)} bytes)")


def read_key(path: str | os.PathLike[str]) -> bytes:
    """Read a signing key file; refuse one that is missing, malformed or not mode 0600.

    Raises
    ------
    ConfigError
        The file is absent (the message says how to create it), readable or writable by group
        or others, or does not hold a 32-byte key.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        raise ConfigError(f"MAVLink signing is on but the key {p} does not exist: `flexhil up` "
                          "creates it on first use, or copy the vehicle's key there "
                          "(mode 0600)") from None
    except OSError as exc:
        raise ConfigError(f"cannot open MAVLink signing key {p}: {exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"MAVLink signing key {p} is not a regular file")
        if st.st_mode & 0o077:
            raise ConfigError(f"MAVLink signing key {p} has mode {stat.S_IMODE(st.st_mode):04o}: "
                              f"it must be readable by its owner only (chmod 600 {p})")
        data = os.read(fd, 4 * KEY_BYTES + 2)
    finally:
        os.close(fd)
    return _parse_key(data, p)


def write_key(path: str | os.PathLike[str], key: bytes) -> None:
    """Write ``key`` to a new file, mode 0600 from the start (parents 0700); never overwrite."""
    if len(key) != KEY_BYTES:
        raise ConfigError(f"a MAVLink signing key has {KEY_BYTES} bytes, not {len(key)}")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        os.write(fd, (key.hex() + "\n").encode("ascii"))
    finally:
        os.close(fd)


def ensure_key(path: str | os.PathLike[str]) -> tuple[bytes, bool]:
    """The key at ``path``, created (32 random bytes, mode 0600) if absent; ``(key, created)``.

    Raises
    ------
    ConfigError
        An existing file is unusable (see :func:`read_key`) or the file cannot be created.
    """
    p = Path(path)
    try:
        write_key(p, secrets.token_bytes(KEY_BYTES))
    except FileExistsError:
        return read_key(p), False
    except OSError as exc:
        raise ConfigError(f"cannot create MAVLink signing key {p}: {exc}") from None
    log.info("created MAVLink signing key %s", p)
    return read_key(p), True


# --------------------------------------------------------------------------- signing


class SignedMAVLink(mav.MAVLink):  # type: ignore[misc]
    """pymavlink's MAVLink 2 encoder/parser with a verify-first signature check.

    ``bad_signatures`` counts signed messages refused (wrong key, or a replayed or old
    timestamp); pymavlink's ``signing.reject_count`` counts every refused message, unsigned
    ones included.
    """

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.bad_signatures = 0

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        sg = self.signing
        digest = hashlib.sha256(sg.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self.bad_signatures += 1
            return False
        link_id = msgbuf[-13]
        timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (link_id, srcSystem, srcComponent)
        last = sg.stream_timestamps.get(stream)
        if (last is not None and timestamp <= last) or \
                (last is None and timestamp + NEW_STREAM_WINDOW < sg.timestamp):
            self.bad_signatures += 1  # a replay, or a stream starting more than 60 s ago
            return False
        sg.stream_timestamps[stream] = timestamp
        sg.timestamp = max(sg.timestamp, timestamp)
        return True


def _allow_unsigned(_mav: Any, msg_id: int) -> bool:
    return msg_id in ALLOWED_UNSIGNED


def enable_signing(m: mav.MAVLink, key: bytes, link_id: int = 0, *, sign_outgoing: bool = True,
                   stream_timestamps: dict[tuple[int, int, int], int] | None = None) -> None:
    """Turn signing on for an encoder and/or parser (what mavutil's ``setup_signing`` does).

    Parameters
    ----------
    m
        A :class:`SignedMAVLink` (a plain ``MAVLink`` works, with pymavlink's weaker check).
    key
        The 32-byte secret.
    link_id
        Our link id in the signature trailer (0..255).
    sign_outgoing
        Sign what ``m`` encodes.
    stream_timestamps
        A dict shared between parsers (the simulated vehicle's one per peer), so a message
        replayed from another socket is refused like one replayed on the same.
    """
    if len(key) != KEY_BYTES:
        raise ConfigError(f"a MAVLink signing key has {KEY_BYTES} bytes, not {len(key)}")
    if not 0 <= link_id <= 255:
        raise ConfigError(f"MAVLink signing link id {link_id} is not in 0..255")
    sg = m.signing
    sg.secret_key = bytes(key)
    sg.link_id = int(link_id)
    sg.sign_outgoing = sign_outgoing
    sg.allow_unsigned_callback = _allow_unsigned
    sg.timestamp = max(sg.timestamp, signing_timestamp())
    if stream_timestamps is not None:
        sg.stream_timestamps = stream_timestamps


def refresh_timestamp(m: mav.MAVLink) -> None:
    """Keep the outgoing signing timestamp at least at wall time (the spec's requirement)."""
    if m.signing.sign_outgoing:
        m.signing.timestamp = max(m.signing.timestamp, signing_timestamp())


def is_signature_reject(msg: Any) -> bool:
    """Is this BAD_DATA a message the signing check refused (unsigned or badly signed)?"""
    return msg.get_type() == "BAD_DATA" and _REJECT_REASON in str(getattr(msg, "reason", ""))
