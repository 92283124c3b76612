"""Velodyne VLP-16 data packets: both ends, in one place.

Pure: bytes in, numpy out (and back); nothing here touches a socket.  The ``lidar`` service
decodes with it and the world's simulated sensor encodes with it.  :mod:`.layout` (sizes,
laser table, timing; the wire layout is documented there), :mod:`.reader` (the strict parser
and per-point geometry), :mod:`.writer` (the encoder), :mod:`.sweep` (packet times on the
session clock, packets to 360 deg sweeps).

Any malformed or foreign packet raises :class:`~common.errors.LidarError` (and nothing else),
whose ``reason`` names what is wrong (``length``, ``flag``, ``product``, ``return_mode``,
``azimuth``, ``timestamp``).
"""

from __future__ import annotations

from services.protocols.velodyne.layout import (
    BLOCK_US,
    DATA_PORT,
    ELEVATION_DEG,
    FIRING_US,
    LASERS,
    PACKET_BYTES,
    PRODUCT_VLP16,
    RETURN_DUAL,
    RETURN_LAST,
    RETURN_STRONGEST,
    RING_OF_LASER,
    SEQUENCE_US,
    VERTICAL_OFFSET_M,
)
from services.protocols.velodyne.reader import (
    Calibration,
    Packet,
    PacketPoints,
    packet_points,
    parse_packet,
)
from services.protocols.velodyne.sweep import PacketClock, Sweep, SweepAssembler
from services.protocols.velodyne.writer import encode_firings, encode_packet

__all__ = [
    "BLOCK_US", "DATA_PORT", "ELEVATION_DEG", "FIRING_US", "LASERS", "PACKET_BYTES",
    "PRODUCT_VLP16", "RETURN_DUAL", "RETURN_LAST", "RETURN_STRONGEST", "RING_OF_LASER",
    "SEQUENCE_US", "VERTICAL_OFFSET_M", "Calibration", "Packet", "PacketClock", "PacketPoints",
    "Sweep", "SweepAssembler", "encode_firings", "encode_packet", "packet_points",
    "parse_packet",
]
