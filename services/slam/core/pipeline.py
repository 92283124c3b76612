"""LIDAR-inertial odometry: one :class:`Slam` object, one :meth:`Slam.step` per sweep.

Per sweep: validate the input, range-filter, predict the body motion over the sweep (IMU
strapdown when samples arrive, constant velocity otherwise), de-skew every point to the scan
stamp, register to the local voxel map (small_gicp VGICP) from the predicted pose and judge the
result (:mod:`services.slam.core.health`).  When an IMU-predicted registration is doubtful (not
tracking, or its residual jumps), the constant-velocity motion is tried too and the better fit
wins: one glitching IMU interval then costs a ``degraded`` scan, not the track.  Unless
tracking is lost, the scan goes into the map and corrects the IMU state.

Frames: world ENU, body FLU, LIDAR frame per ``SlamParams.lidar_*_body``; quaternions
``(x, y, z, w)``.  The world frame is the one the initial pose is given in (identity: the body
frame at the first scan, levelled on gravity when IMU samples arrive).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from common.errors import SensorError
from common.geometry import QUAT_IDENTITY, quat_normalize
from services.slam.core.config import SlamParams
from services.slam.core.deskew import Trajectory
from services.slam.core.health import (
    Health,
    HealthReport,
    assess_alignment,
    classify,
)
from services.slam.core.imu import ImuBatch, ImuPropagator, ImuState, gravity_aligned_rotation
from services.slam.core.registration import RegistrationResult, ScanToMap, remap_degenerate

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

__all__ = ["Estimate", "Health", "ImuBatch", "Slam", "SlamParams"]


@dataclass(frozen=True)
class Estimate:
    """Body pose estimate at a scan stamp.

    Attributes
    ----------
    stamp_s
        Scan stamp, s (session clock).
    position
        (3,) m, body origin in the world (ENU).
    orientation
        (4,) unit ``(x, y, z, w)``, body (FLU) -> world (ENU).
    velocity
        (3,) m/s, body velocity in the world frame.
    health
        ``tracking``, ``degraded`` or ``lost``.
    reason
        Why the health is not ``tracking`` (``""`` when it is, unless a remark applies).
    n_points
        Points used after range filtering.
    n_correspondences
        Scan-to-map correspondences (0 on the first scan).
    rms_m
        RMS correspondence distance, m (``nan`` on the first scan).
    """

    stamp_s: float
    position: FloatArray
    orientation: FloatArray
    velocity: FloatArray
    health: Health
    reason: str
    n_points: int = 0
    n_correspondences: int = 0
    rms_m: float = float("nan")


@dataclass
class _Trial:
    """One motion hypothesis carried through de-skew, registration and health."""

    label: str
    pred_rot: Rotation
    pred_pos: FloatArray
    result: RegistrationResult | None = None
    report: HealthReport = field(default_factory=HealthReport)
    n_corr: int = 0
    rms_m: float = float("nan")
    lidar_trajectory: Trajectory | None = None

    @property
    def rms_sort(self) -> float:
        return self.rms_m if math.isfinite(self.rms_m) else math.inf


def _at(trajectory: Trajectory, stamp_s: float) -> tuple[Rotation, FloatArray]:
    """Single pose (rotation, (3,) position m) of ``trajectory`` at ``stamp_s``."""
    r, t = trajectory.at([stamp_s])
    return Rotation.from_quat(r.as_quat()[0]), t[0]


def _pose(rotation: Rotation, position: npt.ArrayLike) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = rotation.as_matrix()
    T[:3, 3] = np.asarray(position, dtype=np.float64).reshape(3)
    return T


def constant_velocity_trajectory(
    stamp_s: float,
    rotation: Rotation,
    position: npt.ArrayLike,
    angular_velocity_radps: npt.ArrayLike,
    velocity_mps: npt.ArrayLike,
    t_min_s: float,
    t_max_s: float,
) -> Trajectory:
    """Body trajectory around ``stamp_s`` under constant body rate and world velocity.

    Parameters
    ----------
    stamp_s
        s, the instant of ``rotation`` / ``position`` (body -> world, (3,) m).
    angular_velocity_radps
        (3,) rad/s, body frame.
    velocity_mps
        (3,) m/s, world frame.
    t_min_s, t_max_s
        Offsets from ``stamp_s`` the trajectory must span, s.
    """
    lo, hi = min(t_min_s, 0.0) - 1e-3, max(t_max_s, 0.0) + 1e-3
    # Slerp between knots of a constant rate is exact; a few knots cover any sweep.
    ts = np.linspace(lo, hi, 5)
    w = np.asarray(angular_velocity_radps, dtype=np.float64).reshape(3)
    v = np.asarray(velocity_mps, dtype=np.float64).reshape(3)
    rots = rotation * Rotation.from_rotvec(ts[:, None] * w[None, :])
    pos = np.asarray(position, dtype=np.float64).reshape(1, 3) + ts[:, None] * v[None, :]
    return Trajectory(stamp_s + ts, rots, pos)


class Slam:
    """LIDAR-inertial odometry on a local map.

    Parameters
    ----------
    params
        Settings (defaults when ``None``).
    initial_position
        (3,) m, body origin in the world at the first scan.
    initial_orientation
        (4,) ``(x, y, z, w)`` body -> world at the first scan; with ``align_gravity`` and IMU
        samples only its yaw is kept.
    initial_velocity
        (3,) m/s, body velocity in the world at the first scan, or ``None`` when unknown
        (taken as zero: the vehicle at rest).  The first sweep seeds the map, so a moving
        start with an unknown velocity leaves its smear in the map (a few cm at 1 m/s).
    """

    def __init__(
        self,
        params: SlamParams | None = None,
        initial_position: npt.ArrayLike = (0.0, 0.0, 0.0),
        initial_orientation: npt.ArrayLike = QUAT_IDENTITY,
        initial_velocity: npt.ArrayLike | None = None,
    ) -> None:
        self.params = params or SlamParams()
        p = self.params
        self._initial_position = np.asarray(initial_position, dtype=np.float64).reshape(3)
        self._initial_rotation = Rotation.from_quat(quat_normalize(initial_orientation))
        self._R_bl = Rotation.from_quat(quat_normalize(p.lidar_orientation_body))
        self._t_bl = np.asarray(p.lidar_position_body_m, dtype=np.float64)
        self._T_bl = _pose(self._R_bl, self._t_bl)
        self._thresholds = p.health_thresholds()
        self.registration = ScanToMap(
            voxel_size_m=p.voxel_size_m,
            downsample_m=p.downsample_m,
            num_neighbors=p.num_neighbors,
            max_correspondence_m=p.max_correspondence_m,
            max_iterations=p.max_iterations,
            max_threads=p.max_threads,
            lru_horizon=p.lru_horizon,
        )
        self._imu: ImuPropagator | None = None
        self._pending = ImuBatch.empty()
        self._last_imu_s: float | None = None
        self._stamp_s: float | None = None
        self._rotation = self._initial_rotation
        self._position = self._initial_position.copy()
        self._velocity_known = initial_velocity is not None
        self._velocity = (np.zeros(3) if initial_velocity is None
                          else np.asarray(initial_velocity, dtype=np.float64).reshape(3))
        self._rate_body = np.zeros(3)  # constant-velocity model: body rate, rad/s
        self._rms_ref: float | None = None  # running residual of tracking scans, m
        # Stamp and LIDAR-frame motion the last sweep was de-skewed with (deskew_last).
        self._last_sweep: tuple[float, Trajectory | None] | None = None

    # ----------------------------------------------------------------- inputs

    def _validate(
        self, points: npt.ArrayLike, times_s: npt.ArrayLike, stamp_s: float
    ) -> tuple[FloatArray, FloatArray]:
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise SensorError(f"scan points must be (N, 3), got {pts.shape}")
        if len(pts) == 0:
            raise SensorError("empty scan: no points")
        pts = pts.astype(np.float64)
        if not np.all(np.isfinite(pts)):
            raise SensorError(f"scan has {int((~np.isfinite(pts)).any(axis=1).sum())} "
                              "non-finite points")
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        if t.shape != (len(pts),):
            raise SensorError(f"times_s has {t.size} entries for {len(pts)} points")
        if not np.all(np.isfinite(t)) or np.max(np.abs(t)) > self.params.max_point_time_s:
            raise SensorError(
                f"per-point times must be finite and within +-{self.params.max_point_time_s} s "
                "of the scan stamp"
            )
        if not math.isfinite(stamp_s):
            raise SensorError(f"scan stamp {stamp_s} is not finite")
        if self._stamp_s is not None and stamp_s <= self._stamp_s:
            raise SensorError(
                f"scan stamps not increasing: {stamp_s} after {self._stamp_s}"
            )
        return pts, t

    def _take_imu(self, imu: ImuBatch | None) -> None:
        """Queue ``imu``; samples survive a rejected scan and wait for the next one."""
        if imu is None or len(imu) == 0:
            return
        if self._last_imu_s is not None and imu.stamps_s[0] <= self._last_imu_s:
            raise SensorError(
                f"IMU stamps go back in time across batches: {imu.stamps_s[0]} s after "
                f"{self._last_imu_s} s"
            )
        q = self._pending
        self._pending = ImuBatch(
            np.concatenate([q.stamps_s, imu.stamps_s]),
            np.concatenate([q.angular_velocity_radps, imu.angular_velocity_radps]),
            np.concatenate([q.linear_acceleration_mps2, imu.linear_acceleration_mps2]),
        )
        self._last_imu_s = float(imu.stamps_s[-1])

    def _split_imu(self, stamp_s: float) -> ImuBatch:
        """Queued samples up to ``stamp_s``; later ones stay queued."""
        q = self._pending
        now = q.stamps_s <= stamp_s
        self._pending = ImuBatch(q.stamps_s[~now], q.angular_velocity_radps[~now],
                                 q.linear_acceleration_mps2[~now])
        return ImuBatch(q.stamps_s[now], q.angular_velocity_radps[now],
                        q.linear_acceleration_mps2[now])

    # ----------------------------------------------------------------- step

    def step(
        self,
        points: npt.ArrayLike,
        times_s: npt.ArrayLike,
        stamp_s: float,
        imu: ImuBatch | None = None,
    ) -> Estimate:
        """Process one sweep.

        Parameters
        ----------
        points
            (N, 3) m, float32 or float64, LIDAR frame, each at its firing instant.  Returns at
            or beyond ``max_range_m`` (no-return rays) and closer than ``min_range_m`` are
            dropped.
        times_s
            (N,) s, firing instant of each point relative to ``stamp_s``.
        stamp_s
            Scan stamp, s, strictly increasing from call to call.
        imu
            IMU samples since the previous call (body frame); samples after ``stamp_s``, and
            all of them when the scan is rejected, are kept for the next call.

        Returns
        -------
        The body pose at ``stamp_s``.

        Raises
        ------
        SensorError
            Malformed input: wrong shapes, empty scan, non-finite values, scan or IMU stamps
            not increasing, per-point times beyond ``max_point_time_s``.
        """
        p = self.params
        self._take_imu(imu)
        pts, times = self._validate(points, times_s, stamp_s)
        batch = self._split_imu(stamp_s)

        rng = np.linalg.norm(pts, axis=1)
        keep = (rng >= p.min_range_m) & (rng < p.max_range_m)
        pts, times = pts[keep], times[keep]
        t_lo = float(times.min()) if len(times) else 0.0
        t_hi = float(times.max()) if len(times) else 0.0

        first = self._stamp_s is None
        use_imu = p.use_imu and (len(batch) > 0 or (self._imu is not None
                                                     and self._imu.has_samples))
        imu_trusted = False
        # Motion hypotheses over the sweep, best first: the IMU, else constant velocity.
        hypotheses: list[tuple[str, Trajectory]] = []
        if first:
            hypotheses.append(("initial", self._start(batch, stamp_s, t_lo, t_hi, use_imu)))
        elif use_imu:
            if self._imu is None:
                # IMU samples arrived only now: start strapdown from the current estimate.
                self._imu = self._make_propagator(self._stamp_s, self._rotation,
                                                  self._position, self._velocity)
                if self._velocity_known:
                    self._imu.reset_velocity(self._velocity)
            imu_trusted = self._imu.velocity_known
            hypotheses.append(("IMU", self._imu.propagate(batch, stamp_s,
                                                          horizon_s=max(t_hi, 0.0))))
        else:
            hypotheses.append(("constant-velocity",
                               self._constant_velocity(stamp_s, t_lo, t_hi)))

        imu_pred = _at(hypotheses[0][1], stamp_s) if imu_trusted else None
        trials = [self._try(*hypotheses[0], pts, times, stamp_s, imu_pred)]
        if imu_trusted and self._doubtful(trials[0]):
            # A gyro or accelerometer glitch (or a manoeuvre the motion model misses): let
            # the scan decide between the IMU and the constant-velocity motion.
            cv = self._constant_velocity(stamp_s, t_lo, t_hi)
            trials.append(self._try("constant-velocity", cv, pts, times, stamp_s, imu_pred))
        best = min(trials, key=lambda t: (t.report.health is Health.LOST, t.rms_sort))
        if best.label != trials[0].label and trials[0].label == "IMU":
            best.report.flag(Health.DEGRADED,
                             f"IMU prediction rejected: the {best.label} motion fits the scan "
                             f"better ({best.rms_m:.3f} m against {trials[0].rms_m:.3f} m)")
        report, result = best.report, best.result
        if self._doubtful(best) and report.health is Health.TRACKING:
            report.flag(Health.DEGRADED,
                        f"registration residual {best.rms_m:.3f} m jumped above "
                        f"{p.residual_jump:g} x the running {self._rms_ref:.3f} m")
        if report.health is not Health.LOST and math.isfinite(best.rms_m):
            # Degraded scans feed it too, so a legitimately rougher scene is learned.
            self._rms_ref = (best.rms_m if self._rms_ref is None
                             else 0.8 * self._rms_ref + 0.2 * best.rms_m)
        pred_rot, pred_pos = best.pred_rot, best.pred_pos
        n_corr, rms = best.n_corr, best.rms_m
        self._last_sweep = (stamp_s, best.lidar_trajectory)

        if report.health is Health.LOST or result is None:
            new_R, new_p = pred_rot, pred_pos
            if self._imu is not None:
                self._imu.state.rotation, self._imu.state.position = new_R, new_p.copy()
        else:
            self.registration.update(result)
            T_wb = result.pose @ np.linalg.inv(self._T_bl)
            new_R, new_p = Rotation.from_matrix(T_wb[:3, :3]), T_wb[:3, 3].copy()
            if self._imu is not None and use_imu and not first:
                # Biases learn only from scans we trust.
                self._imu.correct(new_R, new_p,
                                  learn_biases=report.health is Health.TRACKING)
            elif self._imu is not None and first:
                self._imu.state.rotation, self._imu.state.position = new_R, new_p.copy()

        self._update_motion(first, stamp_s, new_R, new_p, report.health)
        self._stamp_s = stamp_s
        if report.health is not Health.TRACKING:
            log.debug("slam %s at %.3f s: %s", report.health.value, stamp_s, report.reason)
        return Estimate(
            stamp_s=stamp_s,
            position=new_p.copy(),
            orientation=quat_normalize(new_R.as_quat()),
            velocity=self._velocity.copy(),
            health=report.health,
            reason=report.reason,
            n_points=len(pts),
            n_correspondences=n_corr,
            rms_m=rms,
        )

    # ----------------------------------------------------------------- helpers

    def _doubtful(self, trial: _Trial) -> bool:
        """True when a registration is not clearly good: worth trying another hypothesis."""
        if trial.report.health is not Health.TRACKING:
            return True
        return (self._rms_ref is not None and math.isfinite(trial.rms_m)
                and trial.rms_m > self.params.residual_jump * self._rms_ref)

    def _constant_velocity(self, stamp_s: float, t_lo: float, t_hi: float) -> Trajectory:
        dt = stamp_s - self._stamp_s
        R = self._rotation * Rotation.from_rotvec(self._rate_body * dt)
        p = self._position + self._velocity * dt
        return constant_velocity_trajectory(stamp_s, R, p, self._rate_body, self._velocity,
                                            t_lo, t_hi)

    def _try(self, label: str, trajectory: Trajectory, pts: FloatArray, times: FloatArray,
             stamp_s: float, imu_pred: tuple[Rotation, FloatArray] | None) -> _Trial:
        """De-skew, register and judge the sweep under one motion hypothesis."""
        p = self.params
        pred_rot, pred_pos = _at(trajectory, stamp_s)
        trial = _Trial(label, pred_rot, pred_pos)
        trial.lidar_trajectory = trajectory.with_extrinsic(self._R_bl, self._t_bl)
        if p.deskew and len(pts):
            pts = trial.lidar_trajectory.deskew(pts, times, stamp_s)
        if len(pts) < self._thresholds.min_points:
            trial.report = classify(self._thresholds, len(pts), None)
            return trial
        guess = _pose(pred_rot, pred_pos) @ self._T_bl
        map_was_empty = self.registration.empty
        result = trial.result = self.registration.register(pts, guess)
        if map_was_empty:
            trial.report = classify(self._thresholds, len(pts), None)
            return trial
        quality = assess_alignment(result.source, result.pose, result.hessian,
                                   self.registration.map_points(),
                                   self.registration.map_covariances(), p.health_distance_m)
        trial.n_corr, trial.rms_m = quality.n_correspondences, quality.rms_m
        deviation = None
        if imu_pred is not None:
            T_wb_reg = result.pose @ np.linalg.inv(self._T_bl)
            R_reg = Rotation.from_matrix(T_wb_reg[:3, :3])
            deviation = (float(np.linalg.norm(T_wb_reg[:3, 3] - imu_pred[1])),
                         float((imu_pred[0].inv() * R_reg).magnitude()))
        trial.report = classify(self._thresholds, len(pts), quality, deviation)
        if trial.report.health is not Health.LOST:
            result.pose, _ = remap_degenerate(
                guess, result.pose, result.hessian,
                self._thresholds.min_translation_ratio, self._thresholds.min_rotation_ratio)
        return trial

    def _make_propagator(self, stamp_s: float, rotation: Rotation, position: FloatArray,
                         velocity: FloatArray) -> ImuPropagator:
        p = self.params
        state = ImuState(stamp_s, rotation, position.copy(), velocity.copy(),
                         np.zeros(3), np.zeros(3))
        return ImuPropagator(state, p.gravity_mps2, p.gain_velocity, p.gain_gyro_bias,
                             p.gain_accel_bias)

    def _start(self, batch: ImuBatch, stamp_s: float, t_lo: float, t_hi: float,
               use_imu: bool) -> Trajectory:
        """First sweep: set the initial pose; de-skew on the gyro and the initial velocity."""
        rate = np.zeros(3)
        if use_imu:
            if self.params.align_gravity:
                yaw = float(self._initial_rotation.as_euler("ZYX")[0])
                self._rotation = gravity_aligned_rotation(
                    batch.linear_acceleration_mps2.mean(axis=0), yaw)
            rate = batch.angular_velocity_radps.mean(axis=0)
            self._imu = self._make_propagator(stamp_s, self._rotation, self._position,
                                              self._velocity)
            if self._velocity_known:
                self._imu.reset_velocity(self._velocity)
            # Hold the latest rates so the next interval starts from them.
            self._imu.propagate(batch, stamp_s)
        return constant_velocity_trajectory(stamp_s, self._rotation, self._position, rate,
                                            self._velocity, t_lo, t_hi)

    def _update_motion(self, first: bool, stamp_s: float, R: Rotation, p: FloatArray,
                       health: Health) -> None:
        """Keep the constant-velocity model (and the reported velocity) up to date."""
        if not first and health is not Health.LOST:
            dt = stamp_s - self._stamp_s
            rate = (self._rotation.inv() * R).as_rotvec() / dt
            velocity = (p - self._position) / dt
            # Low-pass the finite differences: a de-skew error biases the registered pose
            # towards the sweep's middle, which feeds back into the next velocity estimate.
            a = self.params.motion_smoothing if self._velocity_known else 0.0
            self._rate_body = a * self._rate_body + (1.0 - a) * rate
            self._velocity = a * self._velocity + (1.0 - a) * velocity
            self._velocity_known = True
        if self._imu is not None and self.params.use_imu:
            self._velocity = self._imu.state.velocity.copy()
        self._rotation, self._position = R, p

    def deskew_last(self, points: npt.ArrayLike, times_s: npt.ArrayLike) -> FloatArray:
        """Points of the last sweep :meth:`step` processed, in the LIDAR frame at its stamp.

        De-skewed with the intra-sweep motion that step chose (relative to the stamp, so the
        registered pose at the stamp places them in the world), or unchanged when de-skewing is
        off or no sweep was processed yet.

        Parameters
        ----------
        points
            (N, 3) m, LIDAR frame at each point's firing instant (any subset of the sweep,
            no-return points included).
        times_s
            (N,) s, firing instants relative to the sweep's stamp.

        Returns
        -------
        (N, 3) float64 m, LIDAR frame at the stamp.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self._last_sweep is None or not self.params.deskew or len(pts) == 0:
            return pts.copy()
        stamp_s, trajectory = self._last_sweep
        if trajectory is None:
            return pts.copy()
        return trajectory.deskew(pts, np.asarray(times_s, dtype=np.float64), stamp_s)

    def imu_state(self) -> ImuState | None:
        """A copy of the strapdown state at the last scan, as that scan corrected it: the
        start of :class:`~services.slam.core.imu.PosePredictor`; None without IMU samples or
        before the velocity is known (the first scans)."""
        if self._imu is None or not self.params.use_imu or not self._imu.velocity_known:
            return None
        return self._imu.state.copy()

    @property
    def map_points(self) -> FloatArray:
        """(P, 3) m, the local map in the world frame."""
        return self.registration.map_points()
