"""Per-point motion compensation ("de-skewing") of a spinning-LIDAR sweep.

A VLP-16 sweep takes 0.1 s; a UAV moving at 2 m/s and yawing at 1 rad/s moves 0.2 m and turns
6 deg meanwhile, so a tree 10 m away is smeared by ~1 m.  Each point is measured in the sensor
frame *at its own firing instant*; de-skewing re-expresses it in the sensor frame at the scan
stamp, given the sensor's motion over the sweep.

Conventions
-----------
``times_s`` (N,) are per-point offsets in seconds relative to the scan stamp (negative before
it, positive after it).  A *relative pose* ``(R_i, t_i)`` maps a point from the sensor frame at
``times_s[i]`` into the sensor frame at the stamp: ``p_stamp = R_i @ p_i + t_i``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

from common.errors import SensorError

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


def apply_relative_poses(
    points: npt.ArrayLike, rotations: Rotation, translations: npt.ArrayLike
) -> FloatArray:
    """De-skew ``points`` with one relative pose per point.

    Parameters
    ----------
    points
        (N, 3) m, sensor frame at each point's firing instant.
    rotations
        N rotations, sensor at the firing instant -> sensor at the stamp.
    translations
        (N, 3) m, position of the firing-instant sensor origin in the stamp sensor frame.

    Returns
    -------
    (N, 3) float64 m, sensor frame at the scan stamp.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    if len(rotations) != len(p) or len(t) != len(p):
        raise SensorError(
            f"de-skew needs one pose a point: {len(p)} points, {len(rotations)} rotations, "
            f"{len(t)} translations"
        )
    return rotations.apply(p) + t


def deskew_constant_velocity(
    points: npt.ArrayLike,
    times_s: npt.ArrayLike,
    angular_velocity_radps: npt.ArrayLike,
    linear_velocity_mps: npt.ArrayLike,
) -> FloatArray:
    """De-skew under constant body rates over the sweep.

    The motion model is decoupled (rotation ``Exp(w t)``, translation ``v t``), which is exact
    for a multicopter translating at constant world velocity while yawing at a constant rate,
    the common case between two scans.

    Parameters
    ----------
    points
        (N, 3) m, sensor frame at each firing instant.
    times_s
        (N,) s, offsets from the scan stamp.
    angular_velocity_radps
        (3,) rad/s, sensor angular velocity expressed in the stamp sensor frame.
    linear_velocity_mps
        (3,) m/s, sensor velocity expressed in the stamp sensor frame.

    Returns
    -------
    (N, 3) float64 m, sensor frame at the scan stamp.
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    w = np.asarray(angular_velocity_radps, dtype=np.float64).reshape(3)
    v = np.asarray(linear_velocity_mps, dtype=np.float64).reshape(3)
    rotations = Rotation.from_rotvec(t[:, None] * w[None, :])
    return apply_relative_poses(points, rotations, t[:, None] * v[None, :])


@dataclass(frozen=True)
class Trajectory:
    """Poses of a frame sampled in time, interpolated linearly (position) and by slerp.

    Attributes
    ----------
    stamps_s
        (K,) s, strictly increasing, K >= 2.
    rotations
        K rotations, frame -> world.
    positions
        (K, 3) m, frame origin in the world.
    """

    stamps_s: FloatArray
    rotations: Rotation
    positions: FloatArray

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps_s, dtype=np.float64).reshape(-1)
        if len(s) < 2 or not np.all(np.diff(s) > 0.0):
            raise SensorError("a trajectory needs >= 2 strictly increasing stamps")
        if len(self.rotations) != len(s) or np.shape(self.positions) != (len(s), 3):
            raise SensorError("trajectory stamps, rotations and positions differ in length")
        object.__setattr__(self, "stamps_s", s)

    def at(self, stamps_s: npt.ArrayLike) -> tuple[Rotation, FloatArray]:
        """Poses at ``stamps_s`` (M,) s, clamped to the sampled span.

        Returns
        -------
        M rotations (frame -> world) and (M, 3) positions m.
        """
        q = np.clip(np.asarray(stamps_s, dtype=np.float64).reshape(-1),
                    self.stamps_s[0], self.stamps_s[-1])
        rot = Slerp(self.stamps_s, self.rotations)(q)
        pos = np.column_stack(
            [np.interp(q, self.stamps_s, self.positions[:, k]) for k in range(3)]
        )
        return rot, pos

    def relative_poses(
        self, stamp_s: float, times_s: npt.ArrayLike
    ) -> tuple[Rotation, FloatArray]:
        """Relative poses (see the module doc) of instants ``stamp_s + times_s`` to ``stamp_s``.

        Returns
        -------
        M rotations and (M, 3) translations m, firing-instant frame -> stamp frame.
        """
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        # Many points share a firing instant (16 channels fire together): interpolate once each.
        uniq, inverse = np.unique(t, return_inverse=True)
        r0, p0 = self.at([stamp_s])
        ri, pi = self.at(stamp_s + uniq)
        r0_inv = r0.inv()
        rel_r = r0_inv * ri
        rel_t = r0_inv.apply(pi - p0)
        return rel_r[inverse], rel_t[inverse]

    def deskew(
        self, points: npt.ArrayLike, times_s: npt.ArrayLike, stamp_s: float
    ) -> FloatArray:
        """De-skew ``points`` (N, 3) m fired at ``stamp_s + times_s`` (N,) s.

        The trajectory must be that of the sensor frame itself (compose any body-to-sensor
        extrinsic first).

        Returns
        -------
        (N, 3) float64 m, sensor frame at ``stamp_s``.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        if len(t) != len(p):
            raise SensorError(f"de-skew needs one time a point: {len(p)} points, "
                              f"{len(t)} times")
        # One relative pose per firing instant (16 channels fire together), applied as
        # matrices: indexing N scipy rotations costs ~10x the arithmetic itself.
        uniq, inverse = np.unique(t, return_inverse=True)
        r0, p0 = self.at([stamp_s])
        ri, pi = self.at(stamp_s + uniq)
        r0_inv = r0.inv()
        rel_m = (r0_inv * ri).as_matrix()
        rel_t = r0_inv.apply(pi - p0)
        return np.einsum("nij,nj->ni", rel_m[inverse], p) + rel_t[inverse]

    def with_extrinsic(self, rotation: Rotation, translation: npt.ArrayLike) -> Trajectory:
        """The trajectory of a frame rigidly attached at ``(rotation, translation)`` in this one.

        ``rotation`` maps the attached frame into this frame and ``translation`` (3,) m is its
        origin in this frame (e.g. the LIDAR mount in the body frame).
        """
        t = np.asarray(translation, dtype=np.float64).reshape(3)
        return Trajectory(
            self.stamps_s,
            self.rotations * rotation,
            self.positions + self.rotations.apply(t),
        )
