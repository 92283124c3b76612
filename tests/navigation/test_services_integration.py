"""The three navigation services as real processes over Zenoh on loopback.

A probe publishes a map update (a free box around the robot, a trunk beyond it), the pose at
10 Hz and goals; the services must answer with an exploration goal and status (explorer), a
path around the trunk or an ``explore/unreachable`` with a reason (global planner), and
``path/local`` at >= 2 Hz (local planner).
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from common.bus import Bus, Router
from common.config import ZenohConfig
from common.messages import ExploreStatus, Goal, MapUpdate, Pose, Unreachable
from common.messages import Path as PathMsg

REPO = Path(__file__).resolve().parents[2]
RES = 0.1

pytestmark = [pytest.mark.integration, pytest.mark.slow]


class _Inbox:
    def __init__(self) -> None:
        self.items: list[tuple[float, Any]] = []
        self.cond = threading.Condition()

    def __call__(self, msg: object) -> None:
        with self.cond:
            self.items.append((time.monotonic(), msg))
            self.cond.notify_all()

    def wait(self, pred: Callable[[Any], bool], timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for _, m in self.items:
                    if pred(m):
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def count_since(self, t0: float) -> int:
        with self.cond:
            return sum(1 for t, _ in self.items if t >= t0)


def _box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    ax = [(np.arange(np.floor(a / RES), np.ceil(b / RES)) + 0.5) * RES
          for a, b in ((x0, x1), (y0, y1), (z0, z1))]
    return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)


def _trunk(cx: float, cy: float, r: float) -> np.ndarray:
    c = _box(cx - r - 0.1, cx + r + 0.1, cy - r - 0.1, cy + r + 0.1, 0.0, 3.0)
    d = np.hypot(c[:, 0] - cx, c[:, 1] - cy)
    return c[(d <= r) & (d > r - 0.15)]


def _profile(tmp_path: Path, endpoint: str) -> Path:
    prof = {
        "name": "nav-test",
        "pose_source": "truth",
        "clock": "wall",
        "zenoh": {"mode": "client", "connect": [endpoint]},
        "services": {
            "explorer": {"params": {"strategy": "paper", "world_size_m": [20.0, 20.0]}},
            "global_planner": {"params": {}},
            "local_planner": {"params": {"rate_hz": 5.0}},
        },
    }
    p = tmp_path / "nav-test.yaml"
    p.write_text(yaml.safe_dump(prof))
    return p


def _dump(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.terminate()
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=5)
    return (out or "")[-3000:]


def test_services_plan_from_map_pose_and_goal(tmp_path, zenoh_endpoint, procs, env) -> None:
    profile = _profile(tmp_path, zenoh_endpoint)
    with Router([zenoh_endpoint]):
        names = ("explorer", "global_planner", "local_planner")
        for name in names:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "services.cli", name, "--profile", str(profile),
                 "--log-level", "INFO"],
                cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            ))
        cfg = ZenohConfig(mode="client", connect=[zenoh_endpoint])
        stop = threading.Event()
        with Bus(cfg, service="probe") as bus:
            goals, status, gpaths, lpaths, unreach = (_Inbox() for _ in range(5))
            bus.subscribe("explore/goal", goals, Goal)
            bus.subscribe("explore/status", status, ExploreStatus)
            bus.subscribe("path/global", gpaths, PathMsg)
            bus.subscribe("path/local", lpaths, PathMsg)
            bus.subscribe("explore/unreachable", unreach, Unreachable)
            try:
                for name in names:
                    assert bus.wait_alive(name, timeout_s=60.0), (
                        f"{name} never came up:\n" + _dump(procs[names.index(name)])
                    )
                free = _box(-2.0, 2.0, -2.0, 2.0, 1.0, 2.0)
                trunk = _trunk(4.0, 0.05, 0.3)
                cells = np.vstack([free, trunk]).astype(np.float32)
                states = np.concatenate([-np.ones(len(free)), np.ones(len(trunk))]).astype(np.int8)

                def feed() -> None:
                    seq = 0
                    while not stop.is_set():
                        now = time.time()
                        bus.publish("pose/truth", Pose(stamp=now, position=(0.05, 0.05, 1.5),
                                                       orientation=(0.0, 0.0, 0.0, 1.0)))
                        if seq % 10 == 0:  # the full map now and then: late joiners get it too
                            bus.publish("map/update", MapUpdate(
                                stamp=now, resolution_m=RES, centers=cells, states=states,
                                seq=seq // 10, full=True))
                        seq += 1
                        stop.wait(0.1)

                feeder = threading.Thread(target=feed, daemon=True)
                feeder.start()

                # Explorer: a goal on the frontier of the free box, and a status.
                g = goals.wait(lambda m: m.kind == "explore", 30.0)
                assert g is not None, "no exploration goal:\n" + _dump(procs[0])
                assert 1.0 < np.hypot(g.position[0], g.position[1]) < 3.5, g
                st = status.wait(lambda m: m.goal_id is not None, 30.0)
                assert st is not None and 0.0 < st.coverage < 1.0 and not st.done

                # Global planner: a path to that goal.
                p = gpaths.wait(lambda m: m.goal_id == g.goal_id, 30.0)
                assert p is not None, "no path for the explorer's goal:\n" + _dump(procs[1])
                np.testing.assert_allclose(p.waypoints[-1], g.position, atol=1e-6)

                # A manual goal behind the trunk: the path goes around it.  Updates are
                # droppable under congestion (bus QoS), so first let one more full map
                # (every 10th update, ~1 s) reach the planner on this loaded machine.
                time.sleep(2.5)
                behind = Goal(stamp=time.time(), goal_id=1000, position=(8.0, 0.0, 1.5),
                              kind="manual")
                bus.publish("explore/goal", behind)
                p = gpaths.wait(lambda m: m.goal_id == 1000, 30.0)
                assert p is not None, "no path around the trunk:\n" + _dump(procs[1])
                w = p.waypoints
                assert len(w) >= 3
                dense = np.vstack([a + np.linspace(0, 1, 200)[:, None] * (b - a)
                                   for a, b in itertools.pairwise(w)])
                d = np.hypot(dense[:, None, 0] - trunk[None, :, 0],
                             dense[:, None, 1] - trunk[None, :, 1])
                assert d.min() - RES / 2 >= 0.45 - 1e-6, "path touches the trunk"

                # A goal outside the world: unreachable with a reason, no path.
                bus.publish("explore/goal", Goal(stamp=time.time(), goal_id=1001,
                                                 position=(80.0, 0.0, 1.5), kind="manual"))
                u = unreach.wait(lambda m: m.goal_id == 1001, 30.0)
                assert u is not None and "outside" in u.reason
                assert gpaths.wait(lambda m: m.goal_id == 1001, 1.0) is None

                # Local planner: path/local at >= 2 Hz (it is the onboard's heartbeat).
                assert lpaths.wait(lambda m: len(m.waypoints) > 0, 30.0) is not None
                t0 = time.monotonic()
                time.sleep(3.0)
                n = lpaths.count_since(t0)
                assert n >= 6, f"path/local at {n / 3.0:.1f} Hz"
            finally:
                stop.set()
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
        for name, proc in zip(names, procs):
            assert proc.returncode in (0, -15), f"{name} exit {proc.returncode}:\n{_dump(proc)}"
