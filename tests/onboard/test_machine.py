"""Unit tests of the pure onboard state machine: every transition and every failsafe."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from services.onboard.core.machine import (
    AutopilotIn,
    CommandIn,
    Commands,
    Inputs,
    MachineConfig,
    MachineState,
    PathIn,
    Phase,
    PoseIn,
    resume_index,
    step,
)

DT = 0.02
SQUARE = np.array([[0, 0, 1.5], [2, 0, 1.5], [2, 2, 1.5], [0, 2, 1.5], [0, 0, 1.5]], float)


class Rig:
    """A kinematic vehicle (first-order velocity response) and a cooperative autopilot."""

    def __init__(self, cfg: MachineConfig | None = None, tau_s: float = 0.15) -> None:
        self.cfg = cfg or MachineConfig()
        self.state = MachineState()
        self.t = 100.0
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.yaw = 0.0
        self.tau = tau_s
        self.ap = AutopilotIn(connected=True, landed=True)
        self.pose_on = True
        self.pose_t = self.t
        self.last_ground = self.t
        self.keepalive = True  # as if the planner republished path/local every tick
        self.path_keepalive = True  # ... and path/local itself (False: other traffic only)
        self.last_path = self.t
        self.explore_done = False
        self.explore_goal: int | None = None
        self.log: list[tuple[float, Commands]] = []
        self.in_land_mode = False
        self.engage_ok = True
        self.min_dist: dict[int, float] = {}

    def pose(self) -> PoseIn | None:
        return PoseIn(self.pos.copy(), self.yaw, self.pose_t, self.vel.copy())

    def tick(self, commands: tuple[str, ...] = (), path: PathIn | None = None,
             collision: str | None = None, altitude_m: float | None = None) -> Commands:
        if self.pose_on:
            self.pose_t = self.t
        if commands or path is not None or self.keepalive:
            self.last_ground = self.t
        if path is not None or (self.keepalive and self.path_keepalive):
            self.last_path = self.t
        inp = Inputs(
            pose=self.pose(), path=path,
            commands=tuple(CommandIn(c, altitude_m) for c in commands),
            last_ground_s=self.last_ground, last_path_s=self.last_path, collision=collision,
            explore_done=self.explore_done, explore_goal_id=self.explore_goal,
            autopilot=self.ap,
        )
        self.state, cmds = step(self.state, inp, self.t, self.cfg)
        self.log.append((self.t, cmds))
        self.apply(cmds)
        self.t += DT
        return cmds

    def apply(self, cmds: Commands) -> None:
        ap = self.ap
        if cmds.engage and ap.connected:
            ap = replace(ap, armed=self.engage_ok, offboard=self.engage_ok, mode="OFFBOARD",
                         engage_error=None if self.engage_ok else "COMMAND_ACK denied")
        if cmds.land and ap.connected:
            ap = replace(ap, offboard=False, mode="LAND")
            self.in_land_mode = True
        if cmds.disarm:
            ap = replace(ap, armed=False)
        v_cmd = np.zeros(3)
        if self.in_land_mode:
            v_cmd = np.array([0.0, 0.0, -0.5])
        elif cmds.setpoint is not None and ap.offboard:
            v_cmd = cmds.setpoint.velocity_mps
            self.yaw += cmds.setpoint.yaw_rate_radps * DT
        if ap.armed:
            self.vel += (v_cmd - self.vel) * (DT / self.tau)
            self.pos += self.vel * DT
        if self.pos[2] <= 0.0:
            self.pos[2] = 0.0
            self.vel[:] = 0.0
            if self.in_land_mode and ap.armed:
                ap = replace(ap, armed=False, landed=True, mode="LAND")
        elif self.pos[2] > 0.05:
            ap = replace(ap, landed=False)
        self.ap = ap
        wps = self.state.waypoints_m
        if wps is not None and self.state.phase is Phase.FLIGHT:
            for i, w in enumerate(wps):
                d = float(np.linalg.norm(w - self.pos))
                self.min_dist[i] = min(self.min_dist.get(i, 1e9), d)

    def run_until(self, phase: Phase, max_s: float, **kw: object) -> None:
        n = int(max_s / DT)
        for _ in range(n):
            self.tick(**kw)  # type: ignore[arg-type]
            if self.state.phase is phase:
                return
        raise AssertionError(f"not {phase} after {max_s} s: {self.state.phase} "
                             f"({self.state.reason})")

    def run_for(self, seconds: float, **kw: object) -> None:
        for _ in range(int(seconds / DT)):
            self.tick(**kw)  # type: ignore[arg-type]

    def airborne_hover(self) -> None:
        self.tick(commands=("takeoff",))
        assert self.state.phase is Phase.ARMING
        self.run_until(Phase.HOVER, 15.0)

    def transitions(self) -> list[tuple[Phase, Phase, str]]:
        return [(t.previous, t.phase, t.reason) for _, c in self.log for t in c.transitions]


# ----------------------------------------------------------------------------- nominal


def test_full_mission_square_and_land() -> None:
    rig = Rig()
    assert rig.state.phase is Phase.DISARMED
    c = rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.ARMING and c.transition is not None
    assert c.setpoint is not None and c.setpoint.is_zero and not c.engage
    rig.run_for(rig.cfg.offboard_prestream_s + 0.1)
    engages = [t for t, cc in rig.log if cc.engage]
    assert len(engages) == 1
    # setpoints were streamed before the engage request (PX4 rule)
    first_engage = engages[0]
    assert sum(1 for t, cc in rig.log if t < first_engage and cc.setpoint is not None) >= 20
    rig.run_until(Phase.HOVER, 15.0)
    assert abs(rig.pos[2] - 1.5) <= rig.cfg.takeoff_tolerance_m + 1e-9
    # waypoints without start: keep hovering
    rig.tick(path=PathIn(SQUARE, goal_id=1))
    rig.run_for(0.5, path=None)
    assert rig.state.phase is Phase.HOVER
    rig.tick(commands=("start",))
    assert rig.state.phase is Phase.FLIGHT
    for _ in range(int(60 / DT)):
        # the planner republishes the same path at 2 Hz: progress must be kept
        path = PathIn(SQUARE, goal_id=1) if int(rig.t / DT) % 25 == 0 else None
        rig.tick(path=path)
        if rig.state.phase is Phase.HOVER:
            break
    assert rig.state.phase is Phase.HOVER, rig.state.reason
    assert "complete" in rig.state.reason
    assert max(rig.min_dist.values()) <= 0.2, rig.min_dist
    rig.run_for(1.0)
    assert np.linalg.norm(rig.pos - SQUARE[-1]) < 0.15
    c = rig.tick(commands=("land",))
    assert rig.state.phase is Phase.LANDING and c.land
    rig.run_until(Phase.LANDED, 10.0)
    phases = [(a, b) for a, b, _ in rig.transitions()]
    assert phases == [
        (Phase.DISARMED, Phase.ARMING), (Phase.ARMING, Phase.TAKEOFF),
        (Phase.TAKEOFF, Phase.HOVER), (Phase.HOVER, Phase.FLIGHT),
        (Phase.FLIGHT, Phase.HOVER), (Phase.HOVER, Phase.LANDING),
        (Phase.LANDING, Phase.LANDED),
    ]


def test_setpoints_respect_limits_in_flight() -> None:
    rig = Rig(MachineConfig(ground_hold_timeout_s=0.0, ground_land_timeout_s=0.0))
    rig.airborne_hover()
    rig.tick(commands=("start",), path=PathIn(np.array([[20.0, 0, 3.0]]), goal_id=2))
    rig.run_for(8.0)
    sps = [c.setpoint for _, c in rig.log if c.setpoint is not None]
    h = max(float(np.hypot(*s.velocity_mps[:2])) for s in sps)
    vz = max(abs(float(s.velocity_mps[2])) for s in sps)
    assert h <= rig.cfg.gains.max_speed_xy_mps + 1e-9 and h > 0.9
    assert vz <= rig.cfg.gains.max_speed_z_mps + 1e-9
    dv = [np.linalg.norm(b.velocity_mps - a.velocity_mps) for a, b in itertools.pairwise(sps)]
    assert max(dv) <= rig.cfg.gains.max_accel_mps2 * DT + 1e-6


def test_start_from_ground_takes_off_and_flies() -> None:
    rig = Rig()
    rig.tick(path=PathIn(np.array([[1.0, 0.0, 1.5]]), goal_id=3))
    rig.tick(commands=("start",))
    assert rig.state.phase is Phase.ARMING
    rig.run_until(Phase.FLIGHT, 15.0)
    rig.run_until(Phase.HOVER, 15.0)
    assert np.linalg.norm(rig.pos - [1.0, 0.0, 1.5]) < 0.15


def test_takeoff_altitude_from_command() -> None:
    rig = Rig()
    rig.tick(commands=("takeoff",), altitude_m=2.5)
    rig.run_until(Phase.HOVER, 15.0)
    assert abs(rig.pos[2] - 2.5) < 0.11


def test_path_yaw_is_tracked() -> None:
    rig = Rig()
    rig.airborne_hover()
    rig.tick(commands=("start",),
             path=PathIn(np.array([[0.5, 0, 1.5]]), goal_id=1, yaw_rad=np.array([1.2])))
    rig.run_for(5.0)
    assert abs(rig.yaw - 1.2) < 0.05


# ----------------------------------------------------------------------------- refused


def test_takeoff_refused_without_heartbeat() -> None:
    rig = Rig()
    rig.ap = AutopilotIn(connected=False)
    c = rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.DISARMED
    assert any("no autopilot heartbeat" in n for n in c.notices)


def test_takeoff_refused_without_pose() -> None:
    rig = Rig()
    rig.pose_on = False
    rig.t += 1.0
    c = rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.DISARMED
    assert any("no fresh pose" in n for n in c.notices)


def test_takeoff_refused_outside_fence() -> None:
    rig = Rig(MachineConfig(geofence_min_m=(1.0, 1.0, -0.5)))
    c = rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.DISARMED
    assert any("outside the geofence" in n for n in c.notices)


def test_arming_denied_goes_back_to_disarmed() -> None:
    rig = Rig()
    rig.engage_ok = False
    rig.tick(commands=("takeoff",))
    rig.run_until(Phase.DISARMED, 3.0)
    assert "arming failed" in rig.state.reason and "denied" in rig.state.reason


def test_arming_timeout() -> None:
    rig = Rig(MachineConfig(arming_timeout_s=1.0))
    rig.tick(commands=("takeoff",))
    rig.ap = AutopilotIn(connected=True, landed=True)  # autopilot never arms nor answers

    def deaf(cmds: Commands) -> None:
        pass

    rig.apply = deaf  # type: ignore[method-assign]
    rig.run_until(Phase.DISARMED, 3.0)
    assert "timed out" in rig.state.reason
    assert any(c.disarm for _, c in rig.log)


def test_land_and_abort_while_arming_disarm() -> None:
    for cmd in ("land", "abort"):
        rig = Rig()
        rig.apply = lambda cmds: None  # type: ignore[method-assign]
        rig.tick(commands=("takeoff",))
        c = rig.tick(commands=(cmd,))
        assert rig.state.phase is Phase.DISARMED and c.disarm


def test_ground_idle_streams_nothing_and_ignores_land() -> None:
    rig = Rig()
    c = rig.tick(commands=("land",))
    assert c.setpoint is None and not c.land and rig.state.phase is Phase.DISARMED
    assert c.notices


# ----------------------------------------------------------------------------- commands in air


def test_abort_in_flight_lands() -> None:
    rig = Rig()
    rig.airborne_hover()
    c = rig.tick(commands=("abort",))
    assert rig.state.phase is Phase.FAILSAFE_LAND and c.land
    rig.run_until(Phase.LANDED, 10.0)


def test_takeoff_timeout_lands() -> None:
    rig = Rig(MachineConfig(takeoff_timeout_s=1.0))
    rig.tau = 1e9  # the vehicle does not climb
    rig.tick(commands=("takeoff",))
    rig.run_until(Phase.FAILSAFE_LAND, 5.0)
    assert "take-off timed out" in rig.state.reason


def test_landed_but_armed_is_disarmed() -> None:
    rig = Rig()
    rig.airborne_hover()
    rig.tick(commands=("land",))
    # An autopilot that lands but never auto-disarms.
    orig = rig.apply

    disarmed = []

    def no_autodisarm(cmds: Commands) -> None:
        orig(cmds)
        disarmed.append(cmds.disarm)
        if rig.pos[2] <= 0.0 and not any(disarmed):
            rig.ap = replace(rig.ap, armed=True, landed=True)

    rig.apply = no_autodisarm  # type: ignore[method-assign]
    rig.run_until(Phase.LANDED, 10.0)
    rig.run_for(rig.cfg.landed_disarm_s + 0.2)
    assert sum(1 for _, c in rig.log if c.disarm) == 1
    assert not rig.ap.armed


def test_land_retried_when_refused() -> None:
    rig = Rig()
    rig.airborne_hover()
    orig = rig.apply

    def refusing(cmds: Commands) -> None:
        if cmds.land:
            rig.ap = replace(rig.ap, land_error="COMMAND_ACK denied")
            cmds = replace(cmds, land=False)
        orig(cmds)

    rig.apply = refusing  # type: ignore[method-assign]
    rig.tick(commands=("land",))
    rig.run_for(2.5)
    assert sum(1 for _, c in rig.log if c.land) == 2
    # the fallback descent is streamed meanwhile
    assert rig.log[-1][1].setpoint is not None
    assert rig.log[-1][1].setpoint.velocity_mps[2] < 0


# ----------------------------------------------------------------------------- failsafes


def _flying(rig: Rig) -> None:
    rig.airborne_hover()
    rig.tick(commands=("start",), path=PathIn(np.array([[5.0, 0, 1.5]]), goal_id=1))
    rig.run_for(1.0)
    assert rig.state.phase is Phase.FLIGHT


def test_pose_stale_holds_then_lands() -> None:
    rig = Rig()
    _flying(rig)
    rig.pose_on = False
    t_stop = rig.t - DT
    rig.run_until(Phase.FAILSAFE_HOLD, 1.0)
    t_hold = rig.log[-1][0]
    hold_s = rig.cfg.pose_hold_timeout_s
    assert hold_s <= t_hold - t_stop <= hold_s + 2 * DT and hold_s <= 0.5
    assert "pose stale" in rig.state.reason
    assert rig.log[-1][1].setpoint is not None and rig.log[-1][1].setpoint.is_zero
    rig.run_until(Phase.FAILSAFE_LAND, 2.0)
    t_land = rig.log[-1][0]
    assert 2.0 <= t_land - t_stop <= 2.0 + 2 * DT
    assert rig.log[-1][1].land and "pose lost" in rig.state.reason


def test_pose_recovery_leaves_hold() -> None:
    rig = Rig()
    _flying(rig)
    rig.pose_on = False
    rig.run_until(Phase.FAILSAFE_HOLD, 1.0)
    rig.pose_on = True
    c = rig.tick()
    assert rig.state.phase is Phase.FLIGHT  # recovered to HOVER, mission resumes
    assert c.transition is not None and "pose recovered" in c.transition.reason


def test_ground_traffic_lost_holds_then_lands() -> None:
    rig = Rig(MachineConfig(ground_hold_timeout_s=1.0, ground_land_timeout_s=3.0))
    _flying(rig)
    rig.keepalive = False
    t0 = rig.last_ground
    rig.run_until(Phase.FAILSAFE_HOLD, 2.0)
    assert "no ground traffic" in rig.state.reason
    assert rig.log[-1][0] - t0 == pytest.approx(1.0, abs=2 * DT)
    rig.run_until(Phase.FAILSAFE_LAND, 3.0)
    assert rig.log[-1][0] - t0 == pytest.approx(3.0, abs=2 * DT)
    assert rig.log[-1][1].land


def test_ground_traffic_back_leaves_hold() -> None:
    rig = Rig(MachineConfig(ground_hold_timeout_s=1.0, ground_land_timeout_s=3.0))
    _flying(rig)
    rig.keepalive = False
    rig.run_until(Phase.FAILSAFE_HOLD, 2.0)
    rig.tick(path=PathIn(np.array([[5.0, 0, 1.5]]), goal_id=1))
    assert rig.state.phase is Phase.FLIGHT


def test_path_outside_fence_rejected() -> None:
    rig = Rig(MachineConfig(geofence_max_m=(10.0, 10.0, 5.0)))
    _flying(rig)
    bad = np.array([[6.0, 0, 1.5], [12.0, 0, 1.5]])
    c = rig.tick(path=PathIn(bad, goal_id=2))
    assert any("path rejected: waypoint 1" in n for n in c.notices)
    assert rig.state.phase is Phase.HOVER and "rejected" in rig.state.reason
    assert rig.state.waypoints_m is None
    # rejected on the ground too (no transition, a notice)
    rig2 = Rig(MachineConfig(geofence_max_m=(10.0, 10.0, 5.0)))
    c = rig2.tick(path=PathIn(bad, goal_id=2))
    assert rig2.state.phase is Phase.DISARMED and c.notices


def test_leaving_fence_holds_until_start() -> None:
    rig = Rig(MachineConfig(geofence_max_m=(3.0, 10.0, 5.0)))
    rig.airborne_hover()
    rig.tick(commands=("start",), path=PathIn(np.array([[2.9, 0, 1.5]]), goal_id=1))
    rig.pos[0], rig.vel[:] = 2.8, [3.0, 0.0, 0.0]  # a gust pushes it out
    rig.run_until(Phase.FAILSAFE_HOLD, 3.0)
    assert "left the geofence" in rig.state.reason
    assert rig.log[-1][1].setpoint.is_zero
    rig.pos[0] = 2.5  # back inside (pushed back, say)
    rig.run_for(0.5)
    assert rig.state.phase is Phase.FAILSAFE_HOLD  # sticky: needs the operator
    rig.tick(commands=("start",))
    assert rig.state.phase in (Phase.HOVER, Phase.FLIGHT)


def test_collision_holds() -> None:
    rig = Rig()
    _flying(rig)
    c = rig.tick(collision="tree 12")
    assert rig.state.phase is Phase.FAILSAFE_HOLD and "collision: tree 12" in rig.state.reason
    assert c.setpoint is not None and c.setpoint.is_zero
    rig.run_for(0.5)
    assert rig.state.phase is Phase.FAILSAFE_HOLD


def test_collision_lands_when_configured() -> None:
    rig = Rig(MachineConfig(collision_action="land"))
    _flying(rig)
    c = rig.tick(collision="tree 12")
    assert rig.state.phase is Phase.FAILSAFE_LAND and c.land


def test_autopilot_lost_stops_streaming_then_lands_when_back() -> None:
    rig = Rig()
    _flying(rig)
    rig.ap = replace(rig.ap, connected=False)
    c = rig.tick()
    assert rig.state.phase is Phase.FAILSAFE_HOLD and c.setpoint is None
    assert "heartbeat lost" in rig.state.reason
    rig.run_for(1.0)
    assert all(cc.setpoint is None for _, cc in rig.log[-10:])
    c = rig.tick(commands=("start",))
    assert rig.state.phase is Phase.FAILSAFE_HOLD and c.notices
    rig.ap = replace(rig.ap, connected=True)
    c = rig.tick()
    assert rig.state.phase is Phase.FAILSAFE_LAND and c.land


def test_autopilot_disarming_in_flight_ends_the_flight() -> None:
    rig = Rig()
    _flying(rig)
    rig.ap = replace(rig.ap, armed=False, offboard=False, mode="AUTO.LOITER", landed=True)
    rig.run_until(Phase.LANDED, 2.0)
    assert "autopilot disarmed" in rig.state.reason


def test_autopilot_leaving_offboard_in_flight_lands() -> None:
    rig = Rig()
    _flying(rig)
    rig.ap = replace(rig.ap, offboard=False, mode="AUTO.LOITER")
    rig.tick()
    assert rig.state.phase is Phase.FLIGHT  # one telemetry hiccup is not a mode change
    rig.run_until(Phase.FAILSAFE_LAND, 2.0)
    assert "left offboard" in rig.state.reason


def test_autopilot_lost_while_arming() -> None:
    rig = Rig()
    rig.apply = lambda cmds: None  # type: ignore[method-assign]
    rig.tick(commands=("takeoff",))
    rig.ap = replace(rig.ap, connected=False)
    rig.tick()
    assert rig.state.phase is Phase.DISARMED and "heartbeat lost" in rig.state.reason


# ----------------------------------------------------------------------------- paths


def test_stale_local_path_stops_the_flight_until_a_fresh_one() -> None:
    rig = Rig(MachineConfig(path_timeout_s=0.5))
    _flying(rig)
    rig.path_keepalive = False  # mission/cmd traffic goes on, path/local stops
    t0 = rig.last_path
    rig.run_until(Phase.HOVER, 1.0)
    assert "local path stale" in rig.state.reason
    assert rig.log[-1][0] - t0 == pytest.approx(0.5, abs=2 * DT)
    assert rig.state.waypoints_left == 0
    p = rig.pos.copy()
    rig.run_for(3.0)
    assert rig.state.phase is Phase.HOVER  # no waypoints to resume: it stays put
    assert np.linalg.norm(rig.pos - p) < 0.6 and np.linalg.norm(rig.vel) < 0.05
    rig.tick(path=PathIn(np.array([[5.0, 0, 1.5]]), goal_id=1))
    assert rig.state.phase is Phase.FLIGHT


def test_path_timeout_off_keeps_flying_the_last_path() -> None:
    rig = Rig(MachineConfig(path_timeout_s=0.0))
    _flying(rig)
    rig.path_keepalive = False
    rig.run_for(1.0)
    assert rig.state.phase is Phase.FLIGHT


def test_empty_path_means_hold() -> None:
    rig = Rig()
    _flying(rig)
    rig.tick(path=PathIn(np.zeros((0, 3)), goal_id=1))
    assert rig.state.phase is Phase.HOVER and "empty path" in rig.state.reason
    p = rig.pos.copy()
    rig.run_for(3.0)
    assert np.linalg.norm(rig.pos - p) < 0.6  # brakes and holds near where it was
    assert np.linalg.norm(rig.vel) < 0.05


def test_mission_done_lands_at_home() -> None:
    rig = Rig()
    rig.airborne_hover()
    home = np.array([[1.0, 0, 1.5], [0.0, 0.0, 1.5]])
    rig.explore_done, rig.explore_goal = True, 7
    rig.tick(commands=("start",), path=PathIn(home, goal_id=7))
    rig.run_until(Phase.LANDING, 20.0)
    assert "mission done" in rig.state.reason
    assert np.linalg.norm(rig.pos[:2]) < 0.15
    rig.run_until(Phase.LANDED, 10.0)


def test_mission_done_needs_the_home_goal() -> None:
    rig = Rig()
    rig.airborne_hover()
    rig.explore_done, rig.explore_goal = True, 7
    rig.tick(commands=("start",), path=PathIn(np.array([[1.0, 0, 1.5]]), goal_id=6))
    rig.run_for(6.0)
    assert rig.state.phase is Phase.HOVER


def test_land_when_done_off_keeps_hovering() -> None:
    rig = Rig(MachineConfig(land_when_done=False))
    rig.airborne_hover()
    rig.explore_done = True
    rig.tick(commands=("start",), path=PathIn(np.array([[1.0, 0, 1.5]]), goal_id=7))
    rig.run_for(6.0)
    assert rig.state.phase is Phase.HOVER


def test_new_path_resumes_from_nearest_segment() -> None:
    wps = np.array([[0, 0, 1], [2, 0, 1], [4, 0, 1]], float)
    assert resume_index(wps, np.array([0.0, 0, 1]), 0.1) == 1
    assert resume_index(wps, np.array([1.0, 0.2, 1]), 0.1) == 1
    assert resume_index(wps, np.array([3.0, -0.3, 1]), 0.1) == 2
    assert resume_index(wps, np.array([4.0, 0, 1]), 0.1) == 3
    assert resume_index(wps, np.array([-1.0, 0, 1]), 0.1) == 0
    assert resume_index(SQUARE, np.array([0.0, 0, 1.5]), 0.1) == 1
    assert resume_index(wps[:1], np.array([3.0, 0, 1]), 0.1) == 0


def test_second_flight_after_landing() -> None:
    rig = Rig()
    rig.airborne_hover()
    rig.tick(commands=("land",))
    rig.run_until(Phase.LANDED, 10.0)
    rig.in_land_mode = False
    rig.ap = replace(rig.ap, mode="HOLD")
    c = rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.ARMING and c.transition is not None
    assert c.transition.previous is Phase.LANDED
    rig.run_until(Phase.HOVER, 15.0)


def test_land_command_from_failsafe_hold() -> None:
    rig = Rig()
    _flying(rig)
    rig.tick(collision="branch")
    assert rig.state.phase is Phase.FAILSAFE_HOLD
    c = rig.tick(commands=("land",))
    assert rig.state.phase is Phase.LANDING and c.land
    rig.run_until(Phase.LANDED, 10.0)


def test_start_resumes_after_collision_hold() -> None:
    rig = Rig()
    _flying(rig)
    rig.tick(collision="branch")
    rig.tick(commands=("start",))
    assert rig.state.phase is Phase.FLIGHT  # resumed via HOVER, the path still pending
    assert [t.phase for t in rig.log[-1][1].transitions] == [Phase.HOVER, Phase.FLIGHT]


# ----------------------------------------------------------------------------- start-up in flight


def _airborne_rig(mode: str, offboard: bool, landed: bool | None = False) -> Rig:
    """A rig as a restarted onboard finds it: the vehicle armed at 1.5 m."""
    rig = Rig()
    rig.pos = np.array([1.0, 0.5, 1.5])
    rig.ap = AutopilotIn(connected=True, armed=True, offboard=offboard, landed=landed, mode=mode)
    return rig


def test_restart_in_flight_in_the_autopilots_failsafe_never_rearms() -> None:
    rig = _airborne_rig("AUTO.LOITER", offboard=False)
    rig.path_keepalive = False
    cmds = [rig.tick(commands=("takeoff",)), rig.tick(commands=("start",))]
    assert rig.state.phase is Phase.AUTOPILOT_CONTROL, rig.state.reason
    assert "AUTO.LOITER" in rig.state.reason
    for _ in range(100):
        cmds.append(rig.tick(commands=("takeoff", "start"), path=PathIn(SQUARE, 1)))
    assert not any(c.engage or c.disarm or c.land for c in cmds)
    assert all(c.setpoint is None for c in cmds)  # nothing that would fight its failsafe
    notices = [n for c in cmds for n in c.notices]
    assert any("no re-arming" in n for n in notices), notices[:3]
    assert rig.state.phase is Phase.AUTOPILOT_CONTROL
    # Its failsafe lands it: the machine follows it down, and only then may fly again.
    rig.pos[2] = 0.0
    rig.ap = replace(rig.ap, landed=True, armed=False, mode="AUTO.LAND")
    rig.tick()
    assert rig.state.phase is Phase.LANDED
    rig.ap = replace(rig.ap, mode="POSCTL")
    rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.ARMING


def test_restart_in_flight_land_command_is_still_obeyed() -> None:
    rig = _airborne_rig("POSCTL", offboard=False)
    rig.tick()
    assert rig.state.phase is Phase.AUTOPILOT_CONTROL
    c = rig.tick(commands=("land",))
    assert rig.state.phase is Phase.LANDING and c.land


def test_restart_in_flight_in_offboard_holds_where_it_is() -> None:
    rig = _airborne_rig("OFFBOARD", offboard=True)
    c = rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.HOVER, rig.state.reason
    assert np.allclose(rig.state.hold_target_m, [1.0, 0.5, 1.5], atol=0.05)
    assert not c.engage and c.setpoint is not None
    assert not rig.state.mission_started  # the operator's start resumes the mission
    assert any("takeoff ignored" in n for n in c.notices)
    rig.run_for(1.0)
    assert rig.state.phase is Phase.HOVER and abs(rig.pos[2] - 1.5) < 0.05
    assert not any(cm.engage for _, cm in rig.log)


def test_restart_in_flight_in_offboard_without_a_pose_holds_zero() -> None:
    rig = _airborne_rig("OFFBOARD", offboard=True)
    rig.pose_on = False
    rig.pose_t = rig.t - 0.5  # stale (hold: 0.4 s), not yet lost (land: 2 s)
    c = rig.tick()
    assert rig.state.phase is Phase.FAILSAFE_HOLD and rig.state.hold_cause == "pose"
    assert c.setpoint is not None and c.setpoint.is_zero and not c.engage


def test_armed_without_landed_state_waits_then_assumes_airborne() -> None:
    rig = _airborne_rig("AUTO.RTL", offboard=False, landed=None)
    c = rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.DISARMED and not rig.state.synced
    assert any("landed state is not known" in n for n in c.notices)

    def run(seconds: float) -> None:
        for _ in range(round(seconds / DT)):
            rig.ap = replace(rig.ap, landed=None)  # no EXTENDED_SYS_STATE from this autopilot
            rig.tick()

    run(0.5)
    assert not rig.state.synced
    run(0.6)
    assert rig.state.phase is Phase.AUTOPILOT_CONTROL and "assumed flying" in rig.state.reason
    assert not any(cm.engage for _, cm in rig.log)


def test_armed_on_the_ground_at_startup_is_landed_and_disarmed() -> None:
    rig = Rig()
    rig.ap = AutopilotIn(connected=True, armed=True, offboard=False, landed=True, mode="POSCTL")
    rig.tick()
    assert rig.state.phase is Phase.LANDED
    rig.run_for(rig.cfg.landed_disarm_s + 0.1)
    assert any(cm.disarm for _, cm in rig.log)


def test_takeoff_refused_while_the_autopilot_reports_in_air() -> None:
    rig = Rig()
    rig.tick()  # synced, disarmed
    rig.ap = replace(rig.ap, landed=False)  # disarmed in the air (kill switch, free fall)
    c = rig.tick(commands=("takeoff",))
    assert rig.state.phase is Phase.DISARMED and not c.engage
    assert any("in the air" in n for n in c.notices)
