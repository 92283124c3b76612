"""Onboard against the world's simulated PX4-like vehicle: a real mission, commanded only by
onboard, over real MAVLink UDP and a real Zenoh session on loopback.

The simulated vehicle is stepped at real time in a thread (100 Hz), its true pose published on
``pose/truth`` and the sim clock on ``clock``; the onboard service runs through
:func:`common.runtime.run_service` with the ``sim`` profile (Zenoh and MAVLink endpoints
overridden to free loopback ports).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from common.bus import Bus
from common.config import ZenohConfig
from common.messages import Clock, ExploreStatus, MissionCmd, OnboardState, Path, Pose
from common.runtime import run_service

world = pytest.importorskip("services.vehicle.api")
from services.vehicle.params import MavlinkLinkParams, VehicleParams  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SQUARE = np.array([[0.0, 0.0, 1.5], [2.0, 0.0, 1.5], [2.0, 2.0, 1.5], [0.0, 2.0, 1.5],
                   [0.0, 0.0, 1.5]])


def wait_for(pred, timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


class SimWorld:
    """SimVehicle stepped at real time, pose and clock on Zenoh, the autopilot instrumented."""

    def __init__(self, bus: Bus, mavlink_port: int, require_external_pose: bool = False) -> None:
        vp = VehicleParams()
        vp.autopilot.require_external_pose = require_external_pose
        vp.mavlink.links = [MavlinkLinkParams(bind_host="127.0.0.1", bind_port=0,
                                              remote_port=mavlink_port, name="onboard")]
        # HIL case starts turned (0.7 rad) so the attitude conversion is checked off-axis.
        start_yaw = 0.7 if require_external_pose else 0.0
        self.sim = world.SimVehicle(vp, (0.0, 0.0, 0.0), start_yaw, mavlink=True)
        self.bus = bus
        self.pose_on = True
        #: The session clock's time last published (sim seconds).
        self.now_s = 0.0
        self.truth: list[tuple[float, np.ndarray, str]] = []
        self.setpoints: list[tuple[float, np.ndarray]] = []
        self.lands: list[float] = []
        ap = self.sim.autopilot
        orig_sp, orig_land = ap.offboard_setpoint, ap.land

        # Record what the autopilot receives, at the moment it receives it; then carry on.
        def rec_sp(sp: Any, t_s: float) -> bool:
            self.setpoints.append((time.monotonic(), np.array(sp.velocity_mps, dtype=float)))
            return orig_sp(sp, t_s)

        def rec_land(t_s: float) -> Any:
            self.lands.append(time.monotonic())
            return orig_land(t_s)

        ap.offboard_setpoint = rec_sp
        ap.land = rec_land
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        dt = 0.01
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            t_sim = k * dt
            self.sim.step(dt, t_sim)
            k += 1
            st = self.sim.state
            if k % 2 == 0:
                now = time.monotonic()
                self.truth.append((now, st.position.copy(), str(st.mode)))
                self.now_s = t_sim + dt
                self.bus.publish("clock", Clock(stamp=t_sim + dt, wall_time=time.time()))
                if self.pose_on:
                    self.bus.publish("pose/truth", Pose(
                        stamp=t_sim + dt, position=tuple(st.position),
                        orientation=tuple(st.orientation_xyzw),
                        velocity_mps=tuple(st.velocity_mps), source="truth"))
            delay = t0 + k * dt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=5)
        self.sim.close()


@pytest.fixture
def mission(request, zenoh_endpoint, udp_port) -> Iterator[Any]:
    hil = getattr(request, "param", False)
    ground = Bus(ZenohConfig(mode="peer", listen=[zenoh_endpoint])).open()
    states: list[OnboardState] = []
    ground.subscribe("onboard/state", states.append, OnboardState)
    simw = SimWorld(ground, udp_port, require_external_pose=hil)
    sets = [f"services.onboard.params.connection=udpin:127.0.0.1:{udp_port}",
            # The vehicle defaults (the sim profile relaxes them for faster-than-real-time).
            "services.onboard.params.pose_hold_timeout_s=0.4",
            "services.onboard.params.pose_land_timeout_s=2.0"]
    if hil:
        sets.append("services.onboard.params.forward_pose=true")
    stop = threading.Event()
    errors: list[BaseException] = []

    def onboard() -> None:
        from services.onboard.service import run

        try:
            run_service("onboard", run, profile="sim", mode="peer", connect=[zenoh_endpoint],
                        sets=sets, stop=stop)
        except BaseException as exc:
            errors.append(exc)

    th = threading.Thread(target=onboard, daemon=True)
    th.start()
    try:
        assert wait_for(lambda: bool(states), 15.0), f"onboard never published: {errors}"
        yield ground, simw, states
    finally:
        stop.set()
        th.join(timeout=15)
        simw.close()
        ground.close()
        assert not errors, errors


def _publisher(ground: Bus, path: np.ndarray, done: bool, stop: threading.Event,
               simw: SimWorld) -> None:
    k = 0
    while not stop.wait(0.5):  # the local planner republishes path/local at 2 Hz
        # Stamped on the session clock, as the planners do: the onboard drops stale paths.
        ground.publish("path/local", Path(stamp=simw.now_s, waypoints=path, source="local",
                                          goal_id=1, seq=k))
        if done:
            ground.publish("explore/status", ExploreStatus(stamp=0.0, coverage=1.0,
                                                           candidates=0, done=True, goal_id=1,
                                                           state="done"))
        k += 1


def _start(ground: Bus, states: list[OnboardState]) -> None:
    assert wait_for(lambda: states[-1].mode not in ("", "no autopilot"), 10.0), states[-1]
    time.sleep(0.6)  # a path/local has arrived
    ground.publish("mission/cmd", MissionCmd(stamp=0.0, command="start", origin="test"))


def _transitions(states: list[OnboardState]) -> list[str]:
    out: list[str] = []
    for s in states:
        if not out or out[-1] != s.state:
            out.append(s.state)
    return out


def test_square_mission_against_simvehicle(mission) -> None:
    ground, simw, states = mission
    stop = threading.Event()
    pub = threading.Thread(target=_publisher, args=(ground, SQUARE, True, stop, simw), daemon=True)
    pub.start()
    try:
        _start(ground, states)
        ok = wait_for(lambda: bool(states) and states[-1].state == "LANDED", 60.0)
        assert ok, f"not LANDED: {_transitions(states)}; last reason {states[-1].reason}"
        assert wait_for(lambda: not simw.sim.state.armed, 6.0)  # PX4 disarms after landing
    finally:
        stop.set()
        pub.join(timeout=2)
    seq = _transitions(states)
    for a, b in (("ARMING", "TAKEOFF"), ("TAKEOFF", "HOVER"), ("HOVER", "FLIGHT"),
                 ("FLIGHT", "HOVER"), ("HOVER", "LANDING"), ("LANDING", "LANDED")):
        assert any(seq[i] == a and seq[i + 1] == b for i in range(len(seq) - 1)), (a, b, seq)
    assert "FAILSAFE_HOLD" not in seq and "FAILSAFE_LAND" not in seq, seq
    landing = next(s for s in states if s.state == "LANDING")
    assert "mission done" in landing.reason
    # truth: reached 1.5 m, passed within 0.2 m of every waypoint, ended on the ground
    z = np.array([p[2] for _, p, _ in simw.truth])
    assert abs(z.max() - 1.5) < 0.15, z.max()
    pos = np.array([p for _, p, _ in simw.truth])
    d = np.linalg.norm(pos[:, None, :] - SQUARE[None, :, :], axis=2).min(axis=0)
    print("closest approach per waypoint (m):", np.round(d, 3))
    assert (d <= 0.2).all(), d
    assert simw.sim.state.landed and pos[-1][2] < 0.05
    # every command came from onboard: setpoints and the land request reached the autopilot
    assert len(simw.setpoints) > 200 and simw.lands


def test_pose_loss_in_flight_measured_at_the_autopilot(mission) -> None:
    ground, simw, states = mission
    stop = threading.Event()
    far = np.array([[6.0, 0.0, 1.5]])
    pub = threading.Thread(target=_publisher, args=(ground, far, False, stop, simw), daemon=True)
    pub.start()
    try:
        _start(ground, states)
        assert wait_for(lambda: bool(states) and states[-1].state == "FLIGHT", 30.0), \
            _transitions(states)
        time.sleep(1.5)  # cruising
        simw.pose_on = False
        t_stop = time.monotonic()
        assert wait_for(lambda: bool(simw.lands), 5.0), _transitions(states)
        time.sleep(0.2)
    finally:
        stop.set()
        pub.join(timeout=2)
    after = [(t, v) for t, v in simw.setpoints if t >= t_stop]
    moving = [v for t, v in simw.setpoints if t_stop - 0.3 < t < t_stop]
    assert moving and max(np.linalg.norm(v) for v in moving) > 0.3  # it was flying
    t_zero = next(t for t, v in after if np.allclose(v[:2], 0.0) and abs(v[2]) < 1e-9)
    t_land = simw.lands[0]
    print(f"setpoint zero after {t_zero - t_stop:.3f} s, land after {t_land - t_stop:.3f} s")
    assert t_zero - t_stop <= 0.5, t_zero - t_stop
    assert t_land - t_stop <= 2.5, t_land - t_stop
    hold = next(s for s in states if s.state == "FAILSAFE_HOLD")
    assert "pose stale" in hold.reason
    land = next(s for s in states if s.state == "FAILSAFE_LAND")
    assert "pose lost" in land.reason


@pytest.mark.parametrize("mission", [True], indirect=True)
def test_vision_forwarding_feeds_the_autopilot(mission) -> None:
    """HIL: the autopilot refuses to arm without an external pose; onboard forwards it."""
    ground, simw, states = mission
    assert wait_for(lambda: simw.sim.vision_pose is not None, 10.0), "no vision pose received"
    vp = simw.sim.vision_pose
    truth = simw.sim.state
    # ENU -> NED in onboard, NED -> ENU in the world's autopilot: the round trip is exact
    assert np.allclose(vp.position, truth.position, atol=0.02)
    dq = abs(float(np.dot(vp.orientation_xyzw, truth.orientation_xyzw)))
    assert dq > 0.9999
    stop = threading.Event()
    pub = threading.Thread(target=_publisher, args=(ground, np.array([[0.5, 0.0, 1.5]]), False,
                                                    stop, simw), daemon=True)
    pub.start()
    try:
        _start(ground, states)
        assert wait_for(lambda: any(s.state == "TAKEOFF" for s in states), 15.0), \
            _transitions(states)
    finally:
        stop.set()
        pub.join(timeout=2)
    assert simw.sim.state.armed
