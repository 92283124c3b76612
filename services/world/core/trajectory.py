"""Recent poses of the LIDAR, so a sweep can be cast from the pose at each firing instant.

A spinning sensor fires its rays over a whole sweep period (0.1 s for a VLP-16, 4.5 s for the
slip-ring Hokuyo) while the vehicle moves; :class:`PoseHistory` keeps the sensor's poses of the
last few sweeps (the sim loop appends one per physics step, the twin one per mocap pose) and
hands :class:`~services.world.core.lidar.Lidar` a :class:`PoseTrack` of one sweep.

Frames: poses are sensor -> world (ENU), positions in m, quaternions ``(x, y, z, w)``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

from common.errors import SensorError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PoseTrack:
    """Sensor poses sampled in time; interpolated linearly (position) and by slerp (attitude).

    Attributes
    ----------
    stamps_s
        (K,) s, strictly increasing, K >= 1 (one sample: the sensor held still).
    positions
        (K, 3) m, sensor origin in the world.
    orientations
        (K, 4) unit ``(x, y, z, w)``, sensor -> world.
    """

    stamps_s: FloatArray
    positions: FloatArray
    orientations: FloatArray

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps_s, dtype=np.float64).reshape(-1)
        p = np.asarray(self.positions, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(self.orientations, dtype=np.float64).reshape(-1, 4)
        if len(s) == 0 or len(p) != len(s) or len(q) != len(s):
            raise SensorError("a pose track needs K >= 1 stamps, (K, 3) positions, (K, 4) "
                              "quaternions")
        if len(s) > 1 and not np.all(np.diff(s) > 0.0):
            raise SensorError("pose track stamps are not strictly increasing")
        if not (np.isfinite(s).all() and np.isfinite(p).all() and np.isfinite(q).all()):
            raise SensorError("pose track has non-finite values")
        n = np.linalg.norm(q, axis=1)
        if np.any(np.abs(n - 1.0) > 1e-3):
            raise SensorError("pose track orientations are not unit quaternions")
        object.__setattr__(self, "stamps_s", s)
        object.__setattr__(self, "positions", p)
        # Rows already unit to rounding are kept as they are: normalising them again could
        # move a last bit, and a track rebuilt from a scan's sensor_track must equal the one
        # the sweep was cast from.
        off = np.abs(n - 1.0) > 1e-12
        object.__setattr__(self, "orientations",
                           np.where(off[:, None], q / n[:, None], q) if off.any() else q)

    @classmethod
    def from_rows(cls, rows: npt.ArrayLike) -> PoseTrack:
        """The track of (K, 8) rows ``[t, x, y, z, qx, qy, qz, qw]`` (:meth:`rows`)."""
        r = np.asarray(rows, dtype=np.float64)
        if r.ndim != 2 or r.shape[1] != 8:
            raise SensorError(f"pose track rows must be (K, 8), got {r.shape}")
        return cls(r[:, 0].copy(), r[:, 1:4].copy(), r[:, 4:8].copy())

    def rows(self) -> FloatArray:
        """(K, 8) rows ``[t, x, y, z, qx, qy, qz, qw]``: what :meth:`from_rows` rebuilds."""
        return np.column_stack([self.stamps_s, self.positions, self.orientations])

    @classmethod
    def still(cls, stamp_s: float, position: npt.ArrayLike, orientation: npt.ArrayLike
              ) -> PoseTrack:
        """A sensor that does not move: one pose."""
        return cls(np.array([stamp_s]), np.asarray(position, dtype=np.float64).reshape(1, 3),
                   np.asarray(orientation, dtype=np.float64).reshape(1, 4))

    def at(self, stamps_s: npt.ArrayLike) -> tuple[FloatArray, Rotation]:
        """Poses at ``stamps_s`` (M,) s, held constant outside the sampled span.

        Returns
        -------
        (M, 3) positions m and M rotations (sensor -> world).
        """
        t = np.asarray(stamps_s, dtype=np.float64).reshape(-1)
        if len(self.stamps_s) == 1:
            return (np.repeat(self.positions, len(t), axis=0),
                    Rotation.from_quat(np.repeat(self.orientations, len(t), axis=0)))
        t = np.clip(t, self.stamps_s[0], self.stamps_s[-1])
        pos = np.column_stack([np.interp(t, self.stamps_s, self.positions[:, k])
                               for k in range(3)])
        rot = Slerp(self.stamps_s, Rotation.from_quat(self.orientations))(t)
        return pos, rot

    def mean_motion(self, t0_s: float, t1_s: float) -> tuple[FloatArray, FloatArray]:
        """Mean motion between ``t0_s`` and ``t1_s`` (> ``t0_s``).

        Returns
        -------
        (3,) m/s velocity of the sensor origin (world frame) and (3,) rad/s angular velocity
        in the sensor frame (``R(t1) = R(t0) exp(w (t1 - t0))``).
        """
        dt = t1_s - t0_s
        if not dt > 0.0:
            raise SensorError(f"mean motion needs t1 > t0 (got {t0_s}, {t1_s})")
        p, r = self.at([t0_s, t1_s])
        v = (p[1] - p[0]) / dt
        w = (r[0].inv() * r[1]).as_rotvec() / dt
        return v, w


class PoseHistory:
    """A ring of the latest sensor poses, ``horizon_s`` long.

    Parameters
    ----------
    horizon_s
        Poses older than this (s, before the newest) are forgotten; make it at least a sweep.
    """

    def __init__(self, horizon_s: float) -> None:
        if not horizon_s > 0.0:
            raise SensorError(f"pose history horizon must be > 0 s (got {horizon_s})")
        self.horizon_s = float(horizon_s)
        self._items: deque[tuple[float, FloatArray, FloatArray]] = deque()

    def __len__(self) -> int:
        return len(self._items)

    def append(self, stamp_s: float, position: npt.ArrayLike, orientation: npt.ArrayLike
               ) -> bool:
        """Add the pose at ``stamp_s``; ``False`` (ignored) when not after the newest one."""
        if self._items and stamp_s <= self._items[-1][0]:
            return False
        self._items.append((float(stamp_s), np.array(position, dtype=np.float64).reshape(3),
                            np.array(orientation, dtype=np.float64).reshape(4)))
        while self._items and self._items[0][0] < stamp_s - self.horizon_s:
            self._items.popleft()
        return True

    def track(self, t0_s: float, t1_s: float) -> PoseTrack:
        """The poses covering ``[t0_s, t1_s]``: those inside plus one on either side.

        Raises
        ------
        SensorError
            The history is empty.
        """
        if not self._items:
            raise SensorError("no sensor pose recorded yet")
        stamps = np.fromiter((it[0] for it in self._items), dtype=np.float64,
                             count=len(self._items))
        lo = max(int(np.searchsorted(stamps, t0_s, side="right")) - 1, 0)
        hi = min(int(np.searchsorted(stamps, t1_s, side="left")) + 1, len(stamps))
        items = list(self._items)[lo:hi]
        return PoseTrack(stamps[lo:hi], np.array([it[1] for it in items]),
                         np.array([it[2] for it in items]))
