"""IMU strapdown propagation between scans, with a fixed-gain correction from registration.

The state is the body (FLU) pose and velocity in the world (ENU) frame plus gyro and
accelerometer biases in the body frame.  Between scans the gyro is integrated for attitude and
the accelerometer (specific force, gravity included, as :class:`common.messages.Imu` carries
it) for velocity and position.  At each scan the registered pose corrects the state with
constant gains: a steady-state filter rather than a full error-state Kalman filter, because the
LIDAR pose is far more accurate than the IMU over 0.1 s and the gains then barely move; the
IMU's job here is the initial guess for registration and the intra-sweep motion for de-skewing.

Bias observability: the rotation residual over one scan interval ``T`` is ``(b_g_est - b_g) T``
and the position residual from an accelerometer bias error is ``1/2 R (b_a - b_a_est) T^2``;
the corrections below invert those two relations, scaled by small gains.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from common.errors import SensorError
from services.slam.core.config import STANDARD_GRAVITY_MPS2
from services.slam.core.deskew import Trajectory

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ImuBatch:
    """IMU samples (body frame FLU) in stamp order.

    Attributes
    ----------
    stamps_s
        (M,) s, strictly increasing, session clock.
    angular_velocity_radps
        (M, 3) rad/s, body frame.
    linear_acceleration_mps2
        (M, 3) m/s^2, specific force in the body frame (reads +g up when at rest and level).
    """

    stamps_s: FloatArray
    angular_velocity_radps: FloatArray
    linear_acceleration_mps2: FloatArray

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps_s, dtype=np.float64).reshape(-1)
        w = np.asarray(self.angular_velocity_radps, dtype=np.float64)
        a = np.asarray(self.linear_acceleration_mps2, dtype=np.float64)
        if w.shape != (len(s), 3) or a.shape != (len(s), 3):
            raise SensorError(
                f"IMU batch shapes differ: stamps {s.shape}, gyro {w.shape}, accel {a.shape}"
            )
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(w)) and np.all(np.isfinite(a))):
            raise SensorError("IMU batch has non-finite values")
        if len(s) > 1 and not np.all(np.diff(s) > 0.0):
            raise SensorError("IMU stamps are not strictly increasing")
        object.__setattr__(self, "stamps_s", s)
        object.__setattr__(self, "angular_velocity_radps", w)
        object.__setattr__(self, "linear_acceleration_mps2", a)

    def __len__(self) -> int:
        return len(self.stamps_s)

    @classmethod
    def empty(cls) -> ImuBatch:
        """A batch with no samples."""
        return cls(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))


@dataclass
class ImuState:
    """Strapdown state: body pose and velocity in the world, biases in the body frame."""

    stamp_s: float
    rotation: Rotation
    position: FloatArray
    velocity: FloatArray
    gyro_bias: FloatArray
    accel_bias: FloatArray

    def __post_init__(self) -> None:
        # Accept a length-1 Rotation stack and lists: the integration wants single values.
        self.rotation = Rotation.from_quat(np.asarray(self.rotation.as_quat()).reshape(4))
        for name in ("position", "velocity", "gyro_bias", "accel_bias"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(3))
        self.stamp_s = float(self.stamp_s)

    def copy(self) -> ImuState:
        return ImuState(self.stamp_s, Rotation.from_quat(self.rotation.as_quat()),
                        self.position.copy(), self.velocity.copy(),
                        self.gyro_bias.copy(), self.accel_bias.copy())


def _exp_so3(v: FloatArray) -> FloatArray:
    """Rotation matrix (3, 3) of the rotation vector ``v`` (3,) rad (Rodrigues)."""
    th = math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * (K @ K)
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / (th * th)) * (K @ K)


@dataclass
class _Strapdown:
    """The integrated part of :class:`ImuState` as plain arrays."""

    t: float
    R: FloatArray
    p: FloatArray
    v: FloatArray
    gyro_bias: FloatArray
    accel_bias: FloatArray

    @classmethod
    def of(cls, s: ImuState) -> _Strapdown:
        return cls(s.stamp_s, s.rotation.as_matrix(), s.position.copy(), s.velocity.copy(),
                   s.gyro_bias, s.accel_bias)

    def store(self, s: ImuState) -> None:
        s.stamp_s, s.rotation = self.t, Rotation.from_matrix(self.R)
        s.position, s.velocity = self.p.copy(), self.v.copy()


def gravity_aligned_rotation(
    accel_mps2: npt.ArrayLike, yaw_rad: float = 0.0
) -> Rotation:
    """Body -> world rotation whose roll and pitch level the mean specific force ``accel`` (3,).

    At rest the accelerometer reads ``R^T (0, 0, +g)``, so the body z axis in the world is
    ``R^T`` applied to the world up; ``yaw_rad`` (ENU) is kept, since gravity says nothing of it.
    """
    f = np.asarray(accel_mps2, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(f))
    if not np.isfinite(n) or n < 1.0:
        raise SensorError(f"cannot level on a specific force of {n:.3f} m/s^2")
    roll = float(np.arctan2(f[1], f[2]))
    pitch = float(np.arctan2(-f[0], np.hypot(f[1], f[2])))
    return Rotation.from_euler("ZYX", [yaw_rad, pitch, roll])


class ImuPropagator:
    """Strapdown integration of an :class:`ImuBatch` and fixed-gain correction.

    Parameters
    ----------
    state
        Initial state (its ``stamp_s`` is the time of the first scan).
    gravity_mps2
        Magnitude of gravity, m/s^2; the world vector is ``(0, 0, -g)`` (ENU).
    gain_velocity, gain_gyro_bias, gain_accel_bias
        Correction gains in [0, 1] (dimensionless; see the module doc).
    """

    def __init__(
        self,
        state: ImuState,
        gravity_mps2: float = STANDARD_GRAVITY_MPS2,
        gain_velocity: float = 0.5,
        gain_gyro_bias: float = 0.2,
        gain_accel_bias: float = 0.02,
    ) -> None:
        self.state = state
        self._g = np.array([0.0, 0.0, -float(gravity_mps2)])
        self._k_v = gain_velocity
        self._k_bg = gain_gyro_bias
        self._k_ba = gain_accel_bias
        # Zero-order hold of the latest sample: rates between the last sample and a scan stamp.
        self._held_gyro: FloatArray | None = None
        self._held_accel: FloatArray | None = None
        self._velocity_known = False
        self._last_correction_s = state.stamp_s

    @property
    def has_samples(self) -> bool:
        """True once any IMU sample has been seen."""
        return self._held_gyro is not None

    def _step(self, s: _Strapdown, gyro: FloatArray, accel: FloatArray, dt: float) -> None:
        w = gyro - s.gyro_bias
        f = accel - s.accel_bias
        # Acceleration at the interval's middle attitude: second-order in dt for a turning body.
        a = s.R @ (_exp_so3(0.5 * dt * w) @ f) + self._g
        s.p = s.p + s.v * dt + 0.5 * a * dt * dt
        s.v = s.v + a * dt
        s.R = s.R @ _exp_so3(dt * w)
        s.t += dt

    def propagate(self, batch: ImuBatch, until_s: float, horizon_s: float = 0.0) -> Trajectory:
        """Integrate ``batch`` up to ``until_s`` s and return the body trajectory.

        Samples at or before the current state stamp are ignored except for their rates.  The
        state stops at ``until_s``; the returned trajectory extends ``horizon_s`` s further by
        holding the last rates (points fired after a scan stamp), and starts at the previous
        state stamp.

        Returns
        -------
        Body (FLU) -> world (ENU) :class:`Trajectory`.
        """
        if until_s < self.state.stamp_s:
            raise SensorError(
                f"IMU propagation backwards in time: {until_s} < {self.state.stamp_s}"
            )
        # Plain 3x3 matrices inside the loop: scipy's Rotation costs ~0.1 ms a call here.
        s = _Strapdown.of(self.state)
        stamps, mats, poss = [s.t], [s.R], [s.p]

        def knot(x: _Strapdown) -> None:
            if x.t - stamps[-1] > 1e-9:
                stamps.append(x.t)
                mats.append(x.R)
                poss.append(x.p)

        for t, w, a in zip(batch.stamps_s, batch.angular_velocity_radps,
                           batch.linear_acceleration_mps2):
            if t <= s.t or t > until_s:
                if t <= until_s:
                    self._held_gyro, self._held_accel = w, a
                continue
            if self._held_gyro is None:
                self._held_gyro, self._held_accel = w, a
            # Trapezoid between the held and the new sample.
            self._step(s, 0.5 * (self._held_gyro + w), 0.5 * (self._held_accel + a),
                       float(t - s.t))
            self._held_gyro, self._held_accel = w, a
            knot(s)
        if self._held_gyro is not None and until_s > s.t:
            self._step(s, self._held_gyro, self._held_accel, until_s - s.t)
            knot(s)
        s.t = until_s  # exact, whatever the float sum of the steps
        s.store(self.state)
        if horizon_s > 0.0:
            ahead = _Strapdown.of(self.state)
            gyro = self._held_gyro if self._held_gyro is not None else np.zeros(3)
            accel = (self._held_accel if self._held_accel is not None
                     else ahead.R.T @ (-self._g))
            n = max(1, int(np.ceil(horizon_s / 0.01)))
            for _ in range(n):
                self._step(ahead, gyro, accel, horizon_s / n)
                knot(ahead)
        if len(stamps) < 2:
            # No time has passed (first scan): a stationary two-knot trajectory.
            stamps.append(stamps[0] + 1e-3)
            mats.append(mats[0])
            poss.append(poss[0])
        return Trajectory(np.array(stamps), Rotation.from_matrix(np.array(mats)),
                          np.array(poss))

    @property
    def velocity_known(self) -> bool:
        """True once the velocity was given or learned from a correction."""
        return self._velocity_known

    def correct(self, rotation: Rotation, position: npt.ArrayLike,
                learn_biases: bool = True) -> None:
        """Correct the state at its stamp with a registered body pose.

        Parameters
        ----------
        rotation
            Registered body -> world rotation.
        position
            (3,) m, registered body origin in the world.
        learn_biases
            Update the bias estimates (off for scans whose health is in doubt, so one bad
            registration or IMU glitch does not poison them).
        """
        s = self.state
        p = np.asarray(position, dtype=np.float64).reshape(3)
        T = s.stamp_s - self._last_correction_s
        self._last_correction_s = s.stamp_s
        if T > 1e-6:
            dtheta = (s.rotation.inv() * rotation).as_rotvec()
            dp = p - s.position
            if learn_biases:
                s.gyro_bias = s.gyro_bias - self._k_bg * dtheta / T
            if self._velocity_known:
                s.velocity = s.velocity + self._k_v * dp / T
                if learn_biases:
                    s.accel_bias = (s.accel_bias
                                    - self._k_ba * 2.0 * s.rotation.inv().apply(dp) / T**2)
            else:
                # First interval: the initial velocity was a guess (zero); take it whole.
                s.velocity = s.velocity + dp / T
                self._velocity_known = True
        s.rotation = rotation
        s.position = p.copy()

    def reset_velocity(self, velocity: npt.ArrayLike | None = None) -> None:
        """Forget the velocity (after a loss of tracking); the next correction re-learns it."""
        self.state.velocity = (np.zeros(3) if velocity is None
                               else np.asarray(velocity, dtype=np.float64).reshape(3))
        self._velocity_known = velocity is not None


class PosePredictor:
    """The last scan's estimate carried forward on the IMU samples that came after it.

    A scan's estimate is stamped at the end of its sweep and known only after registration,
    0.1-0.3 s later; a vehicle flying on it wants a pose now.  Between scans this integrates
    each new IMU sample from the state the last scan corrected (pose, velocity, biases), the
    way an autopilot's EKF outputs at IMU rate, and is reset by every scan.

    Parameters
    ----------
    gravity_mps2
        Magnitude of gravity, m/s^2 (as the estimator's).
    max_horizon_s
        Predict at most this far past the last scan, s: beyond it the IMU alone is not to be
        flown on, and :meth:`add` returns None (the vehicle's stale-pose failsafe decides).
    """

    def __init__(self, gravity_mps2: float = STANDARD_GRAVITY_MPS2,
                 max_horizon_s: float = 1.0) -> None:
        if not max_horizon_s > 0:
            raise SensorError(f"max_horizon_s must be > 0, got {max_horizon_s}")
        self.gravity_mps2 = float(gravity_mps2)
        self.max_horizon_s = float(max_horizon_s)
        self._prop: ImuPropagator | None = None
        self._scan_s = -math.inf

    @property
    def ready(self) -> bool:
        """True between a :meth:`reset` with a state and the horizon."""
        return self._prop is not None

    def reset(self, state: ImuState | None) -> None:
        """Start again from a scan's corrected state (a copy is kept); None: nothing to
        predict from (no IMU yet, or tracking lost)."""
        self._prop = None if state is None else ImuPropagator(state.copy(), self.gravity_mps2)
        self._scan_s = -math.inf if state is None else state.stamp_s

    def add(self, stamp_s: float, angular_velocity_radps: npt.ArrayLike,
            linear_acceleration_mps2: npt.ArrayLike) -> ImuState | None:
        """Integrate one sample (body FLU, rad/s and m/s^2 specific force at ``stamp_s``) and
        return the predicted state at it; None when not :attr:`ready`, the sample is not
        after the current state, or it lies beyond the horizon."""
        prop = self._prop
        if prop is None or stamp_s <= prop.state.stamp_s:
            return None
        if stamp_s - self._scan_s > self.max_horizon_s:
            self._prop = None
            return None
        batch = ImuBatch(np.array([stamp_s]),
                         np.asarray(angular_velocity_radps, dtype=np.float64).reshape(1, 3),
                         np.asarray(linear_acceleration_mps2, dtype=np.float64).reshape(1, 3))
        prop.propagate(batch, stamp_s)
        return prop.state
