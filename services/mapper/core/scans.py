"""Which scans may enter the map, and where their points are in the world."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from common.errors import MapError
from common.geometry import quat_norm, quat_to_matrix
from common.messages import Scan

#: Tolerance on |q| - 1 for a sensor orientation.
QUAT_TOLERANCE = 1e-3


class ScanRejected(MapError):
    """A scan failed validation; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def check_scan(points: object, position: npt.ArrayLike, orientation: npt.ArrayLike,
               max_range_m: float, max_points: int, max_abs_coord_m: float) -> None:
    """Raise :class:`ScanRejected` unless a scan can be inserted.

    Parameters
    ----------
    points
        Sensor-frame points, must be an ``(N, 3)`` array with ``0 < N <= max_points``, finite.
    position, orientation
        Sensor pose in the world (m ENU; unit quaternion ``(x, y, z, w)``).
    max_range_m
        The sensor's range (m), must be finite and positive.
    max_abs_coord_m
        Largest ``|coordinate|`` (m) of a sensor origin the map's keys can hold.
    """
    if not isinstance(points, np.ndarray) or points.ndim != 2 or points.shape[1] != 3:
        raise ScanRejected("bad_shape", f"points must be (N, 3), got {np.shape(points)}")
    if len(points) == 0:
        raise ScanRejected("empty", "scan has no points")
    if len(points) > max_points:
        raise ScanRejected("too_large", f"{len(points)} points > {max_points}")
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        raise ScanRejected("nan_points",
                           f"{int((~finite).sum())} of {len(points)} points are NaN or inf")
    pos = np.asarray(position, dtype=np.float64)
    q = np.asarray(orientation, dtype=np.float64)
    if pos.shape != (3,) or not np.isfinite(pos).all():
        raise ScanRejected("bad_pose", f"sensor position {pos.tolist()} is not finite")
    if np.abs(pos).max() > max_abs_coord_m:
        raise ScanRejected("bad_pose", f"sensor position {pos.tolist()} is outside the "
                           f"map's +-{max_abs_coord_m:.0f} m")
    if q.shape != (4,) or not np.isfinite(q).all():
        raise ScanRejected("bad_pose", f"sensor orientation {q.tolist()} is not finite")
    norm = quat_norm(q)
    if abs(norm - 1.0) > QUAT_TOLERANCE:
        raise ScanRejected("bad_pose", f"sensor orientation {q.tolist()} is not a unit "
                           f"quaternion (|q| = {norm:.6f})")
    if not (math.isfinite(max_range_m) and max_range_m > 0):
        raise ScanRejected("bad_range", f"max_range_m {max_range_m} must be > 0")


def scan_to_world(scan: Scan) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) float64 and sensor origin (3,) of a scan (sensor FLU -> world ENU).

    Each point was measured in the sensor frame of its firing instant ``stamp + times_s``.
    When the scan carries the sensor's sweep motion (``sensor_velocity_mps``, world, and
    ``sensor_angular_velocity_radps``, sensor frame), every point is moved with the pose at its
    own instant under that constant motion, ending before ``stamp``; without it (a real driver,
    or a de-skewed scan whose times are zero) all points take ``sensor_pose``.  No-return points
    keep their range from the origin, so de-skewing never brings one inside the sensor's range.
    """
    if scan.sensor_pose is None:
        raise ScanRejected("no_pose", "scan has no sensor pose (a driver's sensor-frame scan)")
    R = quat_to_matrix(scan.sensor_pose.orientation)
    t = np.asarray(scan.sensor_pose.position, dtype=np.float64)
    local = np.asarray(scan.points, dtype=np.float64)
    times = np.asarray(scan.times_s, dtype=np.float64)
    v, w = scan.sensor_velocity_mps, scan.sensor_angular_velocity_radps
    if v is None or w is None or len(local) == 0 or not np.any(times):
        return local @ R.T + t, t
    # Many points share a firing instant (16 channels at once): one rotation per instant.
    uniq, inverse = np.unique(times, return_inverse=True)
    rel = _rotvec_matrices(uniq[:, None] * np.asarray(w, dtype=np.float64)[None, :])
    in_stamp = np.einsum("nij,nj->ni", rel[inverse], local)
    offsets = times[:, None] * np.asarray(v, dtype=np.float64)[None, :]
    pts = in_stamp @ R.T + t + offsets
    norm = np.linalg.norm(local, axis=1)
    far = norm >= float(scan.max_range_m)
    if far.any():
        d = pts[far] - t
        pts[far] = t + d * (norm[far] / np.maximum(np.linalg.norm(d, axis=1), 1e-9))[:, None]
    return pts, t


def _rotvec_matrices(rotvecs: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotation matrices of (M, 3) rotation vectors (rad), Rodrigues' formula."""
    theta = np.linalg.norm(rotvecs, axis=1)
    small = theta < 1e-12
    k = rotvecs / np.where(small, 1.0, theta)[:, None]
    K = np.zeros((len(rotvecs), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * K + c * (K @ K)
