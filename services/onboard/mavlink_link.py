"""MAVLink adapter of the onboard service: the only module that speaks MAVLink (and NED).

It keeps one pymavlink connection to the autopilot and runs three threads:

- *rx*: reads every message (deadline 0.1 s per read), tracks the autopilot's HEARTBEAT
  (armed flag, custom mode), COMMAND_ACK, EXTENDED_SYS_STATE and LOCAL_POSITION_NED, and, when
  an IMU rate is asked for, hands each HIGHRES_IMU (with the latest ATTITUDE_QUATERNION) to
  ``on_imu`` in ENU/FLU, as :class:`ImuSample`;
- *heartbeat*: our own HEARTBEAT (onboard controller) at ``heartbeat_rate_hz``;
- *actions*: arming / mode switch / land / disarm requests, each a sequence of COMMAND_LONGs
  whose COMMAND_ACK is awaited with a deadline and retried, so the control loop never blocks.

Protocols:

- PX4 OFFBOARD: setpoints must already stream (the state machine streams zero velocity while
  ARMING); MAV_CMD_DO_SET_MODE with ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` and PX4 custom main
  mode 6 (OFFBOARD); MAV_CMD_COMPONENT_ARM_DISARM; both acks checked, then the HEARTBEAT must
  show armed + OFFBOARD.  Land: MAV_CMD_NAV_LAND, falling back to the AUTO.LAND mode.
- ArduPilot GUIDED (``autopilot="ardupilot"``): mode GUIDED (4), arm, MAV_CMD_NAV_TAKEOFF
  (ArduPilot does not climb on velocity setpoints from the ground); velocity setpoints are held
  back until the take-off reached 90 % of its height.  Land: mode LAND (9).

Trust: the first valid autopilot HEARTBEAT (signed, when signing is on) pins the autopilot's
system/component id and, on UDP, its address; from then on every message from another id is
ignored (``stats.foreign_rx``) and every datagram from another address is dropped by the
transport (``stats.foreign_datagrams``), so a forged HEARTBEAT, COMMAND_ACK or
EXTENDED_SYS_STATE from another socket changes nothing.  With a signing key
(:mod:`services.protocols.mavlink_signing`) everything we send is signed and every unsigned or
wrongly signed message is dropped before it is read (``stats.unsigned_rx``,
``stats.bad_signature_rx``).  Rejections are logged (the first ten, then every hundredth).

Frames: the service speaks ENU/FLU; this module converts to NED/FRD for the wire
(``x_ned = y_enu``, ``y_ned = x_enu``, ``z_ned = -z_enu``; yaw rate sign flips) with
:mod:`common.geometry`.  The PX4/ArduPilot mode numbers are :mod:`services.protocols.px4`'s, the
byte transports :mod:`services.onboard.transport`'s.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

# Only the MAVLink 2 "common" dialect, not pymavlink.mavutil: mavutil drags in every dialect
# (~8 MB more resident on a 1 GB board) and a per-message bookkeeping we do not need.
from pymavlink.dialects.v20 import common as mav

from common.errors import ConfigError, MavlinkError
from common.geometry import enu_to_ned, euler_ned_frd, quat_ned_frd_to_enu_flu
from services.onboard.core.connection import parse_connection
from services.onboard.core.machine import AutopilotIn
from services.onboard.transport import Transport, open_transport
from services.protocols.mavlink_signing import (
    SignedMAVLink,
    enable_signing,
    is_signature_reject,
    refresh_timestamp,
)
from services.protocols.px4 import (
    APM_GUIDED,
    APM_LAND,
    PX4_AUTO,
    PX4_AUTO_LAND,
    PX4_OFFBOARD,
    MessageWriter,
    decode_mode,
    px4_split_custom_mode,
)

__all__ = ["MavlinkLink", "decode_mode", "parse_connection"]

log = logging.getLogger(__name__)

#: type_mask of SET_POSITION_TARGET_LOCAL_NED: use velocity and yaw rate, ignore the rest.
VELOCITY_YAWRATE_MASK = (
    mav.POSITION_TARGET_TYPEMASK_X_IGNORE | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)

#: Telemetry the onboard does not use (it navigates on the Zenoh pose): muted on our link.
MUTED_STREAMS = (
    mav.MAVLINK_MSG_ID_HIGHRES_IMU, mav.MAVLINK_MSG_ID_ATTITUDE,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mav.MAVLINK_MSG_ID_ALTITUDE,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
)

#: The IMU streams, asked for at ``imu_rate_hz`` when the onboard publishes ``imu``.
IMU_STREAMS = (mav.MAVLINK_MSG_ID_HIGHRES_IMU, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)

#: HIGHRES_IMU fields_updated bits of the accelerometer and gyroscope (x, y, z each).
_HIGHRES_ACC_GYRO = 0x3F

#: Pause before retrying a command the autopilot temporarily rejected (s).
TEMP_REJECT_BACKOFF_S = 0.4

_ACK_FINAL_FAIL = {mav.MAV_RESULT_DENIED: "denied", mav.MAV_RESULT_UNSUPPORTED: "unsupported",
                   mav.MAV_RESULT_FAILED: "failed"}
_ACK_NAMES = {mav.MAV_RESULT_ACCEPTED: "accepted",
              mav.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
              mav.MAV_RESULT_IN_PROGRESS: "in progress", **_ACK_FINAL_FAIL}


@dataclass
class LinkStats:
    """Counters of the link (read by the service, tests and the benchmark)."""

    heartbeats_rx: int = 0
    heartbeats_tx: int = 0
    setpoints_tx: int = 0
    setpoints_dropped: int = 0
    vision_tx: int = 0
    acks_rx: int = 0
    bad_packets: int = 0
    unsigned_rx: int = 0
    bad_signature_rx: int = 0
    foreign_rx: int = 0
    foreign_datagrams: int = 0
    send_errors: int = 0
    last_setpoint_wall: float = 0.0
    imu_rx: int = 0
    imu_rejected: int = 0


@dataclass(frozen=True)
class ImuSample:
    """One flight-controller IMU sample, converted out of NED/FRD.

    Attributes
    ----------
    time_s : the autopilot's clock (HIGHRES_IMU ``time_usec``, usually since boot), s.
    angular_velocity_radps : (3,) body FLU, rad/s.
    linear_acceleration_mps2 : (3,) body FLU specific force (gravity included: +9.81 on z at
        rest), m/s^2.
    orientation : (x, y, z, w) body FLU -> world ENU from the latest ATTITUDE_QUATERNION, or
        None before the first.
    """

    time_s: float
    angular_velocity_radps: tuple[float, float, float]
    linear_acceleration_mps2: tuple[float, float, float]
    orientation: tuple[float, float, float, float] | None


class MavlinkLink:
    """A MAVLink link to one autopilot.

    Parameters
    ----------
    connection
        See :func:`parse_connection`.
    autopilot
        ``"px4"`` or ``"ardupilot"``.
    source_system, source_component
        Our ids (191: onboard computer).
    heartbeat_rate_hz, heartbeat_timeout_s
        Our HEARTBEAT rate; the autopilot is lost after this long without one.
    ack_timeout_s, retries
        Deadline per COMMAND_ACK and tries per command.
    mute_telemetry
        Ask the autopilot to stop the streams in :data:`MUTED_STREAMS` on this link.
    imu_rate_hz, on_imu
        Ask for :data:`IMU_STREAMS` at this rate (0: muted with the rest) and call ``on_imu``
        with each :class:`ImuSample` (from the rx thread; it must not block).
    signing_key, signing_link_id
        MAVLink 2 signing: the shared 32-byte key (None: unsigned) and our link id.
    """

    def __init__(self, connection: str, autopilot: str = "px4", source_system: int = 1,
                 source_component: int = 191, heartbeat_rate_hz: float = 1.0,
                 heartbeat_timeout_s: float = 3.0, ack_timeout_s: float = 1.5,
                 retries: int = 3, mute_telemetry: bool = True,
                 signing_key: bytes | None = None, signing_link_id: int = 0,
                 imu_rate_hz: float = 0.0,
                 on_imu: Callable[[ImuSample], None] | None = None) -> None:
        if autopilot not in ("px4", "ardupilot"):
            raise ConfigError(f"autopilot must be px4 or ardupilot, got {autopilot!r}")
        if not (math.isfinite(imu_rate_hz) and 0.0 <= imu_rate_hz <= 1000.0):
            raise ConfigError(f"imu_rate_hz must be within 0..1000, got {imu_rate_hz}")
        self.imu_rate_hz = float(imu_rate_hz)
        self.on_imu = on_imu
        self._attitude_xyzw: tuple[float, float, float, float] | None = None
        parse_connection(connection)  # fail early on a malformed string
        self.connection = connection
        self.autopilot = autopilot
        self.source_system = source_system
        self.source_component = source_component
        self.heartbeat_period_s = 1.0 / heartbeat_rate_hz
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.ack_timeout_s = ack_timeout_s
        self.retries = retries
        self.stats = LinkStats()
        self._transport: Transport | None = None
        self._writer = MessageWriter()
        # Separate encoder and parser objects: sending (any thread, under _send_lock) and
        # parsing (rx thread) then share no state.
        self._enc = SignedMAVLink(self._writer, srcSystem=source_system,
                                  srcComponent=source_component)
        self._parser = SignedMAVLink(None)
        self._parser.robust_parsing = True
        self.signed = signing_key is not None
        if signing_key is not None:
            enable_signing(self._enc, signing_key, link_id=signing_link_id)
            enable_signing(self._parser, signing_key, sign_outgoing=False)
        self._bad_sig_seen = 0
        self.mute_telemetry = mute_telemetry
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._actions: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue(maxsize=16)
        self._t0 = time.monotonic()
        # autopilot state (guarded by _cond); _pinned: its (system, component), fixed by the
        # first valid HEARTBEAT
        self._pinned: tuple[int, int] | None = None
        self._target_system = 0
        self._target_component = 0
        self._hb_mono: float | None = None
        self._armed = False
        self._custom_mode = 0
        self._landed_state: int | None = None
        self._local_z_ned: float | None = None
        self._acks: dict[int, tuple[int, float]] = {}
        self._engage_error: str | None = None
        self._land_error: str | None = None
        self._hold_setpoints_until: float = 0.0
        self._takeoff_target_z_ned: float | None = None

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> MavlinkLink:
        """Open the port and start the threads (does not wait for the autopilot)."""
        if self._transport is not None:
            return self
        self._transport = open_transport(self.connection)
        self._writer.sink = self._transport.write
        self._stop.clear()
        for name, fn in (("mav-rx", self._rx_loop), ("mav-hb", self._hb_loop),
                         ("mav-act", self._action_loop)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        log.info("MAVLink link %s open (%s%s)", self.connection, self.autopilot,
                 ", signed" if self.signed else ", unsigned")
        return self

    def close(self) -> None:
        """Stop the threads and close the port; safe to call twice."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        tr, self._transport = self._transport, None
        self._writer.sink = None
        if tr is not None:
            try:
                tr.close()
            except OSError as exc:
                log.debug("closing MAVLink: %s", exc)

    def __enter__(self) -> MavlinkLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_heartbeat(self, timeout_s: float) -> bool:
        """Block until the autopilot's HEARTBEAT is seen (or the deadline passes)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._hb_mono is None:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return False
                self._cond.wait(min(left, 0.1))
        return True

    # ------------------------------------------------------------------ status

    @property
    def connected(self) -> bool:
        hb = self._hb_mono
        return hb is not None and time.monotonic() - hb < self.heartbeat_timeout_s

    @property
    def mode(self) -> str:
        return decode_mode(self.autopilot, self._custom_mode) if self._hb_mono else ""

    def _in_offboard(self) -> bool:
        if self.autopilot == "ardupilot":
            return self._custom_mode == APM_GUIDED
        return px4_split_custom_mode(self._custom_mode)[0] == PX4_OFFBOARD

    def status(self) -> AutopilotIn:
        """Snapshot for the state machine."""
        with self._cond:
            landed: bool | None = None
            if self._landed_state is not None and self._landed_state != \
                    mav.MAV_LANDED_STATE_UNDEFINED:
                landed = self._landed_state == mav.MAV_LANDED_STATE_ON_GROUND
            return AutopilotIn(
                connected=self.connected, armed=self._armed, offboard=self._in_offboard(),
                landed=landed, mode=self.mode, engage_error=self._engage_error,
                land_error=self._land_error,
            )

    # ------------------------------------------------------------------ streams

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _send(self, fn_name: str, *args: Any) -> bool:
        if self._transport is None:
            return False
        try:
            with self._send_lock:
                refresh_timestamp(self._enc)
                getattr(self._enc, fn_name)(*args)
            return True
        except Exception as exc:  # OSError from the socket/serial, struct errors from values
            self.stats.send_errors += 1
            log.warning("MAVLink %s send failed: %s", fn_name, exc)
            return False

    def send_velocity(self, velocity_enu_mps: npt.ArrayLike, yaw_rate_enu_radps: float) -> bool:
        """Stream one velocity setpoint: (3,) m/s ENU and a yaw rate rad/s (CCW positive)."""
        if self.autopilot == "ardupilot" and self._hold_setpoints():
            self.stats.setpoints_dropped += 1
            return False
        v = enu_to_ned(velocity_enu_mps)
        ok = self._send("set_position_target_local_ned_send", self._time_boot_ms(),
                        self._target_system, self._target_component, mav.MAV_FRAME_LOCAL_NED,
                        VELOCITY_YAWRATE_MASK, 0.0, 0.0, 0.0, float(v[0]), float(v[1]),
                        float(v[2]), 0.0, 0.0, 0.0, 0.0, -float(yaw_rate_enu_radps))
        if ok:
            self.stats.setpoints_tx += 1
            self.stats.last_setpoint_wall = time.time()
        return ok

    def _hold_setpoints(self) -> bool:
        # ArduPilot's guided take-off is overridden by velocity targets: hold them back
        # until the climb is nearly done (or its deadline passed).
        with self._cond:
            if self._takeoff_target_z_ned is None:
                return False
            if time.monotonic() > self._hold_setpoints_until:
                self._takeoff_target_z_ned = None
                return False
            z = self._local_z_ned
            if z is not None and z <= 0.9 * self._takeoff_target_z_ned:
                self._takeoff_target_z_ned = None
                return False
            return True

    def send_vision(self, position_enu_m: npt.ArrayLike, orientation_xyzw: npt.ArrayLike,
                    stamp_s: float | None = None, taken_mono_s: float | None = None) -> bool:
        """Forward a pose (m ENU, quaternion FLU->ENU) as VISION_POSITION_ESTIMATE (NED/FRD).

        ``usec`` is ``stamp_s``, else the pose's capture time ``taken_mono_s`` (monotonic
        clock), else now, on this link's boot clock: the estimator then knows how old it is.
        """
        p = enu_to_ned(position_enu_m)
        roll, pitch, yaw = euler_ned_frd(orientation_xyzw)
        taken = time.monotonic() if taken_mono_s is None else taken_mono_s
        t = max(0.0, taken - self._t0) if stamp_s is None else stamp_s
        ok = self._send("vision_position_estimate_send", int(t * 1e6), float(p[0]), float(p[1]),
                        float(p[2]), roll, pitch, yaw)
        if ok:
            self.stats.vision_tx += 1
        return ok

    # ------------------------------------------------------------------ threads

    def _hb_loop(self) -> None:
        while not self._stop.wait(self.heartbeat_period_s):
            if self._send("heartbeat_send", mav.MAV_TYPE_ONBOARD_CONTROLLER,
                          mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE):
                self.stats.heartbeats_tx += 1

    def _rx_loop(self) -> None:
        failing = False
        while not self._stop.is_set():
            tr = self._transport
            if tr is None:
                return
            try:
                data = tr.read(0.1)
            except OSError as exc:  # a broken serial port or socket: count, keep trying
                self.stats.bad_packets += 1
                if not failing:
                    log.warning("MAVLink receive failed: %s (retrying every 0.2 s)", exc)
                failing = True
                self._stop.wait(0.2)
                continue
            if failing:
                log.info("MAVLink receive works again")
                failing = False
            self.stats.foreign_datagrams = tr.foreign_datagrams
            if not data:
                continue
            try:
                msgs = self._parser.parse_buffer(data) or []
            except Exception as exc:  # pymavlink raises assorted errors on hostile bytes
                self.stats.bad_packets += 1
                log.debug("MAVLink garbage: %s", exc)
                continue
            for msg in msgs:
                try:
                    self._handle(msg)
                except (AttributeError, TypeError, ValueError) as exc:
                    self.stats.bad_packets += 1
                    log.warning("MAVLink %s rejected: %s", msg.get_type(), exc)

    def _signature_reject(self) -> None:
        bad = self._parser.bad_signatures
        if bad > self._bad_sig_seen:
            self._bad_sig_seen = bad
            self.stats.bad_signature_rx += 1
            what = "wrongly signed (other key or replayed)"
        else:
            self.stats.unsigned_rx += 1
            what = "unsigned"
        n = self.stats.unsigned_rx + self.stats.bad_signature_rx
        if n <= 10 or n % 100 == 0:
            log.warning("MAVLink signing: %s message ignored (%d unsigned, %d wrongly signed so "
                        "far)", what, self.stats.unsigned_rx, self.stats.bad_signature_rx)

    def _foreign(self, kind: str, src: tuple[int, int]) -> None:
        self.stats.foreign_rx += 1
        n = self.stats.foreign_rx
        if n <= 10 or n % 100 == 0:
            log.warning("MAVLink %s from %d/%d ignored: the autopilot is %d/%d (%d foreign "
                        "messages so far)", kind, src[0], src[1], *(self._pinned or (0, 0)), n)

    def _pin(self, msg: Any) -> bool:
        """Pin the autopilot on its first valid HEARTBEAT; False if ``msg`` is none."""
        if msg.type in (mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER) or \
                msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
            return False  # another ground station or companion, not the autopilot
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        where = ""
        if self._transport is not None:
            where = self._transport.pin_peer()
        with self._cond:
            self._pinned = src
            self._target_system, self._target_component = src
        log.info("autopilot pinned: system %d component %d%s%s", *src,
                 f" at {where}" if where else "", " (signed)" if self.signed else "")
        return True

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            if is_signature_reject(msg):
                self._signature_reject()
            else:
                self.stats.bad_packets += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._pinned is None:
            if kind != "HEARTBEAT" or not self._pin(msg):
                return  # nothing counts before the autopilot's first heartbeat
        elif src != self._pinned:
            self._foreign(kind, src)
            return
        if kind == "HEARTBEAT":
            if msg.type in (mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER) or \
                    msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                return
            with self._cond:
                first = self._hb_mono is None
                self._hb_mono = time.monotonic()
                self._armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self._custom_mode = int(msg.custom_mode)
                self.stats.heartbeats_rx += 1
                self._cond.notify_all()
            if first:
                log.info("autopilot %d/%d up: %s, %s", self._target_system,
                         self._target_component, self.mode,
                         "armed" if self._armed else "disarmed")
                if self.mute_telemetry or self.imu_rate_hz > 0:
                    self.request("streams")
            return
        if kind == "COMMAND_ACK":
            ts = int(getattr(msg, "target_system", 0) or 0)
            tc = int(getattr(msg, "target_component", 0) or 0)
            if (ts and ts != self.source_system) or (tc and tc != self.source_component):
                return  # the answer to another client's command on the same link
            with self._cond:
                self._acks[int(msg.command)] = (int(msg.result), time.monotonic())
                self.stats.acks_rx += 1
                self._cond.notify_all()
            return
        if kind == "EXTENDED_SYS_STATE":
            with self._cond:
                self._landed_state = int(msg.landed_state)
            return
        if kind == "LOCAL_POSITION_NED":
            with self._cond:
                self._local_z_ned = float(msg.z)
            return
        if kind == "ATTITUDE_QUATERNION":
            q = (float(msg.q2), float(msg.q3), float(msg.q4), float(msg.q1))
            n = math.sqrt(sum(c * c for c in q))
            if math.isfinite(n) and abs(n - 1.0) < 0.01:
                xyzw = quat_ned_frd_to_enu_flu(np.array(q) / n)
                self._attitude_xyzw = (float(xyzw[0]), float(xyzw[1]), float(xyzw[2]),
                                       float(xyzw[3]))
            else:
                self._reject_imu(f"ATTITUDE_QUATERNION not a unit quaternion (norm {n})")
            return
        if kind == "HIGHRES_IMU":
            if self.on_imu is not None and self.imu_rate_hz > 0:
                self._imu(msg)
            return
        if kind == "STATUSTEXT":
            log.info("autopilot: %s", getattr(msg, "text", ""))

    def _imu(self, msg: Any) -> None:
        vals = (msg.xgyro, msg.ygyro, msg.zgyro, msg.xacc, msg.yacc, msg.zacc)
        if int(msg.fields_updated) & _HIGHRES_ACC_GYRO != _HIGHRES_ACC_GYRO:
            self._reject_imu(f"HIGHRES_IMU without accelerometer and gyroscope "
                             f"(fields_updated 0x{int(msg.fields_updated):x})")
            return
        # Beyond any MEMS IMU's range (2000 deg/s, 16 g ~ 160 m/s^2, with margin): corrupt.
        if not all(math.isfinite(v) for v in vals) or max(map(abs, vals[:3])) > 50.0 or \
                max(map(abs, vals[3:])) > 500.0:
            self._reject_imu(f"HIGHRES_IMU out of range: {vals}")
            return
        gx, gy, gz, ax, ay, az = (float(v) for v in vals)
        sample = ImuSample(time_s=int(msg.time_usec) * 1e-6,
                           angular_velocity_radps=(gx, -gy, -gz),
                           linear_acceleration_mps2=(ax, -ay, -az),
                           orientation=self._attitude_xyzw)
        self.stats.imu_rx += 1
        assert self.on_imu is not None
        self.on_imu(sample)

    def _reject_imu(self, why: str) -> None:
        self.stats.imu_rejected += 1
        n = self.stats.imu_rejected
        if n <= 10 or n % 100 == 0:
            log.warning("IMU sample dropped (%d so far): %s", n, why)

    # ------------------------------------------------------------------ commands

    def command(self, command: int, *params: float, timeout_s: float | None = None) -> int:
        """Send COMMAND_LONG and wait for its COMMAND_ACK (retrying); return the MAV_RESULT.

        Raises
        ------
        MavlinkError
            No ack within ``retries`` x ``timeout_s``, or no autopilot.
        """
        if not self.connected:
            raise MavlinkError(f"command {command}: no autopilot heartbeat")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        timeout_s = self.ack_timeout_s if timeout_s is None else timeout_s
        last = None
        for attempt in range(self.retries):
            sent = time.monotonic()
            self._send("command_long_send", self._target_system, self._target_component,
                       command, attempt, *p)
            deadline = sent + timeout_s
            with self._cond:
                while True:
                    ack = self._acks.get(command)
                    if ack is not None and ack[1] >= sent:
                        result = ack[0]
                        if result == mav.MAV_RESULT_IN_PROGRESS:
                            last = result
                            deadline = max(deadline, time.monotonic() + timeout_s)
                        elif result == mav.MAV_RESULT_TEMPORARILY_REJECTED:
                            last = result
                            # e.g. OFFBOARD before the stream counts: give it a moment.
                            self._cond.wait(TEMP_REJECT_BACKOFF_S)
                            break
                        else:
                            return result
                    left = deadline - time.monotonic()
                    if left <= 0 or self._stop.is_set():
                        break
                    self._cond.wait(min(left, 0.05))
            if self._stop.is_set():
                break
            log.debug("command %d: attempt %d got %s", command, attempt + 1,
                      "no ack" if last is None else _ACK_NAMES.get(last, last))
        if last is not None:
            return last
        raise MavlinkError(f"command {command}: no COMMAND_ACK after {self.retries} tries of "
                           f"{timeout_s:.1f} s")

    def _expect(self, what: str, command: int, *params: float) -> None:
        result = self.command(command, *params)
        if result != mav.MAV_RESULT_ACCEPTED:
            raise MavlinkError(f"{what} {_ACK_NAMES.get(result, str(result))} "
                               f"(COMMAND_ACK {result})")

    def _wait_heartbeat_state(self, what: str, pred: Any, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    raise MavlinkError(f"{what}: HEARTBEAT did not confirm within "
                                       f"{timeout_s:.1f} s (mode {self.mode}, "
                                       f"{'armed' if self._armed else 'disarmed'})")
                self._cond.wait(min(left, 0.05))

    def set_mode(self, what: str, custom_main: int, custom_sub: int = 0) -> None:
        """MAV_CMD_DO_SET_MODE with a custom mode (PX4: main/sub mode; ArduPilot: mode number)."""
        self._expect(f"mode {what}", mav.MAV_CMD_DO_SET_MODE,
                     mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_main, custom_sub)

    def arm(self, arm: bool = True) -> None:
        """Arm (or disarm) with the ack checked and the HEARTBEAT confirming."""
        self._expect("arm" if arm else "disarm", mav.MAV_CMD_COMPONENT_ARM_DISARM,
                     1.0 if arm else 0.0)
        self._wait_heartbeat_state("arm" if arm else "disarm", lambda: self._armed == arm,
                                   self.ack_timeout_s * 2)

    def engage(self, takeoff_altitude_m: float = 1.5) -> None:
        """Blocking: switch to OFFBOARD/GUIDED and arm (ArduPilot: and take off)."""
        if self.autopilot == "px4":
            self.set_mode("OFFBOARD", PX4_OFFBOARD)
            self._wait_heartbeat_state("OFFBOARD", self._in_offboard, self.ack_timeout_s * 2)
            self.arm(True)
        else:
            self.set_mode("GUIDED", APM_GUIDED)
            self._wait_heartbeat_state("GUIDED", self._in_offboard, self.ack_timeout_s * 2)
            self.arm(True)
            with self._cond:
                self._takeoff_target_z_ned = -abs(takeoff_altitude_m)
                self._hold_setpoints_until = time.monotonic() + 20.0
            self._expect("take-off", mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0,
                         takeoff_altitude_m)

    def land(self) -> None:
        """Blocking: command the autopilot's own landing."""
        if self.autopilot == "ardupilot":
            self.set_mode("LAND", APM_LAND)
            return
        try:
            self._expect("land", mav.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan,
                         math.nan)
        except MavlinkError as exc:
            log.warning("NAV_LAND refused (%s): switching to AUTO.LAND", exc)
            self.set_mode("AUTO.LAND", PX4_AUTO, PX4_AUTO_LAND)

    def set_streams(self) -> None:
        """Ask the autopilot to stop streams the onboard never reads, and for the IMU streams
        at ``imu_rate_hz`` when asked for, on this link only.

        PX4 applies MAV_CMD_SET_MESSAGE_INTERVAL to the link it arrives on, so a GCS or MAVSDK
        on another link is unaffected; on a slow board this is most of the rx CPU.  A refusal
        to mute is harmless (logged); a refusal of the IMU rate is a warning (SLAM then gets
        the autopilot's default rate, or none).
        """
        want_imu = self.imu_rate_hz > 0
        plan: list[tuple[int, float]] = []
        if self.mute_telemetry:
            plan += [(m, -1.0) for m in MUTED_STREAMS if not (want_imu and m in IMU_STREAMS)]
        if want_imu:
            plan += [(m, 1e6 / self.imu_rate_hz) for m in IMU_STREAMS]
        for msg_id, interval_us in plan:
            try:
                result = self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us,
                                      timeout_s=min(self.ack_timeout_s, 0.5))
            except MavlinkError as exc:
                (log.warning if interval_us > 0 else log.info)(
                    "cannot set the interval of message %d: %s", msg_id, exc)
                return
            if result != mav.MAV_RESULT_ACCEPTED:
                (log.warning if interval_us > 0 else log.info)(
                    "autopilot refused interval %.0f us for message %d (%s)", interval_us,
                    msg_id, _ACK_NAMES.get(result, result))

    # ------------------------------------------------------------------ async requests

    def request(self, action: str, **kw: Any) -> None:
        """Queue ``engage``, ``land`` or ``disarm`` for the action thread (non-blocking)."""
        with self._cond:
            if action == "engage":
                self._engage_error = None
            elif action == "land":
                self._land_error = None
        try:
            self._actions.put_nowait((action, kw))
        except queue.Full:
            log.error("MAVLink action queue full: %s dropped", action)
            with self._cond:
                if action == "engage":
                    self._engage_error = "action queue full"
                elif action == "land":
                    self._land_error = "action queue full"

    def _action_loop(self) -> None:
        while not self._stop.is_set():
            try:
                action, kw = self._actions.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                if action == "engage":
                    self.engage(**kw)
                elif action == "land":
                    self.land()
                elif action == "disarm":
                    self.arm(False)
                elif action == "streams":
                    self.set_streams()
                log.info("%s done (mode %s, %s)", action, self.mode,
                         "armed" if self._armed else "disarmed")
            except MavlinkError as exc:
                log.warning("%s failed: %s", action, exc)
                with self._cond:
                    if action == "engage":
                        self._engage_error = str(exc)
                    elif action == "land":
                        self._land_error = str(exc)
