"""Simulated PX4-SITL-like vehicle: dynamics + autopilot behind a MAVLink UDP endpoint.

:class:`SimVehicle` couples the pure quadrotor model (:mod:`services.vehicle.core.dynamics`,
:mod:`services.vehicle.core.control`) and the pure autopilot
(:mod:`services.vehicle.core.autopilot`) with MAVLink 2 over UDP as PX4 SITL speaks it: system 1 /
component 1, ``MAV_AUTOPILOT_PX4``, HEARTBEAT with PX4 custom modes, SYS_STATUS,
COMMAND_LONG/COMMAND_INT with COMMAND_ACK, SET_POSITION_TARGET_LOCAL_NED, SET_ATTITUDE_TARGET,
MANUAL_CONTROL, VISION_POSITION_ESTIMATE/ODOMETRY in; LOCAL_POSITION_NED, ATTITUDE,
ATTITUDE_QUATERNION, HIGHRES_IMU, EXTENDED_SYS_STATE, ALTITUDE, HOME_POSITION,
GLOBAL_POSITION_INT, STATUSTEXT out, plus enough of the parameter and message-request protocols
for MAVSDK and QGroundControl.

The MAVLink side is split by concern into mixins: the UDP links and peers
(:mod:`services.vehicle.mavlink_endpoint`), the incoming messages
(:mod:`services.vehicle.commands`) and the outgoing telemetry (:mod:`services.vehicle.telemetry`).
Only those modules know NED: the local NED frame has its origin at the world origin (or the start
position, ``mavlink.local_origin``) with x north, y east, z down; body FRD.  The conversions
themselves are :mod:`common.geometry`'s.

Usage (world, labsim)::

    params = VehicleParams()                     # or Params.vehicle from the profile
    params.mavlink.links = [MavlinkLinkParams(bind_port=0, remote_port=14540)]  # tests: free
    v = SimVehicle(params, start_position=(0, 0, 0), start_yaw_rad=0.0,
                   ground_height_fn=terrain.height_at)
    v.step(0.004, t)                              # every physics step, on the session clock
    s = v.state                                   # VehicleState snapshot, world ENU
    v.on_collision(normal_from_obstacle, depth_m) # after a contact query
    v.close()

Without MAVLink (``mavlink=False``) drive it through :attr:`SimVehicle.autopilot`
(:class:`~services.vehicle.core.autopilot.Autopilot`: ``arm``, ``takeoff``, ``set_mode``,
``offboard_setpoint`` ...).  Call :func:`services.vehicle.core.control.warm_up` early in a
fresh checkout: the compiled kernels take ~10 s to build once (then cached on disk).

Threading: :meth:`SimVehicle.step` is meant to be called from one thread; :attr:`state`,
:attr:`vision_pose`, :meth:`external_pose` and :meth:`on_collision` are safe from others.
Times: ``sim_time_s`` is the caller's clock at the start of the step (sim time in simulated
profiles, wall time in labsim); every autopilot timeout and telemetry rate runs on it.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable

import numpy as np

from common.errors import VehicleError
from common.geometry import quat_normalize, quat_positive
from services.vehicle.commands import CommandHandler, px4_custom_mode, px4_mode_from_custom
from services.vehicle.core.autopilot import Autopilot
from services.vehicle.core.control import CascadedController, run_substeps
from services.vehicle.core.dynamics import Quadrotor
from services.vehicle.core.modes import ExternalPose, FlightMode, VehicleState
from services.vehicle.mavlink_endpoint import Link, MavlinkEndpoint
from services.vehicle.params import VehicleParams
from services.vehicle.telemetry import STREAM_IDS, TelemetryFrame, TelemetryStreams

__all__ = [
    "ExternalPose",
    "FlightMode",
    "SimVehicle",
    "VehicleParams",
    "VehicleState",
    "px4_custom_mode",
    "px4_mode_from_custom",
]

log = logging.getLogger(__name__)


class SimVehicle(MavlinkEndpoint, CommandHandler, TelemetryStreams):
    """A quadrotor with a PX4-like autopilot speaking MAVLink over UDP like PX4 SITL.

    Parameters
    ----------
    params : VehicleParams
    start_position : (3,) world ENU, m; also home, and (default) the ground height
    start_yaw_rad : heading, ENU (0 east)
    mavlink : open the UDP links (False: a pure in-process vehicle, driven through
        :attr:`autopilot`)
    ground_height_fn : ``f(x, y) -> z`` terrain height, m; default flat at the start height
    signing_key : 32-byte MAVLink 2 signing key (:mod:`services.protocols.mavlink_signing`):
        sign everything sent, ignore every command, setpoint or pose received unsigned or
        wrongly signed (counted in ``stats``); None: no signing (PX4 SITL's default)

    Raises
    ------
    MavlinkError
        A link's port cannot be bound.
    """

    def __init__(
        self,
        params: VehicleParams,
        start_position: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
        start_yaw_rad: float = 0.0,
        *,
        mavlink: bool = True,
        ground_height_fn: Callable[[float, float], float] | None = None,
        signing_key: bytes | None = None,
    ) -> None:
        self.params = params
        self._signing_key = signing_key
        self._sign_streams: dict[tuple[int, int, int], int] = {}
        start = np.asarray(start_position, dtype=float).reshape(3)
        if not np.all(np.isfinite(start)) or not math.isfinite(start_yaw_rad):
            raise VehicleError(f"start pose must be finite, got {start}, yaw {start_yaw_rad}")
        self.quadrotor = Quadrotor(params.dynamics, start, start_yaw_rad, ground_height_fn)
        self.controller = CascadedController(params.dynamics, params.control)
        self.autopilot = Autopilot(params.autopilot, params.control, start, start_yaw_rad)
        self._lock = threading.RLock()
        self._closed = False
        self._boot_t: float | None = None
        self._t = 0.0
        self.stats: dict[str, int] = {
            "rx_datagrams": 0,
            "rx_messages": 0,
            "rx_bad": 0,
            "rx_ignored": 0,
            "rx_rejected": 0,
            "rx_unsigned": 0,
            "rx_bad_signature": 0,
            "tx_messages": 0,
            "tx_errors": 0,
            "commands": 0,
            "setpoints": 0,
            "collisions": 0,
        }
        mp = params.mavlink
        self._origin = start.copy() if mp.local_origin == "start" else np.zeros(3)
        self._intervals: dict[int, float] = {}
        self._default_intervals = {
            STREAM_IDS["HEARTBEAT"]: mp.heartbeat_hz,
            STREAM_IDS["SYS_STATUS"]: mp.sys_status_hz,
            STREAM_IDS["LOCAL_POSITION_NED"]: mp.local_position_ned_hz,
            STREAM_IDS["ATTITUDE"]: mp.attitude_hz,
            STREAM_IDS["ATTITUDE_QUATERNION"]: mp.attitude_quaternion_hz,
            STREAM_IDS["HIGHRES_IMU"]: mp.highres_imu_hz,
            STREAM_IDS["EXTENDED_SYS_STATE"]: mp.extended_sys_state_hz,
            STREAM_IDS["ALTITUDE"]: mp.altitude_hz,
            STREAM_IDS["HOME_POSITION"]: mp.home_position_hz,
            STREAM_IDS["GLOBAL_POSITION_INT"]: mp.global_position_hz,
        }
        for mid, hz in self._default_intervals.items():
            self._intervals[mid] = 1.0 / hz if hz > 0 else -1.0
        self._next_due: dict[int, float] = {}
        self._earliest_due = -math.inf
        self._tele_cache: TelemetryFrame | None = None
        self._requested_once: list[tuple[int, Link | None]] = []
        self._params_table = self._make_param_table()
        self._builders = self._make_builders()
        self._links: list[Link] = []
        self._state = self._snapshot(0.0)
        if mavlink and mp.enabled:
            try:
                for lp in mp.links:
                    self._links.append(self._open_link(lp))
            except BaseException:
                self.close()
                raise

    # ------------------------------------------------------------------ public API

    @property
    def state(self) -> VehicleState:
        """The latest snapshot (after the last :meth:`step`)."""
        return self._state

    @property
    def vision_pose(self) -> ExternalPose | None:
        """The last external pose received (VISION_POSITION_ESTIMATE, ODOMETRY or
        :meth:`external_pose`), world ENU; None before the first."""
        return self.autopilot.external_pose


    def step(self, dt_s: float, sim_time_s: float) -> None:
        """Advance the vehicle by ``dt_s`` seconds starting at ``sim_time_s``.

        Drains the MAVLink links (non-blocking), runs the autopilot's commander and navigator
        once, the controllers and the integrator in substeps of at most ``1 / physics_rate_hz``,
        and sends the telemetry due by ``sim_time_s + dt_s``.  Call it with ``dt_s`` of at most
        ~0.02 s: autopilot timing (timeouts, land detection) has the resolution of a step.

        Raises
        ------
        VehicleError
            ``dt_s`` not positive and finite, or the vehicle is closed.
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0 and math.isfinite(sim_time_s)):
            raise VehicleError(f"step needs dt_s > 0 and finite times, got {dt_s}, {sim_time_s}")
        if self._closed:
            raise VehicleError("SimVehicle is closed")
        with self._lock:
            if self._boot_t is None:
                self._boot_t = sim_time_s
            self._t = sim_time_s
            self._drain(sim_time_s)
            n = max(1, math.ceil(dt_s * self.params.dynamics.physics_rate_hz - 1e-9))
            h = dt_s / n
            q = self.quadrotor
            st = q.state
            # Commander/navigator once per step, the cascade and the integrator every substep
            # (one compiled call).
            sp = self.autopilot.update(
                sim_time_s, st.position, st.velocity_mps, st.orientation_xyzw, st.on_ground
            )
            run_substeps(q, self.controller, sp, n, h)
            t_end = sim_time_s + dt_s
            self._t = t_end
            self._state = self._snapshot(t_end)
            if self._links:
                self._send_events()
                self._send_telemetry(t_end)

    def on_collision(self, normal: np.ndarray, depth_m: float) -> None:
        """Contact with an obstacle: pushed out along ``normal`` (world ENU, from the obstacle
        towards the vehicle) by ``depth_m``; velocity into the obstacle removed."""
        with self._lock:
            try:
                self.quadrotor.apply_collision(np.asarray(normal, dtype=float), float(depth_m))
            except ValueError as exc:
                raise VehicleError(str(exc)) from exc
            self.stats["collisions"] += 1
            self._tele_cache = None
            self._state = self._snapshot(self._t)

    def external_pose(self, position: np.ndarray, orientation: np.ndarray, stamp: float) -> None:
        """Give the autopilot an external pose (world ENU position (3,), orientation (4,)
        ``(x, y, z, w)``, ``stamp`` s), as a VISION_POSITION_ESTIMATE would."""
        p = np.asarray(position, dtype=float).reshape(3)
        q = np.asarray(orientation, dtype=float).reshape(4)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and math.isfinite(stamp)):
            raise VehicleError("external pose must be finite")
        if abs(float(np.linalg.norm(q)) - 1.0) > 1e-2:
            raise VehicleError(f"external pose quaternion not unit length: {q}")
        self.autopilot.set_external_pose(
            ExternalPose(p.copy(), quat_positive(quat_normalize(q)), float(stamp), self._t)
        )

    def close(self) -> None:
        """Close the links (idempotent)."""
        self._closed = True
        for lk in self._links:
            try:
                lk.sock.close()
            except OSError:
                pass
        self._links = []

    def __enter__(self) -> SimVehicle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ state

    def _snapshot(self, t: float) -> VehicleState:
        s = self.quadrotor.state
        ap = self.autopilot
        return VehicleState(
            position=s.position.copy(),
            velocity_mps=s.velocity_mps.copy(),
            orientation_xyzw=s.orientation_xyzw.copy(),
            angular_velocity_radps=s.angular_velocity_radps.copy(),
            specific_force_mps2=s.specific_force_mps2.copy(),
            armed=ap.armed,
            mode=ap.mode,
            landed=ap.landed,
            stamp_s=t,
        )
