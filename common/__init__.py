"""Shared foundation of flexhil: messages, codec, keys, bus, config, clock, geometry."""

from __future__ import annotations

__all__ = ["__version__"]
__version__ = "0.1.0"
