"""The onboard's MAVLink link against intruders on real loopback UDP (issue 15, item 4).

The autopilot is the test's PX4-like pymavlink peer (``conftest.Px4Peer``; signed with
pymavlink's own ``setup_signing`` where the test says so), the intruder another pymavlink
connection on its own socket that forges the autopilot's system/component id.
"""

from __future__ import annotations

import os
import secrets
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from services.onboard.mavlink_link import MavlinkLink

pytestmark = pytest.mark.integration

mav = mavutil.mavlink
OFFBOARD_CUSTOM = 6 << 16


def wait_for(pred: Any, timeout_s: float = 5.0, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


class Intruder:
    """A pymavlink peer on its own socket claiming to be the autopilot (system 1, comp 1):
    at 50 Hz an armed OFFBOARD HEARTBEAT, an accepting COMMAND_ACK for arm and an in-air
    EXTENDED_SYS_STATE.  It records whatever the onboard sends it."""

    def __init__(self, port: int, key: bytes | None = None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                               source_component=1)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.received: list[str] = []
        self.sent = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            m = self.conn.mav
            m.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                             mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED |
                             mav.MAV_MODE_FLAG_SAFETY_ARMED, OFFBOARD_CUSTOM,
                             mav.MAV_STATE_ACTIVE)
            m.command_ack_send(mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_RESULT_ACCEPTED)
            m.extended_sys_state_send(0, mav.MAV_LANDED_STATE_IN_AIR)
            self.sent += 3
            while True:
                try:
                    msg = self.conn.recv_match(blocking=False)
                except OSError:
                    break
                if msg is None:
                    break
                self.received.append(msg.get_type())

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=3)
        self.conn.close()


@pytest.fixture
def intruders() -> Iterator[Any]:
    made: list[Intruder] = []

    def make(port: int, key: bytes | None = None) -> Intruder:
        i = Intruder(port, key)
        made.append(i)
        return i

    yield make
    for i in made:
        i.close()


def _link(port: int, key: bytes | None = None) -> MavlinkLink:
    return MavlinkLink(f"udpin:127.0.0.1:{port}", heartbeat_rate_hz=5.0, heartbeat_timeout_s=1.0,
                       ack_timeout_s=0.5, retries=2, mute_telemetry=False,
                       signing_key=key).open()


def _setpoints_to(peer: Any) -> int:
    return len(peer.received("SET_POSITION_TARGET_LOCAL_NED"))


def _assert_unmoved(link: MavlinkLink, peer: Any, intruder: Intruder) -> None:
    """Armed flag, mode and landed state are the autopilot's; the setpoints go to it."""
    st = link.status()
    assert st.connected and not st.armed and st.mode == "POSCTL", st
    assert st.landed is True, st  # the peer sits on the ground; the intruder says "in air"
    before = _setpoints_to(peer)
    for _ in range(10):
        link.send_velocity([0.1, 0.0, 0.0], 0.0)
        time.sleep(0.01)
    assert wait_for(lambda: _setpoints_to(peer) >= before + 10, 2.0)
    time.sleep(0.2)
    assert "SET_POSITION_TARGET_LOCAL_NED" not in intruder.received
    assert "HEARTBEAT" not in intruder.received  # our heartbeats never went its way


def test_forged_heartbeat_ack_and_landed_state_change_nothing(udp_port, px4_peer,
                                                             intruders) -> None:
    link = _link(udp_port)
    try:
        peer = px4_peer(udp_port)
        assert link.wait_heartbeat(5.0)
        assert wait_for(lambda: link.status().landed is True, 2.0)
        intruder = intruders(udp_port)
        assert wait_for(lambda: intruder.sent >= 150, 5.0)
        _assert_unmoved(link, peer, intruder)
        # Every forged datagram was dropped unread; none reached the parser.
        assert link.stats.foreign_datagrams >= 100, link.stats
        assert link.stats.foreign_rx == 0 and link.stats.bad_packets == 0
        # A command the intruder "acknowledges" is still the autopilot's to answer.
        peer.answer_commands = False
        with pytest.raises(Exception, match="no COMMAND_ACK"):
            link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, timeout_s=0.3)
        assert not link.status().armed
    finally:
        link.close()


def test_signed_link_pins_only_a_correctly_signed_autopilot(udp_port, px4_peer,
                                                            intruders) -> None:
    key = secrets.token_bytes(32)
    link = _link(udp_port, key)
    try:
        # The intruder speaks first, unsigned, then a second one with the wrong key: neither
        # becomes "the autopilot".
        unsigned = intruders(udp_port)
        wrong = intruders(udp_port, secrets.token_bytes(32))
        assert wait_for(lambda: link.stats.unsigned_rx >= 20 and
                        link.stats.bad_signature_rx >= 20, 5.0), link.stats
        assert not link.status().connected and link.stats.heartbeats_rx == 0
        # The real autopilot signs with pymavlink's setup_signing: pinned, and it can command.
        peer = px4_peer(udp_port, signing_key=key)
        assert link.wait_heartbeat(5.0), link.stats
        assert wait_for(lambda: link.status().landed is True, 2.0)
        time.sleep(0.5)
        _assert_unmoved(link, peer, unsigned)
        assert "SET_POSITION_TARGET_LOCAL_NED" not in wrong.received
        assert link.stats.foreign_datagrams > 0
        # Everything we send verifies under pymavlink's signing check on the peer's side.
        assert peer.conn.mav.signing.goodsig_count > 10
        assert peer.conn.mav.signing.badsig_count == 0
        # Arm + OFFBOARD end to end over the signed link, acks checked.
        for _ in range(30):
            link.send_velocity([0.0, 0.0, 0.0], 0.0)
            time.sleep(0.02)
        streamer = threading.Event()

        def stream() -> None:
            while not streamer.wait(0.05):
                link.send_velocity([0.0, 0.0, 0.0], 0.0)

        t = threading.Thread(target=stream, daemon=True)
        t.start()
        try:
            link.engage()
        finally:
            streamer.set()
            t.join(timeout=2)
        assert link.status().armed and link.status().offboard
    finally:
        link.close()


def test_replayed_signed_heartbeat_from_another_socket_is_refused(udp_port, px4_peer) -> None:
    key = secrets.token_bytes(32)
    link = _link(udp_port, key)
    try:
        peer = px4_peer(udp_port, signing_key=key)
        assert link.wait_heartbeat(5.0)
        # A signed message captured off the air and replayed from elsewhere: the address pin
        # drops it before the signature check would.
        w = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        w.signing.secret_key = key
        w.signing.sign_outgoing = True
        w.signing.timestamp = 1
        buf = w.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                 mav.MAV_MODE_FLAG_SAFETY_ARMED, OFFBOARD_CUSTOM, 4).pack(w)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(5):
                s.sendto(buf, ("127.0.0.1", udp_port))
        assert wait_for(lambda: link.stats.foreign_datagrams >= 5, 2.0), link.stats
        assert not link.status().armed and peer.conn.mav.signing.badsig_count == 0
    finally:
        link.close()
