"""Bus benchmark: Pose at 200 Hz and VLP-16-sized Scans at 10 Hz between two processes.

The publisher stamps each message with ``time.monotonic()`` (system-wide on Linux, so valid
across processes); the subscriber, a separate process, records arrival minus stamp.  Prints JSON:
``pose_p50_ms``, ``pose_p99_ms``, ``scan_p50_ms``, ``scan_p99_ms``, ``scan_codec_ms``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.bus import Bus  # noqa: E402
from common.codec import decode, encode  # noqa: E402
from common.config import ZenohConfig  # noqa: E402
from common.messages import Pose, Scan, Transform  # noqa: E402

VLP16_POINTS = 28_800


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _scan(stamp: float, rng: np.random.Generator) -> Scan:
    pts = rng.uniform(-30, 30, (VLP16_POINTS, 3)).astype(np.float32)
    return Scan(stamp=stamp, points=pts, times_s=np.zeros(len(pts), np.float32),
                sensor_pose=Transform(), sensor_model="vlp16",
                max_range_m=100.0)


def subscriber(endpoint: str, n_pose: int, n_scan: int) -> int:
    """Child process: listen, collect latencies, print them as JSON."""
    lat = {"pose": [], "scan": []}
    done = threading.Event()
    with Bus(ZenohConfig(mode="peer", listen=[endpoint]), service="bench_sub") as bus:
        def on_pose(m: Pose) -> None:
            lat["pose"].append(time.monotonic() - m.stamp)

        def on_scan(m: Scan) -> None:
            if m.seq < 0:
                return  # warm-up: first large messages size the transport's buffers
            lat["scan"].append(time.monotonic() - m.stamp)
            if len(lat["scan"]) >= n_scan:
                done.set()

        bus.subscribe("pose/truth", on_pose, Pose)
        bus.subscribe("scan", on_scan, Scan)
        print("ready", flush=True)
        done.wait(120)
        time.sleep(0.2)
    print(json.dumps(lat), flush=True)
    return 0


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q)) if xs else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print only the JSON result")
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of each phase")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return subscriber(args.child[0], int(args.child[1]), int(args.child[2]))

    rng = np.random.default_rng(0)
    scan = _scan(0.0, rng)
    for _ in range(5):  # warm caches and allocator before timing
        decode(encode(scan), Scan)
    samples = []
    for _ in range(200):
        t0 = time.perf_counter()
        decode(encode(scan), Scan)
        samples.append(time.perf_counter() - t0)
    codec_ms = float(np.median(samples)) * 1e3

    n_pose = int(200 * args.seconds)
    n_scan = int(10 * args.seconds)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = subprocess.Popen(
        [sys.executable, __file__, "--child", endpoint, str(n_pose), str(n_scan)],
        stdout=subprocess.PIPE, text=True, env=env,
    )
    try:
        if child.stdout is None or child.stdout.readline().strip() != "ready":
            raise RuntimeError("subscriber process did not start")
        with Bus(ZenohConfig(mode="peer", connect=[endpoint]), service="bench_pub") as bus:
            if not bus.wait_alive("bench_sub", timeout_s=20):
                raise RuntimeError("subscriber never joined")
            time.sleep(0.5)
            pub_pose = bus.publisher("pose/truth")
            pub_scan = bus.publisher("scan")
            period = 1 / 200
            nxt = time.monotonic()
            for _ in range(n_pose):
                pub_pose.put(Pose(stamp=time.monotonic(), position=(1, 2, 3),
                                  orientation=(0, 0, 0, 1), velocity_mps=(0.1, 0, 0)))
                nxt += period
                time.sleep(max(0.0, nxt - time.monotonic()))
            time.sleep(0.3)
            for _ in range(5):
                warm = _scan(0.0, rng)
                warm.seq = -1
                warm.stamp = time.monotonic()
                pub_scan.put(warm)
                time.sleep(0.1)
            for i in range(n_scan):
                msg = _scan(0.0, rng)
                msg.seq = i
                msg.stamp = time.monotonic()
                pub_scan.put(msg)
                time.sleep(0.1)
            out, _ = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
    lat = json.loads(out.strip().splitlines()[-1])
    result = {
        "pose_p50_ms": round(_pct(lat["pose"], 50), 3),
        "pose_p99_ms": round(_pct(lat["pose"], 99), 3),
        "scan_p50_ms": round(_pct(lat["scan"], 50), 3),
        "scan_p99_ms": round(_pct(lat["scan"], 99), 3),
        "scan_codec_ms": round(codec_ms, 3),
        "pose_received": len(lat["pose"]),
        "pose_sent": n_pose,
        "scan_received": len(lat["scan"]),
        "scan_sent": n_scan,
        "scan_points": VLP16_POINTS,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
