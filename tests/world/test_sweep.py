"""Sweeps like a spinning sensor: per-point firing times and motion distortion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.errors import SensorError
from services.world.core.lidar import Lidar, make_sensor
from services.world.core.trajectory import PoseHistory, PoseTrack


class _Box:
    """Analytic caster: the inside of an axis-aligned box (walls at +-half_m, floor, ceiling)."""

    def __init__(self, half_m: float = 8.0, z_lo: float = -2.0, z_hi: float = 4.0) -> None:
        self.lo = np.array([-half_m, -half_m, z_lo])
        self.hi = np.array([half_m, half_m, z_hi])

    def cast(self, origins: np.ndarray, directions: np.ndarray, max_range_m: float
             ) -> np.ndarray:
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64).reshape(-1, 3), d.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(d > 0, (self.hi - o) / d, np.where(d < 0, (self.lo - o) / d, np.inf))
        dist = t.min(axis=1)
        dist[dist > max_range_m] = np.inf
        return dist


def _exact(name: str) -> Lidar:
    m = make_sensor({"model": name, "range_noise_m": 0.0, "dropout_prob": 0.0})
    return Lidar(m, _Box(), np.random.default_rng(0))


def _moving_track(stamp_s: float, period_s: float, v: np.ndarray, yaw_rate: float
                  ) -> PoseTrack:
    ts = np.linspace(stamp_s - period_s - 0.02, stamp_s + 0.02, 40)
    dt = ts - stamp_s
    pos = np.array([0.5, -0.3, 1.0]) + dt[:, None] * v[None, :]
    quats = Rotation.from_euler("z", (0.3 + yaw_rate * dt)[:, None]).as_quat()
    return PoseTrack(ts, pos, quats)


@pytest.mark.parametrize("name", ["vlp16", "hokuyo-slipring"])
def test_times_lie_in_the_sweep_and_increase_with_azimuth(name: str) -> None:
    lidar = _exact(name)
    m = lidar.model
    sw = lidar.sweep(PoseTrack.still(5.0, [0, 0, 1], [0, 0, 0, 1]), 5.0)
    assert sw.times_s.dtype == np.float32 and len(sw.times_s) == len(sw.points)
    assert sw.times_s.min() >= -m.period_s - 1e-6 and sw.times_s.max() < 0.0
    # Rays are stored in firing order: time never decreases along them.
    assert np.all(np.diff(m.times_s()) >= 0.0)
    if name == "vlp16":
        # All 16 channels of one azimuth fire together; the turn goes CCW from +x.
        t = m.times_s().reshape(1800, 16)
        assert np.all(t == t[:, :1])
        az = np.mod(np.degrees(m.azimuths_rad().reshape(1800, 16)[:, 0]), 360.0)
        assert np.all(np.diff(az) > 0) and np.all(np.diff(t[:, 0]) > 0)
        assert t[-1, 0] - t[0, 0] == pytest.approx(0.1 * 1799 / 1800, abs=1e-9)
    else:
        # One 25 ms fan turn per slip-ring position, 180 of them in the 4.5 s sweep.
        t = m.times_s().reshape(180, 1081)
        assert np.all(np.diff(t[:, 0]) == pytest.approx(4.5 / 180))


def test_a_still_sweep_equals_the_static_scan() -> None:
    lidar = _exact("vlp16")
    pts, rings = lidar.scan([0.5, -0.3, 1.0], Rotation.from_euler("z", 0.3).as_quat())
    sw = lidar.sweep(PoseTrack.still(2.0, [0.5, -0.3, 1.0],
                                     Rotation.from_euler("z", 0.3).as_quat()), 2.0)
    np.testing.assert_allclose(sw.points, pts, atol=1e-5)
    np.testing.assert_array_equal(sw.rings, rings)
    np.testing.assert_allclose(sw.velocity_mps, 0.0, atol=1e-12)


def test_a_moving_sweep_is_distorted_and_each_point_fits_the_pose_at_its_time() -> None:
    lidar = _exact("vlp16")
    stamp, v, yaw_rate = 3.0, np.array([2.0, 1.0, 0.2]), 1.5
    track = _moving_track(stamp, lidar.model.period_s, v, yaw_rate)
    sw = lidar.sweep(track, stamp)
    static = lidar.sweep(PoseTrack.still(stamp, *[a[0] for a in _pose_at(track, stamp)]), stamp)
    # The sensor-frame points differ from a sweep taken at the stamp pose (distortion)...
    hit = np.linalg.norm(sw.points, axis=1) < lidar.model.max_range_m
    assert hit.all()
    err_static = _box_residual(track, sw.points, sw.times_s, stamp, at_stamp=True)
    assert np.percentile(err_static, 90) > 0.05
    assert not np.allclose(sw.points, static.points, atol=0.02)
    # ...and every point, put in the world with the pose at its own firing instant, lies on
    # the box (exact caster, no noise: float32 rounding only).
    err = _box_residual(track, sw.points, sw.times_s, stamp, at_stamp=False)
    assert err.max() < 2e-3
    # The message's pose is the stamp pose; its motion the mean over the sweep.
    p_end, r_end = track.at([stamp])
    np.testing.assert_allclose(sw.position, p_end[0], atol=1e-9)
    assert (r_end[0].inv() * Rotation.from_quat(sw.orientation)).magnitude() < 1e-9
    np.testing.assert_allclose(sw.velocity_mps, v, atol=1e-6)
    np.testing.assert_allclose(sw.angular_velocity_radps, [0, 0, yaw_rate], atol=1e-6)


def _pose_at(track: PoseTrack, t: float) -> tuple[np.ndarray, np.ndarray]:
    p, r = track.at([t])
    return p, r.as_quat()


def _box_residual(track: PoseTrack, pts: np.ndarray, times: np.ndarray, stamp: float,
                  at_stamp: bool) -> np.ndarray:
    when = np.full(len(pts), stamp) if at_stamp else stamp + times.astype(np.float64)
    p, r = track.at(when)
    world = r.apply(pts.astype(np.float64)) + p
    box = _Box()
    lo, hi = box.lo, box.hi
    return np.min(np.abs(np.concatenate([world - lo, hi - world], axis=1)), axis=1)


def test_pose_history_windows_and_forgets() -> None:
    h = PoseHistory(horizon_s=0.5)
    with pytest.raises(SensorError):
        h.track(0.0, 1.0)
    for k in range(100):
        h.append(k * 0.01, [k * 0.01, 0, 0], [0, 0, 0, 1])
    assert not h.append(0.5, [0, 0, 0], [0, 0, 0, 1])  # not after the newest: ignored
    assert len(h) <= 52
    tr = h.track(0.8, 0.9)
    assert tr.stamps_s[0] <= 0.8 and tr.stamps_s[-1] >= 0.9
    p, _ = tr.at([0.855])
    assert p[0, 0] == pytest.approx(0.855)


def test_the_mapper_puts_a_distorted_sweep_where_it_was_measured() -> None:
    from common.codec import decode, encode
    from common.messages import Scan, Transform
    from services.mapper.core.scans import scan_to_world

    lidar = _exact("vlp16")
    stamp, v, yaw_rate = 3.0, np.array([2.0, 1.0, 0.2]), 1.5
    track = _moving_track(stamp, lidar.model.period_s, v, yaw_rate)
    sw = lidar.sweep(track, stamp)
    msg = Scan(stamp=stamp, points=sw.points, times_s=sw.times_s, sensor_model="vlp16",
               max_range_m=100.0, sensor_pose=Transform(position=tuple(sw.position),
                                                        orientation=tuple(sw.orientation)),
               sensor_velocity_mps=tuple(sw.velocity_mps),
               sensor_angular_velocity_radps=tuple(sw.angular_velocity_radps))
    msg = decode(encode(msg), Scan)
    world, origin = scan_to_world(msg)
    np.testing.assert_allclose(origin, sw.position)
    box = _Box()
    on_box = np.min(np.abs(np.concatenate([world - box.lo, box.hi - world], axis=1)), axis=1)
    assert on_box.max() < 3e-3
    # Without the sweep motion every point takes the stamp pose: the map would smear.
    still = msg.model_copy(update={"sensor_velocity_mps": None,
                                   "sensor_angular_velocity_radps": None})
    smeared, _ = scan_to_world(still)
    off = np.min(np.abs(np.concatenate([smeared - box.lo, box.hi - smeared], axis=1)), axis=1)
    assert np.percentile(off, 90) > 0.05
