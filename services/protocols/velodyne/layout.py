"""VLP-16 data-packet layout, laser table and firing timing, from the VLP-16 user manual.

A data packet is the 1206-byte payload of one UDP datagram (destination port 2368):

=========  =====  ==========================================================================
offset     bytes  field
=========  =====  ==========================================================================
0          1200   12 data blocks of 100 bytes: flag ``FF EE``, azimuth ``uint16`` LE in
                  0.01 deg (0..35999), then 32 channel records of 3 bytes (distance ``uint16``
                  LE in 2 mm units, 0 = no return; reflectivity ``uint8``): lasers 0..15 of the
                  block's first firing sequence, then lasers 0..15 of its second
1200       4      timestamp ``uint32`` LE, microseconds past the top of the hour, of the first
                  laser firing of the first block
1204       1      return mode: 0x37 strongest, 0x38 last, 0x39 dual
1205       1      product id: 0x22 VLP-16 (0x21 HDL-32E, 0x24 Puck Hi-Res, 0x28 VLP-32C, ...)
=========  =====  ==========================================================================

Timing: the 16 lasers fire one after the other every 2.304 us, and a firing sequence (16
firings and the recharge) lasts 55.296 us, so a single-return block holds two sequences
(110.592 us).  In dual-return mode blocks come in pairs with the same azimuth and firing times
(the even block the last return, the odd one the strongest, or the second strongest when both
are the same).  The block's azimuth is the rotor's at the block's first firing; the azimuth of
every later firing is interpolated from the next block's (:mod:`.reader`).

Angles: laser ``i`` points ``ELEVATION_DEG[i]`` above the horizontal plane; even ids are the
lower half (-15, -13, ... -1), odd ids the upper half (+1, +3, ... +15).  Each laser's origin
sits ``VERTICAL_OFFSET_M[i]`` above the sensor's (the manual's vertical correction).
"""

from __future__ import annotations

import numpy as np

#: Bytes of a data packet (the UDP payload).
PACKET_BYTES = 1206
#: Data blocks per packet and bytes per block.
BLOCKS = 12
BLOCK_BYTES = 100
#: Lasers of the VLP-16, firing sequences per (single-return) block, channel records per block.
LASERS = 16
SEQUENCES_PER_BLOCK = 2
CHANNELS = LASERS * SEQUENCES_PER_BLOCK
#: Block start flag as it appears on the wire (bytes FF EE), and read as a LE uint16.
BLOCK_FLAG_BYTES = b"\xff\xee"
BLOCK_FLAG = 0xEEFF
#: Distance unit (m per count) and the largest distance the field can carry (m).
DISTANCE_UNIT_M = 0.002
MAX_DISTANCE_M = 0xFFFF * DISTANCE_UNIT_M
#: Azimuth unit (deg per count) and counts per turn.
AZIMUTH_UNIT_DEG = 0.01
AZIMUTH_COUNTS = 36000
#: Timestamps count microseconds past the top of the hour.
US_PER_HOUR = 3_600_000_000

#: Laser timing (us): one firing, one firing sequence (16 firings and the recharge), one block.
FIRING_US = 2.304
SEQUENCE_US = 55.296
BLOCK_US = SEQUENCES_PER_BLOCK * SEQUENCE_US

#: Return modes (byte 1204).
RETURN_STRONGEST = 0x37
RETURN_LAST = 0x38
RETURN_DUAL = 0x39
RETURN_MODES: dict[int, str] = {RETURN_STRONGEST: "strongest", RETURN_LAST: "last",
                                RETURN_DUAL: "dual"}

#: Product ids (byte 1205); only the VLP-16's is decoded, the others are named in errors.
PRODUCT_VLP16 = 0x22
PRODUCTS: dict[int, str] = {0x21: "HDL-32E", 0x22: "VLP-16", 0x24: "Puck Hi-Res",
                            0x28: "VLP-32C", 0x31: "Velarray", 0xA1: "VLS-128"}

#: Default UDP destination port of data packets (position packets go to 8308).
DATA_PORT = 2368

#: (16,) elevation of each laser id above the sensor's xy plane, deg: ids 0, 2, .. 14 are
#: -15, -13, .. -1 and ids 1, 3, .. 15 are +1, +3, .. +15.
ELEVATION_DEG: np.ndarray = np.array(
    [-15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0, -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0]
)
ELEVATION_DEG.setflags(write=False)
#: (16,) ring of each laser id: its rank by elevation, 0 the lowest beam (ROS convention).
RING_OF_LASER: np.ndarray = np.argsort(np.argsort(ELEVATION_DEG)).astype(np.uint8)
RING_OF_LASER.setflags(write=False)
#: (16,) laser id of each ring.
LASER_OF_RING: np.ndarray = np.argsort(ELEVATION_DEG).astype(np.uint8)
LASER_OF_RING.setflags(write=False)

#: (16,) vertical correction of each laser id, m: the height of its origin above the sensor's
#: (the manual's laser table: 11.2, -0.7, 9.7, ... -11.2 mm), added to each point's z.
VERTICAL_OFFSET_M: np.ndarray = 1e-3 * np.array(
    [11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2]
)
VERTICAL_OFFSET_M.setflags(write=False)

_RECORD = np.dtype([("distance", "<u2"), ("reflectivity", "u1")])
_BLOCK = np.dtype([("flag", "<u2"), ("azimuth", "<u2"), ("channels", _RECORD, (CHANNELS,))])
#: numpy layout of a data packet (one record is exactly :data:`PACKET_BYTES`).
PACKET_DTYPE = np.dtype([("blocks", _BLOCK, (BLOCKS,)), ("timestamp", "<u4"),
                         ("return_mode", "u1"), ("product_id", "u1")])
assert _BLOCK.itemsize == BLOCK_BYTES and PACKET_DTYPE.itemsize == PACKET_BYTES


def channel_offsets_us(dual: bool) -> np.ndarray:
    """(12, 32) firing instant of every channel record after the packet's timestamp, us.

    Single return: block ``b``, record ``k`` (sequence ``s = k // 16``, laser ``j = k % 16``)
    fires at ``(2 b + s) * 55.296 + j * 2.304``.  Dual return: the two blocks of a pair share
    their firings, ``(2 (b // 2) + s) * 55.296 + j * 2.304``.
    """
    b = np.arange(BLOCKS)[:, None]
    k = np.arange(CHANNELS)[None, :]
    seq = (b // 2) * 2 if dual else 2 * b
    return (seq + k // LASERS) * SEQUENCE_US + (k % LASERS) * FIRING_US
