"""A degraded ground<->onboard link during a sim mission (issue 16, item 5).

Every service is a real process on loopback, each started as on its own host: the router, the
world (simulated autopilot), mapper, explorer and both planners connect to the router directly;
the onboard service's Zenoh client connects through the link-fault proxy
(``tests/link_proxy.py``); ``flexhil mission`` drives the mission.  MAVLink between the onboard
and the autopilot stays on its own UDP link (the serial cable).  Mid-flight the link gets 300 ms
of delay with 100 ms of jitter, then a 3 s stall, then the delay again and a clean link.

Asserted: the vehicle holds during the stall (FAILSAFE_HOLD for a stale pose, zero setpoints,
the true position still), resumes after, never lands for it, and completes the mission with no
collision; and it never flies on a stale path: every path the onboard took was younger than
its path timeout, and the stale ones the stall delivered in a burst were dropped.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from link_proxy import LinkProxy  # type: ignore[import-not-found]
from tests_support import free_port  # type: ignore[import-not-found]

from common.bus import Bus
from common.config import ZenohConfig
from common.messages import OnboardState, Pose

REPO = Path(__file__).resolve().parents[2]
GROUND = ("world", "mapper", "explorer", "global_planner", "local_planner")

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: Link faults: one-way delay and jitter (s), the stall (s).
DELAY_S, JITTER_S, STALL_S = 0.3, 0.1, 3.0
#: The onboard's path timeout in the sim profile (s): no path older than this may be flown.
PATH_TIMEOUT_S = 1.0


class Observer:
    """A ground-side bus on the router itself (not through the proxy): ``pose/truth`` (the
    world's, so on time) and ``onboard/state`` (through the proxy, so late after a stall)."""

    def __init__(self, endpoint: str) -> None:
        self.bus = Bus(ZenohConfig(mode="client", connect=[endpoint], connect_timeout_s=60))
        self.bus.open(wait=True)
        self.lock = threading.Lock()
        self.states: list[tuple[float, OnboardState]] = []
        self.poses: list[tuple[float, float, np.ndarray, np.ndarray]] = []
        self.bus.subscribe("onboard/state", self._on_state, OnboardState)
        self.bus.subscribe("pose/truth", self._on_pose, Pose)

    def _on_state(self, msg: OnboardState) -> None:
        with self.lock:
            self.states.append((time.monotonic(), msg))

    def _on_pose(self, msg: Pose) -> None:
        with self.lock:
            self.poses.append((time.monotonic(), float(msg.stamp),
                               np.asarray(msg.position, dtype=float),
                               np.asarray(msg.velocity_mps or (0, 0, 0), dtype=float)))

    def latest_state(self) -> str | None:
        with self.lock:
            return self.states[-1][1].state if self.states else None

    def sim_now(self) -> float:
        """The session clock now, by the world's last pose (on time: not through the proxy)."""
        with self.lock:
            return self.poses[-1][1] if self.poses else 0.0

    def close(self) -> None:
        self.bus.close()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def _wait(pred, timeout_s: float, what: str, logs: Path) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.1)
    dump = "\n".join(f"--- {p.name} ---\n{p.read_text(errors='replace')[-2500:]}"
                     for p in sorted(logs.glob("*.log")))
    pytest.fail(f"{what} not within {timeout_s:.0f} s\n{dump}")


def test_delay_then_stall_on_the_onboard_link_holds_and_resumes(tmp_path: Path, env) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    router = f"tcp/127.0.0.1:{free_port('tcp')}"
    bind, remote = free_port("udp"), free_port("udp")
    links = (f"[{{bind_host: 127.0.0.1, bind_port: {bind}, remote_host: 127.0.0.1, "
             f"remote_port: {remote}, name: onboard}}]")
    sets = [f"services.world.params.vehicle.mavlink.links={links}",
            f"services.onboard.params.connection=udpin:127.0.0.1:{remote}",
            # Big enough that the take-off spot does not see it all: the mission must fly (an
            # 8 x 8 m box was explored from the ground at real time, and the test never saw
            # FLIGHT).
            "services.explorer.params.world_size_m=[14.0, 14.0]",
            f"services.mapper.params.data_dir={tmp_path / 'mapper'}",
            f"services.onboard.params.path_timeout_s={PATH_TIMEOUT_S}",
            # The subject is the Zenoh link, not CPU starvation: on a shared 2-core machine the
            # world (autopilot) was seen to miss its heartbeats for 3 s (RTF 0.3), which lands
            # the vehicle by design.  Give the MAVLink side more slack than the default 3 s.
            "services.onboard.params.heartbeat_timeout_s=8.0"]
    set_args = [x for s in sets for x in ("--set", s)]
    stats = tmp_path / "onboard-stats.json"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    files = []

    def start(name: str, argv: list[str]) -> None:
        f = (logs / f"{name}.log").open("wb")
        files.append(f)
        procs[name] = subprocess.Popen(argv, cwd=REPO, env=env, stdout=f,
                                       stderr=subprocess.STDOUT)

    port = int(router.rsplit(":", 1)[1])
    observer: Observer | None = None
    try:
        start("router", _cli("router", "--listen", router))
        observer = Observer(router)
        with LinkProxy(("127.0.0.1", port), seed=16) as link:
            for svc in GROUND:
                # Real time: the autopilot's offboard-loss timeout (3 s of sim time) stays 3 s
                # of wall time when the onboard process is starved for a moment.
                extra = ["--speed", "1"] if svc == "world" else []
                start(svc, _cli(svc, "--profile", "sim", "--mode", "client", "--connect",
                                router, *set_args, *extra))
            start("onboard", _cli("onboard", "--profile", "sim", "--mode", "client",
                                  "--connect", link.endpoint, "--stats", str(stats),
                                  *set_args))
            start("mission", _cli("mission", "--profile", "sim", "--connect", router,
                                  "--run-dir", str(tmp_path / "run"), "--no-record",
                                  "--max-wall-s", "480", "--log-level", "INFO", *set_args))

            _wait(lambda: observer.latest_state() == "FLIGHT", 300, "onboard in FLIGHT", logs)
            time.sleep(2.0)
            link.set(delay_s=DELAY_S, jitter_s=JITTER_S)
            time.sleep(5.0)
            assert procs["mission"].poll() is None, "the mission ended before the stall"
            stall_from = observer.sim_now()
            t_stall = time.monotonic()
            link.stall()
            time.sleep(STALL_S)
            link.resume()
            t_resume = time.monotonic()
            stall_to = observer.sim_now()
            time.sleep(5.0)
            link.clear()
            assert link.stats.resets == 0 and link.stats.accepted >= 1

            _wait(lambda: procs["mission"].poll() is not None, 480, "the mission's end", logs)
        mission_rc = procs["mission"].returncode
        procs["onboard"].send_signal(signal.SIGTERM)
        procs["onboard"].wait(timeout=60)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in files:
            f.close()
        if observer is not None:
            observer.close()

    text = {p.stem: p.read_text(errors="replace") for p in logs.glob("*.log")}
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert mission_rc == 0 and summary["outcome"] == "complete", (summary, text["mission"][-3000:])
    assert summary["collisions"] == 0

    states = [m for _, m in observer.states]
    seen = [m.state for m in states]
    assert "FAILSAFE_LAND" not in seen, [f"{m.state}: {m.reason}" for m in states[-30:]]
    # The hold: entered during the stall for a stale pose, with zero setpoints, and left after.
    # Stamped on the onboard's session clock, which reaches it over the stalled link too: it
    # stands still during the stall, at about its start (less the delay).
    holds = [m for m in states if m.state == "FAILSAFE_HOLD"
             and stall_from - 2.0 <= m.stamp <= stall_to + 2.0]
    assert holds, ("no FAILSAFE_HOLD during the stall", stall_from, stall_to,
                   [(m.stamp, m.state, m.reason) for m in states
                    if stall_from - 5 <= m.stamp <= stall_to + 5])
    assert any("pose stale" in m.reason for m in holds), [m.reason for m in holds]
    for m in holds:
        if m.last_setpoint is not None:
            assert np.allclose(m.last_setpoint.velocity_mps, 0.0), m
    after = [m.state for m in states if m.stamp > stall_to]
    assert "FLIGHT" in after, after[:40]  # resumed the mission
    assert after[-1] in ("LANDED", "DISARMED"), after[-10:]

    # The vehicle itself (the world's truth, on time), from the hold (1 s into the stall, wall
    # time) to the resume: it brakes and stays.  The world may run well below real time on a
    # loaded machine (RTF 0.2 seen), so braking is judged on sim time.
    window = [(s, p, v) for t, s, p, v in observer.poses if t_stall + 1.2 <= t <= t_resume]
    assert len(window) > 5, len(window)
    pos = np.array([p for _, p, _ in window])
    drift = float(np.linalg.norm(pos.max(axis=0) - pos.min(axis=0)))
    speeds = [float(np.linalg.norm(v)) for _, _, v in window]
    speed = float(np.mean(speeds[-3:]))
    braked_s = window[-1][0] - window[0][0]
    assert drift < 0.5, (drift, speeds)  # braking from at most 1 m/s, then still
    if braked_s >= 1.5:
        assert speed < 0.15, (speed, braked_s, speeds)
    else:
        assert speed <= max(0.2, speeds[0]), (speed, braked_s, speeds)

    # Never a stale path: the onboard dropped what the stall delivered late and flew only
    # paths younger than its path timeout (ages by their stamps, at the tick that took them).
    st = json.loads(stats.read_text())
    assert st["paths_used"] > 10, st
    # Checked on arrival; taken by the next 20 ms tick (100 ms: a tick late under load).
    assert st["path_age_max_ms"] <= PATH_TIMEOUT_S * 1e3 + 100.0, st
    assert st["paths_stale"] >= 1, st
    print(json.dumps({"path_age_max_ms": st["path_age_max_ms"],
                      "path_age_p99_ms": st["path_age_p99_ms"],
                      "paths_stale": st["paths_stale"], "paths_used": st["paths_used"],
                      "poses_late": st.get("poses_late"), "hold_drift_m": round(drift, 3),
                      "hold_end_speed_mps": round(speed, 3), "braked_sim_s": round(braked_s, 2),
                      "flight_time_s": summary.get("flight_time_s"),
                      "holds": len(holds)}))
