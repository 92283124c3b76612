"""Ray counts and beam geometry of the LIDAR models, and the Lidar scan semantics."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import SensorError
from services.world.core.lidar import NO_RETURN_SCALE, Lidar, make_sensor


def _deg(a: np.ndarray) -> np.ndarray:
    return np.degrees(a)


def test_vlp16_rays_and_geometry() -> None:
    m = make_sensor({"model": "vlp16"})
    assert m.rays == 28_800
    assert m.max_range_m == 100.0 and m.rate_hz == 10.0
    d = m.directions()
    assert d.shape == (28_800, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    elev = _deg(m.elevations_rad())
    np.testing.assert_allclose(np.unique(np.round(elev, 6)), np.arange(-15, 16, 2), atol=1e-6)
    # 1800 azimuths per channel, 0.2 deg apart, covering the full turn.
    for ring in range(16):
        az = np.sort(np.mod(_deg(m.azimuths_rad()[m.rings == ring]), 360.0))
        assert len(az) == 1800
        np.testing.assert_allclose(np.diff(az), 0.2, atol=1e-6)
        # ring 0 is the lowest beam, ring 15 the highest.
        np.testing.assert_allclose(elev[m.rings == ring], -15 + 2 * ring, atol=1e-6)


def test_hokuyo_slipring_rays_and_geometry() -> None:
    m = make_sensor({"model": "hokuyo-slipring"})
    assert m.rays == 1081 * 180 == 194_580
    assert m.max_range_m == 30.0
    d = m.directions().reshape(180, 1081, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=2), 1.0, atol=1e-12)
    # In-plane beam angle from zenith: -135..135 deg in 0.25 deg steps, same at every position.
    # Position 0 has its fan in the x-z plane: direction (sin b, 0, cos b).
    np.testing.assert_allclose(d[0, :, 1], 0.0, atol=1e-12)
    beam = _deg(np.arctan2(d[0, :, 0], d[0, :, 2]))
    np.testing.assert_allclose(beam, np.linspace(-135, 135, 1081), atol=1e-6)
    np.testing.assert_allclose(np.diff(beam), 0.25, atol=1e-6)
    # Every scanner plane is vertical (contains z) and the slip ring steps 1 deg.
    plane_az = _deg(np.arctan2(d[:, -1, 1], d[:, -1, 0]))  # the +135 deg beam of each position
    np.testing.assert_allclose(np.diff(plane_az), 1.0, atol=1e-6)
    assert abs(plane_az[0]) < 1e-9
    # Full horizon covered by the two fan halves; blind 90 deg wedge straight down.
    horizontal = np.abs(m.elevations_rad()) < np.radians(0.01)
    az = np.sort(np.mod(_deg(m.azimuths_rad()[horizontal]), 360.0))
    assert len(az) == 360 and np.allclose(np.diff(az), 1.0, atol=1e-6)
    assert _deg(m.elevations_rad()).min() == pytest.approx(-45.0, abs=1e-6)
    assert _deg(m.elevations_rad()).max() == pytest.approx(90.0, abs=1e-6)


def test_generic_model_from_params() -> None:
    m = make_sensor({"model": "generic", "channels": 32, "vertical_fov_deg": (-30, 10),
                     "horizontal_fov_deg": 90.0, "horizontal_resolution_deg": 0.5,
                     "max_range_m": 40.0})
    assert m.rays == 32 * 181
    elev = np.unique(np.round(_deg(m.elevations_rad()), 6))
    np.testing.assert_allclose(elev, np.linspace(-30, 10, 32), atol=1e-6)
    az = np.unique(np.round(_deg(m.azimuths_rad()), 6))
    np.testing.assert_allclose(az, np.linspace(-45, 45, 181), atol=1e-6)
    assert m.max_range_m == 40.0


@pytest.mark.parametrize("bad", [
    {"model": "velodyne-hdl64"},
    {"model": "generic", "channels": 0},
    {"model": "generic", "vertical_fov_deg": (20, -20)},
    {"model": "vlp16", "max_range_m": -1.0},
])
def test_bad_sensor_params_raise(bad: dict) -> None:
    with pytest.raises(SensorError):
        make_sensor(bad)


class _Wall:
    """Caster stand-in with an exact answer: a plane x = 5 in front of the sensor."""

    def cast(self, origins, directions, max_range_m):
        d = np.asarray(directions, dtype=np.float64)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (5.0 - o[:, 0]) / d[:, 0]
        t[(d[:, 0] <= 0) | (t > max_range_m)] = np.inf
        return t


def test_scan_semantics_noise_free() -> None:
    m = make_sensor({"model": "vlp16", "range_noise_m": 0.0, "dropout_prob": 0.0})
    pts, rings = Lidar(m, _Wall(), np.random.default_rng(0)).scan([0, 0, 0], [0, 0, 0, 1])
    assert pts.dtype == np.float32 and pts.shape == (28_800, 3) and rings.shape == (28_800,)
    r = np.linalg.norm(pts.astype(np.float64), axis=1)
    hit = r < m.max_range_m
    assert hit.sum() > 10_000
    np.testing.assert_allclose(pts[hit, 0], 5.0, atol=1e-5)
    # Rays away from the wall: exactly at max range (never below it after float32 rounding).
    assert (r[~hit] >= m.max_range_m).all()
    assert (r[~hit] <= m.max_range_m * NO_RETURN_SCALE * (1 + 1e-6)).all()


def test_scan_in_sensor_frame_follows_orientation() -> None:
    m = make_sensor({"model": "vlp16", "range_noise_m": 0.0, "dropout_prob": 0.0})
    lidar = Lidar(m, _Wall(), np.random.default_rng(0))
    # Yawed 90 deg left: the wall at world x = 5 is now on the sensor's right (-y).
    q = [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    pts, _ = lidar.scan([1.0, 0, 0], q)
    near = np.linalg.norm(pts, axis=1) < 50
    np.testing.assert_allclose(pts[near, 1], -4.0, atol=1e-5)


def test_noise_dropouts_and_determinism() -> None:
    m = make_sensor({"model": "vlp16", "range_noise_m": 0.05, "dropout_prob": 0.1})
    a = Lidar(m, _Wall(), np.random.default_rng(7)).scan([0, 0, 0], [0, 0, 0, 1])
    b = Lidar(m, _Wall(), np.random.default_rng(7)).scan([0, 0, 0], [0, 0, 0, 1])
    c = Lidar(m, _Wall(), np.random.default_rng(8)).scan([0, 0, 0], [0, 0, 0, 1])
    np.testing.assert_array_equal(a[0], b[0])
    assert a[0].shape != c[0].shape or not np.array_equal(a[0], c[0])
    kept = len(a[0]) / m.rays
    assert 0.87 < kept < 0.93
    r = np.linalg.norm(a[0].astype(np.float64), axis=1)
    hit = r < m.max_range_m
    true_r = 5.0 / (a[0][hit, 0].astype(np.float64) / r[hit])
    err = r[hit] - true_r
    assert abs(float(err.mean())) < 0.005
    assert 0.045 < float(err.std()) < 0.055
    assert (r[~hit] >= m.max_range_m).all()


def test_scan_rejects_bad_pose() -> None:
    lidar = Lidar(make_sensor({"model": "vlp16"}), _Wall(), np.random.default_rng(0))
    with pytest.raises(SensorError):
        lidar.scan([np.nan, 0, 0], [0, 0, 0, 1])
    with pytest.raises(SensorError):
        lidar.scan([0, 0, 0], [0, 0, 0, 0])
