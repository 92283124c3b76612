"""Parameters of the ``slam`` service (``services.slam.params`` in a profile)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from services.slam.core.config import SlamParams


def _default_core() -> SlamParams:
    # The world's default LIDAR mount: 15 cm below the body origin, axes aligned.
    return SlamParams(lidar_position_body_m=(0.0, 0.0, -0.15))


class Params(BaseModel):
    """The SLAM shell: where the initial pose comes from, input buffering, outputs."""

    model_config = ConfigDict(extra="forbid")

    core: SlamParams = Field(default_factory=_default_core,
                             description="the LIDAR-inertial odometry (services.slam.core)")
    seed_from: Literal["truth", "mocap", "none"] = Field(
        "truth", description="pose topic (pose/<seed_from>) the first estimate starts from; "
        "afterwards it only serves evaluation (error_m, the log).  'none': start at the "
        "world origin, levelled on gravity (a vehicle without any external reference)")
    seed_max_age_s: float = Field(
        0.1, gt=0.0, description="a seed pose at most this far (s) from the first scan's stamp")
    imu_buffer_s: float = Field(
        2.0, gt=0.0, description="IMU samples older than this (s) before the newest are dropped")
    queue_scans: int = Field(
        2, ge=1, le=100, description="scans waiting for the estimator; when full the OLDEST is "
        "dropped (a backlog would delay the pose the vehicle flies on)")
    publish_deskewed: bool = Field(
        True, description="publish scan/deskewed: each scan de-skewed to its stamp and posed "
        "by the estimate, the mapper's input in the SLAM profiles")
    predict_rate_hz: float = Field(
        0.0, ge=0.0, le=400.0, description="publish pose/estimate at up to this rate between "
        "scans, the last scan's estimate carried forward on the IMU samples since (0: once per "
        "scan).  A vehicle flying on the estimate then gets a pose as fresh as the IMU's "
        "instead of one a sweep and a registration old")
    predict_horizon_s: float = Field(
        0.5, gt=0.0, le=5.0, description="predict at most this long past the last scan, s; "
        "then the estimate goes stale and the vehicle's failsafe decides")
    log_interval_s: float = Field(10.0, gt=0.0, description="status line period, s (wall)")
