"""Connection strings of the MAVLink adapter (pure parsing, no I/O)."""

from __future__ import annotations

from typing import Any

from common.errors import ConfigError


def parse_connection(conn: str) -> tuple[str, tuple[Any, ...]]:
    """Parse a connection string into ``(kind, args)``.

    ``udpin:HOST:PORT`` (listen; reply to whoever the autopilot is), ``udpout:HOST:PORT``
    (send there, from an ephemeral port), ``tcp:HOST:PORT`` (client), or a serial device
    ``/dev/ttyX,BAUD`` (``COMn,BAUD`` on Windows is not supported; default baud 921600).

    Raises
    ------
    ConfigError
        The string is empty or malformed (the message shows the accepted forms).
    """
    if not isinstance(conn, str) or not conn.strip():
        raise ConfigError("onboard.connection is empty: give e.g. udpin:127.0.0.1:14540")
    conn = conn.strip()
    scheme, _, rest = conn.partition(":")
    if scheme in ("udpin", "udpout", "udp", "tcp"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"onboard.connection {conn!r}: expected {scheme}:HOST:PORT")
        kind = "udpin" if scheme == "udp" else scheme
        return kind, (host, int(port))
    if conn.startswith("/dev/"):
        dev, _, baud = conn.partition(",")
        if baud and not baud.isdigit():
            raise ConfigError(f"onboard.connection {conn!r}: baud rate {baud!r} is not a number")
        return "serial", (dev, int(baud) if baud else 921600)
    raise ConfigError(
        f"onboard.connection {conn!r} is not understood: use udpin:HOST:PORT, udpout:HOST:PORT, "
        "tcp:HOST:PORT or /dev/ttyUSB0,921600"
    )
