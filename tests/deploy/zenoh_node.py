"""A small Zenoh node for the two-host tests: router, publisher or subscriber.

    python zenoh_node.py router --listen tcp/10.1.2.1:7447
    python zenoh_node.py pub --connect tcp/10.1.2.1:7447 --key K --token T --rate-hz 20
    python zenoh_node.py sub --connect tcp/10.1.2.1:7447 --key K --token T --out FILE

Every node uses a short lease so a cut link is noticed in seconds.  ``sub`` appends one line per
event to ``--out`` (``msg <n>``, ``alive <token>``, ``lost <token>``), flushed at once, so the
test can read what the far side saw even when the network between them is gone.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import zenoh


def config(mode: str, connect: list[str], listen: list[str], lease_ms: int) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("transport/link/tx/lease", str(lease_ms))
    cfg.insert_json5("transport/link/tx/keep_alive", "4")
    return cfg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("role", choices=["router", "pub", "sub"])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--key", default="flexhil/uav1/event/netns_test")
    ap.add_argument("--token", default="flexhil/uav1/alive/netns_pub")
    ap.add_argument("--rate-hz", type=float, default=20.0)
    ap.add_argument("--lease-ms", type=int, default=2000)
    ap.add_argument("--out", default=None)
    ap.add_argument("--max-s", type=float, default=300.0, help="exit after this long anyway")
    a = ap.parse_args(argv)

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    mode = "router" if a.role == "router" else "client"
    out = open(a.out, "a", buffering=1) if a.out else sys.stdout  # noqa: SIM115

    def note(line: str) -> None:
        out.write(f"{time.monotonic():.3f} {line}\n")
        out.flush()

    deadline = time.monotonic() + a.max_s
    with zenoh.open(config(mode, a.connect, a.listen, a.lease_ms)) as s:
        note(f"up {a.role}")
        if a.role == "pub":
            token = s.liveliness().declare_token(a.token)
            pub = s.declare_publisher(a.key)
            n = 0
            while not stop.wait(1.0 / a.rate_hz) and time.monotonic() < deadline:
                pub.put(str(n).encode())
                n += 1
            token.undeclare()
        elif a.role == "sub":
            def on_msg(sample: zenoh.Sample) -> None:
                note(f"msg {sample.payload.to_bytes().decode(errors='replace')}")

            def on_alive(sample: zenoh.Sample) -> None:
                kind = "alive" if sample.kind == zenoh.SampleKind.PUT else "lost"
                note(f"{kind} {sample.key_expr}")

            sub = s.declare_subscriber(a.key, on_msg)
            live = s.liveliness().declare_subscriber(a.token, on_alive, history=True)
            while not stop.wait(0.2) and time.monotonic() < deadline:
                pass
            live.undeclare()
            sub.undeclare()
        else:
            while not stop.wait(0.2) and time.monotonic() < deadline:
                pass
        note("down")
    return 0


if __name__ == "__main__":
    sys.exit(main())
