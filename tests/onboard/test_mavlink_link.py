"""MAVLink adapter against a pymavlink PX4-like peer on real loopback UDP."""

from __future__ import annotations

import math
import os
import select
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from common.errors import ConfigError, MavlinkError
from common.geometry import enu_to_ned, euler_ned_frd
from services.onboard.mavlink_link import MavlinkLink, decode_mode, parse_connection


def wait_for(pred, timeout_s: float = 5.0, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


# ----------------------------------------------------------------------------- pure parts


def test_parse_connection_strings() -> None:
    assert parse_connection("udpin:0.0.0.0:14540") == ("udpin", ("0.0.0.0", 14540))
    assert parse_connection("udpout:127.0.0.1:14557") == ("udpout", ("127.0.0.1", 14557))
    assert parse_connection("tcp:127.0.0.1:5760") == ("tcp", ("127.0.0.1", 5760))
    assert parse_connection("/dev/ttyUSB0,921600") == ("serial", ("/dev/ttyUSB0", 921600))
    assert parse_connection("/dev/ttyACM0") == ("serial", ("/dev/ttyACM0", 921600))
    for bad in ("", "udpin:14540", "udpin:0.0.0.0:notaport", "/dev/ttyUSB0,fast", "bogus"):
        with pytest.raises(ConfigError):
            parse_connection(bad)


def test_enu_to_ned_vectors_and_attitude() -> None:
    assert np.allclose(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    # identity: body x forward pointing east -> NED yaw +90 deg, level
    r, p, y = euler_ned_frd([0, 0, 0, 1])
    assert abs(r) < 1e-12 and abs(p) < 1e-12 and abs(y - math.pi / 2) < 1e-12
    # facing north (ENU yaw +90 deg) -> NED yaw 0
    s = math.sin(math.pi / 4)
    r, p, y = euler_ned_frd([0, 0, s, s])
    assert abs(y) < 1e-12
    # nose up 10 deg (ENU: rotation about body y-left by -10 deg) -> NED pitch +10 deg
    a = math.radians(-10) / 2
    r, p, y = euler_ned_frd([0, math.sin(a), 0, math.cos(a)])
    assert abs(p - math.radians(10)) < 1e-9 and abs(r) < 1e-9
    # right wing down 5 deg (ENU: +5 deg about body x-forward lifts the left wing) -> roll +5
    a = math.radians(5) / 2
    r, p, y = euler_ned_frd([math.sin(a), 0, 0, math.cos(a)])
    assert abs(r - math.radians(5)) < 1e-9


def test_decode_modes() -> None:
    assert decode_mode("px4", 6 << 16) == "OFFBOARD"
    assert decode_mode("px4", (6 << 24) | (4 << 16)) == "AUTO.LAND"
    assert decode_mode("ardupilot", 4) == "GUIDED"


# ----------------------------------------------------------------------------- on the wire


@pytest.fixture
def link_and_peer(udp_port, px4_peer):
    link = MavlinkLink(f"udpin:127.0.0.1:{udp_port}", heartbeat_rate_hz=5.0,
                       heartbeat_timeout_s=1.0, ack_timeout_s=0.5, retries=2).open()
    peer = px4_peer(udp_port)
    try:
        assert link.wait_heartbeat(5.0), "no heartbeat from the peer"
        yield link, peer
    finally:
        link.close()


def test_heartbeats_both_ways(link_and_peer) -> None:
    link, peer = link_and_peer
    assert link.status().connected and link.status().mode == "POSCTL"
    assert wait_for(lambda: len(peer.received("HEARTBEAT")) >= 2, 3.0)
    hb = peer.received("HEARTBEAT")[-1].msg
    assert hb.type == mav.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.get_srcComponent() == 191


def test_velocity_setpoint_goes_out_in_ned(link_and_peer) -> None:
    link, peer = link_and_peer
    assert link.send_velocity([0.5, -0.25, 0.1], 0.2)
    assert wait_for(lambda: peer.received("SET_POSITION_TARGET_LOCAL_NED"), 2.0)
    m = peer.received("SET_POSITION_TARGET_LOCAL_NED")[-1].msg
    assert (m.vx, m.vy, m.vz) == pytest.approx((-0.25, 0.5, -0.1), abs=1e-6)
    assert m.yaw_rate == pytest.approx(-0.2, abs=1e-6)
    assert m.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
    assert m.type_mask & mav.POSITION_TARGET_TYPEMASK_X_IGNORE
    assert not m.type_mask & mav.POSITION_TARGET_TYPEMASK_VX_IGNORE
    assert not m.type_mask & mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def test_offboard_refused_without_stream_then_engages_with_it(link_and_peer) -> None:
    link, peer = link_and_peer
    with pytest.raises(MavlinkError, match="OFFBOARD denied"):
        link.engage()
    assert not link.status().armed
    for _ in range(30):
        link.send_velocity([0, 0, 0], 0)
        time.sleep(0.02)
    link.request("engage")
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not (link.status().armed and link.status().offboard):
        link.send_velocity([0, 0, 0], 0)
        time.sleep(0.02)
    st = link.status()
    assert st.armed and st.offboard and st.mode == "OFFBOARD" and st.engage_error is None
    cmds = [r.msg for r in peer.received("COMMAND_LONG")]
    kinds = [int(c.command) for c in cmds]
    assert kinds.index(mav.MAV_CMD_DO_SET_MODE) < kinds.index(mav.MAV_CMD_COMPONENT_ARM_DISARM)


def test_arm_denied_is_reported(udp_port, px4_peer) -> None:
    link = MavlinkLink(f"udpin:127.0.0.1:{udp_port}", ack_timeout_s=0.5, retries=2).open()
    peer = px4_peer(udp_port, deny_arm=True)
    try:
        assert link.wait_heartbeat(5.0)
        for _ in range(30):
            link.send_velocity([0, 0, 0], 0)
            time.sleep(0.02)
        link.request("engage")
        assert wait_for(lambda: link.status().engage_error is not None, 5.0)
        assert "arm denied" in link.status().engage_error
        assert not peer.armed
    finally:
        link.close()


def test_missing_ack_fails_within_deadline(udp_port, px4_peer) -> None:
    link = MavlinkLink(f"udpin:127.0.0.1:{udp_port}", ack_timeout_s=0.3, retries=2).open()
    px4_peer(udp_port, answer_commands=False)
    try:
        assert link.wait_heartbeat(5.0)
        t0 = time.monotonic()
        with pytest.raises(MavlinkError, match="no COMMAND_ACK"):
            link.land()  # NAV_LAND, then the AUTO.LAND fallback: both unanswered
        assert time.monotonic() - t0 < 4 * 0.3 + 1.0
    finally:
        link.close()


def test_land_command(link_and_peer) -> None:
    link, peer = link_and_peer
    link.request("land")
    assert wait_for(lambda: link.status().mode == "AUTO.LAND", 3.0)
    assert link.status().land_error is None
    cmd = [r.msg for r in peer.received("COMMAND_LONG")][-1]
    assert int(cmd.command) == mav.MAV_CMD_NAV_LAND


def test_heartbeat_loss_detected(link_and_peer) -> None:
    link, peer = link_and_peer
    assert link.status().connected
    peer.heartbeat = False
    t0 = time.monotonic()
    assert wait_for(lambda: not link.status().connected, 3.0)
    assert time.monotonic() - t0 >= 0.4  # not before the last heartbeat aged (timeout 1 s)
    with pytest.raises(MavlinkError, match="no autopilot heartbeat"):
        link.command(mav.MAV_CMD_NAV_LAND)
    peer.heartbeat = True
    assert wait_for(lambda: link.status().connected, 3.0)


def test_vision_position_estimate_in_ned(link_and_peer) -> None:
    link, peer = link_and_peer
    s = math.sin(math.pi / 4)
    assert link.send_vision([1.0, 2.0, 0.5], [0, 0, s, s])
    assert wait_for(lambda: peer.received("VISION_POSITION_ESTIMATE"), 2.0)
    m = peer.received("VISION_POSITION_ESTIMATE")[-1].msg
    assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, -0.5), abs=1e-6)
    assert m.yaw == pytest.approx(0.0, abs=1e-6)


def test_bad_packets_are_counted_not_fatal(link_and_peer, udp_port) -> None:
    link, peer = link_and_peer
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.5)
        for _ in range(5):
            s.sendto(b"\xfd\x09garbage-not-mavlink" * 3, ("127.0.0.1", udp_port))
        n = len(peer.received("HEARTBEAT"))
        time.sleep(0.6)
        # a stray sender does not redirect our traffic: the autopilot keeps getting it
        with pytest.raises(TimeoutError):
            s.recvfrom(1024)
    assert len(peer.received("HEARTBEAT")) > n
    assert link.status().connected
    # Not the pinned autopilot's address: dropped unread, every one counted.
    assert wait_for(lambda: link.stats.foreign_datagrams >= 5, 2.0), link.stats


def test_streams_we_do_not_use_are_muted(link_and_peer) -> None:
    _link, peer = link_and_peer
    assert wait_for(lambda: len([r for r in peer.received("COMMAND_LONG") if
                                 int(r.msg.command) == mav.MAV_CMD_SET_MESSAGE_INTERVAL]) >= 1,
                    3.0)
    req = [r.msg for r in peer.received("COMMAND_LONG")
           if int(r.msg.command) == mav.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert int(req[0].param1) == mav.MAVLINK_MSG_ID_HIGHRES_IMU and req[0].param2 == -1


class _Fd:
    def __init__(self, fd: int) -> None:
        self.fd = fd

    def write(self, data: bytes) -> None:
        os.write(self.fd, bytes(data))


def test_serial_transport_on_a_pty() -> None:
    master, slave = os.openpty()
    try:
        link = MavlinkLink(f"{os.ttyname(slave)},115200", heartbeat_rate_hz=10.0,
                           mute_telemetry=False).open()
        try:
            fc = mav.MAVLink(_Fd(master), srcSystem=1, srcComponent=1)
            fc.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                              mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16, 4)
            assert link.wait_heartbeat(3.0)
            assert link.status().mode == "OFFBOARD"
            link.send_velocity([1.0, 0.0, 0.0], 0.0)
            parser = mav.MAVLink(None)
            got: set[str] = set()
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and not {"HEARTBEAT",
                                                        "SET_POSITION_TARGET_LOCAL_NED"} <= got:
                r, _, _ = select.select([master], [], [], 0.1)
                if r:
                    for m in parser.parse_buffer(os.read(master, 4096)) or []:
                        got.add(m.get_type())
            assert {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED"} <= got
        finally:
            link.close()
    finally:
        os.close(master)
        os.close(slave)


def test_unopenable_port_raises_mavlink_error() -> None:
    with pytest.raises(MavlinkError, match="cannot open"):
        MavlinkLink("/dev/does-not-exist-flexhil,57600").open()


def test_tcp_transport(tcp_port) -> None:
    srv = socket.create_server(("127.0.0.1", tcp_port))
    srv.settimeout(5.0)
    try:
        link = MavlinkLink(f"tcp:127.0.0.1:{tcp_port}", heartbeat_rate_hz=10.0,
                           mute_telemetry=False).open()
        try:
            conn, _ = srv.accept()
            conn.settimeout(0.2)

            class _Sock:
                def write(self, data: bytes) -> None:
                    conn.sendall(bytes(data))

            fc = mav.MAVLink(_Sock(), srcSystem=1, srcComponent=1)
            fc.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                              mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16, 4)
            assert link.wait_heartbeat(3.0) and link.status().mode == "POSCTL"
            parser = mav.MAVLink(None)
            got: set[str] = set()
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and "HEARTBEAT" not in got:
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                got |= {m.get_type() for m in parser.parse_buffer(data) or []}
            assert "HEARTBEAT" in got
            conn.close()
        finally:
            link.close()
    finally:
        srv.close()
