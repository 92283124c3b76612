"""IMU error model: white noise plus a bias random walk per axis (gyroscope and accelerometer).

Continuous-time parameters as in Kalibr / the PX4 Gazebo IMU plugin: noise densities
(rad/s/sqrt(Hz), m/s^2/sqrt(Hz)) and bias random walks (rad/s^2/sqrt(Hz), m/s^3/sqrt(Hz)).
For a sample period ``dt`` the discrete white noise has sigma ``density / sqrt(dt)`` and the
bias takes a step of sigma ``random_walk * sqrt(dt)``.  Body frame FLU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from common.errors import SensorError


@dataclass(frozen=True)
class ImuSpec:
    """Continuous-time IMU error parameters (defaults: the PX4 SITL Gazebo IMU)."""

    gyro_noise_density: float = 3.394e-4
    gyro_bias_random_walk: float = 3.8785e-5
    accel_noise_density: float = 4.0e-3
    accel_bias_random_walk: float = 6.0e-3
    gyro_bias_initial_radps: float = 0.0
    accel_bias_initial_mps2: float = 0.0

    def __post_init__(self) -> None:
        for name, v in self.__dict__.items():
            if not np.isfinite(v) or v < 0:
                raise SensorError(f"IMU parameter {name} must be finite and >= 0, got {v}")


class ImuModel:
    """Corrupt true body rates and specific force with noise and drifting biases.

    Parameters
    ----------
    spec : error parameters.
    rng : random generator (seeded for reproducible runs).
    """

    def __init__(self, spec: ImuSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        self.gyro_bias = rng.normal(0.0, spec.gyro_bias_initial_radps, 3)
        self.accel_bias = rng.normal(0.0, spec.accel_bias_initial_mps2, 3)

    def sample(
        self, angular_velocity_radps: npt.ArrayLike, specific_force_mps2: npt.ArrayLike,
        dt_s: float,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """One measurement.

        Parameters
        ----------
        angular_velocity_radps : (3,) true body rates (rad/s, body FLU).
        specific_force_mps2 : (3,) true specific force (m/s^2, body FLU; +9.81 z at rest).
        dt_s : time since the previous sample (s), > 0.

        Returns
        -------
        gyro (3,) rad/s and accel (3,) m/s^2 as the IMU reports them.
        """
        if not (dt_s > 0 and np.isfinite(dt_s)):
            raise SensorError(f"IMU sample period must be > 0, got {dt_s}")
        s = self.spec
        sq = np.sqrt(dt_s)
        self.gyro_bias = self.gyro_bias + self.rng.normal(0.0, s.gyro_bias_random_walk * sq, 3)
        self.accel_bias = self.accel_bias + self.rng.normal(0.0, s.accel_bias_random_walk * sq, 3)
        w = np.asarray(angular_velocity_radps, dtype=np.float64).reshape(3)
        f = np.asarray(specific_force_mps2, dtype=np.float64).reshape(3)
        gyro = w + self.gyro_bias + self.rng.normal(0.0, s.gyro_noise_density / sq, 3)
        accel = f + self.accel_bias + self.rng.normal(0.0, s.accel_noise_density / sq, 3)
        return gyro, accel
