"""Two real processes exchange typed messages over Zenoh on loopback through a real router."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.bus import Bus, Router, qos_for
from common.config import ZenohConfig
from common.errors import BusTimeout
from common.messages import Goal, Pose

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]

pytestmark = pytest.mark.integration


def _wait_router(endpoint: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with Bus(ZenohConfig(mode="client", connect=[endpoint], timeout_s=2)):
                return
        except Exception:
            time.sleep(0.2)
    raise AssertionError(f"router at {endpoint} never came up")


def test_two_processes_exchange_messages_and_survive_garbage(zenoh_endpoint, procs, env) -> None:
    procs.append(subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen",
                                   zenoh_endpoint], cwd=REPO, env=env))
    _wait_router(zenoh_endpoint)
    sub = subprocess.Popen([sys.executable, str(HERE / "peer.py"), "sub", zenoh_endpoint, "20"],
                           cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    procs.append(sub)
    pub = subprocess.Popen([sys.executable, str(HERE / "peer.py"), "pub", zenoh_endpoint, "20"],
                           cwd=REPO, env=env)
    procs.append(pub)
    out, _ = sub.communicate(timeout=60)
    lines = [json.loads(x) for x in out.splitlines() if x.strip()]
    poses = [x["pose"] for x in lines if "pose" in x]
    scans = [x for x in lines if "scan" in x]
    # Poses are latest-value (congestion drops old ones, issue 15): under load a few may be
    # gone, but what arrives is intact and in order.
    expected = [[float(i), 2.0 * i, 1.5] for i in range(20)]
    assert len(poses) >= 10 and all(p in expected for p in poses), poses
    assert [p[0] for p in poses] == sorted({p[0] for p in poses}), poses
    assert scans == [{"scan": 100, "sum": float(sum(range(300)))}]
    final = lines[-1]
    assert final["ok"] is True
    assert final["decode_errors"] == 2  # the garbage pose and the empty scan, counted not fatal
    assert sub.returncode == 0
    assert pub.wait(timeout=30) == 0


def test_query_liveliness_and_timeout(zenoh_endpoint) -> None:
    with Router([zenoh_endpoint]):
        cfg = ZenohConfig(mode="client", connect=[zenoh_endpoint])
        with Bus(cfg, service="explorer") as a, Bus(cfg, service="probe") as b:
            assert b.wait_alive("explorer", timeout_s=10)
            with pytest.raises(BusTimeout):
                b.get("explore/goal", timeout_s=0.5)
            a.queryable("explore/goal", lambda params: Goal(stamp=1.0, goal_id=int(params[3:] or 0),
                                                            position=(1, 2, 3)))
            # the declaration reaches the router asynchronously: a query routed before it
            # finds no queryable and times out, so ask again until it answers (10 s at most)
            deadline = time.monotonic() + 10
            goal = None
            while goal is None:
                try:
                    goal = b.get("explore/goal", parameters="id=7", timeout_s=1.0)
                except BusTimeout:
                    if time.monotonic() > deadline:
                        raise
            assert goal.goal_id == 7 and goal.position == (1.0, 2.0, 3.0)
        with Bus(cfg, service="probe2") as c:
            deadline = time.monotonic() + 10
            while "explorer" in c.alive_services() and time.monotonic() < deadline:
                time.sleep(0.1)
            assert "explorer" not in c.alive_services()


def test_callback_exceptions_are_counted_not_fatal(zenoh_endpoint) -> None:
    with Router([zenoh_endpoint]):
        cfg = ZenohConfig(mode="client", connect=[zenoh_endpoint])
        with Bus(cfg) as a, Bus(cfg) as b:
            got: list[Pose] = []

            def handler(m: Pose) -> None:
                if m.stamp < 1:
                    raise RuntimeError("boom")
                got.append(m)

            b.subscribe("pose/mocap", handler)
            time.sleep(0.3)
            a.publish("pose/mocap", Pose(stamp=0, position=(0, 0, 0), orientation=(0, 0, 0, 1)))
            a.publish("pose/mocap", Pose(stamp=2, position=(0, 0, 0), orientation=(0, 0, 0, 1)))
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                time.sleep(0.05)
            assert [m.stamp for m in got] == [2.0]
            assert b.stats.of("pose/mocap").callback_errors == 1


def test_qos_classes() -> None:
    import zenoh

    assert qos_for("pose/mocap").priority == zenoh.Priority.REAL_TIME
    assert qos_for("pose/mocap").express
    assert qos_for("mission/cmd").congestion == zenoh.CongestionControl.BLOCK
    assert qos_for("scan").congestion == zenoh.CongestionControl.DROP
    assert qos_for("map/update").priority == zenoh.Priority.DATA
    # deltas must not be dropped: a lost one hides its cells from every replica
    assert qos_for("map/update").congestion == zenoh.CongestionControl.BLOCK
