"""The onboard service body over a real Zenoh session and real MAVLink UDP (PX4-like peer)."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from common.bus import Bus
from common.clock import WallClock
from common.config import ZenohConfig
from common.messages import Event, MissionCmd, OnboardState, Path, Pose
from services.onboard.params import Params
from services.onboard.service import Onboard, make_link

pytestmark = pytest.mark.integration

mav = pytest.importorskip("pymavlink.mavutil").mavlink


def wait_for(pred, timeout_s: float, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


class Ground:
    """The ground side of a test: publishes pose (from the peer's body) and paths, records
    ``onboard/state``."""

    def __init__(self, bus: Bus, peer: Any) -> None:
        self.bus = bus
        self.peer = peer
        self.states: list[OnboardState] = []
        self.pose_on = True
        self.health: str | None = None  # SLAM health carried by the pose (None: not SLAM)
        self.path: np.ndarray | None = None
        self.goal_id = 1
        self._stop = threading.Event()
        bus.subscribe("onboard/state", self.states.append, OnboardState)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        k = 0
        while not self._stop.wait(0.02):
            k += 1
            if self.pose_on:
                yaw = self.peer.yaw_enu
                self.bus.publish("pose/truth", Pose(
                    stamp=time.time(), position=tuple(self.peer.position_enu),
                    orientation=(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)),
                    velocity_mps=tuple(self.peer.velocity_enu), health=self.health,
                    health_reason="too few correspondences" if self.health == "lost" else ""))
            if self.path is not None and k % 25 == 0:
                self.bus.publish("path/local", Path(stamp=time.time(), waypoints=self.path,
                                                    source="local", goal_id=self.goal_id))

    def command(self, cmd: str, **kw: Any) -> None:
        self.bus.publish("mission/cmd", MissionCmd(stamp=time.time(), command=cmd, origin="test",
                                                   **kw))

    def wait_state(self, state: str, timeout_s: float) -> OnboardState:
        ok = wait_for(lambda: any(s.state == state for s in self.states), timeout_s)
        assert ok, f"no {state} within {timeout_s} s; states: " + \
            ", ".join(f"{s.state}({s.reason})" for s in self.states[-8:])
        return next(s for s in self.states if s.state == state)

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=2)


@pytest.fixture
def rig(zenoh_endpoint, udp_port, px4_peer) -> Iterator[Any]:
    made: list[Any] = []

    def make(peer_kw: dict[str, Any] | None = None,
             **params: Any) -> tuple[Onboard, Ground, Any, threading.Event, threading.Thread]:
        p = Params(connection=f"udpin:127.0.0.1:{udp_port}", heartbeat_timeout_s=1.0,
                   heartbeat_rate_hz=4.0, ack_timeout_s=0.5, offboard_prestream_s=0.3,
                   **params)
        bus_onboard = Bus(ZenohConfig(mode="peer", listen=[zenoh_endpoint]), service="onboard")
        bus_onboard.open()
        bus_ground = Bus(ZenohConfig(mode="peer", connect=[zenoh_endpoint])).open()
        link = make_link(p).open()
        peer = px4_peer(udp_port, **(peer_kw or {}))
        assert link.wait_heartbeat(5.0)
        onboard = Onboard(p, bus_onboard, link, WallClock(), pose_topic="pose/truth")
        onboard.subscribe()
        ground = Ground(bus_ground, peer)
        stop = threading.Event()
        errors: list[BaseException] = []

        def body() -> None:
            try:
                onboard.run(stop)
            except BaseException as exc:
                errors.append(exc)

        th = threading.Thread(target=body, daemon=True)
        th.start()
        onboard.errors = errors  # type: ignore[attr-defined]
        time.sleep(0.5)  # let Zenoh connect the two sessions
        made.append((stop, th, ground, link, bus_onboard, bus_ground))
        return onboard, ground, peer, stop, th

    yield make
    for stop, th, ground, link, b1, b2 in made:
        stop.set()
        th.join(timeout=10)
        ground.close()
        link.close()
        b1.close()
        b2.close()


def _take_off(onboard: Onboard, ground: Ground, peer: Any) -> None:
    ground.command("takeoff", altitude_m=1.0)
    ground.wait_state("HOVER", 15.0)
    assert abs(peer.position_enu[2] - 1.0) < 0.15


def test_takeoff_fly_land_over_zenoh_and_mavlink(rig) -> None:
    onboard, ground, peer, _stop, _th = rig()
    assert wait_for(lambda: ground.states, 3.0)
    assert ground.states[0].state == "DISARMED"
    # state published at 2-5 Hz between transitions
    n0, t0 = len(ground.states), time.monotonic()
    time.sleep(2.0)
    rate = (len(ground.states) - n0) / (time.monotonic() - t0)
    assert 2.0 <= rate <= 5.5, rate
    # setpoints are not streamed while disarmed on the ground
    time.sleep(0.3)
    assert not peer.received("SET_POSITION_TARGET_LOCAL_NED")
    _take_off(onboard, ground, peer)
    arming = ground.wait_state("ARMING", 1.0)
    assert arming.reason == "takeoff command"
    ground.path = np.array([[1.0, 0.5, 1.0]])
    ground.command("start")
    ground.wait_state("FLIGHT", 3.0)
    assert wait_for(lambda: ground.states[-1].state == "HOVER" and
                    "complete" in ground.states[-1].reason, 15.0)
    assert np.linalg.norm(peer.position_enu - [1.0, 0.5, 1.0]) < 0.2
    ground.command("land")
    ground.wait_state("LANDING", 2.0)
    ground.wait_state("LANDED", 10.0)
    assert not peer.armed
    # PX4 rule: setpoints flowed before the OFFBOARD request, at >= 20 Hz while in OFFBOARD
    sps = [r.t for r in peer.received("SET_POSITION_TARGET_LOCAL_NED")]
    modes = [r for r in peer.received("COMMAND_LONG") if int(r.msg.command) ==
             mav.MAV_CMD_DO_SET_MODE]
    assert modes and sum(1 for t in sps if t < modes[0].t) >= 10
    land = [r for r in peer.received("COMMAND_LONG") if int(r.msg.command) == mav.MAV_CMD_NAV_LAND]
    in_offboard = [t for t in sps if modes[0].t < t < land[0].t]
    gaps = np.diff(in_offboard)
    assert gaps.size > 100 and np.percentile(gaps, 99) < 1 / 20, np.percentile(gaps, 99)
    assert not onboard.errors  # type: ignore[attr-defined]


def test_pose_loss_zero_setpoints_then_land(rig) -> None:
    onboard, ground, peer, _stop, _th = rig()
    _take_off(onboard, ground, peer)
    ground.path = np.array([[3.0, 0.0, 1.0]])
    ground.command("start")
    ground.wait_state("FLIGHT", 3.0)
    time.sleep(0.8)  # moving
    ground.pose_on = False
    t_stop = time.monotonic()
    ground.wait_state("FAILSAFE_LAND", 4.0)

    def lands() -> list[Any]:
        return [r for r in peer.received("COMMAND_LONG")
                if int(r.msg.command) == mav.MAV_CMD_NAV_LAND]

    # the state on Zenoh can overtake the command on its way over MAVLink
    assert wait_for(lambda: bool(lands()), 2.0)
    sps = [r for r in peer.received("SET_POSITION_TARGET_LOCAL_NED") if r.t > t_stop]
    zero = next(r.t for r in sps if math.hypot(r.msg.vx, r.msg.vy) < 1e-6 and
                abs(r.msg.vz) < 1e-6)
    land = lands()[0].t
    assert zero - t_stop <= 0.5, zero - t_stop
    assert land - t_stop <= 2.5, land - t_stop
    hold = next(s for s in ground.states if s.state == "FAILSAFE_HOLD")
    assert "pose stale" in hold.reason
    assert "pose lost" in next(s for s in ground.states if s.state == "FAILSAFE_LAND").reason


def test_slam_lost_is_a_stale_pose_hold_then_land(rig) -> None:
    # The estimate keeps coming, but says it lost track: the vehicle must not fly on it.
    onboard, ground, peer, _stop, _th = rig()
    ground.health = "tracking"
    _take_off(onboard, ground, peer)
    ground.path = np.array([[3.0, 0.0, 1.0]])
    ground.command("start")
    ground.wait_state("FLIGHT", 3.0)
    time.sleep(0.5)
    ground.health = "lost"
    hold = ground.wait_state("FAILSAFE_HOLD", 2.0)
    assert "pose stale" in hold.reason
    ground.wait_state("FAILSAFE_LAND", 4.0)
    assert wait_for(lambda: any(int(r.msg.command) == mav.MAV_CMD_NAV_LAND
                                for r in peer.received("COMMAND_LONG")), 2.0)


def _pose(ground: Ground, stamp: float, position: Any = None) -> None:
    p = ground.peer.position_enu if position is None else position
    ground.bus.publish("pose/truth", Pose(stamp=stamp, position=tuple(float(x) for x in p),
                                          orientation=(0.0, 0.0, 0.0, 1.0),
                                          velocity_mps=(0.0, 0.0, 0.0)))


def test_old_pose_burst_after_a_stall_is_not_fresh(rig) -> None:
    onboard, ground, peer, _stop, _th = rig()
    _take_off(onboard, ground, peer)
    ground.pose_on = False  # a Wi-Fi stall: nothing arrives ...
    t_stall = time.time()
    ground.wait_state("FAILSAFE_HOLD", 1.0)
    time.sleep(max(0.0, t_stall + 1.0 - time.time()))
    # ... then what was queued arrives at once: 50 poses taken 1.0 .. 0.6 s ago.
    n = len(ground.states)
    for k in range(50):
        _pose(ground, t_stall + 0.4 * k / 49)
    time.sleep(0.4)
    after = [s.state for s in ground.states[n:]]
    assert "HOVER" not in after, after  # judged by arrival, the burst would have looked fresh
    assert ground.states[-1].state == "FAILSAFE_HOLD"
    # Poses are latest-value (dropped, not queued, when the link is busy), so not all 50 need
    # arrive; those that did were all judged late, for none of them ended the hold above.
    assert onboard.pose_stats["late"] >= 1, onboard.pose_stats
    assert onboard.pose_stats["late"] <= 50, onboard.pose_stats
    ground.pose_on = True  # the link is back: fresh poses end the hold
    assert wait_for(lambda: ground.states[-1].state == "HOVER", 2.0), ground.states[-1]
    assert "pose recovered" in ground.states[-1].reason


def test_pose_stamp_going_backwards_or_into_the_future_is_dropped(rig) -> None:
    onboard, ground, _peer, _stop, _th = rig()
    ground.pose_on = False
    time.sleep(0.2)
    t = time.time()
    _pose(ground, t, (0.1, 0.2, 0.0))
    assert wait_for(lambda: onboard.inbox.pose is not None, 2.0)
    _pose(ground, t - 0.05, (5.0, 5.0, 5.0))  # older than what we have
    _pose(ground, t, (6.0, 6.0, 6.0))  # the same stamp again
    _pose(ground, t + 30.0, (7.0, 7.0, 7.0))  # half a minute ahead of our clock
    assert wait_for(lambda: sum(onboard.pose_stats[k] for k in
                                ("backwards", "duplicate", "future")) == 3, 2.0)
    assert onboard.pose_stats["backwards"] == 1 and onboard.pose_stats["duplicate"] == 1
    assert onboard.pose_stats["future"] == 1
    assert np.allclose(onboard.inbox.pose.position_m, (0.1, 0.2, 0.0))
    _pose(ground, t + 0.01, (0.3, 0.2, 0.0))  # newer: taken
    assert wait_for(lambda: np.allclose(onboard.inbox.pose.position_m, (0.3, 0.2, 0.0)), 2.0)


def test_stop_in_flight_commands_land(rig) -> None:
    onboard, ground, peer, stop, th = rig()
    _take_off(onboard, ground, peer)
    t = time.monotonic()
    stop.set()
    th.join(timeout=10)
    assert not th.is_alive()
    lands = [r for r in peer.received("COMMAND_LONG")
             if int(r.msg.command) == mav.MAV_CMD_NAV_LAND and r.t >= t]
    assert lands, "no NAV_LAND after stop in flight"
    assert peer.main_mode == 4 and peer.sub_mode == 6  # AUTO.LAND
    assert wait_for(lambda: any(s.state == "FAILSAFE_LAND" and "stopping" in s.reason
                                for s in ground.states), 2.0)


def test_crash_in_flight_commands_land(rig) -> None:
    onboard, ground, peer, _stop, th = rig()
    _take_off(onboard, ground, peer)
    real_tick = onboard.tick

    def broken(now_s: float) -> Any:
        raise RuntimeError("injected fault in the control loop")

    onboard.tick = broken  # type: ignore[method-assign]
    th.join(timeout=10)
    assert not th.is_alive()
    errs = onboard.errors  # type: ignore[attr-defined]
    assert errs and "injected fault" in str(errs[0])  # the crash is not swallowed
    assert any(int(r.msg.command) == mav.MAV_CMD_NAV_LAND for r in peer.received("COMMAND_LONG"))
    onboard.tick = real_tick  # type: ignore[method-assign]


def test_heartbeat_loss_stops_streaming(rig) -> None:
    onboard, ground, peer, _stop, _th = rig()
    _take_off(onboard, ground, peer)
    peer.heartbeat = False
    t = time.monotonic()
    st = ground.wait_state("FAILSAFE_HOLD", 3.0)
    assert "heartbeat lost" in st.reason
    t_detect = time.monotonic()
    time.sleep(0.5)
    late = [r for r in peer.received("SET_POSITION_TARGET_LOCAL_NED") if r.t > t_detect + 0.1]
    assert not late, f"{len(late)} setpoints after the heartbeat loss was reported"
    assert t_detect - t < 1.0 + 1.0
    peer.heartbeat = True
    ground.wait_state("FAILSAFE_LAND", 3.0)


def test_collision_event_holds(rig) -> None:
    onboard, ground, peer, _stop, _th = rig()
    _take_off(onboard, ground, peer)
    ground.bus.publish("event/collision", Event(stamp=time.time(), kind="collision",
                                                detail="tree 4"))
    st = ground.wait_state("FAILSAFE_HOLD", 2.0)
    assert "collision: tree 4" in st.reason


def test_geofence_rejection_published(rig) -> None:
    onboard, ground, peer, _stop, _th = rig(geofence_max_m=(5.0, 5.0, 4.0))
    _take_off(onboard, ground, peer)
    ground.path = np.array([[1.0, 0.0, 1.0], [6.0, 0.0, 1.0]])
    assert wait_for(lambda: any("path rejected" in s.reason for s in ground.states), 3.0)
    assert ground.states[-1].state == "HOVER"


def test_garbage_on_the_bus_is_survived(rig) -> None:
    onboard, ground, peer, _stop, th = rig()
    for topic in ("mission/cmd", "path/local", "pose/truth"):
        ground.bus.put_raw(topic, b"\x00garbage")
    time.sleep(0.3)
    assert th.is_alive()
    _take_off(onboard, ground, peer)


def test_vision_pose_forwarded_in_ned_at_30_to_50_hz(rig) -> None:
    onboard, ground, peer, _stop, _th = rig(forward_pose=True, vision_rate_hz=40.0)
    _take_off(onboard, ground, peer)
    n0, t0 = len(peer.received("VISION_POSITION_ESTIMATE")), time.monotonic()
    time.sleep(2.0)
    n1, t1 = len(peer.received("VISION_POSITION_ESTIMATE")), time.monotonic()
    rate = (n1 - n0) / (t1 - t0)
    assert 30.0 <= rate <= 50.0, rate
    m = peer.received("VISION_POSITION_ESTIMATE")[-1].msg
    assert np.allclose([m.x, m.y, m.z], peer.position_ned, atol=0.05)
    assert m.z < -0.8  # NED: 1 m up is z = -1


def test_vision_not_forwarded_by_default(rig) -> None:
    _onboard, _ground, peer, _stop, _th = rig()
    time.sleep(1.0)
    assert not peer.received("VISION_POSITION_ESTIMATE")


def test_ardupilot_guided_takeoff_and_land(rig) -> None:
    onboard, ground, peer, _stop, _th = rig(peer_kw={"flavour": "ardupilot"},
                                            autopilot="ardupilot")
    _take_off(onboard, ground, peer)
    cmds = [r for r in peer.received("COMMAND_LONG")]
    kinds = [int(r.msg.command) for r in cmds]
    assert mav.MAV_CMD_NAV_TAKEOFF in kinds
    to = cmds[kinds.index(mav.MAV_CMD_NAV_TAKEOFF)]
    assert to.msg.param7 == pytest.approx(1.0)
    assert int(cmds[kinds.index(mav.MAV_CMD_DO_SET_MODE)].msg.param2) == 4  # GUIDED first
    # velocity setpoints held back while ArduPilot's own take-off climbs
    held = [r for r in peer.received("SET_POSITION_TARGET_LOCAL_NED")
            if to.t < r.t and peer_z_at(peer, r.t) > -0.5]
    assert not held
    ground.command("land")
    ground.wait_state("LANDED", 10.0)
    modes = [int(r.msg.param2) for r in peer.received("COMMAND_LONG")
             if int(r.msg.command) == mav.MAV_CMD_DO_SET_MODE]
    assert modes[-1] == 9  # LAND


def peer_z_at(peer: Any, t: float) -> float:
    """z (NED) the peer reported in LOCAL_POSITION_NED closest before ``t`` (from our log)."""
    return float(np.interp(t, *zip(*peer.z_log, strict=True))) if peer.z_log else 0.0


def test_import_graph_is_base_only(env) -> None:
    code = (
        "import sys, services.onboard.service, services.onboard.cli, "
        "services.onboard.mavlink_link\n"
        # The CLI validates its profile against the whole service registry, so every spec and
        # params module is on the onboard's import path too.
        "from services.registry import REGISTRY\n"
        "from common.config import load_profile\n"
        "load_profile('sim', catalog=REGISTRY)\n"
        f"bad = sorted(m for m in {GROUND_ONLY!r} if m in sys.modules)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"ground-only packages imported: {out.stdout.strip()}"


GROUND_ONLY = ("scipy", "numba", "pybullet", "embreex", "trimesh", "matplotlib", "octomap",
               "psutil", "mavsdk", "natnet")

WITHOUT_GROUND_EXTRA = f"""
import sys, runpy
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {GROUND_ONLY!r}:
            raise ImportError(f'{{name}} is ground-only and blocked in this test')
        return None
sys.meta_path.insert(0, _Block())
runpy.run_module('services.onboard.cli', run_name='__main__')
"""


@pytest.mark.slow
def test_ctrl_c_in_flight_lands_real_process(zenoh_endpoint, udp_port, px4_peer, env,
                                              procs) -> None:
    import signal

    peer = px4_peer(udp_port)
    bus = Bus(ZenohConfig(mode="peer", listen=[zenoh_endpoint])).open()
    ground = Ground(bus, peer)
    try:
        # The ground extra is made unimportable in the child: the flight below proves the
        # onboard runs on the base dependencies alone, lazy imports included.
        cmd = [sys.executable, "-c", WITHOUT_GROUND_EXTRA, "--profile", "sim", "--mode", "peer",
               "--connect", zenoh_endpoint, "--mavlink", f"udpin:127.0.0.1:{udp_port}"]
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        procs.append(proc)
        assert wait_for(lambda: ground.states and ground.states[-1].mode == "POSCTL", 20.0), \
            "onboard process never reported the autopilot"
        ground.command("takeoff", altitude_m=1.0)
        ground.wait_state("HOVER", 20.0)
        t = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
        lands = [r for r in peer.received("COMMAND_LONG")
                 if int(r.msg.command) == mav.MAV_CMD_NAV_LAND and r.t >= t]
        assert lands, out
        assert (peer.main_mode, peer.sub_mode) == (4, 6)
        assert "onboard stopping in HOVER: land" in out
    finally:
        ground.close()
        bus.close()


# ----------------------------------------------------------------------------- restart in flight
# The first ``flexhil onboard`` takes off with the PX4-like peer and is SIGKILLed in HOVER (no
# ``finally`` land: a crash, an OOM kill, a power glitch of the companion computer); the vehicle
# keeps flying.  The second process must take its phase from the autopilot, never arm it again,
# never switch it back to OFFBOARD when the autopilot has gone to its own failsafe, and still
# obey a land command (issue 15, item 7).

ENGAGING = (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE)


def _onboard(endpoint: str, port: int, env: dict[str, str]) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "services.cli", "onboard", "--profile", "sim", "--mode", "peer",
           "--connect", endpoint, "--mavlink", f"udpin:127.0.0.1:{port}"]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["offboard", "own-failsafe"])
def test_onboard_restarted_in_flight_takes_the_autopilots_state(
        autopilot: str, zenoh_endpoint, udp_port, px4_peer, env, procs) -> None:
    peer = px4_peer(udp_port)
    bus = Bus(ZenohConfig(mode="peer", listen=[zenoh_endpoint])).open()
    ground = Ground(bus, peer)
    try:
        first = _onboard(zenoh_endpoint, udp_port, env)
        procs.append(first)
        assert wait_for(lambda: ground.states and ground.states[-1].mode == "POSCTL", 20.0)
        ground.command("takeoff", altitude_m=1.0)
        ground.wait_state("HOVER", 20.0)
        first.kill()
        first.communicate(timeout=10)
        if autopilot == "own-failsafe":
            with peer._lock:  # what PX4 does when the offboard stream stops: AUTO.LOITER
                peer.main_mode, peer.sub_mode = 4, 3
        time.sleep(1.0)
        assert peer.armed and peer.position_enu[2] > 0.8

        t_restart = time.monotonic()
        n = len(ground.states)
        second = _onboard(zenoh_endpoint, udp_port, env)
        procs.append(second)
        want = "HOVER" if autopilot == "offboard" else "AUTOPILOT_CONTROL"
        assert wait_for(lambda: any(s.state == want for s in ground.states[n:]), 20.0), \
            [(s.state, s.reason) for s in ground.states[n:]][-5:]
        took = next(s for s in ground.states[n:] if s.state == want)
        assert took.reason.startswith("start-up: autopilot armed in the air"), took.reason
        # The supervisor's usual opening, repeated: it must not (re-)engage the vehicle.
        for _ in range(3):
            ground.command("takeoff", altitude_m=1.0)
            ground.command("start")
            time.sleep(0.5)
        engaging = [r for r in peer.received("COMMAND_LONG")
                    if r.t >= t_restart and int(r.msg.command) in ENGAGING]
        assert not engaging, [int(r.msg.command) for r in engaging]
        later = [s.state for s in ground.states[n:] if s.state != "DISARMED"]
        assert set(later) == {want}, later
        assert peer.armed and peer.position_enu[2] > 0.8
        setpoints = [r for r in peer.received("SET_POSITION_TARGET_LOCAL_NED")
                     if r.t >= t_restart]
        if autopilot == "offboard":
            assert len(setpoints) > 20  # it holds the vehicle where it is
        else:
            assert not setpoints  # nothing that would fight the autopilot's own failsafe
            assert (peer.main_mode, peer.sub_mode) == (4, 3)
        # The operator can still bring it down.
        ground.command("land")
        ground.wait_state("LANDED", 20.0)
        assert not peer.armed
        second.send_signal(signal.SIGINT)
        out, _ = second.communicate(timeout=20)
        assert second.returncode == 0, out[-3000:]
    finally:
        ground.close()
        bus.close()
