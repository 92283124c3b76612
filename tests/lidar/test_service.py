"""The ``lidar`` service over real UDP on loopback: packets of a simulated VLP-16 in (with
foreign and malformed datagrams among them), whole sweeps out as ``Scan``, drops counted; the
same through ``run_service`` and a real Zenoh session; and its import graph is base-only."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from common.bus import Bus
from common.codec import decode, encode
from common.config import ZenohConfig
from common.messages import Scan
from common.runtime import run_service
from services.lidar import service as lidar_service
from services.lidar.params import Params
from services.protocols.velodyne import encode_firings
from tests.lidar.vlp16_manual import build_packet

SEQ_US = 100_000 / 1800  # 10 Hz, 1800 firing sequences a turn


def _turns(n: int, t0_s: float = 10.0) -> list[bytes]:
    f = 1800 * n
    rng = np.random.default_rng(5)
    az = (np.arange(f) * 0.2) % 360.0
    d = rng.uniform(1.0, 40.0, size=(f, 16))
    d[rng.random((f, 16)) < 0.02] = 0.0
    return encode_firings(az, d, t0_s * 1e6, SEQ_US)


def _junk() -> list[bytes]:
    good = _turns(1)[0]
    blocks = [(100 * b, [(1000, 1)] * 32) for b in range(12)]
    return [good[:600], good + b"\x00" * 10, build_packet(blocks, 0, product_id=0x21),
            build_packet(blocks, 0, flag=b"\xff\xdd"), b"\x00" * 512]


def _send(port: int, datagrams: list[bytes]) -> None:
    """Send at a real VLP-16's pace (24 sequences a packet), never ahead of it."""
    period = 24 * SEQ_US * 1e-6
    start = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i, d in enumerate(datagrams):
            delay = start + i * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            s.sendto(d, ("127.0.0.1", port))


@pytest.mark.timeout(60)
def test_driver_turns_loopback_packets_into_scans_and_counts_junk() -> None:
    params = Params(host="127.0.0.1", recv_timeout_s=0.05, min_points=100)
    sock = lidar_service.PacketSocket(params.host, 0, params.recv_timeout_s)
    got: list[Scan] = []
    stop = threading.Event()
    packets = _turns(3)
    junk = _junk()
    stream = packets[:10] + junk + packets[10:]
    sender = threading.Thread(target=_send, args=(sock.port, stream), daemon=True)

    def publish(m: Scan) -> None:
        got.append(m)
        if len(got) >= 2:
            stop.set()

    threading.Timer(20.0, stop.set).start()  # a deadline, should the scans never come
    sender.start()
    try:
        driver = lidar_service.drive(params, sock, publish, time.time, stop)
    finally:
        stop.set()
        sock.close()
    st = driver.stats
    assert st.dropped == {"length": 3, "product": 1, "flag": 1}, st.as_dict()
    assert "HDL-32E" in st.last_drop["product"]
    assert st.packets >= 150
    # Turn 1 starts at azimuth 0 (whole), turn 2 ends where turn 3 begins.
    assert len(got) == 2
    for i, scan in enumerate(got):
        assert scan.seq == i and scan.sensor_pose is None and scan.sensor_model == "vlp16"
        assert len(scan.points) == 28800 and scan.rings is not None
        assert scan.times_s.max() == 0.0 and -0.1 < scan.times_s.min() < -0.099
        assert np.isfinite(scan.points).all()
        r = np.linalg.norm(scan.points, axis=1)
        far = r >= params.max_range_m
        assert 0.01 < far.mean() < 0.03  # the 2 % no-return rays, at the max range
        assert r[~far].max() < 40.1
        # Over the wire and back.
        assert decode(encode(scan), Scan) == scan
    assert 0.09 < got[1].stamp - got[0].stamp < 0.11  # host stamps, wall clock


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_lidar_service_publishes_scan_over_zenoh(zenoh_endpoint: str, udp_port: int) -> None:
    stop = threading.Event()
    errors: list[BaseException] = []
    # The autonomous profile defaults to mtls; this test's peer is a plain loopback session
    # (the mtls paths are tested in tests/common/test_security.py).
    sets = ["zenoh.connect=[]", "security.mode=off", "services.lidar.params.host=127.0.0.1",
            f"services.lidar.params.port={udp_port}"]

    def body() -> None:
        try:
            run_service("lidar", lidar_service.run, profile="autonomous", mode="peer",
                        listen=[zenoh_endpoint], sets=sets, stop=stop)
        except BaseException as exc:  # surfaced by the assertion below
            errors.append(exc)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    try:
        with Bus(ZenohConfig(mode="peer", connect=[zenoh_endpoint])) as bus:
            got: list[Scan] = []
            bus.subscribe("scan", got.append, Scan)
            deadline = time.monotonic() + 40
            t0 = 100.0
            while len(got) < 2 and time.monotonic() < deadline and not errors:
                _send(udp_port, _turns(2, t0_s=t0))
                t0 += 0.2
    finally:
        stop.set()
        th.join(timeout=15)
    assert not th.is_alive() and not errors, errors
    assert len(got) >= 2
    assert all(s.sensor_pose is None and len(s.points) == 28800 for s in got)


GROUND_ONLY = ("scipy", "numba", "pybullet", "embreex", "trimesh", "matplotlib", "octomap",
               "psutil", "mavsdk", "natnet", "small_gicp", "velodyne_decoder")


def test_import_graph_is_base_only(env) -> None:
    code = (
        "import sys, services.lidar.service, services.lidar.cli\n"
        "from services.registry import REGISTRY\n"
        "from common.config import load_profile\n"
        "load_profile('autonomous', catalog=REGISTRY).params_for('lidar')\n"
        f"bad = sorted(m for m in {GROUND_ONLY!r} if m in sys.modules)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"ground-only packages imported: {out.stdout.strip()}"
