"""Small rigid-body helpers for the world core (quaternions are ``(x, y, z, w)``)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def quat_normalize(q: npt.ArrayLike) -> FloatArray:
    """Return ``q`` (4,) ``(x, y, z, w)`` scaled to unit length; raises ValueError if ~0."""
    a = np.asarray(q, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {a.tolist()} has no direction")
    return a / n


def quat_to_matrix(q: npt.ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) of the unit quaternion ``q`` ``(x, y, z, w)`` (body -> world)."""
    x, y, z, w = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_multiply(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` of two ``(x, y, z, w)`` quaternions (apply b, then a)."""
    x1, y1, z1, w1 = np.asarray(a, dtype=np.float64)
    x2, y2, z2, w2 = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Quaternion ``(x, y, z, w)`` of intrinsic Z-Y-X (yaw, pitch, roll) Euler angles."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ]
    )


def yaw_of(q: npt.ArrayLike) -> float:
    """Heading (rad, ENU, CCW from x) of the quaternion ``q`` ``(x, y, z, w)``."""
    x, y, z, w = quat_normalize(q)
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def compose(
    position_a: npt.ArrayLike,
    orientation_a: npt.ArrayLike,
    position_b: npt.ArrayLike,
    orientation_b: npt.ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Compose poses: frame B given in frame A, A given in the world -> B in the world.

    Returns
    -------
    position (3,) m and orientation (4,) ``(x, y, z, w)`` of B in the world.
    """
    R = quat_to_matrix(orientation_a)
    p = np.asarray(position_a, dtype=np.float64) + R @ np.asarray(position_b, dtype=np.float64)
    q = quat_multiply(quat_normalize(orientation_a), quat_normalize(orientation_b))
    return p, q / np.linalg.norm(q)
