"""Parameters of the ``world`` service (``services.world.params`` of a profile).

Defaults are what the ``sim`` profile needs: the paper's 20 x 20 m forest, a VLP-16 mounted
below the vehicle, an IMU, a simulated Pelican-class vehicle with its MAVLink autopilot, real
time.  HIL profiles usually set ``scene: lab-pillars`` and keep the rest.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from common.config import ipv4_address
from services.vehicle.params import VehicleParams


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LidarParams(_Strict):
    """The simulated 3D LIDAR: model, error model and mount on the vehicle."""

    enabled: bool = Field(True, description="Simulate the LIDAR and publish `scan`.")
    model: Literal["vlp16", "hokuyo-slipring", "generic"] = Field(
        "vlp16", description="vlp16 (28,800 rays, 100 m), hokuyo-slipring (194,580 rays, 30 m) "
        "or generic (channels/FOV/resolution below)."
    )
    max_range_m: float | None = Field(None, gt=0.0, description="Override the model's range, m.")
    min_range_m: float | None = Field(None, ge=0.0, description="Closer hits are discarded, m.")
    rate_hz: float | None = Field(
        None, gt=0.0, le=100.0, description="Scans per second of sim time (model default)."
    )
    range_noise_m: float | None = Field(
        None, ge=0.0, description="Gaussian range noise sigma, m (model default: 0.02 / 0.01)."
    )
    dropout_prob: float | None = Field(
        None, ge=0.0, lt=1.0, description="Probability that a ray returns nothing at all."
    )
    channels: int = Field(16, ge=1, le=256, description="generic: number of channels.")
    vertical_fov_deg: tuple[float, float] = Field(
        (-15.0, 15.0), description="generic: lowest and highest beam elevation, deg."
    )
    horizontal_fov_deg: float = Field(
        360.0, gt=0.0, le=360.0, description="generic: horizontal field of view, deg."
    )
    horizontal_resolution_deg: float = Field(
        0.2, gt=0.0, description="generic: azimuth step, deg."
    )
    slipring_positions: int = Field(
        180, ge=1, le=3600, description="hokuyo-slipring: slip-ring positions per 3D scan."
    )
    slipring_step_deg: float = Field(
        1.0, gt=0.0, le=360.0,
        description="hokuyo-slipring: slip-ring step, deg (1.0 over a half turn covers the "
        "horizon with the 270 deg fan; the paper quotes 0.5).",
    )
    mount_position_m: tuple[float, float, float] = Field(
        (0.0, 0.0, -0.15),
        description="Sensor origin in the body frame (FLU), m; the paper mounts it below the UAV.",
    )
    mount_rpy_deg: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="Sensor orientation in the body frame (roll, pitch, yaw), deg."
    )
    threads: int | None = Field(
        None, ge=1, le=64, description="Ray-casting threads (default: CPU count)."
    )
    output: Literal["scan", "packets"] = Field(
        "scan", description="scan: publish `scan` on the bus; packets: stand in for a real "
        "VLP-16 and send its UDP data packets to packets_host:packets_port instead (fired as "
        "the real sensor fires: clockwise, lasers 2.304 us apart), for the `lidar` driver.",
    )
    packets_host: str = Field(
        "127.0.0.1", description="packets: destination IPv4 address (the sensor's "
        "destination IP).",
    )
    packets_port: int = Field(2368, ge=1, le=65535, description="packets: destination port.")

    @field_validator("vertical_fov_deg")
    @classmethod
    def _fov(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (-90.0 <= v[0] <= v[1] <= 90.0):
            raise ValueError(f"vertical_fov_deg {v} must satisfy -90 <= low <= high <= 90")
        return v

    @field_validator("packets_host")
    @classmethod
    def _ipv4(cls, v: str) -> str:
        return ipv4_address(v)

    @model_validator(mode="after")
    def _packets_need_vlp16(self) -> LidarParams:
        if self.output == "packets" and self.model != "vlp16":
            raise ValueError(f"output 'packets' sends VLP-16 packets: model must be vlp16, "
                             f"not {self.model}")
        if self.output == "packets" and self.max_range_m is not None \
                and self.max_range_m > 131.0:
            raise ValueError("output 'packets': a VLP-16 packet carries ranges up to 131 m")
        return self


class ImuParams(_Strict):
    """The simulated IMU (sim profiles): rate and error model (PX4 SITL Gazebo defaults)."""

    enabled: bool = Field(True, description="Publish `imu` in the sim profiles.")
    rate_hz: float = Field(100.0, gt=0.0, le=1000.0, description="IMU samples per sim second.")
    gyro_noise_density: float = Field(3.394e-4, ge=0.0, description="rad/s/sqrt(Hz).")
    gyro_bias_random_walk: float = Field(3.8785e-5, ge=0.0, description="rad/s^2/sqrt(Hz).")
    accel_noise_density: float = Field(4.0e-3, ge=0.0, description="m/s^2/sqrt(Hz).")
    accel_bias_random_walk: float = Field(6.0e-3, ge=0.0, description="m/s^3/sqrt(Hz).")
    gyro_bias_initial_radps: float = Field(
        0.0, ge=0.0, description="Sigma of the turn-on gyro bias, rad/s."
    )
    accel_bias_initial_mps2: float = Field(
        0.0, ge=0.0, description="Sigma of the turn-on accelerometer bias, m/s^2."
    )


class TwinParams(_Strict):
    """The vehicle's collision body and the twin mode (HIL profiles)."""

    body_radius_m: float = Field(
        0.35, gt=0.0, description="Radius of the vehicle's collision cylinder (rotor tips), m."
    )
    body_height_m: float = Field(
        0.30, gt=0.0, description="Height of the collision cylinder (LIDAR below included), m."
    )
    body_offset_z_m: float = Field(
        -0.05, description="Cylinder centre below (-) or above the body origin, m."
    )
    collision_repeat_s: float = Field(
        0.5, gt=0.0, description="While a contact lasts, repeat its event this often, s."
    )
    pose_timeout_s: float = Field(
        0.5, gt=0.0, description="Twin: no scans when the last pose is older than this, s."
    )
    pose_topic: Literal["pose/mocap", "pose/estimate", "pose/truth"] = Field(
        "pose/mocap", description="Twin: the pose the twin follows (hil-slam keeps mocap)."
    )
    scan_on_invalid_tracking: bool = Field(
        False, description="Twin: keep scanning from poses flagged tracking_valid=false."
    )


class Params(_Strict):
    """The ``world`` service: scene, sensors, clock, simulated vehicle, twin."""

    mode: Literal["auto", "sim", "twin"] = Field(
        "auto", description="auto: sim when the profile's clock is sim (or its pose source is "
        "truth), else twin (follow the real vehicle's pose).",
    )
    scene: str = Field(
        "forest-default",
        description="Scene preset (common/data/scenes: forest-default, forest-1ha, forest-rough, "
        "lab, lab-pillars) or a path to a scene YAML or an OBJ/STL/PLY mesh.",
    )
    scene_seed: int | None = Field(None, description="Scene seed (default: the scene's own).")
    seed: int = Field(0, description="Seed of the sensor noise: same seed and poses, same scans.")
    speed: float = Field(
        1.0, ge=0.0, le=1000.0,
        description="Sim profiles: run K times faster than real time; 0 = as fast as possible.",
    )
    clock_rate_hz: float = Field(100.0, gt=0.0, le=1000.0, description="`clock` ticks per sim s.")
    pose_rate_hz: float = Field(
        50.0, gt=0.0, le=1000.0, description="Sim: `pose/truth` messages per sim second."
    )
    start_position_m: tuple[float, float, float] | None = Field(
        None, description="Vehicle start (m, ENU) instead of the scene's start."
    )
    start_yaw_deg: float | None = Field(None, description="Start heading instead of the scene's.")
    collisions: bool = Field(True, description="Detect contacts and publish `event/collision`.")
    max_sim_time_s: float | None = Field(
        None, gt=0.0, description="Sim: stop after this much sim time (tests, benchmarks)."
    )
    lidar: LidarParams = Field(default_factory=LidarParams, description="Simulated LIDAR.")
    imu: ImuParams = Field(default_factory=ImuParams, description="Simulated IMU.")
    twin: TwinParams = Field(default_factory=TwinParams, description="Collision body, twin mode.")
    vehicle: VehicleParams = Field(
        default_factory=VehicleParams, description="Simulated vehicle (sim profiles)."
    )

    @field_validator("start_yaw_deg")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("start_yaw_deg must be finite")
        return v
