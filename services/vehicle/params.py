"""Parameters of the simulated vehicle: dynamics, controllers, autopilot, MAVLink endpoint.

Shared by the ``world`` service (simulated vehicle of the ``sim`` profiles) and by ``labsim``
(the lab stand-in); both embed :class:`VehicleParams` in their own service ``Params``.

Defaults describe an AscTec Pelican class quadrotor flown by a PX4-like autopilot with PX4's
default gains and timeouts (the PX4 parameter a field mirrors is named in its description) and a
MAVLink endpoint laid out like PX4 SITL: a GCS link sending to UDP 14550 and an onboard
(offboard/API) link sending to UDP 14540 on localhost.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False, validate_assignment=True)


class DynamicsParams(_Strict):
    """Rigid-body quadrotor (defaults: AscTec Pelican class)."""

    mass_kg: float = Field(1.65, gt=0.0, description="Take-off mass, kg.")
    arm_length_m: float = Field(0.21, gt=0.0, description="Rotor hub to centre distance, m.")
    inertia_kgm2: tuple[float, float, float] = Field(
        (0.0347, 0.0459, 0.0977),
        description="Principal moments of inertia (Ixx, Iyy, Izz) about body FLU axes, kg m^2.",
    )
    configuration: Literal["+", "x"] = Field(
        "+", description="Rotor layout: '+' (Pelican: rotor 1 on +x) or 'x' (rotor 1 at +45 deg)."
    )
    thrust_coefficient_n_per_radps2: float = Field(
        8.54858e-6, gt=0.0, description="Rotor thrust f = k_f * omega^2, N/(rad/s)^2."
    )
    torque_coefficient_m: float = Field(
        0.016, ge=0.0, description="Rotor drag torque = k_m * thrust, m (torque per newton)."
    )
    rotor_speed_max_radps: float = Field(1000.0, gt=0.0, description="Rotor speed limit, rad/s.")
    rotor_speed_min_radps: float = Field(
        0.0, ge=0.0, description="Rotor speed when armed and idle (0 disarmed), rad/s."
    )
    motor_time_constant_s: float = Field(
        0.02, gt=0.0, description="First-order motor lag on rotor speed, s."
    )
    drag_linear_n_per_mps: tuple[float, float, float] = Field(
        (0.25, 0.25, 0.30), description="Linear drag per world axis (x, y, z), N/(m/s)."
    )
    drag_quadratic_n_per_mps2: float = Field(
        0.05, ge=0.0, description="Quadratic drag -c |v| v, N/(m/s)^2."
    )
    angular_drag_nm_per_radps: float = Field(
        0.003, ge=0.0, description="Rotational damping torque per body rate, N m/(rad/s)."
    )
    gravity_mps2: float = Field(9.81, gt=0.0, description="Gravity, m/s^2.")
    physics_rate_hz: float = Field(
        250.0, ge=50.0, le=5000.0, description="Integration (and inner control loop) rate, Hz."
    )
    integrator: Literal["rk4", "semi-implicit-euler"] = Field(
        "rk4", description="Rigid-body integrator for each substep."
    )
    ground_friction: bool = Field(
        True, description="Landed on the ground: no sliding, no spinning (static friction)."
    )

    @field_validator("inertia_kgm2", "drag_linear_n_per_mps")
    @classmethod
    def _positive_triplet(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) and x >= 0.0 for x in v):
            raise ValueError(f"must be three finite non-negative numbers, got {v}")
        return v

    @model_validator(mode="after")
    def _can_hover(self) -> DynamicsParams:
        max_thrust = 4.0 * self.thrust_coefficient_n_per_radps2 * self.rotor_speed_max_radps**2
        if max_thrust <= self.mass_kg * self.gravity_mps2 * 1.05:
            raise ValueError(
                f"rotors cannot lift the vehicle: max thrust {max_thrust:.1f} N <= "
                f"1.05 * weight {self.mass_kg * self.gravity_mps2:.1f} N"
            )
        return self


class ControlParams(_Strict):
    """Cascaded multicopter controllers (PX4 mc_pos_control / mc_att_control / mc_rate_control)."""

    position_gain_xy: float = Field(0.95, ge=0.0, description="MPC_XY_P, (m/s)/m.")
    position_gain_z: float = Field(1.0, ge=0.0, description="MPC_Z_P, (m/s)/m.")
    velocity_p_xy: float = Field(1.8, ge=0.0, description="MPC_XY_VEL_P_ACC, (m/s^2)/(m/s).")
    velocity_i_xy: float = Field(0.4, ge=0.0, description="MPC_XY_VEL_I_ACC, (m/s^2)/m.")
    velocity_d_xy: float = Field(0.2, ge=0.0, description="MPC_XY_VEL_D_ACC, m/s^2/(m/s^2).")
    velocity_p_z: float = Field(4.0, ge=0.0, description="MPC_Z_VEL_P_ACC, (m/s^2)/(m/s).")
    velocity_i_z: float = Field(2.0, ge=0.0, description="MPC_Z_VEL_I_ACC, (m/s^2)/m.")
    velocity_d_z: float = Field(0.0, ge=0.0, description="MPC_Z_VEL_D_ACC.")
    speed_max_xy_mps: float = Field(12.0, gt=0.0, le=50.0, description="MPC_XY_VEL_MAX, m/s.")
    cruise_speed_xy_mps: float = Field(
        5.0, gt=0.0, le=50.0, description="MPC_XY_CRUISE: speed of position moves (hold, RTL), m/s."
    )
    speed_max_up_mps: float = Field(3.0, gt=0.0, le=20.0, description="MPC_Z_VEL_MAX_UP, m/s.")
    speed_max_down_mps: float = Field(1.5, gt=0.0, le=20.0, description="MPC_Z_VEL_MAX_DN, m/s.")
    accel_max_xy_mps2: float = Field(
        5.0, gt=0.0, le=20.0, description="MPC_ACC_HOR_MAX: horizontal acceleration limit, m/s^2."
    )
    tilt_max_rad: float = Field(
        math.radians(45.0), gt=0.0, lt=math.pi / 2, description="MPC_TILTMAX_AIR, rad."
    )
    thrust_min_frac: float = Field(
        0.12, ge=0.0, lt=1.0, description="MPC_THR_MIN, fraction of max collective thrust."
    )
    thrust_max_frac: float = Field(
        0.95, gt=0.0, le=1.0, description="MPC_THR_MAX, fraction of max collective thrust."
    )
    attitude_gain_rp: float = Field(6.5, ge=0.0, description="MC_ROLL_P / MC_PITCH_P, 1/s.")
    attitude_gain_yaw: float = Field(2.8, ge=0.0, description="MC_YAW_P, 1/s.")
    rate_max_rp_radps: float = Field(
        math.radians(220.0), gt=0.0, description="MC_ROLLRATE_MAX, rad/s."
    )
    rate_max_yaw_radps: float = Field(
        math.radians(200.0), gt=0.0, description="MC_YAWRATE_MAX, rad/s."
    )
    rate_p_rp: float = Field(18.0, ge=0.0, description="Roll/pitch rate P, (rad/s^2)/(rad/s).")
    rate_i_rp: float = Field(8.0, ge=0.0, description="Roll/pitch rate I, (rad/s^2)/rad.")
    rate_d_rp: float = Field(0.1, ge=0.0, description="Roll/pitch rate D, s.")
    rate_p_yaw: float = Field(8.0, ge=0.0, description="Yaw rate P, (rad/s^2)/(rad/s).")
    rate_i_yaw: float = Field(2.0, ge=0.0, description="Yaw rate I, (rad/s^2)/rad.")
    integrator_limit_mps2: float = Field(
        3.0, gt=0.0, description="Velocity integrator clamp, m/s^2 (anti-windup)."
    )


class AutopilotParams(_Strict):
    """PX4 commander/navigator behaviour."""

    takeoff_altitude_m: float = Field(
        2.5,
        gt=0.0,
        le=500.0,
        description="MIS_TAKEOFF_ALT: takeoff height above home when not given, m.",
    )
    takeoff_speed_mps: float = Field(1.5, gt=0.0, le=10.0, description="MPC_TKO_SPEED, m/s.")
    land_speed_mps: float = Field(0.7, gt=0.0, le=5.0, description="MPC_LAND_SPEED, m/s.")
    rtl_altitude_m: float = Field(
        5.0, gt=0.0, le=500.0, description="RTL_RETURN_ALT: return height above home, m."
    )
    acceptance_radius_m: float = Field(
        0.3, gt=0.0, description="Position reached (takeoff altitude, RTL home), m."
    )
    offboard_min_rate_hz: float = Field(
        2.0, gt=0.0, description="Setpoint stream rate OFFBOARD requires before it engages, Hz."
    )
    offboard_stream_window_s: float = Field(
        1.0, gt=0.0, description="Window over which that rate must have held, s."
    )
    offboard_loss_timeout_s: float = Field(
        1.0,
        gt=0.0,
        le=60.0,
        description="COM_OF_LOSS_T: no setpoint this long in OFFBOARD -> failsafe.",
    )
    offboard_loss_action: Literal["hold", "land"] = Field(
        "hold", description="COM_OBL_RC_ACT-like first failsafe action on offboard loss."
    )
    offboard_loss_land_delay_s: float = Field(
        3.0, ge=0.0, description="Then, still in the failsafe hold this long, land, s."
    )
    disarm_land_delay_s: float = Field(
        2.0,
        ge=0.0,
        le=600.0,
        description="COM_DISARM_LAND: landed this long after a flight -> disarm, s.",
    )
    disarm_preflight_s: float = Field(
        10.0,
        ge=0.0,
        le=3600.0,
        description="COM_DISARM_PRFLT: armed but never took off -> disarm, s.",
    )
    land_detect_time_s: float = Field(
        0.3, gt=0.0, description="Ground contact and at rest this long -> landed, s."
    )
    manual_input_timeout_s: float = Field(
        0.5, gt=0.0, description="MANUAL_CONTROL older than this counts as no stick input, s."
    )
    require_external_pose: bool = Field(
        False,
        description="Refuse arming without a recent VISION_POSITION_ESTIMATE/ODOMETRY "
        "(PX4 fusing mocap in HIL).",
    )
    external_pose_timeout_s: float = Field(
        0.5, gt=0.0, description="An external pose older than this is stale, s."
    )
    external_pose_loss_action: Literal["hold", "land"] = Field(
        "hold",
        description="With require_external_pose: the pose going stale in flight -> this, and "
        "after offboard_loss_land_delay_s more in that hold, land (as for offboard loss).",
    )
    battery_voltage_v: float = Field(12.4, gt=0.0, description="Reported battery voltage, V.")
    battery_remaining_pct: int = Field(
        100, ge=0, le=100, description="Reported battery charge, percent."
    )


class MavlinkLinkParams(_Strict):
    """One MAVLink UDP link (a PX4 ``mavlink start -u <bind> -o <remote>`` instance)."""

    bind_host: str = Field(
        "127.0.0.1", description="Local address the link listens on (loopback by default: "
        "another host reaches the simulated autopilot only when a profile says so)."
    )
    bind_port: int = Field(
        0, ge=0, le=65535, description="Local UDP port the link listens on (0: OS-chosen)."
    )
    remote_host: str = Field("127.0.0.1", description="Default peer address it sends to.")
    remote_port: int = Field(
        14540, ge=0, le=65535, description="Default peer UDP port it sends to (0: none)."
    )
    name: str = Field("onboard", description="Link name in logs.")


def _default_links() -> list[MavlinkLinkParams]:
    # PX4 SITL instance 0: the GCS link 18570 -> 14550 and the offboard link 14580 -> 14540.
    return [
        MavlinkLinkParams(bind_port=18570, remote_port=14550, name="gcs"),
        MavlinkLinkParams(bind_port=14580, remote_port=14540, name="onboard"),
    ]


class MavlinkParams(_Strict):
    """The MAVLink endpoint (PX4 SITL-like, on the wire)."""

    enabled: bool = Field(True, description="Open the MAVLink links.")
    system_id: int = Field(1, ge=1, le=255, description="MAV_SYS_ID.")
    component_id: int = Field(1, ge=1, le=255, description="Autopilot component id.")
    links: list[MavlinkLinkParams] = Field(
        default_factory=_default_links, description="UDP links (PX4 SITL: GCS + onboard)."
    )
    max_peers_per_link: int = Field(
        8, ge=1, le=64, description="Learned peers kept per link (oldest forgotten first)."
    )
    peer_timeout_s: float = Field(
        10.0, gt=0.0, description="A learned peer silent this long is forgotten (wall time), s."
    )
    max_packets_per_step: int = Field(
        500, ge=1, description="Datagrams drained per step at most (the rest wait)."
    )
    heartbeat_hz: float = Field(1.0, ge=0.0, description="HEARTBEAT rate, Hz.")
    sys_status_hz: float = Field(1.0, ge=0.0, description="SYS_STATUS rate, Hz.")
    local_position_ned_hz: float = Field(30.0, ge=0.0, description="LOCAL_POSITION_NED, Hz.")
    attitude_hz: float = Field(50.0, ge=0.0, description="ATTITUDE rate, Hz.")
    attitude_quaternion_hz: float = Field(50.0, ge=0.0, description="ATTITUDE_QUATERNION, Hz.")
    highres_imu_hz: float = Field(50.0, ge=0.0, description="HIGHRES_IMU rate, Hz.")
    extended_sys_state_hz: float = Field(5.0, ge=0.0, description="EXTENDED_SYS_STATE, Hz.")
    altitude_hz: float = Field(10.0, ge=0.0, description="ALTITUDE rate, Hz.")
    home_position_hz: float = Field(0.5, ge=0.0, description="HOME_POSITION rate, Hz.")
    global_position_hz: float = Field(
        5.0, ge=0.0, description="GLOBAL_POSITION_INT rate (from the local frame), Hz."
    )
    home_amsl_m: float = Field(
        0.0, description="Altitude of home above mean sea level, m (takeoff param7 is AMSL)."
    )
    home_lat_deg: float = Field(
        47.397742, ge=-90.0, le=90.0, description="Latitude of the local origin (PX4 SITL's)."
    )
    home_lon_deg: float = Field(
        8.545594, ge=-180.0, le=180.0, description="Longitude of the local origin."
    )
    local_origin: Literal["world", "start"] = Field(
        "world",
        description="Origin of LOCAL_POSITION_NED: the world origin (as PX4 fusing mocap in the "
        "world frame) or the start position (as PX4 SITL's EKF origin).",
    )


class VehicleParams(_Strict):
    """Everything the simulated vehicle needs."""

    dynamics: DynamicsParams = Field(default_factory=DynamicsParams, description="Dynamics.")
    control: ControlParams = Field(default_factory=ControlParams, description="Controllers.")
    autopilot: AutopilotParams = Field(
        default_factory=AutopilotParams, description="Autopilot logic."
    )
    mavlink: MavlinkParams = Field(default_factory=MavlinkParams, description="MAVLink endpoint.")
