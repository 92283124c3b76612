"""The world standing in for a VLP-16: its manual-fired sweeps, encoded to packets and
decoded by the driver, are the same points; and the sim loop with ``lidar.output: packets``
sends them over real UDP instead of publishing ``scan``."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.messages import Message
from services.lidar import service as lidar_service
from services.lidar.core.driver import LidarDriver
from services.lidar.params import Params as LidarParams
from services.protocols.velodyne import ELEVATION_DEG
from services.scene import load_scene
from services.vehicle.api import SimVehicle
from services.world.core.lidar import Lidar, make_sensor, vlp16_manual_model
from services.world.core.trajectory import PoseTrack
from services.world.packets import PacketSink
from services.world.params import Params
from services.world.service import SimLoop
from tests.world.test_sweep import _Box


def _manual_lidar(noise: float = 0.0, dropout: float = 0.0) -> Lidar:
    base = make_sensor({"model": "vlp16", "range_noise_m": noise, "dropout_prob": dropout})
    return Lidar(vlp16_manual_model(base), _Box(), np.random.default_rng(0))


def test_the_manual_model_fires_as_the_vlp16_does() -> None:
    m = _manual_lidar().model
    assert m.rays == 28800 and m.info["firing"] == "vlp16-manual"
    el = np.degrees(m.elevations_rad()).reshape(1800, 16)
    np.testing.assert_allclose(el[0], ELEVATION_DEG, atol=1e-9)
    # Clockwise from forward: the second sequence is 0.2 deg to the right (y < 0).
    az = np.degrees(m.azimuths_rad()).reshape(1800, 16)
    assert az[1, 0] == pytest.approx(-0.2) and az[0, 15] == pytest.approx(-15 * 0.2 / 24)
    t = m.fire_s.reshape(1800, 16)
    assert t[0, 1] == pytest.approx(0.1 / 1800 * 2.304 / 55.296)
    assert np.all(np.diff(m.fire_s) > 0)


def _moving_track(stamp: float) -> PoseTrack:
    ts = np.linspace(stamp - 0.15, stamp + 0.02, 30)
    dt = ts - stamp
    pos = np.array([0.5, -0.3, 1.0]) + dt[:, None] * np.array([2.0, 1.0, 0.2])
    return PoseTrack(ts, pos, Rotation.from_euler("z", (0.3 + 1.5 * dt)[:, None]).as_quat())


def test_the_drivers_sweep_is_the_worlds_sweep() -> None:
    lidar = _manual_lidar(noise=0.02, dropout=0.01)
    sink = PacketSink(lidar.model, "127.0.0.1", 9, speed=0.0)  # encoder only, nothing sent
    try:
        sweeps = [lidar.sweep(_moving_track(t), t) for t in (7.1, 7.2)]
        packets = [sink.packets(sw, t) for sw, t in zip(sweeps, (7.1, 7.2), strict=True)]
    finally:
        sink.close()
    assert [len(p) for p in packets] == [75, 75]
    driver = LidarDriver(stamp_source="sensor", no_return_points=False, min_points=1)
    out = []
    for p in packets[0] + packets[1]:
        out += driver.feed(p, now_s=7.2)
    assert len(out) == 1 and out[0].complete and driver.stats.dropped == {}
    got, sw = out[0], sweeps[0]
    hit = np.isfinite(sw.ranges_m)
    want = sw.points[hit]
    assert len(got.points) == len(want) == got.returns
    # The range field's 2 mm quantisation (+-1 mm), float32 rounding.
    err = np.linalg.norm(got.points - want, axis=1)
    assert err.max() < 1.0e-3 + 2e-6 * np.linalg.norm(want, axis=1).max()
    np.testing.assert_array_equal(got.rings, sw.rings[hit])
    # Times: the driver's 55.296 us sequences against the sim's 1e5/1800 = 55.56 us, drifting
    # 0.26 us a sequence within a packet (24 of them); its stamp is the last firing.
    t_world = 7.1 + sw.times_s[hit].astype(np.float64)
    t_driver = got.stamp_s + got.times_s.astype(np.float64)
    assert np.abs(t_driver - t_world).max() < 1e-5
    assert got.stamp_s == pytest.approx(7.1 - 0.1 / 1800 * (1 - 15 * 2.304 / 55.296),
                                        abs=1e-5)


@pytest.mark.timeout(120)
def test_the_sim_loop_sends_packets_instead_of_publishing_scan(udp_port: int) -> None:
    params = Params(scene="forest-default", lidar={"output": "packets", "packets_port": udp_port})
    scene = load_scene(params.scene)
    out: dict[str, list[Message]] = {}
    lock = threading.Lock()

    def publish(topic: str, msg: Message) -> None:
        with lock:
            out.setdefault(topic, []).append(msg)

    sock = lidar_service.PacketSocket("127.0.0.1", udp_port, 0.05)
    veh = SimVehicle(params.vehicle, start_position=scene.start, start_yaw_rad=0.0,
                     mavlink=False, ground_height_fn=scene.ground.height_at)
    loop = SimLoop(params, scene, publish, vehicle=veh, speed=1.0)
    scans: list = []
    stop = threading.Event()
    lp = LidarParams(stamp_source="sensor", host="127.0.0.1", port=udp_port)
    drivers: list[LidarDriver] = []

    def receive() -> None:
        drivers.append(lidar_service.drive(lp, sock, scans.append,
                                           lambda: loop.stats.sim_time_s, stop))

    rx = threading.Thread(target=receive, daemon=True)
    rx.start()
    try:
        loop.run(threading.Event(), speed=1.0, max_sim_time_s=1.05)
    finally:
        loop.close()  # sends the sweeps still queued
        # Let the receiver drain its socket: until no new scan for half a second (bounded).
        deadline, seen, quiet_since = time.monotonic() + 10.0, -1, time.monotonic()
        while time.monotonic() < deadline and time.monotonic() - quiet_since < 0.5:
            if len(scans) != seen:
                seen, quiet_since = len(scans), time.monotonic()
            time.sleep(0.05)
        stop.set()
        rx.join(10)
        sock.close()
    assert drivers and drivers[0].stats.dropped == {}
    assert "scan" not in out and len(out["imu"]) >= 60
    # Ten sweeps by 1.0 s, the first from azimuth 0 (whole), each closed when the next begins
    # (the last stays open), all sent before the world closes: nine whole ones, unless this
    # loaded machine let the receive buffer overflow (a sweep with a gap is withheld).
    st = drivers[0].stats
    assert len(scans) + st.sweeps_dropped["incomplete"] >= 9
    assert len(scans) >= 5, st.as_dict()
    for s in scans:
        assert len(s.points) == 28800 and s.sensor_pose is None
        assert s.times_s.min() > -0.1 and s.times_s.max() == 0.0
        # On sim time (stamp_source sensor): each ends within a firing of a 0.1 s grid.
        assert abs(s.stamp - round(s.stamp, 1)) < 1e-4
    # A forest: most rays hit something (the ground at least) within the range.
    r = np.linalg.norm(scans[0].points, axis=1)
    assert (r < 100.0).mean() > 0.4
