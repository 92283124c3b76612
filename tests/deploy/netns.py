"""Two test hosts on one machine: network namespaces ``ground`` and ``onboard`` joined by veths.

Each :class:`TwoHosts` makes ``flexhil-ground-<id>`` and ``flexhil-onboard-<id>`` with loopback
up, and one veth pair per named link (``wifi`` for Zenoh by default; add ``serial`` for the
MAVLink cable between companion computer and autopilot, so that cutting the radio does not cut
the autopilot). Addresses are from 10.0.0.0/8 and exist only inside these namespaces. Everything
is removed on exit, on failure, and at interpreter exit.
"""

from __future__ import annotations

import atexit
import os
import secrets
import shutil
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

IP = shutil.which("ip") or "/usr/sbin/ip"
_LIVE: set[TwoHosts] = set()


class NetnsError(RuntimeError):
    """A namespace or link command failed."""


def _ip(*args: str, timeout_s: float = 10.0) -> subprocess.CompletedProcess[str]:
    r = subprocess.run([IP, *args], capture_output=True, text=True, timeout=timeout_s,
                       check=False)
    if r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)} failed: {r.stderr.strip()}")
    return r


def unavailable_reason() -> str | None:
    """Why namespaces cannot be made here (None when they can): tried for real, then undone."""
    if not os.path.exists(IP):
        return "iproute2 (ip) is not installed (run .ci/install-system-deps.sh)"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN)"
    probe = f"flexhil-probe-{secrets.token_hex(3)}"
    try:
        _ip("netns", "add", probe)
    except (NetnsError, OSError, subprocess.TimeoutExpired) as exc:
        return f"ip netns add is not permitted here: {exc}"
    try:
        _ip("-n", probe, "link", "add", "fhp0", "type", "veth", "peer", "name", "fhp1")
    except NetnsError as exc:
        return f"veth pairs are not available: {exc}"
    finally:
        subprocess.run([IP, "netns", "del", probe], capture_output=True, timeout=10, check=False)
    return None


@dataclass(eq=False)
class TwoHosts:
    """Namespaces ``ground`` and ``onboard`` joined by one veth pair per link name.

    Link ``i`` uses ``10.<a>.<b+i>.1/24`` on the ground side and ``.2`` on the onboard side.
    """

    links: Sequence[str] = ("wifi",)
    id: str = field(default_factory=lambda: secrets.token_hex(3))
    procs: list[subprocess.Popen[Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.ground = f"flexhil-ground-{self.id}"
        self.onboard = f"flexhil-onboard-{self.id}"
        a = 100 + int(self.id[:2], 16) % 100
        b = int(self.id[2:4], 16) % 200
        self._net = {name: f"10.{a}.{b + i}" for i, name in enumerate(self.links)}
        self._dev = {name: (f"fhg{self.id}{i}", f"fho{self.id}{i}")
                     for i, name in enumerate(self.links)}
        self._made: list[str] = []

    # ------------------------------------------------------------------ addresses
    def ground_ip(self, link: str = "wifi") -> str:
        return f"{self._net[link]}.1"

    def onboard_ip(self, link: str = "wifi") -> str:
        return f"{self._net[link]}.2"

    def ns(self, host: str) -> str:
        """Namespace name of ``"ground"`` or ``"onboard"``."""
        if host not in ("ground", "onboard"):
            raise ValueError(f"host must be 'ground' or 'onboard', not {host!r}")
        return self.ground if host == "ground" else self.onboard

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> TwoHosts:
        try:
            for ns in (self.ground, self.onboard):
                _ip("netns", "add", ns)
                self._made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for name in self.links:
                g, o = self._dev[name]
                _ip("-n", self.ground, "link", "add", g, "type", "veth", "peer", "name", o,
                    "netns", self.onboard)
                _ip("-n", self.ground, "addr", "add", f"{self.ground_ip(name)}/24", "dev", g)
                _ip("-n", self.onboard, "addr", "add", f"{self.onboard_ip(name)}/24", "dev", o)
                _ip("-n", self.ground, "link", "set", g, "up")
                _ip("-n", self.onboard, "link", "set", o, "up")
        except BaseException:
            self.close()
            raise
        _LIVE.add(self)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop every process started in the namespaces and delete them (idempotent)."""
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        self.procs.clear()
        for ns in reversed(self._made):
            # Anything still running inside (grandchildren) would keep the namespace alive.
            pids = subprocess.run([IP, "netns", "pids", ns], capture_output=True, text=True,
                                  timeout=10, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            subprocess.run([IP, "netns", "del", ns], capture_output=True, timeout=10,
                           check=False)
        self._made.clear()
        _LIVE.discard(self)

    # ------------------------------------------------------------------ commands
    def exec_argv(self, host: str, argv: Sequence[str]) -> list[str]:
        return [IP, "netns", "exec", self.ns(host), *argv]

    def run(self, host: str, argv: Sequence[str], timeout_s: float = 30.0,
            **kw: Any) -> subprocess.CompletedProcess[str]:
        """Run a command in a namespace and wait for it (bounded by ``timeout_s``)."""
        kw.setdefault("capture_output", True)
        kw.setdefault("text", True)
        return subprocess.run(self.exec_argv(host, argv), timeout=timeout_s, check=False, **kw)

    def popen(self, host: str, argv: Sequence[str], **kw: Any) -> subprocess.Popen[Any]:
        """Start a command in a namespace; it is stopped by :meth:`close`."""
        kw.setdefault("stdin", subprocess.DEVNULL)
        p = subprocess.Popen(self.exec_argv(host, argv), **kw)
        self.procs.append(p)
        return p

    # ------------------------------------------------------------------ link control
    def set_link(self, up: bool, link: str = "wifi") -> None:
        """Bring both ends of ``link`` up or down (``down`` cuts it like a radio loss)."""
        g, o = self._dev[link]
        state = "up" if up else "down"
        _ip("-n", self.ground, "link", "set", g, state)
        _ip("-n", self.onboard, "link", "set", o, state)

    def cut(self, link: str = "wifi") -> None:
        self.set_link(False, link)

    def restore(self, link: str = "wifi") -> None:
        self.set_link(True, link)

    def ping(self, src: str, dst_ip: str, timeout_s: float = 5.0) -> bool:
        """Whether ``src`` reaches ``dst_ip``: a TCP connect to port 9 answered (even refused)."""
        code = (
            "import socket,sys\n"
            f"s=socket.socket(); s.settimeout({timeout_s!r})\n"
            f"try:\n s.connect(({dst_ip!r}, 9)); sys.exit(0)\n"
            "except ConnectionRefusedError: sys.exit(0)\n"
            "except OSError: sys.exit(1)\n"
        )
        r = self.run(src, [sys.executable, "-c", code], timeout_s=timeout_s + 10)
        return r.returncode == 0


@atexit.register
def _cleanup_all() -> None:
    for hosts in list(_LIVE):
        hosts.close()
