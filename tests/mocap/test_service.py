"""The mocap bridge over real UDP (unicast and loopback multicast) publishing over real Zenoh,
and both services started from their CLIs with the ``hil`` profile."""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.bus import Bus
from common.config import ZenohConfig
from common.geometry import quat_from_yaw, yaw_of
from common.messages import Pose
from common.runtime import run_service
from services.labsim.core.motive import BodySpec, CaptureConfig, MotiveEmulator
from services.labsim.natnet_server import MotiveStreamer, NatNetServer
from services.mocap import service as mocap_service

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


def _port(kind: str = "udp") -> int:
    t = socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, t) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _collect(bus: Bus, topic: str) -> list[Pose]:
    out: list[Pose] = []
    bus.subscribe(topic, out.append)
    return out


def _wait(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


@pytest.mark.timeout(90)
@pytest.mark.parametrize("connection", ["unicast", "multicast"])
def test_bridge_publishes_pose_mocap_over_zenoh(connection: str) -> None:
    # Lab: the drone hovering at (1, 2, 0.5) facing 30 deg, a box elsewhere.
    yaw = math.radians(30)
    emu = MotiveEmulator(CaptureConfig(rate_hz=240, latency_s=0.004, jitter_s=0.0,
                                       position_noise_m=0.0, angle_noise_rad=0.0),
                         [BodySpec("box", 4), BodySpec("uav1", 1)])
    poses = {1: ((1.0, 2.0, 0.5), quat_from_yaw(yaw)), 4: ((-3.0, 0.0, 0.0), (0, 0, 0, 1))}
    data_port = _port() if connection == "multicast" else 0
    group = "239.255.42.123"
    server = NatNetServer(command_port=0, data_port=data_port,
                          multicast=connection == "multicast", multicast_address=group,
                          model_definitions=emu.model_definitions())
    ep = f"tcp/127.0.0.1:{_port('tcp')}"
    stop = threading.Event()
    errors: list[BaseException] = []
    with server, MotiveStreamer(server, emu, lambda t: poses):
        sets = [
            "zenoh.connect=[]",
            f"services.mocap.params.connection={connection}",
            f"services.mocap.params.command_port={server.command_port}",
            f"services.mocap.params.data_port={server.data_port}",
            f"services.mocap.params.multicast_address={group}",
            "services.mocap.params.body_name=uav1",
            "services.mocap.params.offset_xyz_m=[10.0, 0.0, 0.0]",
        ]

        def body() -> None:
            try:
                run_service("mocap", mocap_service.run, profile="hil", mode="peer",
                            listen=[ep], sets=sets, stop=stop)
            except BaseException as exc:  # surfaced by the assertion below
                errors.append(exc)

        th = threading.Thread(target=body, daemon=True)
        th.start()
        try:
            with Bus(ZenohConfig(mode="peer", connect=[ep])) as bus:
                got = _collect(bus, "pose/mocap")
                assert _wait(lambda: len(got) >= 200, 30), (len(got), errors)
        finally:
            stop.set()
            th.join(timeout=15)
    assert not th.is_alive() and not errors
    for p in got:
        assert p.source == "mocap" and p.frame == "world" and p.tracking_valid
        assert p.position == pytest.approx((11.0, 2.0, 0.5), abs=1e-5)
        assert yaw_of(p.orientation) == pytest.approx(yaw, abs=1e-5)
        assert p.latency_s == pytest.approx(0.004, abs=2e-6)
    stamps = [p.stamp for p in got]
    assert stamps == sorted(stamps)
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert 120 < rate < 400  # the mocap rate, not something throttled or duplicated


@pytest.mark.timeout(120)
def test_cli_labsim_and_mocap_with_hil_profile() -> None:
    """``flexhil labsim`` and ``flexhil mocap`` as processes, ``--profile hil``, on loopback."""
    cmd_port = _port()
    ep_lab, ep_mocap = (f"tcp/127.0.0.1:{_port('tcp')}" for _ in range(2))
    env_cmd = [sys.executable, "-m", "services.cli"]
    common = ["--profile", "hil", "--mode", "peer", "--set", "zenoh.connect=[]"]
    # A plain loopback peer: the hil profile's mTLS default is for tests/common/test_security.py.
    env = {"PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", "PATH": "/usr/bin:/bin",
           "FLEXHIL_SECURITY__MODE": "off"}
    lab = subprocess.Popen(
        [*env_cmd, "labsim", *common, "--listen", ep_lab, "--no-vehicle", "--unicast",
         "--command-port", str(cmd_port), "--data-port", "0", "--rate", "120",
         "--set", "services.labsim.params.start_position_m=[0.5, -0.5, 0.0]"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    mocap = subprocess.Popen(
        [*env_cmd, "mocap", *common, "--listen", ep_mocap, "--connection", "unicast",
         "--server", "127.0.0.1", "--command-port", str(cmd_port), "--body", "uav1"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    procs = [lab, mocap]
    try:
        with Bus(ZenohConfig(mode="peer", connect=[ep_lab, ep_mocap])) as bus:
            got = _collect(bus, "pose/mocap")
            truth = _collect(bus, "pose/truth")
            ok = _wait(lambda: len(got) >= 50 and len(truth) >= 5, 40)
            if not ok:
                for p in procs:
                    p.terminate()
                outs = [p.communicate(timeout=10)[0] for p in procs]
                pytest.fail(f"got {len(got)} mocap, {len(truth)} truth poses\n" +
                            "\n----\n".join(o[-3000:] for o in outs))
        for p in procs:
            p.send_signal(signal.SIGTERM)
        rcs = [p.wait(timeout=20) for p in procs]
        outs = [p.communicate(timeout=5)[0] for p in procs]
        assert rcs == [0, 0], outs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5)
    # Default labsim noise is 0.2 mm: the bridge's pose is the truth within a few sigma.
    for p in got:
        assert p.position == pytest.approx((0.5, -0.5, 0.0), abs=0.002)
        assert p.latency_s is not None and 0.003 < p.latency_s < 0.02
    assert truth[-1].position == pytest.approx((0.5, -0.5, 0.0))
    assert "mocap: published" in outs[1]


@pytest.mark.timeout(60)
def test_reconnects_after_the_server_goes_silent() -> None:
    """Motive stops (or restarts, numbering frames from 1 again): the bridge warns, reconnects
    and follows the new stream without calling its frames 'backwards'."""
    from services.mocap.params import Params
    from services.mocap.service import NatNetClient

    cmd_port = _port()
    poses = {1: ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))}
    got: list = []
    client = NatNetClient(Params(connection="unicast", command_port=cmd_port, body_name="uav1",
                                 silence_timeout_s=0.5, retry_period_s=0.2), got.append)
    stop = threading.Event()
    th = threading.Thread(target=lambda: client.run(stop), daemon=True)

    def serve(seconds: float) -> None:
        emu = MotiveEmulator(CaptureConfig(rate_hz=120), [BodySpec("uav1", 1)])
        srv = NatNetServer(command_port=cmd_port, data_port=0,
                           model_definitions=emu.model_definitions())
        with srv, MotiveStreamer(srv, emu, lambda t: poses):
            time.sleep(seconds)

    with client:
        th.start()
        serve(2.0)
        n_first = len(got)
        assert n_first > 60
        time.sleep(1.0)  # silence
        assert len(got) == n_first
        serve(1.2)
        stop.set()
        th.join(timeout=5)
    st = client.bridge.stats
    assert st.reconnects >= 1 and st.server_infos >= 2
    assert st.frame_backwards == 0 and st.dropped <= 2
    assert len(got) > n_first + 60
    assert got[-1].frame_number < got[n_first - 1].frame_number  # a new numbering, followed
