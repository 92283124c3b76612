"""A tiny bus peer run as a separate process by the integration tests.

``python peer.py sub ENDPOINT N``: print one JSON line per valid Pose/Scan until N arrived, then
the decode-error count.  ``python peer.py pub ENDPOINT N``: send garbage, then N valid Poses and
one Scan.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np

from common.bus import Bus
from common.config import ZenohConfig
from common.messages import Pose, Scan, Transform


def main(argv: list[str]) -> int:
    role, endpoint, n = argv[0], argv[1], int(argv[2])
    cfg = ZenohConfig(mode="client", connect=[endpoint])
    if role == "sub":
        done = threading.Event()
        count = {"pose": 0, "scan": 0}
        with Bus(cfg, service="sub") as bus:
            def on_pose(m: Pose) -> None:
                count["pose"] += 1
                print(json.dumps({"pose": list(m.position), "stamp": m.stamp}), flush=True)
                if count["pose"] >= n and count["scan"] >= 1:
                    done.set()

            def on_scan(m: Scan) -> None:
                count["scan"] += 1
                print(json.dumps({"scan": m.points.shape[0],
                                  "sum": float(m.points.sum())}), flush=True)
                if count["pose"] >= n:
                    done.set()

            bus.subscribe("pose/truth", on_pose, Pose)
            bus.subscribe("scan", on_scan, Scan)
            print(json.dumps({"ready": True}), flush=True)
            ok = done.wait(30)
            print(json.dumps({"decode_errors": bus.stats.decode_errors, "ok": ok}), flush=True)
            return 0 if ok else 1
    with Bus(cfg, service="pub") as bus:
        if not bus.wait_alive("sub", timeout_s=20):
            return 2
        time.sleep(0.3)
        bus.put_raw("pose/truth", b"\x00garbage\xff" * 3)
        bus.put_raw("scan", b"")
        for i in range(n):
            bus.publish("pose/truth", Pose(stamp=float(i), position=(i, 2.0 * i, 1.5),
                                           orientation=(0, 0, 0, 1)))
            time.sleep(0.01)
        pts = np.arange(300, dtype=np.float32).reshape(100, 3)
        bus.publish("scan", Scan(stamp=1.0, points=pts, times_s=np.zeros(len(pts), np.float32),
                                 sensor_pose=Transform(),
                                 sensor_model="vlp16", max_range_m=100.0))
        time.sleep(0.5)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
