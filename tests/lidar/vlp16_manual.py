"""A test-only VLP-16 packet builder written from the VLP-16 user manual, not from flexhil.

Field by field with :mod:`struct`, sharing no code with ``services.protocols.velodyne``:

* 12 data blocks of 100 bytes: the flag bytes ``FF EE``, the azimuth as ``uint16``
  little-endian in hundredths of a degree, then 32 channel records of 3 bytes each, a
  ``uint16`` little-endian distance in 2 mm units and a ``uint8`` reflectivity: lasers 0..15 of
  the first firing sequence, then lasers 0..15 of the second;
* a ``uint32`` little-endian timestamp, microseconds past the top of the hour;
* one byte of return mode (0x37 strongest, 0x38 last, 0x39 dual) and one of product id
  (0x22 VLP-16).

And what the manual says a receiver should compute from it: laser ``i``'s vertical angle
(``MANUAL_ELEVATION_DEG``), the firing time of each record (2.304 us between lasers, 55.296 us
between firing sequences) and the azimuth of the second sequence of a block, interpolated half
way to the next block's.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

#: The manual's laser table, vertical angle by laser id.
MANUAL_ELEVATION_DEG = (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15)
#: The manual's vertical correction by laser id, mm.
MANUAL_VERTICAL_CORRECTION_MM = (11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7,
                                 -8.1, 2.2, -9.7, 0.7, -11.2)

Block = tuple[int, Sequence[tuple[int, int]]]


def build_packet(blocks: Sequence[Block], timestamp_us: int, return_mode: int = 0x37,
                 product_id: int = 0x22, flag: bytes = b"\xff\xee") -> bytes:
    """A packet of 12 ``(azimuth_counts, [(distance_counts, reflectivity)] * 32)`` blocks."""
    assert len(blocks) == 12
    out = bytearray()
    for azimuth, records in blocks:
        assert len(records) == 32
        out += flag
        out += struct.pack("<H", azimuth)
        for distance, reflectivity in records:
            out += struct.pack("<HB", distance, reflectivity)
    out += struct.pack("<I", timestamp_us)
    out += struct.pack("<BB", return_mode, product_id)
    assert len(out) == 1206
    return bytes(out)


def record_time_us(block: int, record: int, dual: bool = False) -> float:
    """Firing time of a record after the packet's timestamp, us (the manual's timing table)."""
    sequence = 2 * (block // 2) + record // 16 if dual else 2 * block + record // 16
    return sequence * 55.296 + (record % 16) * 2.304


def second_sequence_azimuth(azimuth: int, next_azimuth: int) -> float:
    """Azimuth (0.01 deg) of a block's second firing sequence: half way to the next block."""
    gap = (next_azimuth - azimuth) % 36000
    return (azimuth + gap / 2) % 36000
