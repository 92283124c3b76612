"""The VLP-16 packet encoder: what the simulated sensor sends (single-return modes).

:func:`encode_packet` writes one 1206-byte packet from its fields; :func:`encode_firings` cuts a
run of firing sequences (an azimuth each, 16 laser ranges each) into packets of 24 sequences,
two a block, as the sensor does: each block carries its first sequence's azimuth, the second
sequence's azimuth is left to the receiver's interpolation (:func:`.reader.packet_points`).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from common.errors import LidarError
from services.protocols.velodyne.layout import (
    AZIMUTH_COUNTS,
    AZIMUTH_UNIT_DEG,
    BLOCK_FLAG,
    BLOCKS,
    CHANNELS,
    DISTANCE_UNIT_M,
    LASERS,
    PACKET_DTYPE,
    PRODUCT_VLP16,
    RETURN_MODES,
    RETURN_STRONGEST,
    SEQUENCES_PER_BLOCK,
    US_PER_HOUR,
)

#: Firing sequences per single-return packet.
SEQUENCES_PER_PACKET = BLOCKS * SEQUENCES_PER_BLOCK


def encode_packet(
    azimuth_counts: npt.ArrayLike, distance_counts: npt.ArrayLike,
    reflectivity: npt.ArrayLike | None, timestamp_us: int,
    return_mode: int = RETURN_STRONGEST, product_id: int = PRODUCT_VLP16,
) -> bytes:
    """One data packet from its fields.

    Parameters
    ----------
    azimuth_counts : (12,) block azimuths, 0.01 deg, in [0, 36000).
    distance_counts : (12, 32) distances, 2 mm units, in [0, 65535] (0: no return).
    reflectivity : (12, 32) in [0, 255], or None for all zero.
    timestamp_us : microseconds past the hour of block 0's first firing, [0, 3.6e9).
    return_mode, product_id : bytes 1204 and 1205.

    Raises
    ------
    LidarError
        ``encode``: a field has the wrong shape or is out of its range.
    """
    az = np.asarray(azimuth_counts)
    dist = np.asarray(distance_counts)
    refl = np.zeros((BLOCKS, CHANNELS)) if reflectivity is None else np.asarray(reflectivity)
    if az.shape != (BLOCKS,) or dist.shape != (BLOCKS, CHANNELS) or refl.shape != dist.shape:
        raise LidarError("encode", f"need (12,) azimuths and (12, 32) distances/reflectivity, "
                         f"got {az.shape}, {dist.shape}, {refl.shape}")
    if az.min() < 0 or az.max() >= AZIMUTH_COUNTS:
        raise LidarError("encode", f"azimuths must lie in [0, {AZIMUTH_COUNTS}) counts")
    if dist.min() < 0 or dist.max() > 0xFFFF or refl.min() < 0 or refl.max() > 0xFF:
        raise LidarError("encode", "distance counts must fit uint16 and reflectivity uint8")
    if not 0 <= int(timestamp_us) < US_PER_HOUR:
        raise LidarError("encode", f"timestamp {timestamp_us} us is not within an hour")
    if not (0 <= return_mode <= 0xFF and 0 <= product_id <= 0xFF):
        raise LidarError("encode", "return mode and product id are single bytes")
    rec = np.zeros((), dtype=PACKET_DTYPE)
    rec["blocks"]["flag"] = BLOCK_FLAG
    rec["blocks"]["azimuth"] = az.astype(np.uint16)
    rec["blocks"]["channels"]["distance"] = dist.astype(np.uint16)
    rec["blocks"]["channels"]["reflectivity"] = refl.astype(np.uint8)
    rec["timestamp"] = int(timestamp_us)
    rec["return_mode"] = return_mode
    rec["product_id"] = product_id
    return rec.tobytes()


def distance_counts_of(distance_m: npt.ArrayLike) -> npt.NDArray[np.uint16]:
    """Ranges (m) to 2 mm counts, rounded; non-finite, non-positive or too far: 0 (no return)."""
    d = np.asarray(distance_m, dtype=np.float64)
    counts = np.rint(np.where(np.isfinite(d), d, 0.0) / DISTANCE_UNIT_M)
    counts[(counts <= 0) | (counts > 0xFFFF)] = 0
    return counts.astype(np.uint16)


def encode_firings(
    azimuth_deg: npt.ArrayLike, distance_m: npt.ArrayLike, first_time_us: float,
    sequence_us: float, reflectivity: npt.ArrayLike | None = None,
    return_mode: int = RETURN_STRONGEST,
) -> list[bytes]:
    """Packets of a run of firing sequences (single-return).

    Parameters
    ----------
    azimuth_deg : (F,) azimuth of each sequence's first firing, deg clockwise from forward
        (wrapped into [0, 360)); ``F`` a multiple of 24.
    distance_m : (F, 16) range of each laser id, m; 0, negative, NaN or inf: no return;
        beyond 131.07 m: no return.
    first_time_us : instant of sequence 0's first firing, microseconds (taken modulo an hour).
    sequence_us : time from one sequence to the next, us (55.296 on the real sensor).
    reflectivity : (F, 16) in [0, 255] or None.
    return_mode : 0x37 (strongest) or 0x38 (last).

    Returns
    -------
    ``F / 24`` packets, each timestamped with its first sequence's instant.
    """
    az = np.asarray(azimuth_deg, dtype=np.float64).reshape(-1)
    dist = np.asarray(distance_m, dtype=np.float64)
    f = len(az)
    if f % SEQUENCES_PER_PACKET or dist.shape != (f, LASERS):
        raise LidarError("encode", f"need (F,) azimuths and (F, 16) ranges with F a multiple "
                         f"of 24, got {az.shape} and {dist.shape}")
    if return_mode not in RETURN_MODES or return_mode == 0x39:
        raise LidarError("encode", "encode_firings writes single-return packets (0x37, 0x38)")
    if not np.isfinite(az).all() or not np.isfinite(first_time_us):
        raise LidarError("encode", "azimuths and the first firing time must be finite")
    counts = np.mod(np.rint(np.mod(az, 360.0) / AZIMUTH_UNIT_DEG), AZIMUTH_COUNTS)
    d = distance_counts_of(dist)
    refl = (np.zeros((f, LASERS), np.uint8) if reflectivity is None
            else np.clip(np.asarray(reflectivity), 0, 255).astype(np.uint8))
    out: list[bytes] = []
    for p in range(f // SEQUENCES_PER_PACKET):
        s = slice(p * SEQUENCES_PER_PACKET, (p + 1) * SEQUENCES_PER_PACKET)
        ts = round(first_time_us + p * SEQUENCES_PER_PACKET * sequence_us) % US_PER_HOUR
        out.append(encode_packet(counts[s][::2], d[s].reshape(BLOCKS, CHANNELS),
                                 refl[s].reshape(BLOCKS, CHANNELS), ts, return_mode))
    return out
