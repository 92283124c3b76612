"""MAVLink 2 signing of the simulated autopilot, against pymavlink's own implementation.

The vehicle signs with :mod:`services.protocols.mavlink_signing`; the peers are plain
``mavutil`` connections with ``setup_signing`` (pymavlink's signing, the third-party end), or
without it, or with another key.  Like ArduPilot with signing on, the vehicle must ignore every
unsigned or wrongly signed command and setpoint, and count them.
"""

from __future__ import annotations

import secrets
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from mavlink_gcs import ML, GroundStation  # type: ignore[import-not-found]

from services.protocols.mavlink_signing import SignedMAVLink, enable_signing
from services.protocols.px4 import MessageWriter
from services.vehicle.api import MavlinkLinkParams, SimVehicle, VehicleParams

pytestmark = pytest.mark.integration

KEY = secrets.token_bytes(32)
VEL_ONLY = 0b0000_1001_1100_0111
ARM = ML.MAV_CMD_COMPONENT_ARM_DISARM


def wait_until(pred: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def signed_vehicle() -> Iterator[tuple[SimVehicle, int]]:
    """A signing SimVehicle stepping in real time; yields (vehicle, client port)."""
    port = _free_udp_port()
    params = VehicleParams()
    params.mavlink.links = [MavlinkLinkParams(bind_host="127.0.0.1", bind_port=0,
                                              remote_port=port, name="onboard")]
    vehicle = SimVehicle(params, (0.0, 0.0, 0.0), 0.0, signing_key=KEY)
    stop = threading.Event()

    def run() -> None:  # sim time = wall time since start, 100 Hz
        t0 = time.monotonic()
        k = 0
        while not stop.is_set():
            vehicle.step(0.01, k * 0.01)
            k += 1
            stop.wait(max(0.0, t0 + k * 0.01 - time.monotonic()))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield vehicle, port
    finally:
        stop.set()
        th.join(timeout=10)
        vehicle.close()


def _peer(port: int, key: bytes | None) -> GroundStation:
    gs = GroundStation(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191)
    if key is not None:
        gs.conn.setup_signing(key, sign_outgoing=True)
    return gs


def _setpoint(m: Any) -> None:
    m.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0,
                                         0.0, 0.0, 0.0, 0, 0, 0, 0, 0)


def _first_contact(vehicle: SimVehicle, gs: GroundStation) -> None:
    """The vehicle learns the peer from its first datagram (any, even a refused one); the peer
    (pymavlink ``udpin``) learns the vehicle's address from the telemetry it sends first."""
    assert wait_until(lambda: gs.conn.mav.signing.sig_count > 0, 5.0)  # signed telemetry in
    gs.mav.heartbeat_send(ML.MAV_TYPE_ONBOARD_CONTROLLER, ML.MAV_AUTOPILOT_INVALID, 0, 0, 4)
    assert wait_until(lambda: vehicle.stats["rx_datagrams"] > 0, 5.0)


def test_pymavlink_signed_peer_commands_and_flies(signed_vehicle) -> None:
    vehicle, port = signed_vehicle
    gs = _peer(port, KEY)
    try:
        _first_contact(vehicle, gs)
        gs.heartbeat()  # pymavlink verified it: with a key and no unsigned callback, it
        sg = gs.conn.mav.signing  # refuses anything unsigned or signed otherwise
        assert sg.goodsig_count > 0  # (sig_count also counts what came before setup_signing)
        assert sg.badsig_count == 0 and sg.reject_count == 0
        gs.stream(_setpoint, 20.0)
        time.sleep(1.2)
        assert vehicle.stats["setpoints"] >= 10
        ack = gs.command(ML.MAV_CMD_DO_SET_MODE, ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0,
                         target=(1, 1), timeout_s=5)
        assert ack.result == ML.MAV_RESULT_ACCEPTED
        ack = gs.command(ARM, 1.0, target=(1, 1), timeout_s=5)
        assert ack.result == ML.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: vehicle.state.armed, 2.0)
        assert vehicle.stats["rx_unsigned"] == 0 and vehicle.stats["rx_bad_signature"] == 0
    finally:
        gs.close()


@pytest.mark.parametrize("peer_key", [None, secrets.token_bytes(32)], ids=["unsigned",
                                                                           "wrong-key"])
def test_unsigned_or_wrongly_signed_commands_are_ignored(signed_vehicle, peer_key) -> None:
    vehicle, port = signed_vehicle
    gs = _peer(port, peer_key)
    try:
        _first_contact(vehicle, gs)
        gs.stream(_setpoint, 20.0)
        time.sleep(1.2)
        with gs._send_lock:
            for _ in range(5):
                gs.conn.mav.command_long_send(1, 1, ML.MAV_CMD_DO_SET_MODE, 0,
                                              ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0,
                                              0, 0, 0)
                gs.conn.mav.command_long_send(1, 1, ARM, 0, 1.0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.6)
        gs.stream(None)
        st = vehicle.stats
        counter = "rx_unsigned" if peer_key is None else "rx_bad_signature"
        # Every setpoint and command was dropped before the autopilot saw it, and counted.
        assert st[counter] >= 30, st
        assert st["setpoints"] == 0 and st["commands"] == 0, st
        assert not vehicle.state.armed
        if peer_key is None:
            # The unsigned peer still reads telemetry (signing authenticates, it does not
            # encrypt), but no COMMAND_ACK ever came back.
            assert gs.counts.get("HEARTBEAT", 0) > 0
            assert gs.counts.get("COMMAND_ACK", 0) == 0
    finally:
        gs.close()


def test_signed_setpoint_replayed_from_another_socket_is_refused(signed_vehicle) -> None:
    vehicle, port = signed_vehicle
    gs = _peer(port, KEY)  # only to be a second, genuine peer (its own stream)
    try:
        _first_contact(vehicle, gs)
        w = MessageWriter()
        enc = SignedMAVLink(w, srcSystem=1, srcComponent=191)
        enable_signing(enc, KEY, link_id=7)
        enc.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, VEL_ONLY,
                                               0, 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0)
        captured = w.buf
        base = vehicle.stats["setpoints"]
        vp = vehicle.mavlink_addresses[0]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a, \
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
            a.sendto(captured, vp)
            assert wait_until(lambda: vehicle.stats["setpoints"] == base + 1, 2.0)
            a.sendto(captured, vp)  # the same socket, again
            b.sendto(captured, vp)  # another socket
            assert wait_until(lambda: vehicle.stats["rx_bad_signature"] >= 2, 2.0)
        time.sleep(0.2)
        assert vehicle.stats["setpoints"] == base + 1
    finally:
        gs.close()


def test_wrong_key_length_is_a_config_error() -> None:
    from common.errors import ConfigError

    params = VehicleParams()
    params.mavlink.links = [MavlinkLinkParams(bind_host="127.0.0.1", bind_port=0,
                                              remote_port=0)]
    with pytest.raises(ConfigError, match="32 bytes"):
        SimVehicle(params, signing_key=b"short")
