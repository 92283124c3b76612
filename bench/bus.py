"""Bus benchmark: Pose at 200 Hz and VLP-16-sized Scans at 10 Hz between two processes.

The publisher stamps each message with ``time.monotonic()`` (system-wide on Linux, so valid
across processes); the subscriber, a separate process, records arrival minus stamp.  Prints JSON:
``pose_p50_ms``, ``pose_p99_ms``, ``scan_p50_ms``, ``scan_p99_ms``, ``scan_codec_ms``.

``--security mtls`` measures the deployed topology twice in the same run, each through a real
``flexhil router`` process: ``plain`` (TCP, no rules) and ``mtls`` (TLS with client
certificates, the generated access rules and the router's denial audit), publishing as the
``world`` and subscribing as the ``supervisor`` identity; it prints both and the targets
(pose p99 <= 2 ms, scan p99 <= 10 ms).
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


def subscriber(endpoint: str, n_pose: int, n_scan: int, config_file: str = "") -> int:
    """Child process: listen (or connect to a router), collect latencies, print them as JSON."""
    lat = {"pose": [], "scan": []}
    done = threading.Event()
    if config_file == "-":  # through a plain router
        zcfg = ZenohConfig(mode="client", connect=[endpoint])
    elif config_file:
        zcfg = ZenohConfig(mode="client", connect=[endpoint], config_file=config_file)
    else:
        zcfg = ZenohConfig(mode="peer", listen=[endpoint])
    with Bus(zcfg, service="supervisor" if config_file else "bench_sub") as bus:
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


def _start_router(endpoint: str, security_dir: str | None) -> subprocess.Popen[bytes]:
    """A ``flexhil router`` process: plain on ``endpoint``, or the mtls profile's config."""
    argv = [sys.executable, "-m", "services.cli", "router", "--log-level", "WARNING"]
    if security_dir is None:
        argv += ["--listen", endpoint]
    else:
        port = endpoint.rsplit(":", 1)[1]
        argv += ["--profile", "sim", "--set", "security.mode=mtls",
                 "--set", f"security.dir={security_dir}", "--set", f"security.port={port}"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(argv, env=env, cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def _open_retrying(zcfg: ZenohConfig, service: str, timeout_s: float = 30.0) -> Bus:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return Bus(zcfg, service=service).open()
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def measure(seconds: float, mode: str = "peer", security_dir: str | None = None
            ) -> dict[str, object]:
    """One phase: ``peer`` (direct), ``plain`` (through a router) or ``mtls`` (through the
    mtls router with the access rules)."""
    rng = np.random.default_rng(0)
    n_pose = int(200 * seconds)
    n_scan = int(10 * seconds)
    port = _free_port()
    router = None
    child_cfg = ""
    if mode == "peer":
        endpoint = f"tcp/127.0.0.1:{port}"
        pub_cfg = ZenohConfig(mode="peer", connect=[endpoint])
    elif mode == "plain":
        endpoint = f"tcp/127.0.0.1:{port}"
        router = _start_router(endpoint, None)
        pub_cfg = ZenohConfig(mode="client", connect=[endpoint])
        child_cfg = "-"
    else:
        from common import security
        from common.config import load_profile
        from services.registry import REGISTRY

        endpoint = f"tls/127.0.0.1:{port}"
        prof = load_profile("sim", sets=["security.mode=mtls", f"security.dir={security_dir}",
                                         f"security.port={port}"], catalog=REGISTRY)
        security.ensure_material(prof, REGISTRY)
        router = _start_router(endpoint, security_dir)
        pub_cfg = ZenohConfig(mode="client", connect=[endpoint], config_file=str(
            security.client_config_path(prof, "world")))
        child_cfg = str(security.client_config_path(prof, "supervisor"))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = None
    try:
        if router is not None:  # wait until the router listens
            _open_retrying(pub_cfg, "world").close()
        child = subprocess.Popen(
            [sys.executable, __file__, "--child", endpoint, str(n_pose), str(n_scan),
             *([child_cfg] if child_cfg else [])],
            stdout=subprocess.PIPE, text=True, env=env,
        )
        if child.stdout is None or child.stdout.readline().strip() != "ready":
            raise RuntimeError("subscriber process did not start")
        with _open_retrying(pub_cfg, "world" if router else "bench_pub") as bus:
            pub_pose = bus.publisher("pose/truth")
            pub_scan = bus.publisher("scan")
            deadline = time.monotonic() + 20
            while not pub_pose._pub.matching_status.matching or \
                    not pub_scan._pub.matching_status.matching:
                if time.monotonic() > deadline:
                    raise RuntimeError("subscriber never matched")
                time.sleep(0.05)
            time.sleep(0.5)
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
        if child is not None and child.poll() is None:
            child.kill()
        if router is not None:
            router.terminate()
            try:
                router.wait(timeout=10)
            except subprocess.TimeoutExpired:
                router.kill()
    lat = json.loads(out.strip().splitlines()[-1])
    return {
        "pose_p50_ms": round(_pct(lat["pose"], 50), 3),
        "pose_p99_ms": round(_pct(lat["pose"], 99), 3),
        "scan_p50_ms": round(_pct(lat["scan"], 50), 3),
        "scan_p99_ms": round(_pct(lat["scan"], 99), 3),
        "pose_received": len(lat["pose"]),
        "pose_sent": n_pose,
        "scan_received": len(lat["scan"]),
        "scan_sent": n_scan,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print only the JSON result")
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of each phase")
    ap.add_argument("--security", choices=("off", "mtls"), default="off",
                    help="mtls: plain and mtls through a router process, in the same run")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return subscriber(args.child[0], int(args.child[1]), int(args.child[2]),
                          args.child[3] if len(args.child) > 3 else "")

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

    if args.security == "mtls":
        import tempfile

        with tempfile.TemporaryDirectory(prefix="flexhil-bench-sec-") as sec:
            plain = measure(args.seconds, "plain")
            mtls = measure(args.seconds, "mtls", security_dir=sec)
        result: dict[str, object] = {
            "plain": plain, "mtls": mtls, "scan_codec_ms": round(codec_ms, 3),
            "scan_points": VLP16_POINTS,
            "targets": {"pose_p99_ms": 2.0, "scan_p99_ms": 10.0},
            "mtls_within_targets": bool(mtls["pose_p99_ms"] <= 2.0
                                        and mtls["scan_p99_ms"] <= 10.0),
        }
        print(json.dumps(result))
        return 0
    result = measure(args.seconds, "peer")
    result.update({"scan_codec_ms": round(codec_ms, 3), "scan_points": VLP16_POINTS})
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
