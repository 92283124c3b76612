"""Simulated PX4-SITL-like vehicle: dynamics + autopilot behind a MAVLink UDP endpoint.

:class:`SimVehicle` couples the pure quadrotor model (:mod:`services.world.core.quadrotor`) and
the pure autopilot (:mod:`services.world.core.px4`) with MAVLink 2 over UDP as PX4 SITL speaks
it: system 1 / component 1, ``MAV_AUTOPILOT_PX4``, HEARTBEAT with PX4 custom modes, SYS_STATUS,
COMMAND_LONG/COMMAND_INT with COMMAND_ACK, SET_POSITION_TARGET_LOCAL_NED, SET_ATTITUDE_TARGET,
MANUAL_CONTROL, VISION_POSITION_ESTIMATE/ODOMETRY in; LOCAL_POSITION_NED, ATTITUDE,
ATTITUDE_QUATERNION, HIGHRES_IMU, EXTENDED_SYS_STATE, ALTITUDE, HOME_POSITION,
GLOBAL_POSITION_INT, STATUSTEXT out, plus enough of the parameter and message-request protocols
for MAVSDK and QGroundControl.

Links are laid out like PX4 SITL (``mavlink start -u 18570 -o 14550`` for the GCS and
``-u 14580 -o 14540`` for the onboard/API side): each link listens on its bind port, sends to its
default remote, and also answers every peer that talks to it (peers are learned from incoming
datagrams and forgotten when silent).

This is the only module that knows NED: the local NED frame has its origin at the world origin
(or the start position, ``mavlink.local_origin``) with x north, y east, z down; body FRD.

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
(:class:`~services.world.core.px4.Autopilot`: ``arm``, ``takeoff``, ``set_mode``,
``offboard_setpoint`` ...).  Call :func:`services.world.core.quadrotor.warm_up` early in a
fresh checkout: the compiled kernels take ~10 s to build once (then cached on disk).

Threading: :meth:`SimVehicle.step` is meant to be called from one thread; :attr:`state`,
:attr:`vision_pose`, :meth:`external_pose` and :meth:`on_collision` are safe from others.
Times: ``sim_time_s`` is the caller's clock at the start of the step (sim time in simulated
profiles, wall time in labsim); every autopilot timeout and telemetry rate runs on it.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from common.errors import MavlinkError, VehicleError
from services.world.core.px4 import (
    Ack,
    Autopilot,
    CommandResult,
    ExternalPose,
    FlightMode,
    ManualInput,
    OffboardSetpoint,
    VehicleState,
)
from services.world.core.quadrotor import (
    CascadedController,
    Quadrotor,
    quat_normalize,
    quat_to_rot,
    rot_to_quat,
    run_substeps,
)
from services.world.vehicle_params import MavlinkLinkParams, VehicleParams

__all__ = [
    "ExternalPose",
    "FlightMode",
    "SimVehicle",
    "VehicleParams",
    "VehicleState",
    "enu_to_ned",
    "ned_to_enu",
    "px4_custom_mode",
    "px4_mode_from_custom",
]

log = logging.getLogger(__name__)

M = mavlink2

# ENU <-> NED (the same permutation both ways) and FLU <-> FRD.
_T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_B = np.diag([1.0, -1.0, -1.0])

# PX4 custom modes: main mode in bits 16..23, AUTO sub mode in bits 24..31.
_MAIN_MANUAL, _MAIN_ALTCTL, _MAIN_POSCTL, _MAIN_AUTO = 1, 2, 3, 4
_MAIN_ACRO, _MAIN_OFFBOARD, _MAIN_STABILIZED = 5, 6, 7
_SUB_READY, _SUB_TAKEOFF, _SUB_LOITER, _SUB_MISSION, _SUB_RTL, _SUB_LAND = 1, 2, 3, 4, 5, 6

_MODE_TO_PX4: dict[FlightMode, tuple[int, int]] = {
    FlightMode.MANUAL: (_MAIN_MANUAL, 0),
    FlightMode.POSCTL: (_MAIN_POSCTL, 0),
    FlightMode.HOLD: (_MAIN_AUTO, _SUB_LOITER),
    FlightMode.OFFBOARD: (_MAIN_OFFBOARD, 0),
    FlightMode.TAKEOFF: (_MAIN_AUTO, _SUB_TAKEOFF),
    FlightMode.LAND: (_MAIN_AUTO, _SUB_LAND),
    FlightMode.RTL: (_MAIN_AUTO, _SUB_RTL),
}

_RESULT = {
    CommandResult.ACCEPTED: M.MAV_RESULT_ACCEPTED,
    CommandResult.TEMPORARILY_REJECTED: M.MAV_RESULT_TEMPORARILY_REJECTED,
    CommandResult.DENIED: M.MAV_RESULT_DENIED,
    CommandResult.UNSUPPORTED: M.MAV_RESULT_UNSUPPORTED,
    CommandResult.FAILED: M.MAV_RESULT_FAILED,
}

_SEVERITY = {
    "critical": M.MAV_SEVERITY_CRITICAL,
    "warning": M.MAV_SEVERITY_WARNING,
    "info": M.MAV_SEVERITY_INFO,
}

_FORCE_DISARM_MAGIC = 21196

# SYS_STATUS sensor bits PX4 reports for a healthy multicopter.
_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK

_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
_FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # "v1.14.0 release"

_EARTH_RADIUS_M = 6_378_137.0

# NED-like frames an ODOMETRY pose may come in: LOCAL_NED, MOCAP_NED, VISION_NED, ESTIM_NED
# (14, 16, 18: "reserved" in newer dialects but still sent by older mocap bridges), LOCAL_FRD.
_ODOMETRY_FRAMES = frozenset({1, 14, 16, 18, 20})


# --------------------------------------------------------------------------- frame helpers


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """Vector (3,) world ENU -> NED (x north, y east, z down)."""
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """Vector (3,) NED -> world ENU."""
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def rot_enu_to_ned(R_enu_flu: np.ndarray) -> np.ndarray:
    """Attitude matrix body FLU -> ENU as body FRD -> NED."""
    return _T @ R_enu_flu @ _B


def rot_ned_to_enu(R_ned_frd: np.ndarray) -> np.ndarray:
    """Attitude matrix body FRD -> NED as body FLU -> ENU."""
    return _T @ R_ned_frd @ _B


def euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) rad of a rotation matrix, aerospace Z-Y-X convention."""
    roll = math.atan2(R[2, 1], R[2, 2])
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def rot_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def px4_custom_mode(mode: FlightMode) -> int:
    """HEARTBEAT ``custom_mode`` of a flight mode, PX4 encoding."""
    main, sub = _MODE_TO_PX4[FlightMode(mode)]
    return (main << 16) | (sub << 24)


def px4_mode_from_custom(main: int, sub: int) -> FlightMode | None:
    """Flight mode of PX4 main/sub custom mode numbers; None if this vehicle lacks it."""
    if main in (_MAIN_MANUAL, _MAIN_STABILIZED):
        return FlightMode.MANUAL
    if main in (_MAIN_POSCTL, _MAIN_ALTCTL):
        return FlightMode.POSCTL
    if main == _MAIN_OFFBOARD:
        return FlightMode.OFFBOARD
    if main == _MAIN_AUTO:
        return {
            _SUB_LOITER: FlightMode.HOLD,
            _SUB_READY: FlightMode.HOLD,
            _SUB_TAKEOFF: FlightMode.TAKEOFF,
            _SUB_LAND: FlightMode.LAND,
            _SUB_RTL: FlightMode.RTL,
        }.get(sub)
    return None


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


# --------------------------------------------------------------------------- links


class _Writer:
    """File-like sink pymavlink's encoder writes one packed message into."""

    def __init__(self) -> None:
        self.buf = b""

    def write(self, data: bytes) -> None:
        self.buf = bytes(data)


@dataclass
class _Peer:
    addr: tuple[str, int]
    last_seen: float
    parser: mavlink2.MAVLink


@dataclass
class _Link:
    params: MavlinkLinkParams
    sock: socket.socket
    encoder: mavlink2.MAVLink
    writer: _Writer
    default_remote: tuple[str, int] | None
    peers: dict[tuple[str, int], _Peer] = field(default_factory=dict)

    def targets(self) -> list[tuple[str, int]]:
        out = list(self.peers)
        if self.default_remote is not None and self.default_remote not in self.peers:
            out.append(self.default_remote)
        return out


# --------------------------------------------------------------------------- the vehicle

# A plausible mid-latitude magnetic field, gauss, NED.
_MAG_NED = np.array([0.21, 0.015, 0.43])


@dataclass(frozen=True)
class _Telemetry:
    t: float
    boot_ms: int
    boot_us: int
    pos_ned: tuple[float, float, float]
    vel_ned: tuple[float, float, float]
    rpy: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]
    rates_frd: tuple[float, float, float]
    acc_frd: tuple[float, float, float]
    mag_frd: tuple[float, float, float]
    alt_rel_m: float
    alt_amsl_m: float


_STREAM_IDS = {
    "HEARTBEAT": M.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": M.MAVLINK_MSG_ID_SYS_STATUS,
    "LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE": M.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "HIGHRES_IMU": M.MAVLINK_MSG_ID_HIGHRES_IMU,
    "EXTENDED_SYS_STATE": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "ALTITUDE": M.MAVLINK_MSG_ID_ALTITUDE,
    "HOME_POSITION": M.MAVLINK_MSG_ID_HOME_POSITION,
    "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
}


class SimVehicle:
    """A quadrotor with a PX4-like autopilot speaking MAVLink over UDP like PX4 SITL.

    Parameters
    ----------
    params : VehicleParams
    start_position : (3,) world ENU, m; also home, and (default) the ground height
    start_yaw_rad : heading, ENU (0 east)
    mavlink : open the UDP links (False: a pure in-process vehicle, driven through
        :attr:`autopilot`)
    ground_height_fn : ``f(x, y) -> z`` terrain height, m; default flat at the start height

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
    ) -> None:
        self.params = params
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
            _STREAM_IDS["HEARTBEAT"]: mp.heartbeat_hz,
            _STREAM_IDS["SYS_STATUS"]: mp.sys_status_hz,
            _STREAM_IDS["LOCAL_POSITION_NED"]: mp.local_position_ned_hz,
            _STREAM_IDS["ATTITUDE"]: mp.attitude_hz,
            _STREAM_IDS["ATTITUDE_QUATERNION"]: mp.attitude_quaternion_hz,
            _STREAM_IDS["HIGHRES_IMU"]: mp.highres_imu_hz,
            _STREAM_IDS["EXTENDED_SYS_STATE"]: mp.extended_sys_state_hz,
            _STREAM_IDS["ALTITUDE"]: mp.altitude_hz,
            _STREAM_IDS["HOME_POSITION"]: mp.home_position_hz,
            _STREAM_IDS["GLOBAL_POSITION_INT"]: mp.global_position_hz,
        }
        for mid, hz in self._default_intervals.items():
            self._intervals[mid] = 1.0 / hz if hz > 0 else -1.0
        self._next_due: dict[int, float] = {}
        self._earliest_due = -math.inf
        self._tele_cache: _Telemetry | None = None
        self._requested_once: list[tuple[int, _Link | None]] = []
        self._params_table = self._make_param_table()
        self._builders = self._make_builders()
        self._links: list[_Link] = []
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

    @property
    def mavlink_addresses(self) -> list[tuple[str, int]]:
        """Bound (host, port) of each open link, in ``params.mavlink.links`` order."""
        out = []
        for lk in self._links:
            host, port = lk.sock.getsockname()[:2]
            out.append((str(host), int(port)))
        return out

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
            ExternalPose(p.copy(), quat_normalize(q), float(stamp), self._t)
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

    # ------------------------------------------------------------------ links

    def _open_link(self, lp: MavlinkLinkParams) -> _Link:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # No SO_REUSEADDR: on Linux it lets two vehicles share a UDP port silently.
            sock.bind((lp.bind_host, lp.bind_port))
        except OSError as exc:
            sock.close()
            raise MavlinkError(
                f"MAVLink link {lp.name!r}: cannot bind UDP {lp.bind_host}:{lp.bind_port}: {exc}"
            ) from exc
        sock.setblocking(False)
        writer = _Writer()
        mp = self.params.mavlink
        enc = mavlink2.MAVLink(writer, srcSystem=mp.system_id, srcComponent=mp.component_id)
        remote = (lp.remote_host, lp.remote_port) if lp.remote_port > 0 else None
        log.info(
            "MAVLink link %s: listening on %s, sending to %s",
            lp.name,
            sock.getsockname()[:2],
            remote,
        )
        return _Link(lp, sock, enc, writer, remote)

    def _send(self, link: _Link, msg: mavlink2.MAVLink_message) -> None:
        link.encoder.send(msg)
        data = link.writer.buf
        for addr in link.targets():
            try:
                link.sock.sendto(data, addr)
                self.stats["tx_messages"] += 1
            except OSError as exc:
                # A full buffer or an unreachable peer must not stop the simulation.
                self.stats["tx_errors"] += 1
                log.debug("MAVLink send to %s failed: %s", addr, exc)

    def _broadcast(self, build: Callable[[mavlink2.MAVLink], mavlink2.MAVLink_message]) -> None:
        for lk in self._links:
            self._send(lk, build(lk.encoder))

    def _drain(self, t: float) -> None:
        mp = self.params.mavlink
        now = time.monotonic()
        for lk in self._links:
            for _ in range(mp.max_packets_per_step):
                try:
                    data, addr = lk.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:
                    # ICMP errors from earlier sends surface here on some systems.
                    self.stats["rx_bad"] += 1
                    log.debug("MAVLink recv on %s: %s", lk.params.name, exc)
                    continue
                self.stats["rx_datagrams"] += 1
                peer = self._peer(lk, (str(addr[0]), int(addr[1])), now)
                try:
                    msgs = peer.parser.parse_buffer(data) or []
                except Exception as exc:  # pymavlink raises assorted errors on garbage
                    self.stats["rx_bad"] += 1
                    log.debug("MAVLink garbage from %s: %s", addr, exc)
                    continue
                for msg in msgs:
                    if msg.get_type() == "BAD_DATA":
                        self.stats["rx_bad"] += 1
                        continue
                    self.stats["rx_messages"] += 1
                    try:
                        self._handle(lk, msg, t)
                    except (ValueError, TypeError, OverflowError, struct.error) as exc:
                        self.stats["rx_rejected"] += 1
                        n = self.stats["rx_rejected"]
                        # Every rejection is counted; a flood is not logged line by line.
                        if n <= 10 or n % 100 == 0:
                            log.warning(
                                "MAVLink %s from %s rejected (%d so far): %s",
                                msg.get_type(),
                                addr,
                                n,
                                exc,
                            )
                    except Exception:
                        # A message we mishandle must not take the vehicle down mid-flight.
                        self.stats["rx_rejected"] += 1
                        log.exception("MAVLink %s from %s: handler failed", msg.get_type(), addr)
            stale = [a for a, p in lk.peers.items() if now - p.last_seen > mp.peer_timeout_s]
            for a in stale:
                del lk.peers[a]

    def _peer(self, lk: _Link, addr: tuple[str, int], now: float) -> _Peer:
        peer = lk.peers.get(addr)
        if peer is None:
            if len(lk.peers) >= self.params.mavlink.max_peers_per_link:
                oldest = min(lk.peers.values(), key=lambda p: p.last_seen)
                del lk.peers[oldest.addr]
            parser = mavlink2.MAVLink(None)
            parser.robust_parsing = True
            peer = _Peer(addr, now, parser)
            lk.peers[addr] = peer
            log.info("MAVLink link %s: new peer %s:%d", lk.params.name, *addr)
        peer.last_seen = now
        return peer

    # ------------------------------------------------------------------ incoming

    def _for_us(self, msg: mavlink2.MAVLink_message) -> bool:
        mp = self.params.mavlink
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, mp.system_id) and tc in (0, mp.component_id)

    def _handle(self, lk: _Link, msg: mavlink2.MAVLink_message, t: float) -> None:
        mtype = msg.get_type()
        if mtype in ("HEARTBEAT", "SYSTEM_TIME", "PING", "RADIO_STATUS"):
            return
        if mtype == "TIMESYNC":
            if msg.tc1 == 0:
                now_ns = int((t - (self._boot_t or 0.0)) * 1e9)
                self._send(lk, lk.encoder.timesync_encode(now_ns, msg.ts1))
            return
        if mtype == "VISION_POSITION_ESTIMATE":
            self._vision(msg, t)
            return
        if mtype == "ODOMETRY":
            self._odometry(msg, t)
            return
        if not self._for_us(msg):
            self.stats["rx_ignored"] += 1
            return
        if mtype == "COMMAND_LONG":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self._command(lk, msg, msg.command, p, t)
        elif mtype == "COMMAND_INT":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
            self._command(lk, msg, msg.command, p, t)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target(msg, t)
        elif mtype == "SET_ATTITUDE_TARGET":
            self._attitude_target(msg, t)
        elif mtype == "MANUAL_CONTROL":
            vals = (msg.x, msg.y, msg.z, msg.r)
            if any(v == 0x7FFF for v in vals):  # INT16_MAX: axis invalid
                raise ValueError("MANUAL_CONTROL with an invalid axis")
            self.autopilot.manual_input(
                ManualInput(
                    x=max(-1.0, min(1.0, msg.x / 1000.0)),
                    y=max(-1.0, min(1.0, msg.y / 1000.0)),
                    z=max(0.0, min(1.0, msg.z / 1000.0)),
                    r=max(-1.0, min(1.0, msg.r / 1000.0)),
                ),
                t,
            )
        elif mtype == "SET_MODE":
            if not msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                raise ValueError("SET_MODE without custom mode")
            main = (msg.custom_mode >> 16) & 0xFF
            sub = (msg.custom_mode >> 24) & 0xFF
            mode = px4_mode_from_custom(main, sub)
            if mode is not None:
                self._announce(self.autopilot.set_mode(mode, t))
        elif mtype == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self._params_table):
                self._send_param(lk, name, i)
        elif mtype == "PARAM_REQUEST_READ":
            names = list(self._params_table)
            pid = _param_id(msg.param_id)
            if pid in self._params_table:
                self._send_param(lk, pid, names.index(pid))
            elif 0 <= msg.param_index < len(names):
                self._send_param(lk, names[msg.param_index], msg.param_index)
        elif mtype == "PARAM_SET":
            pid = _param_id(msg.param_id)
            if pid in self._params_table and math.isfinite(msg.param_value):
                _, setter = self._params_table[pid]
                try:
                    setter(float(msg.param_value))
                except ValueError as exc:
                    log.warning("PARAM_SET %s=%s refused: %s", pid, msg.param_value, exc)
                names = list(self._params_table)
                self._send_param(lk, pid, names.index(pid))
        else:
            self.stats["rx_ignored"] += 1

    def _announce(self, ack: Ack) -> Ack:
        if not ack.ok and ack.reason:
            log.info("autopilot refused: %s", ack.reason)
        return ack

    def _command(
        self,
        lk: _Link,
        msg: mavlink2.MAVLink_message,
        cmd: int,
        p: tuple[float, ...],
        t: float,
    ) -> None:
        self.stats["commands"] += 1
        try:
            result = self._run_command(lk, cmd, p, t)
        except (ValueError, OverflowError) as exc:
            # NaN/inf where an integer belongs: refuse, but still answer.
            self.stats["rx_rejected"] += 1
            if self.stats["rx_rejected"] <= 10 or self.stats["rx_rejected"] % 100 == 0:
                log.warning("command %d with bad parameters %s: %s", cmd, p, exc)
            result = CommandResult.DENIED
        self._send(
            lk,
            lk.encoder.command_ack_encode(
                cmd,
                _RESULT[result],
                0,
                0,
                getattr(msg, "get_srcSystem", lambda: 0)(),
                getattr(msg, "get_srcComponent", lambda: 0)(),
            ),
        )

    def _run_command(self, lk: _Link, cmd: int, p: tuple[float, ...], t: float) -> CommandResult:
        ap = self.autopilot
        result = CommandResult.UNSUPPORTED
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                result = ap.arm(t).result
            elif p[0] == 0.0:
                result = ap.disarm(t, force=int(p[1]) == _FORCE_DISARM_MAGIC).result
            else:
                result = CommandResult.DENIED
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt_amsl = p[6]
            rel = None
            if math.isfinite(alt_amsl):
                # param7 is AMSL; home sits at home_amsl_m.
                rel = alt_amsl - self.params.mavlink.home_amsl_m
            result = ap.takeoff(rel, t).result
        elif cmd == M.MAV_CMD_NAV_LAND:
            result = ap.land(t).result
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = ap.rtl(t).result
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            base, main, sub = int(p[0]), int(p[1]), int(p[2])
            mode = (
                px4_mode_from_custom(main, sub)
                if base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                else None
            )
            if mode is None:
                result = CommandResult.UNSUPPORTED
            else:
                result = ap.set_mode(mode, t).result
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), p[1])
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            result = self._request_message(lk, int(p[0]))
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = self._request_message(lk, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            result = self._request_message(lk, M.MAVLINK_MSG_ID_HOME_POSITION)
        elif cmd == M.MAV_CMD_DO_SET_HOME:
            if int(p[0]) == 1:
                ap.set_home(self.quadrotor.state.position)
                result = CommandResult.ACCEPTED
            else:
                result = CommandResult.UNSUPPORTED
        return result

    def _set_interval(self, msg_id: int, interval_us: float) -> CommandResult:
        if msg_id not in self._default_intervals:
            return CommandResult.UNSUPPORTED
        if not math.isfinite(interval_us):
            return CommandResult.DENIED
        if interval_us < 0:
            self._intervals[msg_id] = -1.0
        elif interval_us == 0:
            hz = self._default_intervals[msg_id]
            self._intervals[msg_id] = 1.0 / hz if hz > 0 else -1.0
        else:
            self._intervals[msg_id] = max(interval_us * 1e-6, 0.001)
        self._next_due.pop(msg_id, None)
        self._earliest_due = -math.inf
        return CommandResult.ACCEPTED

    def _request_message(self, lk: _Link, msg_id: int) -> CommandResult:
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION or msg_id in self._default_intervals:
            self._requested_once.append((msg_id, lk))
            return CommandResult.ACCEPTED
        return CommandResult.UNSUPPORTED

    def _position_target(self, msg: mavlink2.MAVLink_message, t: float) -> None:
        tm = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if frame not in (
            M.MAV_FRAME_LOCAL_NED,
            M.MAV_FRAME_LOCAL_OFFSET_NED,
            M.MAV_FRAME_BODY_NED,
            M.MAV_FRAME_BODY_OFFSET_NED,
            M.MAV_FRAME_BODY_FRD,
        ):
            raise ValueError(f"SET_POSITION_TARGET_LOCAL_NED frame {frame} not supported")

        def pick(vals: tuple[float, float, float], bit0: int) -> np.ndarray:
            out = np.full(3, np.nan)
            for i in range(3):
                if not tm & (1 << (bit0 + i)):
                    if not math.isfinite(vals[i]):
                        raise ValueError("non-finite setpoint component")
                    out[i] = vals[i]
            return out

        pos_ned = pick((msg.x, msg.y, msg.z), 0)
        vel_ned = pick((msg.vx, msg.vy, msg.vz), 3)
        acc_ned = pick((msg.afx, msg.afy, msg.afz), 6)
        here = self.quadrotor.state
        if frame == M.MAV_FRAME_LOCAL_NED:
            pos = ned_to_enu(pos_ned) + self._origin
            vel, acc = ned_to_enu(vel_ned), ned_to_enu(acc_ned)
        else:
            # Body frames rotate by heading only (PX4); offset frames are relative to here.
            yaw_ned = euler_zyx(rot_enu_to_ned(quat_to_rot(here.orientation_xyzw)))[2]
            if frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
                Rz = np.eye(3)
            else:
                c, s = math.cos(yaw_ned), math.sin(yaw_ned)
                Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            pos = ned_to_enu(Rz @ pos_ned) + here.position
            vel = ned_to_enu(Rz @ vel_ned)
            acc = ned_to_enu(Rz @ acc_ned)
        yaw = math.nan
        if not tm & (1 << 10):
            if not math.isfinite(msg.yaw):
                raise ValueError("non-finite yaw")
            yaw = math.pi / 2.0 - msg.yaw
        yaw_rate = math.nan
        if not tm & (1 << 11):
            if not math.isfinite(msg.yaw_rate):
                raise ValueError("non-finite yaw rate")
            yaw_rate = -msg.yaw_rate
        sp = OffboardSetpoint(
            position=pos,
            velocity_mps=vel,
            acceleration_mps2=acc,
            yaw_rad=yaw,
            yaw_rate_radps=yaw_rate,
        )
        if not self.autopilot.offboard_setpoint(sp, t):
            raise ValueError(f"setpoint with type_mask {tm:#x} sets nothing")
        self.stats["setpoints"] += 1

    def _attitude_target(self, msg: mavlink2.MAVLink_message, t: float) -> None:
        tm = int(msg.type_mask)
        if tm & 128 or tm & 64:
            raise ValueError("SET_ATTITUDE_TARGET without attitude and thrust is not supported")
        w, x, y, z = (float(v) for v in msg.q)
        if not _finite(w, x, y, z, msg.thrust):
            raise ValueError("non-finite attitude target")
        q_ned = quat_normalize(np.array([x, y, z, w]))
        R = rot_ned_to_enu(quat_to_rot(q_ned))
        yaw_rate = math.nan if tm & 4 else -float(msg.body_yaw_rate)
        sp = OffboardSetpoint(
            attitude_xyzw=rot_to_quat(R),
            thrust_frac=float(np.clip(msg.thrust, 0.0, 1.0)),
            yaw_rate_radps=yaw_rate if math.isfinite(yaw_rate) else math.nan,
        )
        self.autopilot.offboard_setpoint(sp, t)
        self.stats["setpoints"] += 1

    def _vision(self, msg: mavlink2.MAVLink_message, t: float) -> None:
        vals = (msg.x, msg.y, msg.z, msg.roll, msg.pitch, msg.yaw)
        if not _finite(*vals):
            raise ValueError("non-finite VISION_POSITION_ESTIMATE")
        pos = ned_to_enu(np.array(vals[:3])) + self._origin
        R = rot_ned_to_enu(rot_from_euler_zyx(*vals[3:]))
        self.autopilot.set_external_pose(ExternalPose(pos, rot_to_quat(R), msg.usec * 1e-6, t))

    def _odometry(self, msg: mavlink2.MAVLink_message, t: float) -> None:
        if msg.frame_id not in _ODOMETRY_FRAMES:
            raise ValueError(f"ODOMETRY frame {msg.frame_id} not supported")
        w, x, y, z = (float(v) for v in msg.q)
        if not _finite(msg.x, msg.y, msg.z, w, x, y, z):
            raise ValueError("non-finite ODOMETRY pose")
        if abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) > 1e-2:
            raise ValueError("ODOMETRY quaternion not unit length")
        pos = ned_to_enu(np.array([msg.x, msg.y, msg.z])) + self._origin
        R = rot_ned_to_enu(quat_to_rot(np.array([x, y, z, w])))
        self.autopilot.set_external_pose(ExternalPose(pos, rot_to_quat(R), msg.time_usec * 1e-6, t))

    # ------------------------------------------------------------------ parameters

    def _make_param_table(
        self,
    ) -> dict[str, tuple[Callable[[], float], Callable[[float], None]]]:
        ap = self.params.autopilot
        ctl = self.params.control

        def attr(obj: object, name: str) -> tuple[Callable[[], float], Callable[[float], None]]:
            return (lambda: float(getattr(obj, name))), (lambda v: setattr(obj, name, v))

        return {
            "MIS_TAKEOFF_ALT": attr(ap, "takeoff_altitude_m"),
            "MPC_TKO_SPEED": attr(ap, "takeoff_speed_mps"),
            "MPC_LAND_SPEED": attr(ap, "land_speed_mps"),
            "RTL_RETURN_ALT": attr(ap, "rtl_altitude_m"),
            "COM_OF_LOSS_T": attr(ap, "offboard_loss_timeout_s"),
            "COM_DISARM_LAND": attr(ap, "disarm_land_delay_s"),
            "COM_DISARM_PRFLT": attr(ap, "disarm_preflight_s"),
            "MPC_XY_CRUISE": attr(ctl, "cruise_speed_xy_mps"),
            "MPC_XY_VEL_MAX": attr(ctl, "speed_max_xy_mps"),
            "MPC_Z_VEL_MAX_UP": attr(ctl, "speed_max_up_mps"),
            "MPC_Z_VEL_MAX_DN": attr(ctl, "speed_max_down_mps"),
        }

    def _send_param(self, lk: _Link, name: str, index: int) -> None:
        getter, _ = self._params_table[name]
        self._send(
            lk,
            lk.encoder.param_value_encode(
                name.encode(), getter(), M.MAV_PARAM_TYPE_REAL32, len(self._params_table), index
            ),
        )

    # ------------------------------------------------------------------ outgoing

    def _send_events(self) -> None:
        for severity, text in self.autopilot.pop_events():
            data = text.encode("utf-8", "replace")[:50]
            sev = _SEVERITY.get(severity, M.MAV_SEVERITY_INFO)
            self._broadcast(lambda e, d=data, s=sev: e.statustext_encode(s, d))

    def _send_telemetry(self, t: float) -> None:
        for msg_id, lk in self._requested_once:
            build = self._builder(msg_id)
            if build is None:
                continue
            if lk is not None and any(lk is x for x in self._links):
                self._send(lk, build(lk.encoder))
            else:
                self._broadcast(build)
        self._requested_once = []
        if t < self._earliest_due - 1e-9:
            return
        earliest = math.inf
        for msg_id, interval in self._intervals.items():
            if interval <= 0:
                continue
            due = self._next_due.get(msg_id)
            if due is not None and t < due - 1e-9:
                earliest = min(earliest, due)
                continue
            # Keep the long-run rate; resynchronise after a pause instead of bursting.
            nxt = (due if due is not None else t) + interval
            nxt = nxt if nxt > t else t + interval
            self._next_due[msg_id] = nxt
            earliest = min(earliest, nxt)
            build = self._builder(msg_id)
            if build is not None:
                self._broadcast(build)
        self._earliest_due = earliest

    def _builder(
        self, msg_id: int
    ) -> Callable[[mavlink2.MAVLink], mavlink2.MAVLink_message] | None:
        return self._builders.get(msg_id)

    def _make_builders(
        self,
    ) -> dict[int, Callable[[mavlink2.MAVLink], mavlink2.MAVLink_message]]:
        return {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            M.MAVLINK_MSG_ID_HIGHRES_IMU: self._highres_imu,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            M.MAVLINK_MSG_ID_ALTITUDE: self._altitude,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }

    def _boot_ms(self) -> int:
        return max(0, round((self._t - (self._boot_t or 0.0)) * 1000.0)) & 0xFFFFFFFF

    def _boot_us(self) -> int:
        return max(0, round((self._t - (self._boot_t or 0.0)) * 1e6))

    def _heartbeat(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        ap = self.autopilot
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if ap.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if ap.mode is FlightMode.MANUAL:
            base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif ap.mode is FlightMode.POSCTL:
            base |= (
                M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | M.MAV_MODE_FLAG_STABILIZE_ENABLED
                | M.MAV_MODE_FLAG_GUIDED_ENABLED
            )
        else:
            base |= (
                M.MAV_MODE_FLAG_AUTO_ENABLED
                | M.MAV_MODE_FLAG_STABILIZE_ENABLED
                | M.MAV_MODE_FLAG_GUIDED_ENABLED
            )
        if ap.failsafe:
            status = M.MAV_STATE_CRITICAL
        else:
            status = M.MAV_STATE_ACTIVE if ap.armed else M.MAV_STATE_STANDBY
        return e.heartbeat_encode(
            M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, px4_custom_mode(ap.mode), status, 3
        )

    def _sys_status(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        ap = self.autopilot
        p = self.params.autopilot
        can_arm = ap.landed and (
            not p.require_external_pose
            or (
                ap.external_pose is not None
                and self._t - ap.external_pose.received_s <= p.external_pose_timeout_s
            )
        )
        health = _SENSORS | (_PREARM if can_arm else 0)
        return e.sys_status_encode(
            _SENSORS | _PREARM,
            _SENSORS | _PREARM,
            health,
            200,
            int(p.battery_voltage_v * 1000),
            -1,
            p.battery_remaining_pct,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _tele(self) -> _Telemetry:
        """Derived NED quantities, computed once per step and shared by every message."""
        if self._tele_cache is not None and self._tele_cache.t == self._t:
            return self._tele_cache
        s = self.quadrotor.state
        p = s.position
        v = s.velocity_mps
        w = s.angular_velocity_radps
        f = s.specific_force_mps2
        o = self._origin
        R = rot_enu_to_ned(quat_to_rot(s.orientation_xyzw))
        roll, pitch, yaw = euler_zyx(R)
        qx, qy, qz, qw = rot_to_quat(R)
        mag = R.T @ _MAG_NED
        rel = float(p[2] - self.autopilot.home[2])
        tc = _Telemetry(
            t=self._t,
            boot_ms=self._boot_ms(),
            boot_us=self._boot_us(),
            pos_ned=(float(p[1] - o[1]), float(p[0] - o[0]), float(o[2] - p[2])),
            vel_ned=(float(v[1]), float(v[0]), float(-v[2])),
            rpy=(roll, pitch, yaw),
            q_wxyz=(float(qw), float(qx), float(qy), float(qz)),
            rates_frd=(float(w[0]), float(-w[1]), float(-w[2])),
            acc_frd=(float(f[0]), float(-f[1]), float(-f[2])),
            mag_frd=(float(mag[0]), float(mag[1]), float(mag[2])),
            alt_rel_m=rel,
            alt_amsl_m=self.params.mavlink.home_amsl_m + rel,
        )
        self._tele_cache = tc
        return tc

    def _local_position(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        tc = self._tele()
        return e.local_position_ned_encode(tc.boot_ms, *tc.pos_ned, *tc.vel_ned)

    def _attitude(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        tc = self._tele()
        return e.attitude_encode(tc.boot_ms, *tc.rpy, *tc.rates_frd)

    def _attitude_quaternion(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        tc = self._tele()
        return e.attitude_quaternion_encode(tc.boot_ms, *tc.q_wxyz, *tc.rates_frd)

    def _highres_imu(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        tc = self._tele()
        pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * tc.alt_amsl_m) ** 5.25588
        return e.highres_imu_encode(
            tc.boot_us,
            *tc.acc_frd,
            *tc.rates_frd,
            *tc.mag_frd,
            float(pressure_hpa),
            0.0,
            tc.alt_amsl_m,
            25.0,
            0x1FFF,
        )

    def _landed_state(self) -> int:
        ap = self.autopilot
        if ap.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if ap.mode is FlightMode.TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if ap.mode is FlightMode.LAND or (
            ap.mode is FlightMode.RTL and self.quadrotor.state.velocity_mps[2] < -0.2
        ):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _extended_sys_state(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        return e.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _altitude(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        s = self.quadrotor.state
        rel = float(s.position[2] - self.autopilot.home[2])
        amsl = self.params.mavlink.home_amsl_m + rel
        gz = self.quadrotor.ground_z()
        return e.altitude_encode(
            self._boot_us(),
            amsl,
            amsl,
            float(s.position[2] - self._origin[2]),
            rel,
            float("nan"),
            float(s.position[2] - gz),
        )

    def _latlon(self, enu: np.ndarray) -> tuple[int, int]:
        mp = self.params.mavlink
        lat0 = math.radians(mp.home_lat_deg)
        d = enu - self._origin
        lat = mp.home_lat_deg + math.degrees(d[1] / _EARTH_RADIUS_M)
        lon = mp.home_lon_deg + math.degrees(d[0] / (_EARTH_RADIUS_M * math.cos(lat0)))
        return round(lat * 1e7), round(lon * 1e7)

    def _home_position(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        home = self.autopilot.home
        lat, lon = self._latlon(home)
        h = enu_to_ned(home - self._origin)
        return e.home_position_encode(
            lat,
            lon,
            round(self.params.mavlink.home_amsl_m * 1000),
            *map(float, h),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self._boot_us(),
        )

    def _global_position(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        tc = self._tele()
        lat, lon = self._latlon(self.quadrotor.state.position)
        rel, amsl = tc.alt_rel_m, tc.alt_amsl_m
        v = tc.vel_ned
        hdg = (math.degrees(tc.rpy[2]) + 360.0) % 360.0

        def cms(x: float) -> int:
            return max(-32768, min(32767, round(x * 100)))

        return e.global_position_int_encode(
            self._boot_ms(),
            lat,
            lon,
            round(amsl * 1000),
            round(rel * 1000),
            cms(v[0]),
            cms(v[1]),
            cms(v[2]),
            round(hdg * 100) % 36000,
        )

    def _autopilot_version(self, e: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        return e.autopilot_version_encode(
            _CAPABILITIES,
            _FLIGHT_SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            0x464C4558 + self.params.mavlink.system_id,  # "FLEX"
        )


def _param_id(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0].strip()
