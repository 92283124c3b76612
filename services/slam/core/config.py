"""Configuration of the SLAM core: one pydantic model, like KISS-ICP's ``KISSConfig``."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.slam.core.health import HealthThresholds

#: Standard gravity, m/s^2.  Here rather than in ``imu`` so that loading the parameters (which
#: every process does through the service registry) needs no scipy.
STANDARD_GRAVITY_MPS2 = 9.80665


class SlamParams(BaseModel):
    """LIDAR-inertial odometry settings; defaults suit a VLP-16 on a small UAV in a forest."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # -- input
    min_range_m: float = Field(0.5, ge=0.0, description="drop returns closer than this, m "
                               "(the airframe and propellers)")
    max_range_m: float = Field(60.0, gt=0.0, description="drop returns at or beyond this, m; "
                               "the world's no-return points sit at the sensor's max range")
    lidar_position_body_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="LIDAR origin in the body frame (FLU), m")
    lidar_orientation_body: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 1.0), description="LIDAR -> body rotation (x, y, z, w)")
    max_point_time_s: float = Field(
        0.5, gt=0.0, description="|per-point time offset| bound, s; larger is a bad input")

    # -- motion model
    use_imu: bool = Field(True, description="predict and de-skew with the IMU when samples "
                          "arrive; otherwise (or without samples) constant velocity")
    deskew: bool = Field(True, description="motion-compensate each sweep point by point")
    motion_smoothing: float = Field(
        0.5, ge=0.0, lt=1.0, description="constant-velocity model: weight of the previous "
        "rate and velocity against the latest pose difference")
    gravity_mps2: float = Field(STANDARD_GRAVITY_MPS2, gt=0.0, description="gravity, m/s^2")
    align_gravity: bool = Field(True, description="level the initial attitude on the first "
                                "IMU samples (the vehicle is at rest at start)")
    gain_velocity: float = Field(0.5, gt=0.0, le=1.0,
                                 description="IMU velocity correction gain per scan")
    gain_gyro_bias: float = Field(0.2, ge=0.0, le=1.0,
                                  description="gyro bias correction gain per scan")
    gain_accel_bias: float = Field(0.02, ge=0.0, le=1.0,
                                   description="accelerometer bias correction gain per scan")

    # -- registration (small_gicp VGICP)
    voxel_size_m: float = Field(1.0, gt=0.0, description="map voxel edge, m")
    downsample_m: float = Field(0.25, gt=0.0, description="scan voxel-grid down-sampling, m")
    num_neighbors: int = Field(10, ge=4, description="neighbours per point covariance")
    max_correspondence_m: float = Field(1.0, gt=0.0,
                                        description="registration correspondence bound, m")
    max_iterations: int = Field(30, ge=1, description="Gauss-Newton iterations at most")
    max_threads: int = Field(1, ge=1, description="registration threads")
    lru_horizon: int = Field(100, ge=1, description="map voxels untouched for this many "
                             "scans are dropped")

    # -- health
    min_points: int = Field(200, ge=1, description="lost below this many points in range")
    min_correspondences: int = Field(100, ge=1,
                                     description="lost below this many correspondences")
    min_inlier_fraction: float = Field(0.3, ge=0.0, le=1.0,
                                       description="lost below this fraction matched")
    max_rms_m: float = Field(0.25, gt=0.0, description="degraded above this residual, m")
    health_distance_m: float = Field(
        0.5, gt=0.0, description="correspondence bound for the health residual, m")
    min_translation_ratio: float = Field(
        0.02, ge=0.0, le=1.0, description="degraded below this weakest/strongest translation "
        "information ratio")
    min_rotation_ratio: float = Field(
        0.005, ge=0.0, le=1.0, description="degraded below this weakest/strongest rotation "
        "information ratio")
    residual_jump: float = Field(
        1.5, gt=1.0, description="a residual this many times the running one makes an "
        "IMU-predicted registration doubtful: the constant-velocity motion is tried as well")
    max_imu_translation_m: float = Field(
        0.3, gt=0.0, description="degraded when registration and IMU differ by more, m")
    max_imu_rotation_deg: float = Field(
        5.0, gt=0.0, description="degraded when registration and IMU differ by more, deg")

    @model_validator(mode="after")
    def _ranges(self) -> SlamParams:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m {self.min_range_m} >= max_range_m {self.max_range_m}")
        q = self.lidar_orientation_body
        if not all(math.isfinite(c) for c in q) or abs(math.sqrt(sum(c * c for c in q)) - 1) > 1e-3:
            raise ValueError(f"lidar_orientation_body {q} is not a unit quaternion")
        return self

    def health_thresholds(self) -> HealthThresholds:
        """The health bounds as :class:`HealthThresholds`."""
        return HealthThresholds(
            min_points=self.min_points,
            min_correspondences=self.min_correspondences,
            min_inlier_fraction=self.min_inlier_fraction,
            max_rms_m=self.max_rms_m,
            min_translation_ratio=self.min_translation_ratio,
            min_rotation_ratio=self.min_rotation_ratio,
            max_imu_translation_m=self.max_imu_translation_m,
            max_imu_rotation_rad=math.radians(self.max_imu_rotation_deg),
        )
