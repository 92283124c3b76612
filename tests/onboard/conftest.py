"""A test-side PX4-like MAVLink peer on real UDP, for the onboard adapter and service tests.

It is deliberately small: HEARTBEAT with PX4 custom modes, COMMAND_ACK for set-mode / arm /
land, OFFBOARD refused unless setpoints streamed during the last second (the PX4 rule),
EXTENDED_SYS_STATE, LOCAL_POSITION_NED, and a kinematic body that follows velocity setpoints in
OFFBOARD and descends in AUTO.LAND.  With ``flavour="ardupilot"`` it speaks ArduCopter's modes
instead (GUIDED 4, LAND 9, MAV_CMD_NAV_TAKEOFF climbs in GUIDED).  Every message it receives is
recorded with its arrival time.  With ``signing_key`` it signs and verifies with pymavlink's own
``setup_signing`` (the third-party end of the onboard's signing).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

mav = mavutil.mavlink


@dataclass
class Received:
    t: float
    kind: str
    msg: Any


@dataclass
class Px4Peer:
    """A fake PX4 autopilot that sends to ``udpout:127.0.0.1:<port>``."""

    port: int
    deny_arm: bool = False
    answer_commands: bool = True
    heartbeat: bool = True
    rate_hz: float = 100.0
    flavour: str = "px4"
    log: list[Received] = field(default_factory=list)
    position_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_ned: float = 0.0
    armed: bool = False
    main_mode: int = 3  # POSCTL (ArduPilot flavour: the copter mode number)
    sub_mode: int = 0
    takeoff_target_z_ned: float | None = None
    signing_key: bytes | None = None
    z_log: list[tuple[float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}",
                                               source_system=1, source_component=1)
        if self.signing_key is not None:
            self.conn.setup_signing(self.signing_key, sign_outgoing=True)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sp_times: list[float] = []
        self._sp_vel = np.zeros(3)
        self._sp_yaw_rate = 0.0
        self._thread = threading.Thread(target=self._run, daemon=True)

    # -------------------------------------------------------------- lifecycle

    def start(self) -> Px4Peer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)
        self.conn.close()

    # -------------------------------------------------------------- queries

    def received(self, kind: str) -> list[Received]:
        with self._lock:
            return [r for r in self.log if r.kind == kind]

    @property
    def landed(self) -> bool:
        return self.position_ned[2] >= -0.01

    @property
    def position_enu(self) -> np.ndarray:
        p = self.position_ned
        return np.array([p[1], p[0], -p[2]])

    @property
    def velocity_enu(self) -> np.ndarray:
        v = self.velocity_ned
        return np.array([v[1], v[0], -v[2]])

    @property
    def yaw_enu(self) -> float:
        return math.pi / 2 - self.yaw_ned

    # -------------------------------------------------------------- loop

    def _run(self) -> None:
        dt = 1.0 / self.rate_hz
        next_hb = 0.0
        next_ext = 0.0
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            while True:
                m = self.conn.recv_match(blocking=False)
                if m is None:
                    break
                self._on(m, time.monotonic())
            self._integrate(now - last)
            last = now
            self.z_log.append((now, float(self.position_ned[2])))
            if self.heartbeat and now >= next_hb:
                next_hb = now + 0.5
                base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                    mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                if self.flavour == "ardupilot":
                    custom, ap_type = self.main_mode, mav.MAV_AUTOPILOT_ARDUPILOTMEGA
                else:
                    custom = (self.sub_mode << 24) | (self.main_mode << 16)
                    ap_type = mav.MAV_AUTOPILOT_PX4
                self.conn.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, ap_type, base, custom,
                                             mav.MAV_STATE_ACTIVE)
            if self.heartbeat and now >= next_ext:
                next_ext = now + 0.2
                state = mav.MAV_LANDED_STATE_ON_GROUND if self.landed else \
                    mav.MAV_LANDED_STATE_IN_AIR
                self.conn.mav.extended_sys_state_send(0, state)
                p, v = self.position_ned, self.velocity_ned
                self.conn.mav.local_position_ned_send(0, p[0], p[1], p[2], v[0], v[1], v[2])
            self._stop.wait(dt)

    def _integrate(self, dt: float) -> None:
        with self._lock:
            if not self.armed:
                self.velocity_ned[:] = 0
                return
            if self.flavour == "ardupilot":
                target = self._ardupilot_target()
            elif self.main_mode == 6:
                recent = self._sp_times and time.monotonic() - self._sp_times[-1] < 1.0
                target = self._sp_vel if recent else np.zeros(3)
                if recent:
                    self.yaw_ned += self._sp_yaw_rate * dt
            elif self.main_mode == 4 and self.sub_mode == 6:
                target = np.array([0.0, 0.0, 0.7])
            else:
                target = np.zeros(3)
            self.velocity_ned += (target - self.velocity_ned) * min(1.0, dt / 0.15)
            self.position_ned += self.velocity_ned * dt
            if self.position_ned[2] > 0:
                self.position_ned[2] = 0.0
                self.velocity_ned[:] = 0.0
                if (self.main_mode, self.sub_mode) == (4, 6) or (
                        self.flavour == "ardupilot" and self.main_mode == 9):
                    self.armed = False

    def _ardupilot_target(self) -> np.ndarray:
        if self.main_mode == 9:  # LAND
            return np.array([0.0, 0.0, 0.7])
        if self.main_mode != 4:
            return np.zeros(3)
        if self.takeoff_target_z_ned is not None:
            err = self.takeoff_target_z_ned - self.position_ned[2]
            if abs(err) < 0.05:
                self.takeoff_target_z_ned = None
            return np.array([0.0, 0.0, max(-1.0, min(1.0, 1.5 * err))])
        recent = self._sp_times and time.monotonic() - self._sp_times[-1] < 1.0
        return self._sp_vel if recent else np.zeros(3)

    def _on_ardupilot(self, m: Any) -> int:
        if m.command == mav.MAV_CMD_DO_SET_MODE:
            self.main_mode = int(m.param2)
        elif m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 == 1.0 and self.main_mode != 4:
                return mav.MAV_RESULT_DENIED
            self.armed = m.param1 == 1.0
        elif m.command == mav.MAV_CMD_NAV_TAKEOFF:
            if not self.armed or self.main_mode != 4:
                return mav.MAV_RESULT_FAILED
            self.takeoff_target_z_ned = -float(m.param7)
        else:
            return mav.MAV_RESULT_UNSUPPORTED
        return mav.MAV_RESULT_ACCEPTED

    def _on(self, m: Any, t: float) -> None:
        kind = m.get_type()
        with self._lock:
            self.log.append(Received(t, kind, m))
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                self._sp_times.append(t)
                self._sp_times = self._sp_times[-200:]
                self._sp_vel = np.array([m.vx, m.vy, m.vz])
                self._sp_yaw_rate = m.yaw_rate
                return
        if kind != "COMMAND_LONG" or not self.answer_commands:
            return
        result = mav.MAV_RESULT_ACCEPTED
        with self._lock:
            if self.flavour == "ardupilot":
                result = self._on_ardupilot(m)
            elif m.command == mav.MAV_CMD_DO_SET_MODE:
                main, sub = int(m.param2), int(m.param3)
                if main == 6:
                    window = [s for s in self._sp_times if t - s <= 1.0]
                    if len(window) < 2:
                        result = mav.MAV_RESULT_DENIED
                if result == mav.MAV_RESULT_ACCEPTED:
                    self.main_mode, self.sub_mode = main, sub
            elif m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                if m.param1 == 1.0 and self.deny_arm:
                    result = mav.MAV_RESULT_DENIED
                else:
                    self.armed = m.param1 == 1.0
            elif m.command == mav.MAV_CMD_NAV_LAND:
                self.main_mode, self.sub_mode = 4, 6
            else:
                result = mav.MAV_RESULT_UNSUPPORTED
        self.conn.mav.command_ack_send(m.command, result)


@pytest.fixture
def px4_peer() -> Iterator[Any]:
    """Factory ``px4_peer(port, **options)``; every peer is stopped at teardown."""
    peers: list[Px4Peer] = []

    def make(port: int, **kw: Any) -> Px4Peer:
        p = Px4Peer(port, **kw).start()
        peers.append(p)
        return p

    yield make
    for p in peers:
        p.stop()
