"""Ground-side mission driver and recorder for the two-host test (runs in the ground namespace).

    python mission_probe.py --connect tcp/10.1.2.1:7447 --out probe.jsonl \
        --waypoints "1,0,1.5;1,1,1.5"

Waits for ``world`` and ``onboard`` to be alive, sends ``mission/cmd start`` (take-off), streams
``path/local`` with the waypoints until the vehicle has flown them, then keeps recording.  Every
``onboard/state`` and (at most 5 Hz) ``pose/truth`` is appended to ``--out`` as one JSON line
with the monotonic time, flushed at once, so the test can read it while this runs.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import numpy as np

from common.bus import Bus
from common.config import ZenohConfig
from common.messages import Clock, MissionCmd, OnboardState, Path, Pose


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--vehicle", default="uav1")
    ap.add_argument("--waypoints", default="1.0,0.0,1.5")
    ap.add_argument("--alive-timeout-s", type=float, default=120.0)
    ap.add_argument("--mission-timeout-s", type=float, default=120.0)
    ap.add_argument("--max-s", type=float, default=400.0)
    a = ap.parse_args(argv)

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    out = open(a.out, "a", buffering=1)  # noqa: SIM115
    lock = threading.Lock()
    # "clock": the session clock (the world's), which paths are stamped with as the planners
    # do: the onboard drops a path older than its path timeout.
    last = {"state": None, "waypoints_left": None, "pose_t": 0.0, "clock": 0.0}

    def note(**kw: object) -> None:
        with lock:
            out.write(json.dumps({"t": time.monotonic(), **kw}) + "\n")
            out.flush()

    def on_state(msg: OnboardState) -> None:
        last["state"] = msg.state
        last["waypoints_left"] = msg.waypoints_left
        note(topic="onboard/state", state=msg.state, previous=msg.previous, reason=msg.reason,
             waypoints_left=msg.waypoints_left, armed=msg.armed)

    def on_clock(msg: Clock) -> None:
        last["clock"] = float(msg.stamp)

    def on_pose(msg: Pose) -> None:
        now = time.monotonic()
        if now - float(last["pose_t"] or 0.0) >= 0.2:
            last["pose_t"] = now
            note(topic="pose/truth", position=list(map(float, msg.position)))

    wps = np.array([[float(v) for v in p.split(",")] for p in a.waypoints.split(";")])
    # Started beside the router: wait for it like the services do (a single attempt lost the
    # race on a loaded machine).
    cfg = ZenohConfig(mode="client", connect=[a.connect], timeout_s=30.0, connect_timeout_s=60.0)
    deadline = time.monotonic() + a.max_s
    with Bus(cfg, vehicle=a.vehicle).open(wait=True, stop=stop) as bus:
        bus.subscribe("onboard/state", on_state, OnboardState)
        bus.subscribe("pose/truth", on_pose, Pose)
        bus.subscribe("clock", on_clock, Clock)
        for svc in ("world", "onboard"):
            bus.wait_alive(svc, timeout_s=a.alive_timeout_s, stop=stop)
            note(event=f"alive {svc}")
        # Alive means the session is open, not yet that its subscriptions are: wait for the
        # first onboard/state (its loop runs), and repeat the start until it leaves DISARMED.
        while last["state"] is None and not stop.wait(0.2) and time.monotonic() < deadline:
            pass
        mission_end = time.monotonic() + a.mission_timeout_s
        flew = False
        seq = 0
        sent_at = -1e9
        while not stop.wait(0.5) and time.monotonic() < min(mission_end, deadline):
            if last["state"] == "DISARMED" and time.monotonic() - sent_at > 3.0:
                bus.publish("mission/cmd",
                            MissionCmd(stamp=0.0, command="start", origin="two-host test"))
                sent_at = time.monotonic()
                note(event="start sent")
            # The planners stream path/local from take-off on; silence is a failsafe trigger.
            if last["state"] not in (None, "DISARMED", "ARMING"):
                bus.publish("path/local", Path(stamp=last["clock"], waypoints=wps, source="local",
                                               goal_id=1, seq=seq))
                seq += 1
            if last["state"] == "FLIGHT":
                flew = True
            if flew and last["state"] == "HOVER" and last["waypoints_left"] == 0:
                note(event="mission done")
                break
        else:
            note(event="mission timeout")
        # Keep the link busy like the ground planners would, and keep recording.
        while not stop.wait(0.5) and time.monotonic() < deadline:
            if last["state"] not in (None, "DISARMED", "LANDED"):
                bus.publish("path/local", Path(stamp=last["clock"], waypoints=wps[-1:],
                                               source="local",
                                               goal_id=1, seq=seq))
                seq += 1
    note(event="down")
    return 0


if __name__ == "__main__":
    sys.exit(main())
