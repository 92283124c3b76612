"""IMU error model statistics and collision-report bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import SensorError
from services.world.core.contact import CollisionTracker, Contact
from services.world.core.imu import ImuModel, ImuSpec


def test_imu_white_noise_sigma_and_bias_walk() -> None:
    spec = ImuSpec(gyro_noise_density=1e-3, gyro_bias_random_walk=0.0,
                   accel_noise_density=2e-2, accel_bias_random_walk=0.0)
    imu = ImuModel(spec, np.random.default_rng(1))
    dt = 0.01
    g = np.array([imu.sample([0.1, 0, 0], [0, 0, 9.81], dt) for _ in range(20000)])
    gyro, acc = g[:, 0], g[:, 1]
    np.testing.assert_allclose(gyro.mean(axis=0), [0.1, 0, 0], atol=3e-4)
    np.testing.assert_allclose(acc.mean(axis=0), [0, 0, 9.81], atol=5e-3)
    np.testing.assert_allclose(gyro.std(axis=0), 1e-3 / np.sqrt(dt), rtol=0.05)
    np.testing.assert_allclose(acc.std(axis=0), 2e-2 / np.sqrt(dt), rtol=0.05)


def test_imu_bias_random_walk_grows_like_sqrt_t() -> None:
    spec = ImuSpec(gyro_noise_density=0.0, gyro_bias_random_walk=1e-3,
                   accel_noise_density=0.0, accel_bias_random_walk=0.0)
    finals = []
    for seed in range(200):
        imu = ImuModel(spec, np.random.default_rng(seed))
        for _ in range(100):
            imu.sample([0, 0, 0], [0, 0, 9.81], 0.01)
        finals.append(imu.gyro_bias)
    # After 1 s the bias sigma is 1e-3 * sqrt(1 s).
    assert np.std(finals) == pytest.approx(1e-3, rel=0.15)


def test_imu_is_deterministic_and_rejects_bad_dt() -> None:
    a = ImuModel(ImuSpec(), np.random.default_rng(3)).sample([0, 0, 0], [0, 0, 9.81], 0.01)
    b = ImuModel(ImuSpec(), np.random.default_rng(3)).sample([0, 0, 0], [0, 0, 9.81], 0.01)
    np.testing.assert_array_equal(a[0], b[0])
    with pytest.raises(SensorError):
        ImuModel(ImuSpec(), np.random.default_rng(3)).sample([0, 0, 0], [0, 0, 9.81], 0.0)
    with pytest.raises(SensorError):
        ImuSpec(gyro_noise_density=-1.0)


def _c(name: str, depth: float) -> Contact:
    return Contact(name, "pillar", depth, np.array([1.0, 0, 0]), np.zeros(3))


def test_collision_tracker_reports_new_contacts_at_once_then_repeats() -> None:
    t = CollisionTracker(repeat_s=0.5)
    assert t.update([], 0.0) == []
    due = t.update([_c("p1", 0.01), _c("p1", 0.03)], 1.0)
    assert [(c.obstacle, c.depth_m) for c in due] == [("p1", 0.03)]
    assert t.update([_c("p1", 0.05)], 1.2) == []          # still touching, too soon
    assert [c.depth_m for c in t.update([_c("p1", 0.06)], 1.5)] == [0.06]  # reminder
    assert [c.obstacle for c in t.update([_c("p1", 0.06), _c("p2", 0.01)], 1.6)] == ["p2"]
    assert t.update([], 1.7) == [] and t.touching == set()
    assert [c.obstacle for c in t.update([_c("p1", 0.02)], 1.8)] == ["p1"]  # a new hit
    assert t.total == 3
