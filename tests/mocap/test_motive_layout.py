"""``flexhil mocap --profile hil`` against a server that lays out NatNet as Motive does.

The server here is written for this test from the NatNet SDK's description (PacketClient's
decode order, :mod:`sdk_frames`), not with flexhil's encoder: its frames end with the 4-byte
end-of-data tag, its ``NAT_SERVERINFO`` advertises unicast or multicast (with its own group and
data port), and the bridge runs with the ``hil`` profile's default connection setting, which
must follow the advertisement.  Every tracked frame must come out as a ``pose/mocap``.
"""

from __future__ import annotations

import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.bus import Bus
from common.config import ZenohConfig
from common.messages import Pose
from tests.mocap.sdk_frames import sdk_frame

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration

RATE_HZ = 100.0
FRAMES = 200
BODY_ID = 3


def _port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _server_info(version: tuple[int, int], multicast: bool, group: str, data_port: int) -> bytes:
    # sSender: szName[256], Version[4], NatNetVersion[4]; 3.0+ sSender_Server adds
    # HighResClockFrequency (uint64), DataPort (uint16), IsMulticast (bool), group (uint8[4]).
    p = b"Motive".ljust(256, b"\0") + bytes([3, 1, 0, 0]) + bytes([*version, 0, 0])
    p += struct.pack("<QHB", 10_000_000, data_port, int(multicast)) + socket.inet_aton(group)
    return struct.pack("<HH", 1, len(p)) + p


def _model_def(version: tuple[int, int]) -> bytes:
    # One rigid body dataset (type 1): name, id, parent id, offset, marker count, marker
    # positions, active labels, and from 4.0 on marker names; 4.1 puts a byte count first.
    rb = b"drone\0" + struct.pack("<ii3f", BODY_ID, -1, 0.0, 0.0, 0.0)
    rb += struct.pack("<i", 3) + struct.pack("<9f", 0.1, 0, 0, 0, 0.1, 0, -0.1, 0, 0)
    rb += struct.pack("<3i", 1, 2, 3)
    if version >= (4, 0):
        rb += b"m1\0m2\0m3\0"
    p = struct.pack("<i", 1) + struct.pack("<i", 1)
    if version >= (4, 1):
        p += struct.pack("<i", len(rb))
    p += rb
    return struct.pack("<HH", 5, len(p)) + p


class MotiveLayoutServer:
    """Command port answering connect / model requests; streams frames once models were sent."""

    def __init__(self, version: tuple[int, int], multicast: bool) -> None:
        self.version = version
        self.multicast = multicast
        self.group = "239.255.42.77"
        self.data_port = _port() if multicast else 0
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind(("127.0.0.1", 0))
        self.cmd.settimeout(0.1)
        self.command_port = self.cmd.getsockname()[1]
        self.client: tuple[str, int] | None = None
        self.models_sent = threading.Event()
        #: Set by the test once its subscriber is in place: frames before it would go unseen.
        self.go = threading.Event()
        self.stop = threading.Event()
        self.tracked_sent = 0
        self.sent_done = threading.Event()
        self._threads = [threading.Thread(target=self._serve, daemon=True),
                         threading.Thread(target=self._stream, daemon=True)]

    def __enter__(self) -> MotiveLayoutServer:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout=5)
        self.cmd.close()

    def _serve(self) -> None:
        while not self.stop.is_set():
            try:
                data, addr = self.cmd.recvfrom(70000)
            except (TimeoutError, OSError):
                continue
            if len(data) < 4:
                continue
            msg = struct.unpack_from("<H", data)[0]
            if msg == 0:  # NAT_CONNECT
                self.client = addr
                self.cmd.sendto(_server_info(self.version, self.multicast, self.group,
                                             self.data_port), addr)
            elif msg == 4:  # NAT_REQUEST_MODELDEF
                self.cmd.sendto(_model_def(self.version), addr)
                self.models_sent.set()

    def _stream(self) -> None:
        if not (self.models_sent.wait(30) and self.go.wait(30)):
            return
        time.sleep(0.3)  # the models reach the bridge before the first frame
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if self.multicast:
            out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                           socket.inet_aton("127.0.0.1"))
            out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        t0 = time.monotonic()
        for i in range(1, FRAMES + 1):
            if self.stop.is_set():
                break
            tracked = i % 10 != 0
            yaw = 0.01 * i
            # Motive Y-up: the drone 1.2 m up (y), moving along x; heading about +y.
            q = (0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2))
            rb = (BODY_ID, (0.01 * i, 1.2, -0.5), q, 0.0003, 1 if tracked else 0)
            other = (9, (2.0, 1.0, 2.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
            tick = 10_000_000 * (time.monotonic() - t0)
            pkt = sdk_frame(self.version, 1000 + i, [other, rb],
                            labeled_markers=[(1, (0.1, 1.2, -0.5), 0.014, 0, 0.0001)],
                            timestamp_s=i / RATE_HZ,
                            stamps=(int(tick), int(tick) + 20_000, int(tick) + 40_000),
                            precision=(1_700_000_000 + i, 0), params=0)
            dest = (self.group, self.data_port) if self.multicast else self.client
            assert dest is not None
            out.sendto(pkt, dest)
            self.tracked_sent += tracked
            time.sleep(max(0.0, t0 + i / RATE_HZ - time.monotonic()))
        out.close()
        self.sent_done.set()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("advertised", ["unicast", "multicast"])
@pytest.mark.parametrize("version", [(3, 0), (3, 1), (4, 0), (4, 1)], ids=str)
def test_cli_publishes_every_tracked_frame(version: tuple[int, int], advertised: str) -> None:
    ep = f"tcp/127.0.0.1:{_port(socket.SOCK_STREAM)}"
    # A plain loopback peer: the hil profile's mTLS default is for tests/common/test_security.py.
    env = {"PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", "PATH": "/usr/bin:/bin",
           "FLEXHIL_SECURITY__MODE": "off"}
    with MotiveLayoutServer(version, advertised == "multicast") as server:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "mocap", "--profile", "hil", "--mode", "peer",
             "--listen", ep, "--set", "zenoh.connect=[]", "--server", "127.0.0.1",
             "--command-port", str(server.command_port), "--body", "drone"],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        got: list[Pose] = []
        try:
            with Bus(ZenohConfig(mode="peer", connect=[ep])) as bus:
                bus.subscribe("pose/mocap", got.append)
                bus.wait_alive("mocap", timeout_s=30)
                time.sleep(0.5)  # our subscription reaches the bridge's session
                server.go.set()
                done = server.sent_done.wait(60)
                deadline = time.monotonic() + 10
                while len(got) < server.tracked_sent and time.monotonic() < deadline:
                    time.sleep(0.05)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=5)
    assert done, out[-3000:]
    assert server.tracked_sent == FRAMES - FRAMES // 10
    assert len(got) == server.tracked_sent, out[-3000:]
    assert f"NatNet frames: {advertised}" in out and "advertised by the server" in out, out
    if advertised == "multicast":
        assert f"{server.group}:{server.data_port}" in out
    assert "garbage" not in out.split("mocap: published")[-1]
    # Y-up -> ENU: Motive (x, 1.2, -0.5) is world (x, 0.5, 1.2); the stream keeps its rate.
    assert got[-1].position == pytest.approx((0.01 * FRAMES - 0.01, 0.5, 1.2), abs=1e-4)
    stamps = [p.stamp for p in got]
    assert stamps == sorted(stamps)
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert 0.5 * RATE_HZ < rate < 2.0 * RATE_HZ
