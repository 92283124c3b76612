"""Byte transports under the onboard's MAVLink parser: UDP, TCP and serial, each with deadlines.

:func:`open_transport` opens the one a connection string names
(:func:`services.onboard.core.connection.parse_connection`); :class:`MavlinkLink
<services.onboard.mavlink_link.MavlinkLink>` reads and writes through it.  No MAVLink here: only
bytes, so the framing (pymavlink) and the wire (sockets, termios) stay apart.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import time

from common.errors import ConfigError, MavlinkError
from services.onboard.core.connection import parse_connection

__all__ = [
    "SerialTransport",
    "TcpTransport",
    "Transport",
    "UdpTransport",
    "open_transport",
]

log = logging.getLogger(__name__)


class Transport:
    """Byte transport under the MAVLink parser: ``read(timeout_s)``, ``write``, ``close``.

    ``foreign_datagrams`` counts what a datagram transport dropped because it came from
    another address than the pinned autopilot's.
    """

    foreign_datagrams: int = 0

    def read(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def pin_peer(self) -> str:
        """The last read came from the autopilot: keep to it from now on (once; a description
        of the peer, empty where the transport has no addresses)."""
        return ""


class UdpTransport(Transport):
    """UDP: ``listen`` binds HOST:PORT (the configured address, e.g. 127.0.0.1 or the
    autopilot-facing interface, not every interface) and replies to the autopilot's address;
    otherwise sends to HOST:PORT.

    :meth:`pin_peer` (the first valid autopilot HEARTBEAT) fixes the autopilot's address for
    the life of the transport: datagrams from any other address are dropped unread and counted
    in ``foreign_datagrams``, so a stray or forged datagram can neither redirect our stream nor
    reach the parser.  No ``SO_REUSEADDR``: on Linux it would let another process bind the same
    port and take the autopilot's datagrams.
    """

    def __init__(self, host: str, port: int, listen: bool) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.listen = listen
        self.foreign_datagrams = 0
        self._pinned: tuple[str, int] | None = None
        try:
            if listen:
                self.sock.bind((host, port))
                self.remote: tuple[str, int] | None = None
            else:
                self.remote = (socket.gethostbyname(host), port)
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self._last_from: tuple[str, int] | None = None

    def read(self, timeout_s: float) -> bytes:
        r, _, _ = select.select([self.sock], [], [], timeout_s)
        if not r:
            return b""
        try:
            data, addr = self.sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return b""
        except ConnectionRefusedError:
            return b""  # ICMP port unreachable from an earlier send: the peer is not up yet
        src = (str(addr[0]), int(addr[1]))
        if self._pinned is not None and src != self._pinned:
            self.foreign_datagrams += 1
            n = self.foreign_datagrams
            if n <= 10 or n % 100 == 0:
                log.warning("MAVLink datagram from %s:%d dropped: the autopilot is at %s:%d "
                            "(%d foreign datagrams so far)", *src, *self._pinned, n)
            return b""
        self._last_from = src
        return data

    def pin_peer(self) -> str:
        if self._pinned is None and self._last_from is not None:
            self._pinned = self._last_from
            if self.listen:
                self.remote = self._pinned
        return "" if self._pinned is None else f"{self._pinned[0]}:{self._pinned[1]}"

    def write(self, data: bytes) -> None:
        if self.remote is not None:
            try:
                self.sock.sendto(data, self.remote)
            except (BlockingIOError, ConnectionRefusedError):
                pass  # a full buffer or an absent peer: like a lost datagram

    def close(self) -> None:
        self.sock.close()


class TcpTransport(Transport):
    """TCP client (e.g. an autopilot simulator or a telemetry bridge)."""

    def __init__(self, host: str, port: int, timeout_s: float = 5.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.sock.settimeout(timeout_s)

    def read(self, timeout_s: float) -> bytes:
        r, _, _ = select.select([self.sock], [], [], timeout_s)
        if not r:
            return b""
        data = self.sock.recv(65535)
        if not data:
            raise OSError("TCP connection closed by the autopilot side")
        return data

    def write(self, data: bytes) -> None:
        self.sock.sendall(data)

    def close(self) -> None:
        self.sock.close()


class SerialTransport(Transport):
    """A serial port in raw 8N1 mode via termios (no pyserial on the vehicle)."""

    def __init__(self, device: str, baud: int, write_timeout_s: float = 0.5) -> None:
        import termios

        speed = getattr(termios, f"B{baud}", None)
        if speed is None:
            raise ConfigError(f"baud rate {baud} is not supported by this system")
        self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            attrs = termios.tcgetattr(self.fd)
            attrs[0] = 0  # iflag: no translation, no flow control
            attrs[1] = 0  # oflag: raw output
            attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL
            attrs[3] = 0  # lflag: no echo, no canonical mode, no signals
            attrs[4] = attrs[5] = speed
            attrs[6][termios.VMIN] = 0
            attrs[6][termios.VTIME] = 0
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except (OSError, termios.error):
            os.close(self.fd)
            raise
        self.write_timeout_s = write_timeout_s

    def read(self, timeout_s: float) -> bytes:
        r, _, _ = select.select([self.fd], [], [], timeout_s)
        if not r:
            return b""
        try:
            return os.read(self.fd, 4096)
        except BlockingIOError:
            return b""

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + self.write_timeout_s
        while view:
            try:
                n = os.write(self.fd, view)
                view = view[n:]
            except BlockingIOError:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise OSError(f"serial write timed out ({len(view)} bytes left)") from None
                select.select([], [self.fd], [], left)

    def close(self) -> None:
        os.close(self.fd)


def open_transport(connection: str) -> Transport:
    """Open the transport a connection string names (raises :class:`MavlinkError`)."""
    kind, args = parse_connection(connection)
    try:
        if kind in ("udpin", "udpout"):
            return UdpTransport(args[0], args[1], listen=kind == "udpin")
        if kind == "tcp":
            return TcpTransport(args[0], args[1])
        return SerialTransport(args[0], args[1])
    except OSError as exc:
        raise MavlinkError(f"cannot open MAVLink connection {connection!r}: {exc}") from exc
