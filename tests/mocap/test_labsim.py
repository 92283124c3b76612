"""The lab stand-in: Motive's capture model, the NatNet server's request handling, and the
emulated drone flown over MAVLink while the mocap bridge watches it through NatNet."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest
from pydantic import ValidationError

from common.geometry import quat_from_yaw
from common.runtime import run_service
from services.labsim import service as labsim_service
from services.labsim.core.motive import BodySpec, CaptureConfig, MotiveEmulator
from services.labsim.core.room import wall_contact
from services.labsim.natnet_server import NatNetServer
from services.labsim.params import Params as LabParams
from services.mocap.core.bridge import MocapPose
from services.mocap.params import Params as MocapParams
from services.mocap.service import NatNetClient
from services.protocols import natnet as nn
from services.protocols.natnet.frames import LabToWorld


def _port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- capture model


def test_emulator_frames_noise_dropouts_and_timing() -> None:
    cfg = CaptureConfig(rate_hz=240, latency_s=0.004, jitter_s=0.0005, position_noise_m=0.001,
                        angle_noise_rad=0.0, dropout_prob=0.1, packet_loss_prob=0.05,
                        outages_s=((1.0, 2.0),), seed=5)
    emu = MotiveEmulator(cfg, [BodySpec("uav1", 1), BodySpec("wand", 2)])
    truth = ((1.0, 2.0, 3.0), quat_from_yaw(0.5))
    caps = [emu.capture(10.0 + k / 240, {1: truth}) for k in range(240 * 3)]
    assert [c.frame.frame_number for c in caps] == list(range(1, len(caps) + 1))
    f = LabToWorld("y")
    tracked = [c for c in caps if c.frame.rigid_bodies[0].tracking_valid]
    # Body 2 has no pose: always streamed untracked, zeros, like Motive.
    assert all(not c.frame.rigid_bodies[1].tracking_valid for c in caps)
    assert 0.85 < len(tracked) / len(caps) < 0.95
    errs = np.array([np.subtract(f.position_to_world(c.frame.rigid_bodies[0].position),
                                 truth[0]) for c in tracked])
    assert np.abs(errs.mean(axis=0)).max() < 3e-4
    assert 0.0007 < errs.std(axis=0).mean() < 0.0013
    # Motive Y-up: world z (3.0) is Motive y.
    assert tracked[0].frame.rigid_bodies[0].position[1] == pytest.approx(3.0, abs=0.01)
    lost = [c for c in caps if c.lost]
    in_outage = [c for c in caps if 1.0 <= c.frame.timestamp_s < 2.0]
    assert all(c.lost for c in in_outage) and len(in_outage) == pytest.approx(240, abs=2)
    assert len(lost) > len(in_outage)  # plus random packet loss
    sends = [c.send_at_s for c in caps]
    assert sends == sorted(sends)  # jitter never reorders
    for c in caps:
        lat = c.frame.latency_s(cfg.clock_frequency_hz)
        assert 0.004 - 1e-6 <= lat < 0.01
    # Deterministic for a seed.
    emu2 = MotiveEmulator(cfg, [BodySpec("uav1", 1), BodySpec("wand", 2)])
    assert emu2.capture(10.0, {1: truth}).frame == caps[0].frame


def test_room_walls() -> None:
    assert wall_contact((0, 0, 1), (10, 10, 4)) is None
    n, d = wall_contact((4.9, 0, 1), (10, 10, 4))
    assert tuple(n) == (-1.0, 0.0, 0.0) and d == pytest.approx(0.2)
    n, d = wall_contact((0, -5.0, 1), (10, 10, 4))
    assert tuple(n) == (0.0, 1.0, 0.0) and d == pytest.approx(0.3)
    n, _ = wall_contact((0, 0, 3.9), (10, 10, 4))
    assert tuple(n) == (0.0, 0.0, -1.0)


def test_params_validation() -> None:
    LabParams()
    with pytest.raises(ValidationError):
        LabParams(static_bodies=[{"name": "box", "id": 1}])  # same id as the drone
    with pytest.raises(ValidationError):
        LabParams(natnet_version="2.9")
    with pytest.raises(ValidationError):
        LabParams(outages_s=[(5.0, 1.0)])
    with pytest.raises(ValidationError):
        LabParams(multicast_address="10.0.0.1")
    with pytest.raises(ValidationError):
        MocapParams(body_name=None, body_id=None)
    with pytest.raises(ValidationError):
        MocapParams(server_address="motive.local")
    assert MocapParams(body_name="", body_id=4).body_name is None


# ----------------------------------------------------------------------------- server


def test_server_answers_like_motive() -> None:
    emu = MotiveEmulator(CaptureConfig(), [BodySpec("uav1", 1), BodySpec("box", 2)])
    with NatNetServer(command_port=0, data_port=0, multicast=False, version=nn.V4_0,
                      model_definitions=emu.model_definitions(), client_timeout_s=0.3) as srv, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
        c.bind(("127.0.0.1", 0))
        c.settimeout(2.0)
        addr = ("127.0.0.1", srv.command_port)

        def ask(pkt: bytes) -> nn.Packet:
            c.sendto(pkt, addr)
            data, src = c.recvfrom(70000)
            assert src == addr  # replies come from the command port
            return nn.split_packet(data)

        p = ask(nn.build_connect(nn.V4_1))
        assert p.message_id == nn.NAT_SERVERINFO
        info = nn.parse_server_info(p.payload)
        assert info.app_name == "Motive" and info.natnet_version == nn.V4_0
        assert info.multicast is False and info.data_port == srv.data_port
        deadline = time.monotonic() + 2  # registered right after the reply went out
        while c.getsockname() not in srv.clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert c.getsockname() in srv.clients
        p = ask(nn.build_request(nn.NAT_REQUEST_MODELDEF))
        md = nn.parse_model_def(p.payload, nn.V4_0)
        assert [(d.name, d.id) for d in md.rigid_bodies] == [("uav1", 1), ("box", 2)]
        assert len(md.rigid_bodies[0].marker_offsets) == 4
        p = ask(nn.build_request(nn.NAT_REQUEST, "Bitstream"))
        assert nn.parse_string(p.payload) == "Bitstream,4.0"
        p = ask(nn.build_request(nn.NAT_REQUEST, "Bitstream,3.1"))
        assert p.message_id == nn.NAT_RESPONSE and bytes(p.payload) == b"\0\0\0\0"
        assert srv.version == nn.V3_1
        p = ask(nn.encode_packet(77, b"?"))
        assert p.message_id == nn.NAT_UNRECOGNIZED_REQUEST
        # Garbage is counted, answered with nothing, and the server keeps serving.
        c.sendto(b"\x01", addr)
        c.sendto(b"\x00\x00\xff\xff", addr)
        p = ask(nn.build_connect())
        assert p.message_id == nn.NAT_SERVERINFO
        assert srv.stats.bad_requests >= 3
        # Frames go to registered clients; a silent client is dropped after the timeout.
        assert srv.send_frame(nn.build_frame(nn.FrameOfData(1), nn.V3_1)) == 1
        assert nn.split_packet(c.recvfrom(70000)[0]).message_id == nn.NAT_FRAMEOFDATA
        deadline = time.monotonic() + 3
        while srv.clients and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not srv.clients and srv.stats.clients_expired == 1


# ----------------------------------------------------------------------------- flying


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_emulated_drone_flies_over_mavlink_and_mocap_sees_it(tmp_path) -> None:
    from mavlink_gcs import ML, GroundStation  # type: ignore[import-not-found]

    from services.protocols.mavlink_signing import ensure_key

    # The hil profile signs MAVLink: the drone answers only a client holding the key.
    key, _ = ensure_key(tmp_path / "mavlink.key")

    cmd_port, mav_bind, mav_remote = _port(), _port(), _port()
    ep = f"tcp/127.0.0.1:{_port(socket.SOCK_STREAM)}"
    links = (f"[{{bind_host: 127.0.0.1, bind_port: {mav_bind}, remote_host: 127.0.0.1, "
             f"remote_port: {mav_remote}, name: onboard}}]")
    sets = [
        "zenoh.connect=[]",
        "services.labsim.params.multicast=false",
        f"services.labsim.params.command_port={cmd_port}",
        "services.labsim.params.data_port=0",
        f"services.labsim.params.vehicle.mavlink.links={links}",
        "services.labsim.params.start_position_m=[1.0, -1.0, 0.0]",
        "services.labsim.params.start_yaw_rad=1.0",
        "services.labsim.params.rate_hz=120",
        # This client sends no vision pose; the hil profile's EKF-fusion requirement is
        # exercised by the hil end-to-end test, where the onboard forwards the mocap pose.
        "services.labsim.params.vehicle.autopilot.require_external_pose=false",
        f"mavlink_signing.key_file={tmp_path / 'mavlink.key'}",
    ]
    stop = threading.Event()
    errors: list[BaseException] = []

    def lab() -> None:
        try:
            run_service("labsim", labsim_service.run, profile="hil", mode="peer", listen=[ep],
                        sets=sets, stop=stop)
        except BaseException as exc:
            errors.append(exc)

    th = threading.Thread(target=lab, daemon=True)
    th.start()
    poses: list[MocapPose] = []
    client = NatNetClient(MocapParams(connection="unicast", command_port=cmd_port,
                                      body_name="uav1"), poses.append)
    mstop = threading.Event()
    mth = threading.Thread(target=lambda: client.run(mstop), daemon=True)
    # A reader thread keeps the socket drained while the test waits for mocap poses, and
    # commands are resent until acknowledged (issue 16: a full receive buffer drops ACKs).
    gcs = GroundStation(f"udpin:127.0.0.1:{mav_remote}")
    gcs.conn.setup_signing(key, sign_outgoing=True)
    try:
        with client:
            mth.start()
            hb, _ = gcs.wait({"HEARTBEAT"}, timeout_s=20, since=0)
            assert hb is not None, errors
            deadline = time.monotonic() + 10
            while not poses and time.monotonic() < deadline:
                time.sleep(0.05)
            assert poses, client.bridge.stats.as_dict()
            p0 = poses[-1]
            assert p0.position == pytest.approx((1.0, -1.0, 0.0), abs=0.01)

            def command(cmd: int, *params: float) -> int:
                return int(gcs.command(cmd, *params, target=(1, 1)).result)

            assert command(ML.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ML.MAV_RESULT_ACCEPTED
            assert command(ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                           1.5) == ML.MAV_RESULT_ACCEPTED
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and poses[-1].position[2] < 1.3:
                time.sleep(0.1)
            top = poses[-1]
            assert top.position[2] > 1.3, top
            assert top.position[:2] == pytest.approx((1.0, -1.0), abs=0.3)
            # The onboard's job in HIL: forward the mocap pose as a vision estimate.
            gcs.mav.vision_position_estimate_send(int(time.time() * 1e6), top.position[1],
                                                  top.position[0], -top.position[2], 0, 0, 0)
            assert command(ML.MAV_CMD_NAV_LAND) == ML.MAV_RESULT_ACCEPTED
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and poses[-1].position[2] > 0.1:
                time.sleep(0.1)
            assert poses[-1].position[2] < 0.1
    finally:
        gcs.close()
        mstop.set()
        mth.join(timeout=5)
        stop.set()
        th.join(timeout=15)
    assert not th.is_alive() and not errors
    st = client.bridge.stats
    # A frame may beat the model definition at start-up (the body's id is not known yet);
    # nothing else may be refused.
    assert st.published > 200 and st.dropped - st.no_model_def == 0, st.as_dict()
    assert st.no_model_def <= 2


def test_streamed_markers_sit_on_the_body() -> None:
    from common.geometry import quat_rotate

    emu = MotiveEmulator(CaptureConfig(position_noise_m=0.0, angle_noise_rad=0.0),
                         [BodySpec("uav1", 3)])
    q = quat_from_yaw(0.7)
    cap = emu.capture(0.0, {3: ((1.0, 2.0, 1.5), q)})
    f = LabToWorld("y")
    (ms,) = cap.frame.marker_sets
    assert ms.name == "uav1" and len(ms.markers) == 4
    for m, off, lm in zip(ms.markers, BodySpec("uav1", 3).markers_m, cap.frame.labeled_markers):
        # Marker offsets are body FLU; in the world they sit at p + R(q) offset.
        want = np.add((1.0, 2.0, 1.5), quat_rotate(q, off))
        assert f.position_to_world(m) == pytest.approx(tuple(want), abs=1e-9)
        assert lm.id >> 16 == 3 and lm.position == m
    raw = nn.build_frame(cap.frame, nn.V4_1)
    back = nn.parse_frame(nn.split_packet(raw).payload, nn.V4_1)
    assert back.n_labeled_markers == 4
    assert back.marker_sets[0].markers[0] == pytest.approx(ms.markers[0], abs=1e-6)


def test_lab_without_vehicle_streams_start_pose_and_static_bodies() -> None:
    from services.labsim.service import Lab, build_emulator

    p = LabParams(vehicle_enabled=False, start_position_m=(1.0, 2.0, 0.0), start_yaw_rad=0.5,
                  static_bodies=[{"name": "box", "id": 7, "position_m": (3.0, 0.0, 0.2),
                                  "yaw_rad": 1.0}])
    lab = Lab(p)
    poses = lab.poses(0.0)
    assert poses[1] == ((1.0, 2.0, 0.0), pytest.approx(quat_from_yaw(0.5)))
    assert poses[7][0] == (3.0, 0.0, 0.2)
    lab.step(0.01, 0.0)  # no vehicle: nothing moves, nothing fails
    assert lab.truth(5.0).position == (1.0, 2.0, 0.0)
    emu = build_emulator(p, seed=1)
    assert [(d.name, d.id) for d in emu.model_definitions()] == [("uav1", 1), ("box", 7)]
    cap = emu.capture(0.0, poses)
    assert [rb.tracking_valid for rb in cap.frame.rigid_bodies] == [True, True]
    lab.close()
