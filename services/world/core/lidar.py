"""3D LIDAR models and the Embree ray caster.

Sensor frame FLU: x forward, y left, z up; rays leave the sensor origin.

Models
------
``vlp16``
    Velodyne VLP-16: 16 channels at -15, -13, ..., +15 deg elevation, 1800 azimuths at 0.2 deg
    (10 Hz) = 28,800 rays a scan, 100 m range, ~2 cm range noise.
``hokuyo-slipring``
    Hokuyo UTM-30LX (1081 beams over 270 deg at 0.25 deg) mounted vertically on a slip ring
    that turns it through 180 positions: 1081 x 180 = 194,580 rays, 30 m range.  The fan lies in
    a vertical plane through the sensor z axis; beam angle ``b`` in [-135, +135] deg is measured
    from straight up, so the 90 deg blind wedge points straight down (towards the mount).  The
    slip ring steps **1.0 deg** over a half turn (0..179 deg): the two halves of the fan then
    cover the whole horizon.  The paper quotes 0.5 deg azimuth; 180 positions at 0.5 deg would
    sweep only a quarter turn and leave half the horizon unseen, so we keep the paper's point
    count and full coverage and make the step a parameter (``slipring_step_deg``).  A full 3D
    sweep takes 180 lines at 40 Hz = 4.5 s (0.222 Hz).
``generic``
    ``channels`` elevations spread evenly over ``vertical_fov_deg``, azimuths every
    ``horizontal_resolution_deg`` over ``horizontal_fov_deg`` centred on +x.

Sweeps
------
Each ray has a firing instant within the sweep (:attr:`SensorModel.fire_s`: VLP-16 and generic
by azimuth, 1800 firings of 16 channels; the slip ring by fan position, then by beam within the
fan's 25 ms turn).  :meth:`Lidar.sweep` casts every ray from the sensor pose at its own firing
instant (one pose per distinct instant, interpolated from a
:class:`~services.world.core.trajectory.PoseTrack`; all rays go to Embree in one batch) and
returns each point in the sensor frame *of its firing instant*: the motion distortion of a real
spinning sensor.  The sweep ends at its stamp, so the per-point offsets lie in
``[-period, 0)``; ``sensor_pose`` is the pose at the stamp.

Returns
-------
A ray with no hit within ``max_range_m`` is emitted at ``max_range_m`` along the ray (scaled up
by 1 ppm so float32 rounding never brings it below the limit): the mapper clears free space along
it and marks nothing occupied.  Dropped rays (``dropout_prob``) and hits closer than
``min_range_m`` produce no point at all.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from common.errors import SensorError
from common.geometry import quat_to_matrix

log = logging.getLogger(__name__)

#: Relative overshoot of a no-return point past ``max_range_m`` (float32-safe, see module doc).
NO_RETURN_SCALE = 1.0 + 1e-6

MODELS = ("vlp16", "hokuyo-slipring", "generic")


@dataclass
class SensorModel:
    """Ray pattern and error model of one LIDAR.

    Attributes
    ----------
    name : model name (``vlp16``, ``hokuyo-slipring``, ``generic``).
    dirs : (R, 3) float64 unit rays in the sensor frame (FLU).
    rings : (R,) uint8 laser channel of each ray (VLP-16: 0 = lowest beam; slip ring: position).
    max_range_m, min_range_m : measurable range (m).
    rate_hz : scans per second.
    range_noise_m : standard deviation of the Gaussian range noise (m).
    dropout_prob : probability that a ray returns nothing at all.
    fire_s : (R,) float64 firing instant of each ray after the sweep's start, s, in
        ``[0, 1 / rate_hz)``; ``None``: all at once.
    origins : (R, 3) float64 origin of each ray in the sensor frame, m (a laser's offset from
        the sensor origin); ``None``: all at the origin.
    """

    name: str
    dirs: npt.NDArray[np.float64]
    rings: npt.NDArray[np.uint8]
    max_range_m: float
    min_range_m: float
    rate_hz: float
    range_noise_m: float
    dropout_prob: float
    info: dict[str, Any] = field(default_factory=dict)
    fire_s: npt.NDArray[np.float64] | None = None
    origins: npt.NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if self.dirs.ndim != 2 or self.dirs.shape[1] != 3 or len(self.dirs) == 0:
            raise SensorError(f"sensor {self.name}: ray directions must be (R, 3), R > 0")
        if len(self.rings) != len(self.dirs):
            raise SensorError(f"sensor {self.name}: {len(self.rings)} rings for "
                              f"{len(self.dirs)} rays")
        if not (0 <= self.min_range_m < self.max_range_m) or not math.isfinite(self.max_range_m):
            raise SensorError(f"sensor {self.name}: need 0 <= min_range_m < max_range_m "
                              f"(got {self.min_range_m}, {self.max_range_m})")
        if not self.rate_hz > 0:
            raise SensorError(f"sensor {self.name}: rate_hz must be > 0")
        if self.range_noise_m < 0 or not 0 <= self.dropout_prob < 1:
            raise SensorError(f"sensor {self.name}: range_noise_m >= 0 and 0 <= dropout_prob < 1")
        if self.fire_s is None:
            self.fire_s = np.zeros(len(self.dirs))
        self.fire_s = np.asarray(self.fire_s, dtype=np.float64).reshape(-1)
        if len(self.fire_s) != len(self.dirs) or not np.isfinite(self.fire_s).all() or (
                self.fire_s.min() < 0 or self.fire_s.max() >= self.period_s):
            raise SensorError(f"sensor {self.name}: fire_s must be (R,) in [0, period)")
        if self.origins is not None:
            self.origins = np.asarray(self.origins, dtype=np.float64)
            if self.origins.shape != self.dirs.shape or not np.isfinite(self.origins).all():
                raise SensorError(f"sensor {self.name}: origins must be (R, 3), finite")
        self._dirs32 = np.ascontiguousarray(self.dirs, dtype=np.float32)
        # Rays fire in groups (16 VLP-16 channels at once): poses are interpolated per group.
        self._fire_groups, self._fire_index = np.unique(self.fire_s, return_inverse=True)

    @property
    def period_s(self) -> float:
        """Sweep period, s."""
        return 1.0 / self.rate_hz

    def times_s(self) -> npt.NDArray[np.float64]:
        """(R,) firing instant of each ray relative to the sweep's end (its stamp), s."""
        return self.fire_s - self.period_s

    @property
    def rays(self) -> int:
        """Rays per scan."""
        return len(self.dirs)

    def directions(self) -> npt.NDArray[np.float64]:
        """(R, 3) unit ray directions in the sensor frame (FLU)."""
        return self.dirs

    def elevations_rad(self) -> npt.NDArray[np.float64]:
        """(R,) elevation of each ray above the sensor's xy plane (rad)."""
        return np.arcsin(np.clip(self.dirs[:, 2], -1.0, 1.0))

    def azimuths_rad(self) -> npt.NDArray[np.float64]:
        """(R,) azimuth of each ray, CCW from +x (rad, in (-pi, pi])."""
        return np.arctan2(self.dirs[:, 1], self.dirs[:, 0])


def _spherical(elev: np.ndarray, azim: np.ndarray) -> np.ndarray:
    ce = np.cos(elev)
    return np.column_stack([ce * np.cos(azim), ce * np.sin(azim), np.sin(elev)])


def vlp16_pattern(azimuth_step_deg: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """VLP-16 rays: azimuth-major (firing order), 16 elevations per azimuth."""
    elev = np.radians(np.arange(-15.0, 15.0 + 1e-9, 2.0))
    n_az = round(360.0 / azimuth_step_deg)
    az = np.radians(np.arange(n_az) * azimuth_step_deg)
    A, E = np.meshgrid(az, elev, indexing="ij")
    rings = np.tile(np.arange(16, dtype=np.uint8), n_az)
    return _spherical(E.ravel(), A.ravel()), rings


def vlp16_manual_model(base: SensorModel, sequences: int = 1800) -> SensorModel:
    """The VLP-16 of ``base`` (range, rate, noise) fired as the real sensor fires.

    What the packet output needs (:mod:`services.protocols.velodyne`): the rotor turns
    clockwise seen from above (azimuth ``a`` from forward, FLU direction ``(cos w cos a,
    -cos w sin a, sin w)``), ``sequences`` firing sequences a turn, the 16 lasers of a sequence
    one after the other in laser-id order (elevations -15, +1, -13, +3 ...) each 2.304/55.296
    of a sequence after the previous and that much further round, each from its origin
    ``VERTICAL_OFFSET_M`` above the sensor's.  Rays are sequence-major, laser-id-minor (ray
    ``16 f + j``); ``rings`` rank the lasers by elevation (0 the lowest), as the driver's do.
    """
    from services.protocols.velodyne.layout import (
        ELEVATION_DEG,
        FIRING_US,
        LASERS,
        RING_OF_LASER,
        SEQUENCE_US,
        VERTICAL_OFFSET_M,
    )

    if sequences % 24:
        raise SensorError(f"VLP-16 packets carry 24 sequences: {sequences} a turn is not whole")
    f = np.arange(sequences, dtype=np.float64)[:, None]
    j = np.arange(LASERS)[None, :]
    phase = f + j * (FIRING_US / SEQUENCE_US)  # in sequences since the turn began
    alpha = np.radians(phase * (360.0 / sequences)).ravel()
    omega = np.broadcast_to(np.radians(ELEVATION_DEG)[j], phase.shape).ravel()
    dirs = np.column_stack([np.cos(omega) * np.cos(alpha), -np.cos(omega) * np.sin(alpha),
                            np.sin(omega)])
    origins = np.zeros_like(dirs)
    origins[:, 2] = np.tile(VERTICAL_OFFSET_M, sequences)
    info = {**base.info, "firing": "vlp16-manual", "sequences": sequences,
            "azimuth_step_deg": 360.0 / sequences}
    return SensorModel(
        name=base.name, dirs=dirs, rings=np.tile(RING_OF_LASER, sequences).astype(np.uint8),
        max_range_m=base.max_range_m, min_range_m=base.min_range_m, rate_hz=base.rate_hz,
        range_noise_m=base.range_noise_m, dropout_prob=base.dropout_prob, info=info,
        fire_s=(phase * (base.period_s / sequences)).ravel(), origins=origins)


def hokuyo_slipring_pattern(
    beams: int = 1081, fan_deg: float = 270.0, positions: int = 180, step_deg: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Vertical UTM-30LX fan turned by a slip ring (see module doc), position-major."""
    b = np.radians(np.linspace(-fan_deg / 2, fan_deg / 2, beams))
    a = np.radians(np.arange(positions) * step_deg)
    A, B = np.meshgrid(a, b, indexing="ij")
    A, B = A.ravel(), B.ravel()
    dirs = np.column_stack([np.sin(B) * np.cos(A), np.sin(B) * np.sin(A), np.cos(B)])
    rings = np.repeat(np.arange(positions) % 256, beams).astype(np.uint8)
    return dirs, rings


def generic_pattern(
    channels: int, vertical_fov_deg: tuple[float, float], horizontal_fov_deg: float,
    horizontal_resolution_deg: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Evenly spread channels x azimuths; a full turn excludes its duplicate end azimuth."""
    lo, hi = vertical_fov_deg
    elev = np.radians(np.linspace(lo, hi, channels) if channels > 1 else np.array([lo]))
    if horizontal_fov_deg >= 360.0 - 1e-9:
        n = round(360.0 / horizontal_resolution_deg)
        az = np.arange(n) * horizontal_resolution_deg
    else:
        n = round(horizontal_fov_deg / horizontal_resolution_deg) + 1
        az = -horizontal_fov_deg / 2 + np.arange(n) * horizontal_resolution_deg
    A, E = np.meshgrid(np.radians(az), elev, indexing="ij")
    rings = np.tile(np.arange(channels) % 256, len(az)).astype(np.uint8)
    return _spherical(E.ravel(), A.ravel()), rings


#: Defaults per model: range (m), min range (m), rate (Hz), noise sigma (m), dropout.
MODEL_DEFAULTS: dict[str, dict[str, float]] = {
    "vlp16": dict(max_range_m=100.0, min_range_m=0.4, rate_hz=10.0, range_noise_m=0.02,
                  dropout_prob=0.002),
    "hokuyo-slipring": dict(max_range_m=30.0, min_range_m=0.1, rate_hz=40.0 / 180.0,
                            range_noise_m=0.01, dropout_prob=0.002),
    "generic": dict(max_range_m=50.0, min_range_m=0.2, rate_hz=10.0, range_noise_m=0.02,
                    dropout_prob=0.0),
}


def _get(params: Any, name: str, default: Any = None) -> Any:
    if isinstance(params, dict):
        return params.get(name, default)
    return getattr(params, name, default)


def _opt(params: Any, name: str, default: Any) -> Any:
    v = _get(params, name)
    return default if v is None else v


def make_sensor(params: Any) -> SensorModel:
    """Build the :class:`SensorModel` of a lidar parameter set.

    Parameters
    ----------
    params : :class:`services.world.params.LidarParams` or a mapping with the same keys
        (``model``; optional ``max_range_m``, ``min_range_m``, ``rate_hz``, ``range_noise_m``,
        ``dropout_prob``; for ``generic`` ``channels``, ``vertical_fov_deg``,
        ``horizontal_fov_deg``, ``horizontal_resolution_deg``; for ``hokuyo-slipring``
        ``slipring_positions``, ``slipring_step_deg``).  ``None`` values take the model default.

    Raises
    ------
    SensorError
        Unknown model or inconsistent numbers.
    """
    model = _get(params, "model", "vlp16")
    if model not in MODEL_DEFAULTS:
        raise SensorError(f"unknown lidar model {model!r}; known: {', '.join(MODELS)}")
    d = dict(MODEL_DEFAULTS[model])
    for k in d:
        v = _get(params, k)
        if v is not None:
            d[k] = float(v)
    if not all(math.isfinite(v) for v in d.values()):
        raise SensorError(f"lidar {model}: non-finite parameter in {d}")
    info: dict[str, Any] = {}
    if model == "vlp16":
        dirs, rings = vlp16_pattern()
        info = {"channels": 16, "elevation_deg": (-15.0, 15.0), "azimuth_step_deg": 0.2}
    elif model == "hokuyo-slipring":
        pos = int(_opt(params, "slipring_positions", 180))
        step = float(_opt(params, "slipring_step_deg", 1.0))
        if not (1 <= pos <= 3600) or not (0 < step <= 360):
            raise SensorError(f"slip ring: bad positions {pos} or step {step} deg")
        dirs, rings = hokuyo_slipring_pattern(positions=pos, step_deg=step)
        info = {"beams": 1081, "fan_deg": 270.0, "beam_step_deg": 0.25,
                "slipring_positions": pos, "slipring_step_deg": step}
    else:
        ch = int(_opt(params, "channels", 16))
        vf = tuple(_opt(params, "vertical_fov_deg", (-15.0, 15.0)))
        hf = float(_opt(params, "horizontal_fov_deg", 360.0))
        hr = float(_opt(params, "horizontal_resolution_deg", 0.2))
        if not (1 <= ch <= 256) or len(vf) != 2 or not (-90 <= vf[0] <= vf[1] <= 90):
            raise SensorError(f"generic lidar: bad channels {ch} or vertical_fov_deg {vf}")
        if not (0 < hf <= 360) or not (0 < hr <= hf):
            raise SensorError(f"generic lidar: bad horizontal fov {hf} / resolution {hr}")
        if ch * (360.0 / hr) > 5_000_000:
            raise SensorError("generic lidar: more than 5 million rays a scan")
        dirs, rings = generic_pattern(ch, (float(vf[0]), float(vf[1])), hf, hr)
        info = {"channels": ch, "elevation_deg": vf, "horizontal_fov_deg": hf,
                "azimuth_step_deg": hr}
    period = 1.0 / d["rate_hz"]
    if model == "hokuyo-slipring":
        # Fan positions one after the other, each a 25 ms turn of the UTM-30LX mirror (1440
        # steps of 0.25 deg a turn, the 1081 beams being the first 270 deg of it).
        line = period / pos
        beam = np.arange(1081) * (0.25 / 360.0) * line
        fire = (np.arange(pos)[:, None] * line + beam[None, :]).ravel()
    else:
        # Azimuth-major patterns: every channel of one azimuth fires at once.
        per_az = dirs.shape[0] // int(info.get("channels", 16))
        fov = float(info.get("horizontal_fov_deg", 360.0))
        fire = np.repeat(np.arange(per_az) / per_az * period * (fov / 360.0),
                         int(info.get("channels", 16)))
    return SensorModel(name=model, dirs=dirs, rings=rings, info=info, fire_s=fire, **d)


# --------------------------------------------------------------------------- ray casting


def ranges_agree(a: npt.ArrayLike, b: npt.ArrayLike, tol_m: float = 0.01
                 ) -> npt.NDArray[np.bool_]:
    """(R,) whether two casts of the same rays agree: both miss, or both hit within ``tol_m``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    fa, fb = np.isfinite(a), np.isfinite(b)
    both = fa & fb
    diff = np.abs(np.where(both, a, 0.0) - np.where(both, b, 0.0))
    return np.where(both, diff <= tol_m, fa == fb)



class RayCaster:
    """Intel Embree (``embreex``) ray caster over a scene's triangle mesh.

    Parameters
    ----------
    scene : anything with ``vertices`` (V, 3) and ``triangles`` (T, 3) (a
        :class:`~services.scene.Scene`).
    threads : worker threads a large batch is split over (embreex releases the GIL while it
        traces); default: the CPU count.
    """

    #: Batches smaller than this run on the calling thread (splitting costs more than it saves).
    SPLIT_MIN_RAYS = 4096

    def __init__(self, scene: Any, threads: int | None = None) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        v = np.ascontiguousarray(scene.vertices, dtype=np.float32)
        t = np.ascontiguousarray(scene.triangles, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
            raise SensorError("ray caster needs a non-empty (V, 3) / (T, 3) triangle mesh")
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, v, t)
        self.triangles = len(t)
        self.threads = max(1, int(threads or os.cpu_count() or 1))
        self._pool: ThreadPoolExecutor | None = None
        # Embree builds its BVH lazily on the first query; pay for it now, not in scan #1.
        self.cast(np.zeros(3), np.array([[0.0, 0.0, 1.0]]), 1.0)

    def cast(
        self, origins: npt.ArrayLike, directions: npt.ArrayLike, max_range_m: float,
        return_ids: bool = False,
    ) -> Any:
        """Distance along each ray to the first hit.

        Parameters
        ----------
        origins : (R, 3) or (3,) ray origins (m, world).
        directions : (R, 3) unit directions (world).
        max_range_m : hits farther than this count as no hit.
        return_ids : also return the (R,) int32 hit triangle index (-1 for none).

        Returns
        -------
        (R,) float64 distances (m), ``inf`` where nothing is hit within ``max_range_m``;
        with ``return_ids`` a tuple ``(distances, triangle_ids)``.
        """
        d = np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3)
        o = np.asarray(origins, dtype=np.float32)
        o = np.ascontiguousarray(np.broadcast_to(o.reshape(-1, 3), d.shape))
        n = len(d)
        if n == 0:
            empty = np.zeros(0)
            return (empty, np.zeros(0, np.int32)) if return_ids else empty
        far = np.full(n, max_range_m, dtype=np.float32)
        if self.threads > 1 and n >= self.SPLIT_MIN_RAYS:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="embree")
            cuts = np.linspace(0, n, self.threads + 1).astype(int)
            parts = list(self._pool.map(
                lambda ab: self._scene.run(o[ab[0]:ab[1]], d[ab[0]:ab[1]],
                                           dists=far[ab[0]:ab[1]], output=1),
                itertools.pairwise(cuts),
            ))
            prim = np.concatenate([np.asarray(r["primID"], dtype=np.int32) for r in parts])
            dist = np.concatenate([np.asarray(r["tfar"], dtype=np.float64) for r in parts])
        else:
            res = self._scene.run(o, d, dists=far, output=1)
            prim = np.asarray(res["primID"], dtype=np.int32)
            dist = np.asarray(res["tfar"], dtype=np.float64)
        miss = prim < 0
        dist[miss] = np.inf
        dist[dist > max_range_m] = np.inf
        if return_ids:
            prim = prim.copy()
            prim[~np.isfinite(dist)] = -1
            return dist, prim
        return dist

    def close(self) -> None:
        """Stop the worker threads (the caster still works afterwards, single-threaded)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self.threads = 1


class Lidar:
    """A LIDAR scanning a scene.

    Parameters
    ----------
    model : the ray pattern and error model.
    caster : a :class:`RayCaster` (or anything with the same ``cast``).
    rng : random generator for noise and dropouts (seeded: same seed and poses, same scans).
    """

    def __init__(self, model: SensorModel, caster: Any, rng: np.random.Generator) -> None:
        self.model = model
        self.caster = caster
        self.rng = rng
        self.scans = 0

    def _returns(self, dist: npt.NDArray[np.float64]
                 ) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
        """Noise, no-return points and dropouts of cast distances (R,) m.

        Returns
        -------
        keep : (R,) rays that make a point; rng_m : (R,) their range, m.
        """
        m = self.model
        hit = np.isfinite(dist)
        rng_m = np.where(hit, dist, m.max_range_m * NO_RETURN_SCALE)
        if m.range_noise_m > 0:
            noisy = rng_m + self.rng.normal(0.0, m.range_noise_m, size=len(rng_m))
            # Noise must not turn a hit into a "no return" nor flip it behind the sensor.
            noisy = np.clip(noisy, 0.0, m.max_range_m * (1.0 - 1e-6))
            rng_m = np.where(hit, noisy, rng_m)
        keep = ~(hit & (rng_m < m.min_range_m))
        if m.dropout_prob > 0:
            keep &= self.rng.random(len(rng_m)) >= m.dropout_prob
        return keep, rng_m

    def scan(
        self, position: npt.ArrayLike, orientation: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
        """One sweep from a still sensor at ``position`` (3,) m and ``orientation`` (4,) xyzw
        (sensor frame -> world, ENU); :meth:`sweep` for a moving one.

        Returns
        -------
        points : (N, 3) float32 in the sensor frame (FLU), m.  Hits carry range noise; rays
            without a hit sit at ``max_range_m`` (see the module doc); dropped rays are absent.
        rings : (N,) uint8 channel of each point.
        """
        m = self.model
        p = np.asarray(position, dtype=np.float64).reshape(3)
        if not np.isfinite(p).all():
            raise SensorError(f"scan position {p.tolist()} is not finite")
        try:
            R = quat_to_matrix(orientation)
        except ValueError as exc:
            raise SensorError(f"scan orientation: {exc}") from exc
        world_dirs = m._dirs32 @ R.T.astype(np.float32)
        origins = p if m.origins is None else p + m.origins @ R.T
        dist = self.caster.cast(origins, world_dirs, m.max_range_m)
        keep, rng_m = self._returns(dist)
        pts = self._points(keep, rng_m, np.isfinite(dist))
        self.scans += 1
        return pts, m.rings[keep]

    def _points(self, keep: npt.NDArray[np.bool_], rng_m: npt.NDArray[np.float64],
                hit: npt.NDArray[np.bool_]) -> npt.NDArray[np.float32]:
        """(N, 3) sensor-frame points of the kept rays: a hit from its ray's origin, a
        no-return ray from the sensor origin (so its range stays >= ``max_range_m``)."""
        m = self.model
        pts = m.dirs[keep] * rng_m[keep, None]
        if m.origins is not None:
            pts += np.where(hit[keep, None], m.origins[keep], 0.0)
        return pts.astype(np.float32)

    def sweep(self, track: Any, stamp_s: float) -> Sweep:
        """One sweep ending at ``stamp_s``, each ray cast from the pose at its firing instant.

        Parameters
        ----------
        track : a :class:`~services.world.core.trajectory.PoseTrack` of the sensor (sensor ->
            world) covering ``[stamp_s - period, stamp_s]`` (held constant beyond its span).
        stamp_s : end of the sweep, s.

        Returns
        -------
        The :class:`Sweep`: points in the sensor frame of their firing instants.
        """
        m = self.model
        times = m.times_s()
        pos_g, rot_g = track.at(stamp_s + (m._fire_groups - m.period_s))
        idx = m._fire_index
        mats = rot_g.as_matrix().astype(np.float32)
        world_dirs = np.einsum("rij,rj->ri", mats[idx], m._dirs32)
        origins = pos_g[idx]
        if m.origins is not None:
            origins = origins + np.einsum("rij,rj->ri", mats[idx], m.origins)
        dist = self.caster.cast(origins, world_dirs, m.max_range_m)
        keep, rng_m = self._returns(dist)
        hit = np.isfinite(dist)
        pts = self._points(keep, rng_m, hit)
        p_end, r_end = track.at([stamp_s])
        v, w = track.mean_motion(stamp_s - m.period_s, stamp_s)
        self.scans += 1
        return Sweep(points=pts, rings=m.rings[keep], times_s=times[keep].astype(np.float32),
                     position=p_end[0], orientation=r_end.as_quat()[0], velocity_mps=v,
                     angular_velocity_radps=w, ray_index=np.flatnonzero(keep),
                     ranges_m=np.where(hit, rng_m, np.inf)[keep])


@dataclass(frozen=True)
class Sweep:
    """One LIDAR sweep as a spinning sensor delivers it.

    Attributes
    ----------
    points : (N, 3) float32 m, each in the sensor frame (FLU) at its firing instant.
    rings : (N,) uint8 channel of each point.
    times_s : (N,) float32 s, firing instant relative to the sweep's end (the stamp), <= 0.
    position, orientation : (3,) m and (4,) xyzw, sensor pose (sensor -> world) at the stamp.
    velocity_mps : (3,) m/s, mean velocity of the sensor origin over the sweep, world frame.
    angular_velocity_radps : (3,) rad/s, mean angular velocity over the sweep, sensor frame.
    ray_index : (N,) int64 ray of the model each point comes from (None: unknown).
    ranges_m : (N,) float64 measured range along each point's ray from its origin, m; ``inf``
        for a no-return ray (None: unknown).
    """

    points: npt.NDArray[np.float32]
    rings: npt.NDArray[np.uint8]
    times_s: npt.NDArray[np.float32]
    position: npt.NDArray[np.float64]
    orientation: npt.NDArray[np.float64]
    velocity_mps: npt.NDArray[np.float64]
    angular_velocity_radps: npt.NDArray[np.float64]
    ray_index: npt.NDArray[np.int64] | None = None
    ranges_m: npt.NDArray[np.float64] | None = None
