"""The flight controller's IMU on ``imu``: HIGHRES_IMU and ATTITUDE_QUATERNION over real
MAVLink UDP, converted out of NED/FRD and stamped on the session clock.

Two peers: pymavlink's own encoder (a third party, so the FRD -> FLU and NED -> ENU conversions
are checked against the MAVLink common dialect's field layout, not against our vehicle), and
flexhil's simulated PX4-like vehicle (the path of the hil-slam profile, through the onboard
service and a real Zenoh session).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from common.bus import Bus
from common.config import ZenohConfig
from common.geometry import yaw_of
from common.messages import Imu, OnboardState
from common.runtime import run_service
from services.onboard.mavlink_link import IMU_STREAMS, ImuSample, MavlinkLink

pytestmark = pytest.mark.integration


def wait_for(pred, timeout_s: float, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


def test_highres_imu_from_a_pymavlink_peer_in_flu_and_enu(udp_port, px4_peer) -> None:
    got: list[ImuSample] = []
    link = MavlinkLink(f"udpin:127.0.0.1:{udp_port}", heartbeat_rate_hz=5.0, ack_timeout_s=0.5,
                       retries=2, imu_rate_hz=200.0, on_imu=got.append).open()
    peer = px4_peer(udp_port)
    try:
        assert link.wait_heartbeat(5.0)
        # Asked for both IMU streams at 200 Hz (5000 us), never muted them.
        def intervals() -> dict[int, float]:
            return {int(r.msg.param1): float(r.msg.param2) for r in peer.received("COMMAND_LONG")
                    if int(r.msg.command) == mav.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert wait_for(lambda: all(m in intervals() for m in IMU_STREAMS), 3.0), intervals()
        assert {m: intervals()[m] for m in IMU_STREAMS} == {m: 5000.0 for m in IMU_STREAMS}
        assert intervals().get(mav.MAVLINK_MSG_ID_ALTITUDE) == -1.0  # the rest stays muted
        # Facing north, level (NED identity: w=1) is ENU yaw +90 deg.
        peer.conn.mav.attitude_quaternion_send(1000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        time.sleep(0.1)
        # FRD body rates and specific force: at rest an accelerometer reads -g on FRD z.
        peer.conn.mav.highres_imu_send(1_234_567, 1.0, 2.0, -9.81, 0.1, 0.2, 0.3,
                                       0.2, 0.0, 0.4, 1013.0, 0.0, 10.0, 25.0, 0x1FFF)
        # Refused: no gyro/accel bits; a NaN; far beyond any MEMS range.
        peer.conn.mav.highres_imu_send(1_240_000, 1.0, 2.0, -9.81, 0.1, 0.2, 0.3,
                                       0.2, 0.0, 0.4, 1013.0, 0.0, 10.0, 25.0, 0x1C0)
        peer.conn.mav.highres_imu_send(1_250_000, math.nan, 2.0, -9.81, 0.1, 0.2, 0.3,
                                       0.2, 0.0, 0.4, 1013.0, 0.0, 10.0, 25.0, 0x1FFF)
        peer.conn.mav.highres_imu_send(1_260_000, 1.0, 2.0, -9.81, 0.1, 0.2, 900.0,
                                       0.2, 0.0, 0.4, 1013.0, 0.0, 10.0, 25.0, 0x1FFF)
        assert wait_for(lambda: link.stats.imu_rejected >= 3, 2.0), link.stats
    finally:
        link.close()
    assert len(got) == 1 and link.stats.imu_rx == 1, (got, link.stats)
    s = got[0]
    assert s.time_s == pytest.approx(1.234567)
    assert s.angular_velocity_radps == pytest.approx((0.1, -0.2, -0.3), abs=1e-6)
    assert s.linear_acceleration_mps2 == pytest.approx((1.0, -2.0, 9.81), abs=1e-5)
    assert s.orientation is not None
    assert yaw_of(s.orientation) == pytest.approx(math.pi / 2, abs=1e-6)


def test_imu_streams_are_muted_when_not_wanted(udp_port, px4_peer) -> None:
    got: list[ImuSample] = []
    link = MavlinkLink(f"udpin:127.0.0.1:{udp_port}", heartbeat_rate_hz=5.0, ack_timeout_s=0.5,
                       retries=2, on_imu=got.append).open()
    peer = px4_peer(udp_port)
    try:
        assert link.wait_heartbeat(5.0)
        assert wait_for(lambda: len([r for r in peer.received("COMMAND_LONG")
                                     if int(r.msg.param1) in IMU_STREAMS]) >= 2, 3.0)
        req = {int(r.msg.param1): float(r.msg.param2) for r in peer.received("COMMAND_LONG")
               if int(r.msg.command) == mav.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert all(req[m] == -1.0 for m in IMU_STREAMS), req
        peer.conn.mav.highres_imu_send(1_000, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 1013.0, 0, 0, 25,
                                       0x1FFF)
        time.sleep(0.3)
    finally:
        link.close()
    assert got == []  # without an IMU rate the samples are not handed on


class _SteppedVehicle:
    """flexhil's simulated PX4-like vehicle on the ground, stepped at 400 Hz real time."""

    def __init__(self, mavlink_port: int, start_yaw_rad: float) -> None:
        from services.vehicle.api import SimVehicle
        from services.vehicle.params import MavlinkLinkParams, VehicleParams

        vp = VehicleParams()
        vp.mavlink.links = [MavlinkLinkParams(bind_host="127.0.0.1", bind_port=0,
                                              remote_port=mavlink_port, name="onboard")]
        self.sim = SimVehicle(vp, (0.0, 0.0, 0.0), start_yaw_rad, mavlink=True)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        dt, t0, k = 0.0025, time.monotonic(), 0
        while not self._stop.is_set():
            self.sim.step(dt, k * dt)
            k += 1
            delay = t0 + k * dt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=5)
        self.sim.close()


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_onboard_publishes_the_simulated_autopilots_imu(zenoh_endpoint, udp_port) -> None:
    vehicle = _SteppedVehicle(udp_port, start_yaw_rad=0.7)
    ground = Bus(ZenohConfig(mode="peer", listen=[zenoh_endpoint])).open()
    imu: list[tuple[float, Imu]] = []
    states: list[OnboardState] = []
    ground.subscribe("imu", lambda m: imu.append((time.time(), m)), Imu)
    ground.subscribe("onboard/state", states.append, OnboardState)
    stop = threading.Event()
    errors: list[BaseException] = []
    # The hil profile (wall clock) with only the onboard running; signing is tested elsewhere.
    sets = [f"services.onboard.params.connection=udpin:127.0.0.1:{udp_port}",
            "services.onboard.params.publish_imu=true", "mavlink_signing.enabled=false"]

    def body() -> None:
        from services.onboard.service import run

        try:
            run_service("onboard", run, profile="hil", mode="peer", connect=[zenoh_endpoint],
                        sets=sets, stop=stop)
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    try:
        assert wait_for(lambda: len(imu) >= 300 or bool(errors), 40.0), (len(imu), errors)
    finally:
        stop.set()
        th.join(timeout=15)
        vehicle.close()
        ground.close()
    assert not errors, errors
    samples = [m for _, m in imu]
    stamps = np.array([m.stamp for m in samples])
    # Stamped on the session (wall) clock, near their arrival, in order, at the asked rate in
    # the autopilot's own time (the vehicle's steps are 2.5 ms: 200 Hz is every second step).
    assert np.all(np.diff(stamps) > 0)
    assert np.median(np.diff(stamps)) == pytest.approx(0.005, abs=2e-4)
    lag = np.array([t for t, _ in imu]) - stamps
    assert np.all(lag > -0.05) and np.median(lag) < 0.5, (lag.min(), np.median(lag))
    # On the ground, at rest: +g on FLU z, no rotation, the start heading.
    last: Any = samples[-1]
    assert last.frame == "body"
    assert last.linear_acceleration_mps2 == pytest.approx((0.0, 0.0, 9.81), abs=0.05)
    assert last.angular_velocity_radps == pytest.approx((0.0, 0.0, 0.0), abs=1e-3)
    assert last.orientation is not None
    assert yaw_of(last.orientation) == pytest.approx(0.7, abs=1e-3)
