"""SLAM benchmark: flexhil's LIDAR-inertial odometry against kiss-icp on the same sweeps.

For each scene (``forest-default``, ``forest-rough``) a bench trajectory is flown once through
the world's own sensor code (``services.world.core.lidar``: Embree rays over the scene mesh,
each azimuth column cast from the pose at its firing instant, so sweeps are motion-distorted as
a spinning VLP-16's are) with a 200 Hz IMU sampled from the same motion; the result is cached
under ``bench/.cache/``.  Then, in the same run, each estimator gets the recorded sweeps in a
fresh process (so its RSS is its own):

- ``ours``: :class:`services.slam.core.pipeline.Slam` with the ``sim-slam`` profile's core
  settings (IMU prediction, point-wise de-skew, VGICP on small_gicp);
- ``kiss``: kiss-icp 1.3 with its default config (``KISSConfig()`` as ``load_config`` fills
  it: max range 100 m, voxel 1.0 m, de-skew on, fed the per-point times normalised to [0, 1]
  over the sweep, 1 at the stamp); and ``kiss_tuned`` (max range 30 m, voxel 0.5 m), since the
  issue asks to tune it honestly.  kiss-icp uses no IMU.

Trajectories: ``forest-default`` a figure-eight (Bernoulli lemniscate, about 11 m a lap) at
1 m/s, heading along the path, two laps; ``forest-rough`` a larger figure-eight over the uneven
ground with the speed swinging between 1 and 2 m/s and an aggressive yaw wobble (+-0.9 rad at
1/3 Hz on top of the path heading, up to ~2.5 rad/s).  Both level (no roll or pitch), 1.5 m
over the ground, clear of every obstacle by >= 0.8 m.

Scores: ATE (RMSE after SE(3) alignment) and RPE per metre with evo
(``services.supervisor.accuracy.trajectory_metrics``), per-scan time p50/p99 (wall clock, one
core each: registration threads = 1), peak RSS.

Prints one JSON object ``{"forest-default": {...}, "forest-rough": {...}}`` with
``ate_ours_m``, ``ate_kiss_m``, ``rpe_ours_pct``, ``rpe_kiss_pct``, ``ms_per_scan_p50``,
``ms_per_scan_p99``, ``rss_mb`` (ours) and extras (``*_kiss_tuned``, kiss timings, ``scans``,
``ate_ratio``...).

Usage: ``python bench/slam.py --json [--scenes forest-default,forest-rough] [--laps 2]``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import multiprocessing as mp
import queue
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CACHE = Path(__file__).resolve().parent / ".cache"
PERIOD_S = 0.1
IMU_RATE_HZ = 200.0
ALTITUDE_M = 1.5
#: IMU noise (white, per sample) and constant biases: a consumer-grade MEMS part.
GYRO_NOISE_RADPS, ACCEL_NOISE_MPS2 = 0.003, 0.04
GYRO_BIAS_RADPS = (0.002, -0.001, 0.0015)
ACCEL_BIAS_MPS2 = (0.03, -0.02, 0.04)
G = 9.80665
#: The sim-slam profile's SLAM core settings (common/data/profiles/sim-slam.yaml), with the
#: sensor at the body origin as in this bench.
OURS_PARAMS: dict[str, Any] = {"max_range_m": 30.0, "min_translation_ratio": 0.008}
KISS_TUNED = {"max_range": 30.0, "voxel_size": 0.5}


# --------------------------------------------------------------------------- trajectory


def _lemniscate(a: float, n: int = 20000) -> np.ndarray:
    """(n, 2) points of a Bernoulli lemniscate of half-width ``a`` m, one lap."""
    u = np.linspace(0.0, 2 * math.pi, n)
    d = 1.0 + np.sin(u) ** 2
    return np.c_[a * np.cos(u) / d, a * np.sin(u) * np.cos(u) / d]


class Motion:
    """Level flight along a closed figure-eight: position, yaw and their derivatives."""

    def __init__(self, scene: Any, rough: bool, laps: int) -> None:
        self.rough = rough
        # ~11 m a lap for the default, as the reference; the rough forest's bushes
        # leave room for a smaller figure-eight only.
        for a in ((4.0, 3.5, 3.0, 2.5) if rough else (2.1,)):
            lap = _lemniscate(a)
            centre = self._clear_centre(scene, lap)
            if centre is not None:
                break
        if centre is None:
            raise RuntimeError(f"no clear centre for the bench trajectory in {scene.name}")
        self.centre = centre
        seg = np.linalg.norm(np.diff(lap, axis=0), axis=1)
        self.lap_m = float(seg.sum())
        self.scene = scene
        s = np.r_[0.0, np.cumsum(seg)]
        self._s = np.concatenate([s + k * self.lap_m for k in range(laps)])
        self._xy = np.vstack([lap] * laps) + self.centre
        keep = np.r_[True, np.diff(self._s) > 0]
        self._s, self._xy = self._s[keep], self._xy[keep]
        # Arc length over time: the speed profile integrated on a fine grid.
        total = laps * self.lap_m
        t = np.arange(0.0, 400.0, 0.001)
        v = self.speed(t)
        arc = np.r_[0.0, np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.001)]
        end = int(np.searchsorted(arc, total))
        self._t, self._arc = t[:end], arc[:end]
        self.duration_s = float(self._t[-1])
        # Dense samples for derivatives (1 kHz).
        self._pos = self._position_raw(self._t)
        self._vel = np.gradient(self._pos, self._t, axis=0)
        self._acc = np.gradient(self._vel, self._t, axis=0)
        heading = np.unwrap(np.arctan2(self._vel[:, 1], self._vel[:, 0]))
        wobble = 0.9 * np.sin(2 * math.pi * self._t / 3.0) if rough else 0.0
        self._yaw = heading + wobble
        self._yaw_rate = np.gradient(self._yaw, self._t)

    def speed(self, t: np.ndarray) -> np.ndarray:
        """Ground speed, m/s: 1 m/s; rough: ramping up from rest, then swinging 1..2 m/s."""
        ramp = np.clip(np.asarray(t) / 2.0, 0.0, 1.0)
        ramp = ramp * ramp * (3 - 2 * ramp)  # smooth start: the IMU sees a real take-off
        if not self.rough:
            return 1.0 * ramp + 1e-3
        return (1.5 - 0.5 * np.cos(2 * math.pi * np.asarray(t) / 8.0)) * ramp + 1e-3

    def _clear_centre(self, scene: Any, lap: np.ndarray) -> np.ndarray | None:
        """A centre near the scene's start where the whole lap keeps >= 0.8 m clearance."""
        start = np.asarray(scene.start, float)[:2]
        rng = np.random.default_rng(0)
        probe = lap[::200]
        for k in range(400):
            c = start if k == 0 else start + rng.uniform(-6.0, 6.0, 2)
            ok = True
            for x, y in probe + c:
                z = float(scene.ground_height(x, y)) + ALTITUDE_M
                if scene.clearance([x, y, z]) < 0.8:
                    ok = False
                    break
            if ok:
                return c
        return None

    def _position_raw(self, t: np.ndarray) -> np.ndarray:
        arc = np.interp(t, self._t, self._arc)
        x = np.interp(arc, self._s, self._xy[:, 0])
        y = np.interp(arc, self._s, self._xy[:, 1])
        z = np.asarray(self.scene.ground_height(x, y), float) + ALTITUDE_M
        if self.rough:
            z = z + 0.25 * np.sin(2 * math.pi * t / 5.0)
        return np.c_[x, y, z]

    def position(self, t: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(t, self._t, self._pos[:, k]) for k in range(3)])

    def velocity(self, t: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(t, self._t, self._vel[:, k]) for k in range(3)])

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(t, self._t, self._acc[:, k]) for k in range(3)])

    def yaw(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self._t, self._yaw)

    def yaw_rate(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self._t, self._yaw_rate)

    def quat(self, t: np.ndarray) -> np.ndarray:
        y = self.yaw(np.asarray(t, float))
        return np.c_[np.zeros_like(y), np.zeros_like(y), np.sin(y / 2), np.cos(y / 2)]


# --------------------------------------------------------------------------- recording


def _cache_dir(scene_name: str, laps: int) -> Path:
    key = json.dumps({"scene": scene_name, "laps": laps, "v": 3, "gyro": GYRO_NOISE_RADPS,
                      "accel": ACCEL_NOISE_MPS2})
    return CACHE / f"slam-{scene_name}-{hashlib.sha1(key.encode()).hexdigest()[:10]}"


def record(scene_name: str, laps: int) -> Path:
    """Fly the bench trajectory once through the world's sensor code; return the cache dir."""
    out = _cache_dir(scene_name, laps)
    if (out / "done").is_file():
        return out
    from services.scene import load_scene
    from services.world.core.lidar import Lidar, RayCaster, make_sensor
    from services.world.core.trajectory import PoseTrack

    scene = load_scene(scene_name)
    motion = Motion(scene, rough=scene_name.endswith("rough"), laps=laps)
    model = make_sensor({"model": "vlp16"})
    lidar = Lidar(model, RayCaster(scene, threads=2), np.random.default_rng(7))
    stamps = np.arange(PERIOD_S, motion.duration_s, PERIOD_S)
    pts_all, times_all, offsets = [], [], [0]
    for k, st in enumerate(stamps):
        ts = np.linspace(st - PERIOD_S - 0.005, st, 106)
        track = PoseTrack(ts, motion.position(ts), motion.quat(ts))
        sw = lidar.sweep(track, float(st))
        # Rays without a return sit at the sensor's max range: no point, as from a VLP-16.
        hit = np.linalg.norm(sw.points, axis=1) < model.max_range_m * 0.999
        pts_all.append(sw.points[hit])
        times_all.append(sw.times_s[hit])
        offsets.append(offsets[-1] + int(hit.sum()))
        if k % 50 == 0:
            print(f"  {scene_name}: sweep {k}/{len(stamps)}", file=sys.stderr)
    rng = np.random.default_rng(11)
    t_imu = np.arange(0.0, motion.duration_s, 1.0 / IMU_RATE_HZ)
    yaw = motion.yaw(t_imu)
    acc_w = motion.acceleration(t_imu) + [0.0, 0.0, G]
    c, s = np.cos(yaw), np.sin(yaw)
    # Specific force in the (level) body frame: R(yaw)^T (a + g).
    f_body = np.c_[c * acc_w[:, 0] + s * acc_w[:, 1], -s * acc_w[:, 0] + c * acc_w[:, 1],
                   acc_w[:, 2]]
    gyro = np.c_[np.zeros_like(yaw), np.zeros_like(yaw), motion.yaw_rate(t_imu)]
    gyro = gyro + GYRO_BIAS_RADPS + rng.normal(0.0, GYRO_NOISE_RADPS, gyro.shape)
    f_body = f_body + ACCEL_BIAS_MPS2 + rng.normal(0.0, ACCEL_NOISE_MPS2, f_body.shape)
    t_gt = np.arange(0.0, motion.duration_s, 0.01)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "points.npy", np.concatenate(pts_all).astype(np.float32))
    np.save(out / "times.npy", np.concatenate(times_all).astype(np.float32))
    np.save(out / "offsets.npy", np.asarray(offsets, dtype=np.int64))
    np.save(out / "stamps.npy", stamps)
    np.save(out / "imu.npy", np.c_[t_imu, gyro, f_body])
    np.save(out / "truth.npy", np.c_[t_gt, motion.position(t_gt), motion.quat(t_gt)])
    np.save(out / "start.npy", np.r_[motion.position(stamps[:1])[0], motion.quat(stamps[:1])[0],
                                     motion.velocity(stamps[:1])[0]])
    (out / "info.json").write_text(json.dumps({
        "scene": scene_name, "duration_s": motion.duration_s, "lap_m": motion.lap_m,
        "laps": laps, "centre": motion.centre.tolist(), "sweeps": len(stamps),
        "max_speed_mps": float(np.linalg.norm(motion._vel, axis=1).max()),
        "max_yaw_rate_radps": float(np.abs(motion._yaw_rate).max())}))
    (out / "done").write_text("ok")
    return out


# --------------------------------------------------------------------------- estimators


def _load(d: Path) -> dict[str, np.ndarray]:
    return {k: np.load(d / f"{k}.npy", mmap_mode="r") for k in
            ("points", "times", "offsets", "stamps", "imu", "start")}


def _ours(d: Path, q: Any) -> None:
    from services.slam.core.config import SlamParams
    from services.slam.core.imu import ImuBatch
    from services.slam.core.pipeline import Slam

    data = _load(d)
    start = np.asarray(data["start"])
    slam = Slam(SlamParams(**OURS_PARAMS), initial_position=start[:3],
                initial_orientation=start[3:7], initial_velocity=start[7:10])
    imu = np.asarray(data["imu"])
    rows, ms, health = [], [], {}
    last = -math.inf
    off = data["offsets"]
    for k, st in enumerate(np.asarray(data["stamps"])):
        pts = np.asarray(data["points"][off[k]:off[k + 1]])
        tt = np.asarray(data["times"][off[k]:off[k + 1]])
        sel = (imu[:, 0] > last) & (imu[:, 0] <= st)
        batch = ImuBatch(imu[sel, 0], imu[sel, 1:4], imu[sel, 4:7]) if sel.any() else None
        last = float(st)
        t0 = time.perf_counter()
        est = slam.step(pts, tt, float(st), batch)
        ms.append((time.perf_counter() - t0) * 1000.0)
        health[est.health.value] = health.get(est.health.value, 0) + 1
        rows.append([st, *est.position, *est.orientation])
    q.put({"rows": rows, "ms": ms, "health": health,
           "rss_mb": _peak_rss_mb()})


def _kiss(d: Path, tuned: bool, q: Any) -> None:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    if tuned:
        cfg.data.max_range = KISS_TUNED["max_range"]
        cfg.mapping.voxel_size = KISS_TUNED["voxel_size"]
    else:
        # What kiss_icp.config.load_config does for a config without a voxel size.
        cfg.mapping.voxel_size = float(cfg.data.max_range / 100.0)
    icp = KissICP(cfg)
    data = _load(d)
    start = np.asarray(data["start"])
    from scipy.spatial.transform import Rotation

    T0 = np.eye(4)
    T0[:3, :3] = Rotation.from_quat(start[3:7]).as_matrix()
    T0[:3, 3] = start[:3]
    rows, ms = [], []
    off = data["offsets"]
    for k, st in enumerate(np.asarray(data["stamps"])):
        pts = np.asarray(data["points"][off[k]:off[k + 1]], dtype=np.float64)
        tt = np.asarray(data["times"][off[k]:off[k + 1]], dtype=np.float64)
        norm = np.clip((tt + PERIOD_S) / PERIOD_S, 0.0, 1.0)
        t0 = time.perf_counter()
        icp.register_frame(pts, norm)
        ms.append((time.perf_counter() - t0) * 1000.0)
        T = T0 @ icp.last_pose
        rows.append([st, *T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_quat()])
    q.put({"rows": rows, "ms": ms,
           "rss_mb": _peak_rss_mb(),
           "config": {"max_range": cfg.data.max_range, "voxel_size": cfg.mapping.voxel_size,
                      "deskew": cfg.data.deskew,
                      "max_points_per_voxel": cfg.mapping.max_points_per_voxel}})


def _peak_rss_mb() -> float:
    """This process's peak RSS, MB: VmHWM, which starts afresh at exec (``ru_maxrss`` keeps the
    forking parent's peak across exec, so a spawned child would report the recorder's)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _run(target: Any, *args: Any, timeout_s: float = 3600.0) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(*args, q))
    p.start()
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            try:
                res = q.get(timeout=1.0)
                break
            except queue.Empty:
                if not p.is_alive():
                    raise RuntimeError(f"{target.__name__} died (exit code {p.exitcode})"
                                       ) from None
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{target.__name__} took over {timeout_s:.0f} s"
                                       ) from None
    finally:
        p.join(timeout=30)
        if p.is_alive():
            p.kill()
    return res


def _score(rows: list[list[float]], d: Path) -> dict[str, Any]:
    from services.supervisor.accuracy import trajectory_metrics

    truth = np.load(d / "truth.npy")
    with tempfile.TemporaryDirectory() as tmp:
        est_f, gt_f = Path(tmp) / "est.tum", Path(tmp) / "gt.tum"
        np.savetxt(est_f, np.asarray(rows), fmt="%.6f")
        np.savetxt(gt_f, truth, fmt="%.6f")
        m = trajectory_metrics(est_f, gt_f)
    m.pop("_series", None)
    return m


def bench_scene(scene_name: str, laps: int) -> dict[str, Any]:
    d = record(scene_name, laps)
    info = json.loads((d / "info.json").read_text())
    print(f"  {scene_name}: ours ...", file=sys.stderr)
    ours = _run(_ours, d)
    print(f"  {scene_name}: kiss-icp ...", file=sys.stderr)
    kiss = _run(_kiss, d, False)
    kiss_t = _run(_kiss, d, True)
    mo, mk, mt = _score(ours["rows"], d), _score(kiss["rows"], d), _score(kiss_t["rows"], d)
    ms = np.asarray(ours["ms"][1:])  # the first sweep only seeds the map
    kms = np.asarray(kiss["ms"][1:])
    out = {
        "ate_ours_m": mo["ate_rmse_m"], "ate_kiss_m": mk["ate_rmse_m"],
        "rpe_ours_pct": mo["rpe_trans_pct"], "rpe_kiss_pct": mk["rpe_trans_pct"],
        "ms_per_scan_p50": round(float(np.percentile(ms, 50)), 2),
        "ms_per_scan_p99": round(float(np.percentile(ms, 99)), 2),
        "rss_mb": round(ours["rss_mb"], 1),
        "ate_kiss_tuned_m": mt["ate_rmse_m"], "rpe_kiss_tuned_pct": mt["rpe_trans_pct"],
        "ate_unaligned_ours_m": mo["ate_unaligned_rmse_m"],
        "ate_unaligned_kiss_m": mk["ate_unaligned_rmse_m"],
        "ate_ratio_ours_over_kiss": (round(mo["ate_rmse_m"] / mk["ate_rmse_m"], 3)
                                     if mo["ate_rmse_m"] and mk["ate_rmse_m"] else None),
        "kiss_ms_per_scan_p50": round(float(np.percentile(kms, 50)), 2),
        "kiss_ms_per_scan_p99": round(float(np.percentile(kms, 99)), 2),
        "kiss_rss_mb": round(kiss["rss_mb"], 1),
        "kiss_config": kiss["config"], "kiss_tuned_config": kiss_t["config"],
        "ours_health": ours["health"], "scans": len(ours["rows"]),
        "path_m": round(info["lap_m"] * laps, 2), "max_speed_mps": round(info["max_speed_mps"], 2),
        "max_yaw_rate_radps": round(info["max_yaw_rate_radps"], 2),
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--json", action="store_true", help="print JSON only (the default anyway)")
    ap.add_argument("--scenes", default="forest-default,forest-rough")
    ap.add_argument("--laps", type=int, default=2)
    args = ap.parse_args()
    res = {s: bench_scene(s, args.laps) for s in args.scenes.split(",") if s}
    print(json.dumps(res, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
