"""NatNet, OptiTrack Motive's streaming protocol: packet layouts, a strict parser and an encoder.

Pure: bytes in, frozen dataclasses out (and back).  Nothing here touches a socket.

Wire format (little-endian throughout).  Every packet is a 4-byte header, ``uint16`` message id
and ``uint16`` payload size, followed by the payload:

* ``NAT_CONNECT`` (client -> server, command port): a ``"Ping"`` sender record; NatNet 4 clients
  put the bitstream version they want at bytes 265..268.
* ``NAT_SERVERINFO`` (server -> client): ``char[256]`` application name, ``uint8[4]`` application
  version, ``uint8[4]`` NatNet version; from NatNet 3.0 on followed by ``uint64`` high-resolution
  clock frequency (ticks per second), ``uint16`` data port, ``uint8`` multicast flag and
  ``uint8[4]`` multicast group address.
* ``NAT_MODELDEF``: ``int32`` dataset count, then per dataset an ``int32`` type (0 marker set,
  1 rigid body, 2 skeleton, 3 force plate, 4 device, 5 camera, 6 asset), from NatNet 4.1 on an
  ``int32`` byte count, and the description.
* ``NAT_FRAMEOFDATA``: ``int32`` frame number, then the sections marker sets, legacy "other"
  markers, rigid bodies, skeletons, assets (4.1+), labeled markers, force plates and devices, each
  an ``int32`` count (from 4.1 on also an ``int32`` byte count), then the suffix: ``uint32``
  timecode and sub-frame, ``float64`` timestamp (s), ``uint64`` camera mid-exposure, camera
  data-received and transmit timestamps (clock ticks), from 4.1 on ``uint32`` precision timestamp
  seconds and fractional seconds, and ``int16`` frame parameters.
* A rigid body (NatNet 3.0+): ``int32`` id, ``float32[3]`` position (m), ``float32[4]``
  quaternion ``(qx, qy, qz, qw)``, ``float32`` mean marker error (m), ``int16`` params whose bit 0
  says the body was tracked in this frame.

Positions and quaternions are in Motive's own frame (Y-up by default); :mod:`.frames` converts.

The parser trusts nothing: every count is bounded by the bytes that remain, every string by
:data:`MAX_NAME_BYTES`, every declared size is checked against the packet, and any inconsistency
raises :class:`~common.errors.MocapError` (and nothing else).
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

from common.errors import MocapError

# --------------------------------------------------------------------------- message ids

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

MESSAGE_NAMES: dict[int, str] = {
    NAT_CONNECT: "NAT_CONNECT",
    NAT_SERVERINFO: "NAT_SERVERINFO",
    NAT_REQUEST: "NAT_REQUEST",
    NAT_RESPONSE: "NAT_RESPONSE",
    NAT_REQUEST_MODELDEF: "NAT_REQUEST_MODELDEF",
    NAT_MODELDEF: "NAT_MODELDEF",
    NAT_REQUEST_FRAMEOFDATA: "NAT_REQUEST_FRAMEOFDATA",
    NAT_FRAMEOFDATA: "NAT_FRAMEOFDATA",
    NAT_MESSAGESTRING: "NAT_MESSAGESTRING",
    NAT_DISCONNECT: "NAT_DISCONNECT",
    NAT_KEEPALIVE: "NAT_KEEPALIVE",
    NAT_UNRECOGNIZED_REQUEST: "NAT_UNRECOGNIZED_REQUEST",
}

#: Dataset types of a model definition.
DATASET_MARKERSET = 0
DATASET_RIGIDBODY = 1
DATASET_SKELETON = 2
DATASET_FORCEPLATE = 3
DATASET_DEVICE = 4
DATASET_CAMERA = 5
DATASET_ASSET = 6

HEADER = struct.Struct("<HH")
#: Largest payload the ``uint16`` size field can describe.
MAX_PAYLOAD_BYTES = 0xFFFF
#: Largest datagram accepted (an IPv4 UDP payload cannot be larger).
MAX_PACKET_BYTES = 65507
#: Longest NUL-terminated name accepted (Motive's MAX_NAMELENGTH).
MAX_NAME_BYTES = 256
SERVER_NAME_BYTES = 256
#: Bytes of one rigid body record in NatNet 3.0+.
RIGID_BODY_BYTES = 38
#: Bytes of one labeled marker record in NatNet 3.0+.
LABELED_MARKER_BYTES = 26
#: Size of the connect request the NatNet 4 SDK sends (version at bytes 265..268).
CONNECT_PAYLOAD_BYTES = 271
DEFAULT_MULTICAST = "239.255.42.99"
DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511

_I32 = struct.Struct("<i")
_COUNT_SIZE = struct.Struct("<ii")
_U32 = struct.Struct("<I")
_I16 = struct.Struct("<h")
_U16 = struct.Struct("<H")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_V3 = struct.Struct("<fff")
_RB = struct.Struct("<i3f4ffh")  # id, position, quaternion, mean error, params: 38 bytes
_LM = struct.Struct("<i3ffhf")  # id, position, size, params, residual: 26 bytes
_ASSET_RB = _RB
_ASSET_MK = _LM
_SUFFIX_30 = struct.Struct("<IIdQQQ")  # timecode, sub, timestamp, 3 hi-res stamps: 40 bytes
_PREC = struct.Struct("<II")
_SENDER = struct.Struct(f"<{SERVER_NAME_BYTES}s4B4B")
_CONN_INFO = struct.Struct("<QHB4s")
assert _RB.size == RIGID_BODY_BYTES and _LM.size == LABELED_MARKER_BYTES


# --------------------------------------------------------------------------- versions


class Version(NamedTuple):
    """A NatNet bitstream version ``major.minor.build.revision`` (compares as a tuple)."""

    major: int
    minor: int
    build: int = 0
    revision: int = 0

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.build}.{self.revision}"

    @property
    def short(self) -> tuple[int, int]:
        return (self.major, self.minor)

    @classmethod
    def parse(cls, text: str) -> Version:
        """``"4.1"`` or ``"4.1.0.0"`` -> :class:`Version`; raises :class:`MocapError`."""
        try:
            parts = [int(p) for p in str(text).split(".")]
        except ValueError:
            raise MocapError(f"NatNet version {text!r} is not like 4.1") from None
        if not 2 <= len(parts) <= 4 or any(not 0 <= p <= 255 for p in parts):
            raise MocapError(f"NatNet version {text!r} is not like 4.1")
        return cls(*parts)  # type: ignore[arg-type]


V3_0 = Version(3, 0)
V3_1 = Version(3, 1)
V4_0 = Version(4, 0)
V4_1 = Version(4, 1)
#: The bitstream versions this module reads and writes with exact layouts.
SUPPORTED_VERSIONS: tuple[Version, ...] = (V3_0, V3_1, V4_0, V4_1)


def check_version(version: Version) -> Version:
    """Return ``version`` if it can be parsed, else raise :class:`MocapError`.

    NatNet 3.0 to 4.x are accepted; 4.2+ are read with the 4.1 layout (their additions are at
    the end of the suffix, which the parser then tolerates).
    """
    if version.major == 3 or (version.major == 4):
        return version
    raise MocapError(
        f"NatNet bitstream {version} is not supported (supported: 3.0, 3.1, 4.0, 4.1)"
    )


def _has_sizes(v: Version) -> bool:
    return v >= V4_1


def _is_exact(v: Version) -> bool:
    return v.short in {s.short for s in SUPPORTED_VERSIONS}


# --------------------------------------------------------------------------- data types

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class ServerInfo:
    """What ``NAT_SERVERINFO`` says about the server.

    ``clock_frequency_hz`` is the tick rate of the frame timestamps; ``data_port``,
    ``multicast`` and ``multicast_address`` describe how it streams (NatNet 3.0+, else ``None``).
    """

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: Version
    clock_frequency_hz: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_address: str | None = None


@dataclass(frozen=True, slots=True)
class ConnectRequest:
    """A client's ``NAT_CONNECT``: the bitstream version it asks for, if any."""

    requested_version: Version | None = None


@dataclass(frozen=True, slots=True)
class RigidBody:
    """One rigid body of a frame, in Motive's frame.

    ``position`` m, ``orientation`` ``(qx, qy, qz, qw)``, ``mean_error_m`` the mean marker
    residual, ``params`` the raw flags (bit 0: tracked in this frame).
    """

    id: int
    position: Vec3
    orientation: Quat
    mean_error_m: float = 0.0
    params: int = 1

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & 0x01)


@dataclass(frozen=True, slots=True)
class MarkerSet:
    """A named marker set and its marker positions (m, Motive frame)."""

    name: str
    markers: tuple[Vec3, ...] = ()


@dataclass(frozen=True, slots=True)
class Skeleton:
    """A skeleton: its id and bones (rigid bodies)."""

    id: int
    bones: tuple[RigidBody, ...] = ()


@dataclass(frozen=True, slots=True)
class LabeledMarker:
    """A labeled marker: id, position (m), size (m), params and residual (m)."""

    id: int
    position: Vec3
    size_m: float = 0.014
    params: int = 0
    residual_m: float = 0.0


@dataclass(frozen=True, slots=True)
class Asset:
    """A NatNet 4.1 asset (trained marker set): its rigid bodies and markers."""

    id: int
    rigid_bodies: tuple[RigidBody, ...] = ()
    markers: tuple[LabeledMarker, ...] = ()


@dataclass(frozen=True, slots=True)
class AnalogDevice:
    """A force plate or other device: ``channels[c]`` the samples of channel ``c`` this frame."""

    id: int
    channels: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True, slots=True)
class FrameOfData:
    """One ``NAT_FRAMEOFDATA``.

    The parser keeps marker sets and rigid bodies and only counts the sections it skips
    (``n_*``); the encoder writes the ``skeletons`` ... ``devices`` given.  Timestamps:
    ``timestamp_s`` seconds since Motive started; ``stamp_*`` in ticks of the server's
    high-resolution clock (:attr:`ServerInfo.clock_frequency_hz`).
    """

    frame_number: int
    rigid_bodies: tuple[RigidBody, ...] = ()
    marker_sets: tuple[MarkerSet, ...] = ()
    other_markers: tuple[Vec3, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogDevice, ...] = ()
    devices: tuple[AnalogDevice, ...] = ()
    timecode: int = 0
    timecode_sub: int = 0
    timestamp_s: float = 0.0
    stamp_camera_mid_exposure: int = 0
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_s: int = 0
    precision_timestamp_frac: int = 0
    params: int = 0
    n_skeletons: int = 0
    n_assets: int = 0
    n_labeled_markers: int = 0
    n_force_plates: int = 0
    n_devices: int = 0

    def latency_s(self, clock_frequency_hz: int | None) -> float | None:
        """Motive's reported latency: mid-exposure to transmit (s), or ``None`` if unknown."""
        if not clock_frequency_hz or clock_frequency_hz <= 0:
            return None
        a, b = self.stamp_camera_mid_exposure, self.stamp_transmit
        if a <= 0 or b < a:
            return None
        return (b - a) / clock_frequency_hz

    def body(self, body_id: int) -> RigidBody | None:
        """The rigid body with ``body_id``, or ``None``."""
        for rb in self.rigid_bodies:
            if rb.id == body_id:
                return rb
        return None


@dataclass(frozen=True, slots=True)
class RigidBodyDescription:
    """A rigid body of the model definitions: name, streaming id, parent, pivot offset (m).

    ``markers`` are the marker offsets (m, body frame) with their active labels and names.
    """

    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    marker_offsets: tuple[Vec3, ...] = ()
    marker_labels: tuple[int, ...] = ()
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class ModelDefinitions:
    """Parsed ``NAT_MODELDEF``: rigid bodies (also inside skeletons) and other dataset names.

    ``complete`` is ``False`` when a dataset of a type this parser cannot walk stopped it
    early (only possible before NatNet 4.1, which carries sizes).
    """

    rigid_bodies: tuple[RigidBodyDescription, ...] = ()
    marker_set_names: tuple[str, ...] = ()
    skeleton_names: tuple[str, ...] = ()
    other_datasets: int = 0
    complete: bool = True

    def by_name(self, name: str) -> RigidBodyDescription | None:
        for rb in self.rigid_bodies:
            if rb.name == name:
                return rb
        return None

    def by_id(self, body_id: int) -> RigidBodyDescription | None:
        for rb in self.rigid_bodies:
            if rb.id == body_id:
                return rb
        return None


@dataclass(frozen=True, slots=True)
class Packet:
    """A packet split into message id and payload (``payload`` is a view, no copy)."""

    message_id: int
    payload: memoryview = field(repr=False)

    @property
    def name(self) -> str:
        return MESSAGE_NAMES.get(self.message_id, f"unknown({self.message_id})")


# --------------------------------------------------------------------------- reading


class _Reader:
    """Bounds-checked cursor over a payload; every failure is a :class:`MocapError`."""

    __slots__ = ("buf", "end", "pos", "what")

    def __init__(self, buf: memoryview, what: str) -> None:
        self.buf = buf
        self.pos = 0
        self.end = len(buf)
        self.what = what

    @property
    def left(self) -> int:
        return self.end - self.pos

    def need(self, n: int, field_name: str) -> None:
        if n < 0 or self.pos + n > self.end:
            raise MocapError(
                f"{self.what}: truncated at {field_name} (needs {n} bytes at offset {self.pos}, "
                f"{self.left} left)"
            )

    def unpack(self, st: struct.Struct, field_name: str) -> tuple:
        # The view ends where the payload ends, so struct's own bounds check is the check.
        try:
            out = st.unpack_from(self.buf, self.pos)
        except struct.error:
            self.need(st.size, field_name)
            raise MocapError(f"{self.what}: cannot read {field_name}") from None
        self.pos += st.size
        return out

    def i32(self, field_name: str) -> int:
        try:
            (v,) = _I32.unpack_from(self.buf, self.pos)
        except struct.error:
            self.need(4, field_name)
            raise MocapError(f"{self.what}: cannot read {field_name}") from None
        self.pos += 4
        return v

    def count(self, field_name: str, min_item_bytes: int) -> int:
        """An ``int32`` element count, rejected when negative or more than the bytes can hold."""
        n = self.i32(field_name)
        if n < 0:
            raise MocapError(f"{self.what}: {field_name} is negative ({n})")
        if min_item_bytes > 0 and n * min_item_bytes > self.left:
            raise MocapError(
                f"{self.what}: {field_name} {n} cannot fit in the {self.left} bytes left"
            )
        return n

    def skip(self, n: int, field_name: str) -> None:
        self.need(n, field_name)
        self.pos += n

    def cstring(self, field_name: str) -> str:
        """A NUL-terminated UTF-8 string of at most :data:`MAX_NAME_BYTES` bytes."""
        limit = min(self.end, self.pos + MAX_NAME_BYTES)
        raw = bytes(self.buf[self.pos : limit])
        nul = raw.find(b"\0")
        if nul < 0:
            if limit == self.end:
                raise MocapError(f"{self.what}: {field_name} is not NUL-terminated")
            raise MocapError(f"{self.what}: {field_name} longer than {MAX_NAME_BYTES} bytes")
        self.pos += nul + 1
        try:
            return raw[:nul].decode("utf-8")
        except UnicodeDecodeError:
            raise MocapError(f"{self.what}: {field_name} is not valid UTF-8") from None


def split_packet(data: bytes | bytearray | memoryview, strict: bool = True) -> Packet:
    """Split a datagram into message id and payload.

    Parameters
    ----------
    data
        The whole datagram.
    strict
        Require the declared payload size to match the datagram exactly (server packets).  With
        ``False`` extra trailing bytes are ignored: the NatNet SDK's own clients append a NUL
        to requests whose declared size is 0.

    Raises
    ------
    MocapError
        Shorter than a header, larger than :data:`MAX_PACKET_BYTES`, truncated (declared size
        larger than the datagram) or, when strict, oversized (trailing bytes).
    """
    view = memoryview(data)
    if view.ndim != 1 or view.itemsize != 1:
        view = view.cast("B")
    n = len(view)
    if n < HEADER.size:
        raise MocapError(f"packet of {n} bytes is shorter than the 4-byte header")
    if n > MAX_PACKET_BYTES:
        raise MocapError(f"packet of {n} bytes is larger than {MAX_PACKET_BYTES}")
    msg_id, size = HEADER.unpack_from(view, 0)
    if HEADER.size + size > n:
        raise MocapError(
            f"truncated {MESSAGE_NAMES.get(msg_id, msg_id)}: header says {size} payload bytes, "
            f"datagram has {n - HEADER.size}"
        )
    if strict and HEADER.size + size < n:
        raise MocapError(
            f"oversized {MESSAGE_NAMES.get(msg_id, msg_id)}: {n - HEADER.size - size} bytes "
            f"after the {size} the header declares"
        )
    return Packet(msg_id, view[HEADER.size : HEADER.size + size])


def parse_server_info(payload: bytes | memoryview) -> ServerInfo:
    """Parse a ``NAT_SERVERINFO`` payload.

    Raises
    ------
    MocapError
        Truncated, a bad name, or a NatNet version this module cannot read.
    """
    r = _Reader(memoryview(payload), "NAT_SERVERINFO")
    name_raw, a0, a1, a2, a3, n0, n1, n2, n3 = r.unpack(_SENDER, "sender")
    nul = name_raw.find(b"\0")
    if nul < 0:
        raise MocapError("NAT_SERVERINFO: application name is not NUL-terminated")
    try:
        app_name = name_raw[:nul].decode("utf-8")
    except UnicodeDecodeError:
        raise MocapError("NAT_SERVERINFO: application name is not valid UTF-8") from None
    version = Version(n0, n1, n2, n3)
    check_version(version)
    freq = port = mcast = addr = None
    if version.major >= 3:
        if r.left >= _CONN_INFO.size:
            f, p, m, a = r.unpack(_CONN_INFO, "connection info")
            if m not in (0, 1):
                raise MocapError(f"NAT_SERVERINFO: multicast flag is {m}, not 0 or 1")
            freq, port, mcast = int(f), int(p), bool(m)
            addr = socket.inet_ntoa(a)
        elif r.left:
            raise MocapError(f"NAT_SERVERINFO: {r.left} stray bytes where connection info goes")
    return ServerInfo(app_name, (a0, a1, a2, a3), version, freq, port, mcast, addr)


def parse_connect(payload: bytes | memoryview) -> ConnectRequest:
    """Parse a client's ``NAT_CONNECT`` payload (lenient: old clients send just ``"Ping"``)."""
    view = memoryview(payload)
    if len(view) >= 269:
        req = Version(*view[265:269])
        if req.major in (3, 4):
            return ConnectRequest(req)
    return ConnectRequest(None)


def _read_rigid_body(r: _Reader) -> RigidBody:
    rid, x, y, z, qx, qy, qz, qw, err, params = r.unpack(_RB, "rigid body")
    return RigidBody(rid, (x, y, z), (qx, qy, qz, qw), err, params & 0xFFFF)


def _section(r: _Reader, v: Version, name: str, min_item_bytes: int) -> tuple[int, int | None]:
    """Read a section's count and, in NatNet 4.1+, its byte count; returns (count, end)."""
    if not _has_sizes(v):
        return r.count(f"{name} count", min_item_bytes), None
    n, size = r.unpack(_COUNT_SIZE, f"{name} count")
    left = r.end - r.pos
    if n < 0:
        raise MocapError(f"{r.what}: {name} count is negative ({n})")
    if size < 0 or size > left:
        raise MocapError(f"{r.what}: {name} byte count {size} exceeds the {left} bytes left")
    if n * min_item_bytes > size:
        raise MocapError(f"{r.what}: {name} count {n} cannot fit in its {size} bytes")
    return n, r.pos + size


def _end_section(r: _Reader, name: str, end: int | None) -> None:
    if end is not None and r.pos != end:
        raise MocapError(
            f"{r.what}: {name} section does not match its declared byte count "
            f"({r.pos - end:+d} bytes)"
        )


def _skip_analog(r: _Reader, name: str, n: int) -> None:
    for _ in range(n):
        r.skip(4, f"{name} id")
        channels = r.count(f"{name} channel count", 4)
        for _c in range(channels):
            samples = r.count(f"{name} sample count", 4)
            r.skip(4 * samples, f"{name} samples")


def parse_frame(payload: bytes | memoryview, version: Version) -> FrameOfData:
    """Parse a ``NAT_FRAMEOFDATA`` payload of bitstream ``version``.

    Marker sets and rigid bodies are decoded; skeletons, assets, labeled markers, force plates
    and devices are walked (or, in 4.1+, skipped by their byte counts) and counted.

    Raises
    ------
    MocapError
        Any truncation, impossible count, section size mismatch, or trailing bytes.
    """
    check_version(version)
    v = version
    r = _Reader(memoryview(payload), "NAT_FRAMEOFDATA")
    frame_number = r.i32("frame number")

    n, end = _section(r, v, "marker set", 5)
    marker_sets = []
    for _ in range(n):
        name = r.cstring("marker set name")
        m = r.count("marker count", 12)
        pts = tuple(r.unpack(_V3, "marker") for _k in range(m))
        marker_sets.append(MarkerSet(name, pts))
    _end_section(r, "marker set", end)

    n, end = _section(r, v, "other marker", 12)
    others = tuple(r.unpack(_V3, "other marker") for _ in range(n))
    _end_section(r, "other marker", end)

    n, end = _section(r, v, "rigid body", RIGID_BODY_BYTES)
    bodies = tuple(_read_rigid_body(r) for _ in range(n))
    _end_section(r, "rigid body", end)

    n_skel, end = _section(r, v, "skeleton", 8)
    if end is not None:
        r.pos = end
    else:
        for _ in range(n_skel):
            r.skip(4, "skeleton id")
            bones = r.count("skeleton bone count", RIGID_BODY_BYTES)
            r.skip(bones * RIGID_BODY_BYTES, "skeleton bones")

    n_assets = 0
    if _has_sizes(v):
        n_assets, end = _section(r, v, "asset", 12)
        r.pos = end  # type: ignore[assignment]

    n_lm, end = _section(r, v, "labeled marker", LABELED_MARKER_BYTES)
    r.skip(n_lm * LABELED_MARKER_BYTES, "labeled markers")
    _end_section(r, "labeled marker", end)

    n_fp, end = _section(r, v, "force plate", 8)
    if end is not None:
        r.pos = end
    else:
        _skip_analog(r, "force plate", n_fp)

    n_dev, end = _section(r, v, "device", 8)
    if end is not None:
        r.pos = end
    else:
        _skip_analog(r, "device", n_dev)

    tc, tcs, ts, s_mid, s_recv, s_tx = r.unpack(_SUFFIX_30, "frame suffix")
    p_s = p_f = 0
    if _has_sizes(v):
        p_s, p_f = r.unpack(_PREC, "precision timestamp")
    (params,) = r.unpack(_I16, "frame params")
    if r.left and _is_exact(v):
        raise MocapError(f"NAT_FRAMEOFDATA: {r.left} trailing bytes after the frame suffix")
    return FrameOfData(
        frame_number=frame_number,
        rigid_bodies=bodies,
        marker_sets=tuple(marker_sets),
        other_markers=others,
        timecode=tc,
        timecode_sub=tcs,
        timestamp_s=ts,
        stamp_camera_mid_exposure=s_mid,
        stamp_data_received=s_recv,
        stamp_transmit=s_tx,
        precision_timestamp_s=p_s,
        precision_timestamp_frac=p_f,
        params=params & 0xFFFF,
        n_skeletons=n_skel,
        n_assets=n_assets,
        n_labeled_markers=n_lm,
        n_force_plates=n_fp,
        n_devices=n_dev,
    )


def _read_rb_description(r: _Reader, v: Version) -> RigidBodyDescription:
    name = r.cstring("rigid body name")
    rid = r.i32("rigid body id")
    parent = r.i32("rigid body parent id")
    offset = r.unpack(_V3, "rigid body offset")
    if v >= Version(4, 2):
        r.skip(16, "rigid body orientation")  # NatNet 4.2 added the pivot orientation
    n = r.count("rigid body marker count", 16)
    offsets = tuple(r.unpack(_V3, "marker offset") for _ in range(n))
    labels = tuple(r.i32("marker active label") for _ in range(n))
    names: tuple[str, ...] = ()
    if v.major >= 4:
        names = tuple(r.cstring("marker name") for _ in range(n))
    return RigidBodyDescription(name, rid, parent, offset, offsets, labels, names)


def _skip_force_plate_description(r: _Reader) -> None:
    r.skip(4, "force plate id")
    r.cstring("force plate serial")
    r.skip(4 * (2 + 3 + 144 + 12 + 2), "force plate geometry")
    n = r.count("force plate channel count", 1)
    for _ in range(n):
        r.cstring("force plate channel name")


def _skip_device_description(r: _Reader) -> None:
    r.skip(4, "device id")
    r.cstring("device name")
    r.cstring("device serial")
    r.skip(8, "device types")
    n = r.count("device channel count", 1)
    for _ in range(n):
        r.cstring("device channel name")


def parse_model_def(payload: bytes | memoryview, version: Version) -> ModelDefinitions:
    """Parse a ``NAT_MODELDEF`` payload of bitstream ``version``.

    Rigid bodies (stand-alone and skeleton bones) are decoded; other datasets are walked or,
    in 4.1+, skipped by their byte counts.

    Raises
    ------
    MocapError
        Truncated or inconsistent descriptions.
    """
    check_version(version)
    v = version
    r = _Reader(memoryview(payload), "NAT_MODELDEF")
    n = r.count("dataset count", 4)
    bodies: list[RigidBodyDescription] = []
    marker_sets: list[str] = []
    skeletons: list[str] = []
    other = 0
    for _ in range(n):
        kind = r.i32("dataset type")
        end: int | None = None
        if _has_sizes(v):
            size = r.i32("dataset byte count")
            if size < 0 or size > r.left:
                raise MocapError(f"NAT_MODELDEF: dataset byte count {size} exceeds {r.left} left")
            end = r.pos + size
        if kind == DATASET_MARKERSET:
            marker_sets.append(r.cstring("marker set name"))
            m = r.count("marker set marker count", 1)
            for _k in range(m):
                r.cstring("marker name")
        elif kind == DATASET_RIGIDBODY:
            bodies.append(_read_rb_description(r, v))
        elif kind == DATASET_SKELETON:
            skeletons.append(r.cstring("skeleton name"))
            r.skip(4, "skeleton id")
            bones = r.count("skeleton bone count", 21)
            bodies.extend(_read_rb_description(r, v) for _k in range(bones))
        elif end is not None:
            other += 1
            r.pos = end
        elif kind == DATASET_FORCEPLATE:
            other += 1
            _skip_force_plate_description(r)
        elif kind == DATASET_DEVICE:
            other += 1
            _skip_device_description(r)
        elif kind == DATASET_CAMERA:
            other += 1
            r.cstring("camera name")
            r.skip(28, "camera pose")
        else:
            # Without sizes an unknown dataset cannot be stepped over: keep what was read.
            return ModelDefinitions(tuple(bodies), tuple(marker_sets), tuple(skeletons),
                                    other, complete=False)
        if end is not None and r.pos != end:
            raise MocapError(
                f"NAT_MODELDEF: dataset of type {kind} used {r.pos - (end - size)} bytes, "
                f"declared {size}"
            )
    if r.left and _is_exact(v):
        raise MocapError(f"NAT_MODELDEF: {r.left} trailing bytes after {n} datasets")
    return ModelDefinitions(tuple(bodies), tuple(marker_sets), tuple(skeletons), other)


def parse_string(payload: bytes | memoryview) -> str:
    """A NUL-terminated (or bare) string payload: responses, message strings, requests."""
    raw = bytes(payload[:MAX_PAYLOAD_BYTES])
    nul = raw.find(b"\0")
    if nul >= 0:
        raw = raw[:nul]
    return raw.decode("utf-8", errors="replace")


# --------------------------------------------------------------------------- writing


def encode_packet(message_id: int, payload: bytes = b"") -> bytes:
    """Header + payload; raises :class:`MocapError` if the payload does not fit ``uint16``."""
    if not 0 <= message_id <= 0xFFFF:
        raise MocapError(f"message id {message_id} does not fit uint16")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MocapError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return HEADER.pack(message_id, len(payload)) + payload


def _cstr(text: str) -> bytes:
    raw = text.encode("utf-8")
    if b"\0" in raw or len(raw) >= MAX_NAME_BYTES:
        raise MocapError(f"name {text!r} has a NUL or is longer than {MAX_NAME_BYTES - 1} bytes")
    return raw + b"\0"


def build_connect(requested_version: Version | None = None) -> bytes:
    """A ``NAT_CONNECT`` packet as the NatNet 4 SDK sends it (``Ping`` + wanted version)."""
    body = bytearray(CONNECT_PAYLOAD_BYTES)
    body[0:4] = b"Ping"
    if requested_version is not None:
        body[265:269] = bytes(requested_version)
    return encode_packet(NAT_CONNECT, bytes(body))


def build_request(message_id: int, text: str = "") -> bytes:
    """A request without payload (model definitions, keep-alive) or a string command."""
    if message_id == NAT_REQUEST or text:
        return encode_packet(message_id, text.encode("utf-8") + b"\0")
    return encode_packet(message_id, b"")


def build_server_info(info: ServerInfo) -> bytes:
    """A ``NAT_SERVERINFO`` packet (with connection info for NatNet 3.0+)."""
    name = info.app_name.encode("utf-8")[: SERVER_NAME_BYTES - 1]
    body = _SENDER.pack(name.ljust(SERVER_NAME_BYTES, b"\0"), *info.app_version,
                        *tuple(info.natnet_version))
    if info.natnet_version.major >= 3:
        body += _CONN_INFO.pack(
            int(info.clock_frequency_hz or 0),
            int(info.data_port or 0),
            1 if info.multicast else 0,
            socket.inet_aton(info.multicast_address or "0.0.0.0"),
        )
    return encode_packet(NAT_SERVERINFO, body)


def _pack_rb(rb: RigidBody) -> bytes:
    return _RB.pack(rb.id, *rb.position, *rb.orientation, rb.mean_error_m, _s16(rb.params))


def _s16(v: int) -> int:
    v &= 0xFFFF
    return v - 0x10000 if v >= 0x8000 else v


def _pack_lm(m: LabeledMarker) -> bytes:
    return _LM.pack(m.id, *m.position, m.size_m, _s16(m.params), m.residual_m)


def _pack_analog(d: AnalogDevice) -> bytes:
    out = bytearray(struct.pack("<ii", d.id, len(d.channels)))
    for ch in d.channels:
        out += struct.pack(f"<i{len(ch)}f", len(ch), *ch)
    return bytes(out)


def _emit(out: bytearray, v: Version, count: int, body: bytes) -> None:
    out += _I32.pack(count)
    if _has_sizes(v):
        out += _I32.pack(len(body))
    out += body


def build_frame(frame: FrameOfData, version: Version) -> bytes:
    """A ``NAT_FRAMEOFDATA`` packet of bitstream ``version`` (one of :data:`SUPPORTED_VERSIONS`)."""
    check_version(version)
    v = version
    out = bytearray(_I32.pack(frame.frame_number))
    body = bytearray()
    for ms in frame.marker_sets:
        body += _cstr(ms.name) + _I32.pack(len(ms.markers))
        for p in ms.markers:
            body += _V3.pack(*p)
    _emit(out, v, len(frame.marker_sets), bytes(body))
    _emit(out, v, len(frame.other_markers), b"".join(_V3.pack(*p) for p in frame.other_markers))
    _emit(out, v, len(frame.rigid_bodies), b"".join(_pack_rb(rb) for rb in frame.rigid_bodies))
    body = bytearray()
    for sk in frame.skeletons:
        body += struct.pack("<ii", sk.id, len(sk.bones))
        body += b"".join(_pack_rb(b) for b in sk.bones)
    _emit(out, v, len(frame.skeletons), bytes(body))
    if _has_sizes(v):
        body = bytearray()
        for a in frame.assets:
            body += struct.pack("<ii", a.id, len(a.rigid_bodies))
            body += b"".join(_pack_rb(b) for b in a.rigid_bodies)
            body += _I32.pack(len(a.markers)) + b"".join(_pack_lm(m) for m in a.markers)
        _emit(out, v, len(frame.assets), bytes(body))
    _emit(out, v, len(frame.labeled_markers),
          b"".join(_pack_lm(m) for m in frame.labeled_markers))
    _emit(out, v, len(frame.force_plates), b"".join(_pack_analog(d) for d in frame.force_plates))
    _emit(out, v, len(frame.devices), b"".join(_pack_analog(d) for d in frame.devices))
    out += _SUFFIX_30.pack(
        frame.timecode & 0xFFFFFFFF, frame.timecode_sub & 0xFFFFFFFF, frame.timestamp_s,
        frame.stamp_camera_mid_exposure, frame.stamp_data_received, frame.stamp_transmit,
    )
    if _has_sizes(v):
        out += _PREC.pack(frame.precision_timestamp_s, frame.precision_timestamp_frac)
    out += _I16.pack(_s16(frame.params))
    return encode_packet(NAT_FRAMEOFDATA, bytes(out))


def _pack_rb_description(d: RigidBodyDescription, v: Version) -> bytes:
    n = len(d.marker_offsets)
    labels = d.marker_labels or tuple(range(1, n + 1))
    names = d.marker_names or tuple(f"Marker{i + 1}" for i in range(n))
    if len(labels) != n or len(names) != n:
        raise MocapError(f"rigid body {d.name!r}: marker offsets, labels and names differ in size")
    out = bytearray(_cstr(d.name) + struct.pack("<ii3f", d.id, d.parent_id, *d.offset))
    out += _I32.pack(n)
    out += b"".join(_V3.pack(*p) for p in d.marker_offsets)
    out += b"".join(_I32.pack(x) for x in labels)
    if v.major >= 4:
        out += b"".join(_cstr(s) for s in names)
    return bytes(out)


def build_model_def(
    rigid_bodies: tuple[RigidBodyDescription, ...] | list[RigidBodyDescription],
    version: Version,
    marker_sets: tuple[MarkerSet, ...] | list[MarkerSet] = (),
    cameras: tuple[tuple[str, Vec3, Quat], ...] | list[tuple[str, Vec3, Quat]] = (),
) -> bytes:
    """A ``NAT_MODELDEF`` packet: marker sets (names), rigid bodies and cameras."""
    check_version(version)
    datasets: list[tuple[int, bytes]] = []
    for ms in marker_sets:
        body = _cstr(ms.name) + _I32.pack(len(ms.markers))
        body += b"".join(_cstr(f"{ms.name}_{i + 1}") for i in range(len(ms.markers)))
        datasets.append((DATASET_MARKERSET, body))
    for d in rigid_bodies:
        datasets.append((DATASET_RIGIDBODY, _pack_rb_description(d, version)))
    for name, pos, quat in cameras:
        datasets.append((DATASET_CAMERA, _cstr(name) + struct.pack("<3f4f", *pos, *quat)))
    out = bytearray(_I32.pack(len(datasets)))
    for kind, body in datasets:
        out += _I32.pack(kind)
        if _has_sizes(version):
            out += _I32.pack(len(body))
        out += body
    return encode_packet(NAT_MODELDEF, bytes(out))
