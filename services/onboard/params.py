"""Parameters of the onboard service (``services.onboard.params`` of a profile).

Defaults are what the ``sim`` profile needs: PX4-like simulated autopilot on UDP 14540, pose
from ``pose/truth``, no pose forwarding.  HIL profiles set ``forward_pose: true`` (mocap pose to
the autopilot as VISION_POSITION_ESTIMATE) and usually a serial ``connection``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from common.errors import ConfigError
from services.onboard.core.connection import parse_connection


class Params(BaseModel):
    """Onboard waypoint controller, state machine, failsafes and MAVLink link."""

    model_config = ConfigDict(extra="forbid")

    # ------------------------------------------------------------------ MAVLink
    connection: str = Field(
        "udpin:127.0.0.1:14540",
        description="MAVLink connection: 'udpin:HOST:PORT' (listen on that address, not every "
        "interface, for an autopilot that sends there: simulation, labsim, a UDP telemetry "
        "bridge), 'udpout:HOST:PORT', 'tcp:HOST:PORT', or a serial device "
        "'/dev/ttyUSB0,921600' (device,baud); empty: no autopilot",
    )
    autopilot: Literal["px4", "ardupilot"] = Field(
        "px4", description="autopilot flavour: PX4 OFFBOARD or ArduPilot GUIDED protocol"
    )
    source_system: int = Field(
        1, ge=1, le=255, description="our MAVLink system id (same as the autopilot's, as PX4 "
        "companion computers do)"
    )
    source_component: int = Field(
        191, ge=1, le=255, description="our MAVLink component id (191 = onboard computer)"
    )
    heartbeat_rate_hz: float = Field(1.0, gt=0.0, le=10.0, description="our HEARTBEAT rate (Hz)")
    heartbeat_timeout_s: float = Field(
        3.0, gt=0.0, description="autopilot considered lost after this long without HEARTBEAT (s)"
    )
    connect_timeout_s: float = Field(
        10.0, gt=0.0, description="wait this long for the first autopilot HEARTBEAT at start (s)"
    )
    ack_timeout_s: float = Field(
        1.5, gt=0.0, description="deadline for each COMMAND_ACK (s)"
    )
    command_retries: int = Field(3, ge=1, le=10, description="tries per command before failing")
    offboard_prestream_s: float = Field(
        1.2, ge=0.0, description="stream setpoints this long before asking for OFFBOARD/GUIDED "
        "(PX4 refuses OFFBOARD without a setpoint stream) (s)"
    )
    mute_telemetry: bool = Field(
        True, description="ask the autopilot (MAV_CMD_SET_MESSAGE_INTERVAL, this link only) to "
        "stop IMU/attitude/altitude/global-position streams the onboard does not read"
    )
    collision_events: bool = Field(
        True, description="act on `event/collision` (the simulator's contact oracle: land); "
        "false where a simulator only stands in for the sensors and the autopilot (autonomous), "
        "whose vehicle must fly on what it senses alone"
    )
    publish_imu: bool = Field(
        False, description="publish the autopilot's IMU (HIGHRES_IMU with ATTITUDE_QUATERNION, "
        "asked for at imu_rate_hz) on `imu`, stamped on the session clock (hil-slam, "
        "autonomous: true; sim-slam takes the world's)"
    )
    imu_rate_hz: float = Field(
        200.0, ge=50.0, le=1000.0, description="IMU stream rate asked of the autopilot when "
        "publishing `imu` (Hz; PX4 streams HIGHRES_IMU at up to its sensor rate)"
    )
    forward_pose: bool = Field(
        False, description="forward the navigation pose to the autopilot as "
        "VISION_POSITION_ESTIMATE (HIL profiles: true)"
    )
    vision_rate_hz: float = Field(
        40.0, ge=30.0, le=50.0, description="VISION_POSITION_ESTIMATE rate when forwarding (Hz)"
    )

    # ------------------------------------------------------------------ loop and publishing
    loop_rate_hz: float = Field(50.0, ge=20.0, le=200.0, description="control loop and "
                                "setpoint stream rate (Hz, >= 20 for PX4 OFFBOARD)")
    realtime_priority: int = Field(
        0, ge=0, le=99, description="SCHED_FIFO priority of the control-loop thread (Linux; "
        "needs CAP_SYS_NICE, e.g. systemd CPUSchedulingPolicy); 0 = normal scheduling"
    )
    state_rate_hz: float = Field(
        4.0, ge=2.0, le=5.0, description="onboard/state rate between transitions (Hz)"
    )

    # ------------------------------------------------------------------ mission
    takeoff_altitude_m: float = Field(1.5, gt=0.2, le=100.0, description="take-off height (m, "
                                      "ENU z) unless mission/cmd gives altitude_m")
    takeoff_tolerance_m: float = Field(0.1, gt=0.0, description="take-off done within this "
                                       "height error (m)")
    takeoff_timeout_s: float = Field(20.0, gt=0.0, description="take-off not done after this "
                                     "long -> failsafe land (s)")
    arming_timeout_s: float = Field(8.0, gt=0.0, description="arming + mode switch not done "
                                    "after this long -> back to disarmed (s)")
    acceptance_radius_m: float = Field(0.12, gt=0.0, description="a waypoint is reached "
                                       "within this distance (m)")
    land_speed_mps: float = Field(0.5, gt=0.0, le=1.0, description="descent speed of the "
                                  "offboard fallback landing (m/s, at most 1: a landing, not "
                                  "a fall) when the autopilot LAND is refused")
    land_when_done: bool = Field(True, description="land when explore/status says done and the "
                                 "last (home) waypoint is reached")
    landed_disarm_s: float = Field(3.0, gt=0.0, description="on the ground but still armed this "
                                   "long after landing -> send disarm (s)")

    # ------------------------------------------------------------------ PID (per axis)
    kp_xy: float = Field(1.2, ge=0.0, description="horizontal P gain (1/s): m error -> m/s")
    ki_xy: float = Field(0.05, ge=0.0, description="horizontal I gain (1/s^2)")
    kd_xy: float = Field(0.15, ge=0.0, description="horizontal D gain (-): on measured velocity")
    kp_z: float = Field(1.5, ge=0.0, description="vertical P gain (1/s)")
    ki_z: float = Field(0.1, ge=0.0, description="vertical I gain (1/s^2)")
    kd_z: float = Field(0.1, ge=0.0, description="vertical D gain (-)")
    kp_yaw: float = Field(1.5, ge=0.0, description="yaw P gain (1/s): rad error -> rad/s")
    integrator_limit_mps: float = Field(0.3, ge=0.0, le=1.0, description="anti-windup: the I "
                                        "term's contribution is clamped to this speed (m/s, "
                                        "at most 1)")
    integral_zone_m: float = Field(0.5, gt=0.0, description="integrate only while the axis "
                                   "error is below this (m)")
    # Hard upper bounds: whatever a profile, an environment variable or --set says, the onboard
    # never commands more than a lab quadrotor flown among obstacles should do.
    max_speed_xy_mps: float = Field(1.0, gt=0.0, le=5.0, description="horizontal speed limit "
                                    "(m/s, at most 5)")
    max_speed_z_mps: float = Field(0.7, gt=0.0, le=2.0, description="vertical speed limit "
                                   "(m/s, at most 2)")
    max_accel_mps2: float = Field(1.5, gt=0.0, le=5.0, description="setpoint change limit "
                                  "(m/s^2, at most 5); not applied when braking to zero in a "
                                  "failsafe")
    max_yaw_rate_radps: float = Field(1.0, gt=0.0, le=3.0, description="yaw rate limit "
                                      "(rad/s, at most 3)")

    # ------------------------------------------------------------------ failsafes
    pose_hold_timeout_s: float = Field(0.4, gt=0.0, description="pose older than this -> "
                                       "failsafe hold, zero velocity (s); 0.4 so that, with "
                                       "a loop period, scheduling jitter and the link, the "
                                       "autopilot has zero velocity within 0.5 s of the last "
                                       "pose")
    pose_land_timeout_s: float = Field(2.0, gt=0.0, description="pose older than this -> "
                                       "failsafe land (s)")
    pose_future_tolerance_s: float = Field(
        0.2, ge=0.0, le=5.0, description="a pose stamped further than this ahead of the "
        "session clock is dropped (s): poses are judged by their stamp, so the hosts' clocks "
        "must agree to this (chrony/NTP) in a multi-host deployment")
    startup_state_wait_s: float = Field(
        1.0, gt=0.0, le=10.0, description="at start-up, an armed autopilot's landed state "
        "(EXTENDED_SYS_STATE) is awaited this long before the vehicle is assumed airborne (s)")
    ground_hold_timeout_s: float = Field(5.0, ge=0.0, description="no path/local or mission/cmd "
                                         "for this long in flight -> hold (s; 0 = off)")
    ground_land_timeout_s: float = Field(15.0, ge=0.0, description="no ground traffic for this "
                                         "long in flight -> land (s; 0 = off)")
    path_timeout_s: float = Field(1.0, ge=0.0, description="in FLIGHT, no path/local for "
                                  "this long -> drop the waypoints and hover until a fresh "
                                  "path (s, wall clock; 0 = off); the local planner "
                                  "republishes at >= 2 Hz")
    geofence_enabled: bool = Field(True, description="reject waypoints and hold outside the box")
    geofence_min_m: tuple[float, float, float] = Field(
        (-50.0, -50.0, -0.5), description="geofence box lower corner (m, ENU world)"
    )
    geofence_max_m: tuple[float, float, float] = Field(
        (50.0, 50.0, 10.0), description="geofence box upper corner (m, ENU world)"
    )
    collision_action: Literal["hold", "land"] = Field(
        "hold", description="reaction to event/collision"
    )

    @field_validator("connection")
    @classmethod
    def _connection(cls, v: str) -> str:
        if v == "":
            return v  # no autopilot: the service runs, never connects (tests, dry runs)
        try:
            parse_connection(v)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return v

    @model_validator(mode="after")
    def _consistent(self) -> Params:
        if self.pose_land_timeout_s <= self.pose_hold_timeout_s:
            raise ValueError("pose_land_timeout_s must be greater than pose_hold_timeout_s")
        if (self.ground_hold_timeout_s and self.ground_land_timeout_s
                and self.ground_land_timeout_s <= self.ground_hold_timeout_s):
            raise ValueError("ground_land_timeout_s must be greater than ground_hold_timeout_s")
        if any(lo >= hi for lo, hi in zip(self.geofence_min_m, self.geofence_max_m, strict=True)):
            raise ValueError("geofence_min_m must be below geofence_max_m on every axis")
        if self.takeoff_altitude_m > self.geofence_max_m[2]:
            raise ValueError("takeoff_altitude_m is above the geofence ceiling")
        if self.integrator_limit_mps > min(self.max_speed_xy_mps, self.max_speed_z_mps):
            raise ValueError("integrator_limit_mps must not exceed the speed limits")
        return self
