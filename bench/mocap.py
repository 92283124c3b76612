"""Mocap bridge benchmark: the labsim Motive stand-in streaming at 240 Hz to the bridge.

The stand-in (a :class:`NatNetServer` driven by :class:`MotiveStreamer`) streams a drone flying a
circle; the bridge (:class:`NatNetClient`, the ``mocap`` service's client) receives it over
loopback UDP and publishes every pose on a real Zenoh session.  Measured in the same run:

* ``latency_p50_ms`` / ``latency_p99_ms``: the bridge's added latency, datagram received ->
  ``pose/mocap`` published (``put`` returned);
* ``frames_dropped``: frames the server sent with the drone tracked that the bridge did not
  publish;
* ``pose_error_mm``: RMS distance between the published position and labsim's ground truth of
  the same frame (noise off by default, so this checks frames and precision);
* extras: the same stream read by the reference peer, the third-party ``natnet`` client, with
  server send -> callback latency for both clients (``send_to_*``), Zenoh deliveries seen by a
  subscriber, and the maximum pose error.

Server, reference peer (+ subscriber) and bridge run in three processes so that the bridge's
figures are not the GIL contention of its neighbours; send times are ``time.monotonic``, which
is system-wide on Linux.

Prints one JSON object (``--json``) or a short table.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.bus import Bus  # noqa: E402
from common.config import ZenohConfig  # noqa: E402
from services.labsim.core.motive import BodySpec, CaptureConfig, MotiveEmulator  # noqa: E402
from services.labsim.natnet_server import MotiveStreamer, NatNetServer  # noqa: E402
from services.mocap.core.bridge import MocapPose  # noqa: E402
from services.mocap.params import Params  # noqa: E402
from services.mocap.service import NatNetClient, pose_message  # noqa: E402


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


def _circle(t: float) -> dict[int, tuple]:
    a = 0.8 * t
    pos = (1.5 * math.cos(a), 1.5 * math.sin(a), 1.2 + 0.3 * math.sin(2 * a))
    yaw = a + math.pi / 2
    return {1: (pos, (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))}


GROUP = "239.255.42.99"


class _TimedServer(NatNetServer):
    """Records when each frame number left (``time.monotonic``: system-wide on Linux)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.sent_at: dict[int, float] = {}

    def send_frame(self, packet: bytes) -> int:
        # Stamped before sendto: a receiver woken by the datagram may preempt this process.
        t = time.monotonic()
        n = super().send_frame(packet)
        if n:
            self.sent_at[int.from_bytes(packet[4:8], "little", signed=True)] = t
        return n


def role_server(args: argparse.Namespace) -> int:
    """Child process: the labsim Motive stand-in; streams on "go", reports truth at the end."""
    noise = args.noise
    cfg = CaptureConfig(rate_hz=args.rate, latency_s=0.004, jitter_s=0.0003 if noise else 0.0,
                        position_noise_m=0.0002 if noise else 0.0,
                        angle_noise_rad=0.0005 if noise else 0.0)
    emu = MotiveEmulator(cfg, [BodySpec("uav1", 1)])
    multicast = args.connection == "multicast"
    truth: dict[int, list[float]] = {}
    tracked: set[int] = set()

    def on_capture(c) -> None:
        truth[c.frame.frame_number] = list(c.truth[1][0])
        if not c.lost and c.frame.rigid_bodies[0].tracking_valid:
            tracked.add(c.frame.frame_number)

    server = _TimedServer(command_port=0, data_port=args.data_port, multicast=multicast,
                          multicast_address=GROUP, model_definitions=emu.model_definitions())
    with server:
        print(f"ready {server.command_port} {server.data_port}", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 1
        with MotiveStreamer(server, emu, _circle, on_capture):
            time.sleep(args.duration)
    sent = {n: t for n, t in server.sent_at.items() if n in tracked}
    print(json.dumps({"sent": sent, "truth": {n: truth[n] for n in sent}}), flush=True)
    return 0


def role_reference(args: argparse.Namespace) -> int:
    """Child process: the third-party ``natnet`` client and a Zenoh subscriber of pose/mocap."""
    import natnet

    frames: dict[int, float] = {}
    zenoh_rx = [0]
    multicast = args.connection == "multicast"
    ref = natnet.NatNetClient(server_ip_address="127.0.0.1", local_ip_address="127.0.0.1",
                              multicast_address=GROUP, command_port=args.command_port,
                              data_port=args.data_port, use_multicast=multicast)
    ref.on_data_frame_received_event.handlers.append(
        lambda df: frames.setdefault(df.prefix.frame_number, time.monotonic()))
    with Bus(ZenohConfig(mode="peer", connect=[args.endpoint])) as bus:
        bus.subscribe("pose/mocap", lambda _m: zenoh_rx.__setitem__(0, zenoh_rx[0] + 1))
        ref.connect(timeout=5)
        ref.run_async()
        print("ready", flush=True)
        sys.stdin.readline()  # "stop" (or EOF)
        time.sleep(0.3)
        ref.stop_async()
        ref.shutdown()
    print(json.dumps({"frames": frames, "zenoh_rx": zenoh_rx[0]}), flush=True)
    return 0


def _child(role: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, "--role", role, *extra],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _expect(proc: subprocess.Popen, prefix: str, timeout_s: float = 20.0) -> str:
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout_s)
    if not box or not box[0].startswith(prefix):
        proc.kill()
        raise RuntimeError(f"child did not say {prefix!r} (got {box[:1]})")
    return box[0]


def run_bench(duration_s: float, rate_hz: float, connection: str, noise: bool,
              with_reference: bool, realtime_priority: int | None = None) -> dict:
    """Server, reference peer and bridge in three processes (no shared GIL); see module doc."""
    multicast = connection == "multicast"
    data_port = _free_port(socket.SOCK_DGRAM) if multicast else 0
    common = ["--duration", str(duration_s), "--rate", str(rate_hz), "--connection",
              connection, "--data-port", str(data_port)] + (["--noise"] if noise else [])
    srv = _child("server", *common)
    ref = None
    try:
        _, cmd_port, data_port_s = _expect(srv, "ready").split()
        ep = f"tcp/127.0.0.1:{_free_port()}"
        ours: list[tuple[MocapPose, float]] = []
        with Bus(ZenohConfig(mode="peer", listen=[ep]), service="mocap") as bus:
            pub = bus.publisher("pose/mocap")

            def publish(p: MocapPose) -> None:
                pub.put(pose_message(p))
                ours.append((p, time.monotonic()))

            params = Params(connection=connection, command_port=int(cmd_port),
                            data_port=int(data_port_s), multicast_address=GROUP,
                            body_name="uav1", stats_period_s=3600,
                            realtime_priority=realtime_priority)
            client = NatNetClient(params, publish)
            stop = threading.Event()
            with client:
                th = threading.Thread(target=client.run, args=(stop,), daemon=True)
                th.start()
                if with_reference:
                    ref = _child("reference", "--command-port", cmd_port, "--data-port",
                                 data_port_s, "--connection", connection, "--endpoint", ep)
                    _expect(ref, "ready")
                time.sleep(1.0)  # clients connected, body named, Zenoh routes up
                srv.stdin.write("go\n")
                srv.stdin.flush()
                out = json.loads(_expect(srv, "{", timeout_s=duration_s + 30))
                time.sleep(0.3)
                stop.set()
                th.join(timeout=5)
            ref_out = {"frames": {}, "zenoh_rx": 0}
            if ref is not None:
                ref.stdin.write("stop\n")
                ref.stdin.flush()
                ref_out = json.loads(_expect(ref, "{", timeout_s=20))
    finally:
        for p in (srv, ref):
            if p is not None and p.poll() is None:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()

    sent = {int(k): v for k, v in out["sent"].items()}
    truth = {int(k): v for k, v in out["truth"].items()}
    published = {p.frame_number for p, _ in ours}
    errs_mm = [1e3 * math.dist(p.position, truth[p.frame_number]) for p, _ in ours
               if p.frame_number in truth]
    lat_ms = [1e3 * x for x in client.latencies_s]
    send_ours = [1e3 * (t - sent[p.frame_number]) for p, t in ours if p.frame_number in sent]
    ref_frames = {int(k): v for k, v in ref_out["frames"].items()}
    send_ref = [1e3 * (t - sent[n]) for n, t in ref_frames.items() if n in sent]
    return {
        "latency_p50_ms": round(_pct(lat_ms, 0.5), 4),
        "latency_p99_ms": round(_pct(lat_ms, 0.99), 4),
        "frames_dropped": len(set(sent) - published),
        "pose_error_mm": round(math.sqrt(sum(e * e for e in errs_mm) / len(errs_mm)), 6)
        if errs_mm else float("nan"),
        "pose_error_max_mm": round(max(errs_mm), 6) if errs_mm else float("nan"),
        "rate_hz": rate_hz,
        "connection": connection,
        "duration_s": duration_s,
        "frames_sent": len(sent),
        "poses_published": len(published & set(sent)),
        "zenoh_received": ref_out["zenoh_rx"],
        "bridge_dropped": client.bridge.stats.dropped,
        "latency_max_ms": round(max(lat_ms), 4) if lat_ms else float("nan"),
        "send_to_publish_p50_ms": round(_pct(send_ours, 0.5), 4),
        "send_to_publish_p99_ms": round(_pct(send_ours, 0.99), 4),
        "ref_natnet_frames": len(set(ref_frames) & set(sent)),
        "ref_natnet_send_to_callback_p50_ms": round(_pct(send_ref, 0.5), 4),
        "ref_natnet_send_to_callback_p99_ms": round(_pct(send_ref, 0.99), 4),
        "noise": noise,
        "realtime_priority": realtime_priority,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--duration", type=float, default=10.0, help="streaming time, s")
    ap.add_argument("--rate", type=float, default=240.0, help="mocap rate, Hz")
    ap.add_argument("--connection", choices=("unicast", "multicast"), default="unicast")
    ap.add_argument("--noise", action="store_true", help="labsim's default noise and jitter")
    ap.add_argument("--no-reference", action="store_true", help="skip the natnet peer")
    ap.add_argument("--realtime-priority", type=int, default=None,
                    help="SCHED_FIFO priority of the bridge's receive thread (needs root)")
    ap.add_argument("--role", choices=("bridge", "server", "reference"), default="bridge",
                    help=argparse.SUPPRESS)
    ap.add_argument("--command-port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--data-port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "server":
        return role_server(args)
    if args.role == "reference":
        return role_reference(args)
    res = run_bench(args.duration, args.rate, args.connection, args.noise,
                    with_reference=not args.no_reference,
                    realtime_priority=args.realtime_priority)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:40s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
