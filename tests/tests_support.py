"""Helpers importable by test modules (``from tests_support import free_port``)."""

from __future__ import annotations

import socket


def free_port(kind: str = "tcp") -> int:
    """A port the OS says is free on 127.0.0.1 right now (``kind`` tcp or udp)."""
    family = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, family) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
