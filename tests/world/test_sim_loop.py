"""The sim-mode world loop in-process (no Zenoh): rates, determinism, pacing, collisions."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common.messages import Message
from services.scene import load_scene
from services.vehicle.api import FlightMode, OffboardSetpoint, SimVehicle
from services.world.params import Params
from services.world.service import SimLoop


def _loop(scene_name: str = "forest-default", seed: int = 0, **kw: object
          ) -> tuple[SimLoop, dict[str, list[Message]]]:
    params = Params(scene=scene_name, seed=seed, **kw)
    scene = load_scene(params.scene)
    out: dict[str, list[Message]] = {}
    lock = threading.Lock()

    def publish(topic: str, msg: Message) -> None:
        with lock:
            out.setdefault(topic, []).append(msg)

    veh = SimVehicle(params.vehicle, start_position=scene.start, start_yaw_rad=0.0,
                     mavlink=False, ground_height_fn=scene.ground.height_at)
    return SimLoop(params, scene, publish, vehicle=veh), out


def test_rates_in_sim_time() -> None:
    loop, out = _loop()
    try:
        loop.run(threading.Event(), speed=0.0, max_sim_time_s=1.0)
    finally:
        loop.close()
    assert len(out["clock"]) == 100 and len(out["imu"]) == 100
    assert len(out["pose/truth"]) == 50 and len(out["scan"]) == 10
    stamps = [m.stamp for m in out["scan"]]
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=1e-9)
    assert [m.seq for m in out["scan"]] == list(range(10))
    # Resting on the ground: the IMU reads +g up, the truth pose is the start.
    acc = np.array([m.linear_acceleration_mps2 for m in out["imu"]])
    assert acc[:, 2].mean() == pytest.approx(9.81, abs=0.05)
    s = out["scan"][0]
    z = loop.vehicle.state.position[2]
    np.testing.assert_allclose(s.sensor_pose.position, [0, 0, z - 0.15], atol=1e-3)
    # A sweep of a spinning sensor: per-point times over the 0.1 s before the stamp; at rest
    # its motion is nil.
    assert len(s.times_s) == len(s.points)
    assert s.times_s.min() >= -0.1 - 1e-6 and s.times_s.max() < 0.0
    assert np.linalg.norm(s.sensor_velocity_mps) < 0.05
    assert np.linalg.norm(s.sensor_angular_velocity_radps) < 0.05


def test_same_seed_same_scans() -> None:
    runs = []
    for seed in (3, 3, 4):
        loop, out = _loop(seed=seed)
        try:
            loop.run(threading.Event(), speed=0.0, max_sim_time_s=0.35)
        finally:
            loop.close()
        runs.append(out["scan"])
    assert len(runs[0]) == len(runs[1]) == 3
    for a, b in zip(runs[0], runs[1], strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.rings, b.rings)
    assert not np.array_equal(runs[0][0].points, runs[2][0].points) or \
        runs[0][0].points.shape != runs[2][0].points.shape


def test_speed_paces_sim_time_against_wall_time() -> None:
    loop, _ = _loop(**{"lidar": {"enabled": False}})
    try:
        t0 = time.monotonic()
        loop.run(threading.Event(), speed=4.0, max_sim_time_s=2.0)
        wall = time.monotonic() - t0
    finally:
        loop.close()
    # At 4x, 2 s of sim time cannot take less than 0.5 s of wall time.
    assert wall >= 0.45
    assert loop.stats.sim_time_s == pytest.approx(2.0, abs=1e-6)


def test_flying_into_a_pillar_publishes_collision_and_pushes_back() -> None:
    loop, out = _loop("lab-pillars")
    v = loop.vehicle
    stop = threading.Event()
    try:
        ap = v.autopilot
        assert ap.arm(0.0).ok
        assert ap.takeoff(1.2, 0.0).ok
        loop.run(stop, speed=0.0, max_sim_time_s=4.0)
        assert v.state.position[2] > 1.0
        # Offboard: stream a velocity setpoint towards pillar-3 at (0.8, 0), from x = -3.
        sp = OffboardSetpoint(position=np.array([np.nan, 0.0, 1.2]),
                              velocity_mps=np.array([1.0, np.nan, np.nan]))
        t = loop.stats.sim_time_s
        max_x = -10.0
        while t < 12.0:
            ap.offboard_setpoint(sp, t)
            if t > 5.0 and v.state.mode != FlightMode.OFFBOARD:
                ap.set_mode(FlightMode.OFFBOARD, t)
            loop.step(stop)
            t = loop.stats.sim_time_s
            max_x = max(max_x, float(v.state.position[0]))
            if "event/collision" in out:
                break
    finally:
        loop.close()
    assert "event/collision" in out, v.state
    ev = out["event/collision"][0]
    assert ev.data["obstacle"] == "pillar-3" and ev.data["source"] == "sim"
    # The body (r = 0.35 m) never gets deep into the pillar (r = 0.15 m at x = 0.8).
    assert max_x < 0.8 - 0.15 - 0.35 + 0.05
