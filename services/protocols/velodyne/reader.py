"""The strict VLP-16 packet parser and the per-point geometry (the manual's chapter 9).

:func:`parse_packet` checks a datagram (length, every block flag, azimuth range, return mode,
product id) and raises :class:`~common.errors.LidarError` with a ``reason`` code on the first
problem; :func:`packet_points` turns a parsed packet into per-channel points with their exact
azimuth, firing time and position.

Sensor frame.  The manual's frame has Y at azimuth 0, X to the right and azimuth growing
clockwise seen from above (``x = R cos w sin a``, ``y = R cos w cos a``, ``z = R sin w``).
Points here are in flexhil's sensor frame FLU, x forward at azimuth 0 (the manual's Y), y to the
left (the manual's -X), z up: ``x = R cos w cos a``, ``y = -R cos w sin a``,
``z = R sin w + dz``, as ROS's velodyne driver emits them.  ``dz`` is the laser's vertical
correction (:class:`Calibration`; by default the manual's table, +11.2 mm for laser 0 down to
-11.2 mm for laser 15).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from common.errors import LidarError
from services.protocols.velodyne.layout import (
    AZIMUTH_COUNTS,
    AZIMUTH_UNIT_DEG,
    BLOCK_FLAG,
    BLOCK_US,
    BLOCKS,
    CHANNELS,
    DISTANCE_UNIT_M,
    ELEVATION_DEG,
    LASERS,
    PACKET_BYTES,
    PACKET_DTYPE,
    PRODUCT_VLP16,
    PRODUCTS,
    RETURN_DUAL,
    RETURN_MODES,
    RING_OF_LASER,
    US_PER_HOUR,
    VERTICAL_OFFSET_M,
    channel_offsets_us,
)


@dataclass(frozen=True)
class Packet:
    """One parsed data packet, fields as on the wire.

    Attributes
    ----------
    azimuth_counts : (12,) uint16 block azimuths, 0.01 deg (0..35999).
    distance_counts : (12, 32) uint16 distances, 2 mm units (0: no return).
    reflectivity : (12, 32) uint8 calibrated reflectivity.
    timestamp_us : microseconds past the hour of the first firing of block 0.
    return_mode : 0x37 strongest, 0x38 last, 0x39 dual.
    product_id : 0x22 (VLP-16).
    """

    azimuth_counts: npt.NDArray[np.uint16]
    distance_counts: npt.NDArray[np.uint16]
    reflectivity: npt.NDArray[np.uint8]
    timestamp_us: int
    return_mode: int
    product_id: int

    @property
    def dual(self) -> bool:
        """True in dual-return mode (blocks in pairs of the same firings)."""
        return self.return_mode == RETURN_DUAL


def parse_packet(data: bytes | bytearray | memoryview) -> Packet:
    """Parse one UDP payload.

    Raises
    ------
    LidarError
        ``reason`` ``length`` (not 1206 bytes), ``flag`` (a block does not start with FF EE),
        ``product`` (not a VLP-16), ``return_mode`` (not 0x37/0x38/0x39), ``azimuth`` (a
        block azimuth >= 36000), ``timestamp`` (>= one hour of microseconds).
    """
    n = len(data)
    if n != PACKET_BYTES:
        what = "truncated" if n < PACKET_BYTES else "oversized"
        raise LidarError("length", f"{what} VLP-16 packet: {n} bytes, expected {PACKET_BYTES}")
    rec = np.frombuffer(bytes(data), dtype=PACKET_DTYPE, count=1)[0]
    product = int(rec["product_id"])
    if product != PRODUCT_VLP16:
        name = PRODUCTS.get(product, "unknown product")
        raise LidarError("product", f"packet from a {name} (product id 0x{product:02x}), "
                         f"not a VLP-16 (0x{PRODUCT_VLP16:02x})")
    flags = rec["blocks"]["flag"]
    bad = np.flatnonzero(flags != BLOCK_FLAG)
    if bad.size:
        b = int(bad[0])
        raise LidarError("flag", f"block {b} starts with {int(flags[b]) & 0xFF:02x} "
                         f"{int(flags[b]) >> 8:02x}, not the flag ff ee")
    mode = int(rec["return_mode"])
    if mode not in RETURN_MODES:
        raise LidarError("return_mode", f"return mode 0x{mode:02x} is not 0x37 (strongest), "
                         "0x38 (last) or 0x39 (dual)")
    az = rec["blocks"]["azimuth"].astype(np.uint16)
    if int(az.max()) >= AZIMUTH_COUNTS:
        b = int(np.argmax(az))
        raise LidarError("azimuth", f"block {b} azimuth {int(az[b])} is not below "
                         f"{AZIMUTH_COUNTS} (0.01 deg)")
    ts = int(rec["timestamp"])
    if ts >= US_PER_HOUR:
        raise LidarError("timestamp", f"timestamp {ts} us is past one hour")
    ch = rec["blocks"]["channels"]
    return Packet(azimuth_counts=az, distance_counts=ch["distance"].astype(np.uint16),
                  reflectivity=ch["reflectivity"].astype(np.uint8), timestamp_us=ts,
                  return_mode=mode, product_id=product)


@dataclass(frozen=True)
class Calibration:
    """Per-laser geometry of the VLP-16.

    Attributes
    ----------
    elevation_deg : (16,) elevation of each laser id, deg (default: the manual's table).
    vertical_offset_m : (16,) height of each laser's origin above the sensor origin, m
        (default: the manual's vertical corrections, :data:`.layout.VERTICAL_OFFSET_M`).
    """

    elevation_deg: npt.NDArray[np.float64] = field(
        default_factory=lambda: np.array(ELEVATION_DEG, dtype=np.float64))
    vertical_offset_m: npt.NDArray[np.float64] = field(
        default_factory=lambda: np.array(VERTICAL_OFFSET_M, dtype=np.float64))

    def __post_init__(self) -> None:
        for name in ("elevation_deg", "vertical_offset_m"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (LASERS,) or not np.isfinite(v).all():
                raise LidarError("calibration", f"{name} must be 16 finite values, got "
                                 f"shape {v.shape}")
            object.__setattr__(self, name, v)


@dataclass(frozen=True)
class PacketPoints:
    """Every channel record of a packet as a point, in firing order (block, then record).

    Attributes
    ----------
    xyz : (384, 3) float64, m, sensor frame FLU (see the module doc); no-return records are
        at the origin (see ``valid``).
    distance_m : (384,) float64 measured range, m (0: no return).
    azimuth_deg : (384,) float64 exact azimuth of each firing, deg in [0, 360), clockwise
        from the sensor's forward axis seen from above.
    time_us : (384,) float64 firing instant after the packet's timestamp, us.
    laser : (384,) uint8 laser id (0..15).
    ring : (384,) uint8 rank of the laser by elevation (0 the lowest beam).
    reflectivity : (384,) uint8.
    sequence : (384,) int32 firing sequence of each record within the packet (0..23; in dual
        mode the two returns of a firing share theirs).
    last_return : (384,) bool, in dual mode the records of the even blocks (the last return);
        else all True when the mode is ``last``, all False when ``strongest``.
    valid : (384,) bool, the record holds a return (distance > 0).
    """

    xyz: npt.NDArray[np.float64]
    distance_m: npt.NDArray[np.float64]
    azimuth_deg: npt.NDArray[np.float64]
    time_us: npt.NDArray[np.float64]
    laser: npt.NDArray[np.uint8]
    ring: npt.NDArray[np.uint8]
    reflectivity: npt.NDArray[np.uint8]
    sequence: npt.NDArray[np.int32]
    last_return: npt.NDArray[np.bool_]
    valid: npt.NDArray[np.bool_]


_OFFSETS = {False: channel_offsets_us(False), True: channel_offsets_us(True)}
_LASER = np.tile(np.arange(LASERS, dtype=np.uint8), BLOCKS * 2)
_SEQ = {False: (2 * np.arange(BLOCKS)[:, None] + np.arange(CHANNELS)[None, :] // LASERS),
        True: (2 * (np.arange(BLOCKS)[:, None] // 2) + np.arange(CHANNELS)[None, :] // LASERS)}


def block_azimuth_gaps(az_counts: npt.ArrayLike, dual: bool) -> npt.NDArray[np.float64]:
    """(12,) rotation (0.01 deg) from each block's azimuth to the next firing block's.

    Single return: block ``b`` to ``b + 1``; dual: pair to pair (both blocks of a pair get the
    gap).  The last block (pair) of a packet has no successor and takes the gap before it, as
    the manual advises.  Gaps are taken modulo a turn (the azimuth wraps at 36000).
    """
    az = np.asarray(az_counts, dtype=np.int64)
    step = 2 if dual else 1
    heads = az[::step]
    gaps = np.empty(len(heads), dtype=np.float64)
    gaps[:-1] = np.mod(heads[1:] - heads[:-1], AZIMUTH_COUNTS)
    gaps[-1] = gaps[-2]
    return np.repeat(gaps, step)


def packet_points(pkt: Packet, calib: Calibration | None = None) -> PacketPoints:
    """Positions, exact azimuths and firing times of every record of ``pkt``.

    The azimuth of record ``k`` of block ``b`` is the block's azimuth plus the rotation over
    its firing offset within the block: ``a = a_b + gap_b * t_k / 110.592 us``, with ``gap_b``
    from :func:`block_azimuth_gaps` and ``t_k`` the record's offset from the block's first
    firing (``s * 55.296 + j * 2.304`` us, sequence ``s``, laser ``j``).
    """
    calib = calib or Calibration()
    dual = pkt.dual
    offsets = _OFFSETS[dual]
    block_start = offsets[:, :1]
    gaps = block_azimuth_gaps(pkt.azimuth_counts, dual)
    az_counts = (pkt.azimuth_counts.astype(np.float64)[:, None]
                 + gaps[:, None] * (offsets - block_start) / BLOCK_US)
    az_deg = np.mod(az_counts * AZIMUTH_UNIT_DEG, 360.0).ravel()
    dist = pkt.distance_counts.astype(np.float64).ravel() * DISTANCE_UNIT_M
    omega = np.radians(calib.elevation_deg)[_LASER]
    alpha = np.radians(az_deg)
    horiz = dist * np.cos(omega)
    valid = dist > 0
    dz = np.where(valid, calib.vertical_offset_m[_LASER], 0.0)
    xyz = np.column_stack([horiz * np.cos(alpha), -horiz * np.sin(alpha),
                           dist * np.sin(omega) + dz])
    if dual:
        last = np.repeat(np.arange(BLOCKS) % 2 == 0, CHANNELS)
    else:
        last = np.full(BLOCKS * CHANNELS, pkt.return_mode == 0x38)
    return PacketPoints(
        xyz=xyz, distance_m=dist, azimuth_deg=az_deg, time_us=offsets.ravel().copy(),
        laser=_LASER.copy(), ring=RING_OF_LASER[_LASER], reflectivity=pkt.reflectivity.ravel(),
        sequence=_SEQ[dual].ravel().astype(np.int32), last_return=last, valid=valid)
