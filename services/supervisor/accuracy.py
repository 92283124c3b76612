"""How good was the estimate: trajectory error against truth (evo) and map agreement.

``flexhil evaluate RUN_DIR`` and every mission with ``pose_source: estimate`` call
:func:`evaluate_run`.  It reads the run's ``trajectory_est.tum`` (what SLAM published) and
``trajectory_gt.tum`` (the simulator's truth, or the motion capture in HIL) and computes, with
evo, the metrics the field reports:

- APE (absolute pose error) of the positions: RMSE and max after an SE(3) Umeyama alignment
  (no scale: a LIDAR measures metres), and the RMSE without alignment (the estimate is seeded in
  the world frame, so a bias there is an error the vehicle flies with);
- RPE per metre travelled, translation part, as a drift percentage (mean error over 1 m
  segments, x 100).

With the run's ``flight.mcap`` it also scores the map: the sweeps the live map was built from
(``scan/deskewed``) are posed by truth instead of the estimate and go through the mapper's
offline replay with the run's parameters, and ``map_agreement`` is the fraction of that truth
map's occupied cells that lie within one voxel (26-neighbourhood) of an occupied cell of the
map built from the estimate (the run's live ``map.bt``).

Outputs: ``evaluation.json``, ``evaluation.png`` (error over time, both paths from above) and
the metrics merged into ``summary.json``.
"""

from __future__ import annotations

import copy
import json
import logging
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from common.errors import FlexhilError

log = logging.getLogger(__name__)

#: Estimate and truth samples further apart than this (s) are not compared.
MAX_ASSOCIATION_DIFF_S = 0.02
#: RPE segment length, m.
RPE_DELTA_M = 1.0


class EvaluationError(FlexhilError):
    """A run cannot be evaluated (files missing, too few matched poses)."""


def read_tum(path: Path) -> Any:
    """A TUM trajectory file as an evo ``PoseTrajectory3D`` (rows ``t x y z qx qy qz qw``).

    Raises
    ------
    EvaluationError
        The file is missing, empty or malformed.
    """
    from evo.tools import file_interface

    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"no trajectory at {path}")
    try:
        traj = file_interface.read_tum_trajectory_file(str(path))
    except Exception as exc:  # evo raises its own FileInterfaceException, or numpy errors
        raise EvaluationError(f"{path}: not a TUM trajectory ({exc})") from exc
    if traj.num_poses < 2:
        raise EvaluationError(f"{path}: {traj.num_poses} pose(s), need at least 2")
    return traj


def trajectory_metrics(est_path: Path, gt_path: Path,
                       max_diff_s: float = MAX_ASSOCIATION_DIFF_S) -> dict[str, Any]:
    """APE and RPE of an estimated trajectory against truth, with evo.

    Parameters
    ----------
    est_path, gt_path
        TUM files (stamps in s of one clock, positions m in the ENU world frame).
    max_diff_s
        Largest stamp difference of an associated pair, s.

    Returns
    -------
    dict
        ``ate_rmse_m``, ``ate_max_m``, ``ate_mean_m`` (aligned), ``ate_unaligned_rmse_m``,
        ``ate_unaligned_max_m``, ``rpe_trans_pct`` (``None`` when the path is shorter than
        the segment), ``matched_poses``, the alignment (``align_rotation_deg``,
        ``align_translation_m``), and ``_series`` (stamps, errors and both paths for the plot).

    Raises
    ------
    EvaluationError
        Too few poses match in time.
    """
    from evo.core import metrics, sync

    est = read_tum(est_path)
    gt = read_tum(gt_path)
    try:
        gt_m, est_m = sync.associate_trajectories(gt, est, max_diff=max_diff_s)
    except Exception as exc:  # evo's SyncException: no overlap at all
        raise EvaluationError(f"estimate and truth do not overlap in time: {exc}") from exc
    if est_m.num_poses < 3:
        raise EvaluationError(f"only {est_m.num_poses} estimate pose(s) have a truth pose "
                              f"within {max_diff_s} s")

    def ape(ref: Any, e: Any) -> Any:
        m = metrics.APE(metrics.PoseRelation.translation_part)
        m.process_data((ref, e))
        return m

    from evo.core.geometry import GeometryException

    raw = ape(gt_m, est_m)
    stat = metrics.StatisticsType
    out: dict[str, Any] = {
        "ate_rmse_m": None, "ate_max_m": None, "ate_mean_m": None,
        "ate_unaligned_rmse_m": round(float(raw.get_statistic(stat.rmse)), 4),
        "ate_unaligned_max_m": round(float(raw.get_statistic(stat.max)), 4),
        "matched_poses": int(est_m.num_poses),
        "path_length_gt_m": round(float(gt_m.path_length), 3),
    }
    aligned_err = None
    try:
        aligned = copy.deepcopy(est_m)
        r, t, _s = aligned.align(gt_m, correct_scale=False)
    except GeometryException as exc:
        # A hover or a straight line leaves rotations about it unobservable: report the
        # unaligned error only, and say why.
        out["alignment_note"] = f"SE(3) alignment not possible: {exc}"
    else:
        al = ape(gt_m, aligned)
        aligned_err = np.asarray(al.error)
        out.update({
            "ate_rmse_m": round(float(al.get_statistic(stat.rmse)), 4),
            "ate_max_m": round(float(al.get_statistic(stat.max)), 4),
            "ate_mean_m": round(float(al.get_statistic(stat.mean)), 4),
            "align_rotation_deg": round(float(np.degrees(np.arccos(np.clip(
                (np.trace(np.asarray(r)) - 1.0) / 2.0, -1.0, 1.0)))), 3),
            "align_translation_m": [round(float(v), 4) for v in np.asarray(t).ravel()],
        })
    out["rpe_trans_pct"] = None
    if gt_m.path_length > 2 * RPE_DELTA_M:
        rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=RPE_DELTA_M,
                          delta_unit=metrics.Unit.meters, all_pairs=False)
        try:
            rpe.process_data((gt_m, est_m))
            out["rpe_trans_pct"] = round(100.0 * float(rpe.get_statistic(stat.mean))
                                         / RPE_DELTA_M, 3)
        except Exception as exc:  # evo's MetricsException: no segment of that length
            log.warning("no RPE: %s", exc)
    out["_series"] = {
        "t_s": np.asarray(est_m.timestamps) - float(est_m.timestamps[0]),
        "ape_unaligned_m": np.asarray(raw.error),
        "ape_aligned_m": aligned_err,
        "gt_xyz": np.asarray(gt_m.positions_xyz),
        "est_xyz": np.asarray(est_m.positions_xyz),
    }
    return out


def map_agreement(truth_occupied: npt.ArrayLike, est_occupied: npt.ArrayLike,
                  resolution_m: float) -> float | None:
    """Fraction of truth-map occupied cells within one voxel of an estimate-map occupied cell.

    Parameters
    ----------
    truth_occupied, est_occupied
        (N, 3) and (M, 3) occupied voxel centres, m, world frame.
    resolution_m
        Voxel edge of both maps, m.

    Returns
    -------
    float or None
        In [0, 1]; ``None`` when the truth map has no occupied cell.
    """
    tr = np.asarray(truth_occupied, dtype=np.float64).reshape(-1, 3)
    es = np.asarray(est_occupied, dtype=np.float64).reshape(-1, 3)
    if len(tr) == 0:
        return None
    if len(es) == 0:
        return 0.0
    tk = np.floor(tr / resolution_m).astype(np.int64)
    ek = np.floor(es / resolution_m).astype(np.int64)
    lo = np.minimum(tk.min(axis=0), ek.min(axis=0)) - 2
    span = np.maximum(tk.max(axis=0), ek.max(axis=0)) + 2 - lo + 1

    def pack(k: np.ndarray) -> np.ndarray:
        k = k - lo
        return (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]

    est_keys = np.unique(pack(ek))
    near = np.zeros(len(tk), dtype=bool)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                near |= np.isin(pack(tk + np.array([dx, dy, dz])), est_keys,
                                assume_unique=False)
    return float(near.mean())


class _Reposed:
    """A recorded ``scan/deskewed`` sweep handed to the mapper's replay as a ``scan``, with its
    sensor pose moved from the estimate to the truth at the same stamp."""

    topic = "scan"

    def __init__(self, rec: Any, scan: Any) -> None:
        self.log_time_s = rec.log_time_s
        # The mapper's replay windows scans by their publish time (the recorded stamp).
        self.publish_time_s = rec.publish_time_s
        self._scan = scan

    def message(self) -> Any:
        return self._scan


def _matrix(p: npt.ArrayLike, q: npt.ArrayLike) -> np.ndarray:
    from common.geometry import quat_to_matrix

    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q)
    T[:3, 3] = np.asarray(p, dtype=np.float64)
    return T


def _truth_at(gt: np.ndarray, stamp_s: float) -> np.ndarray | None:
    """Truth body pose (4, 4) at ``stamp_s`` from TUM rows: position interpolated, the nearest
    sample's attitude (truth comes at >= 50 Hz); ``None`` outside the recorded span."""
    if stamp_s < gt[0, 0] - MAX_ASSOCIATION_DIFF_S or stamp_s > gt[-1, 0] + \
            MAX_ASSOCIATION_DIFF_S:
        return None
    k = int(np.clip(np.searchsorted(gt[:, 0], stamp_s), 1, len(gt) - 1))
    near = k if abs(gt[k, 0] - stamp_s) < abs(gt[k - 1, 0] - stamp_s) else k - 1
    if abs(gt[near, 0] - stamp_s) > MAX_ASSOCIATION_DIFF_S:
        return None
    pos = [np.interp(stamp_s, gt[:, 0], gt[:, c]) for c in (1, 2, 3)]
    return _matrix(pos, gt[near, 4:8])


class _TruthPosedRecords:
    """The recording as the mapper's replay reads it, with SLAM's sweeps posed by truth."""

    def __init__(self, flight_path: Path, est: np.ndarray, gt: np.ndarray) -> None:
        self.flight_path = flight_path
        self.est, self.gt = est, gt
        self.unmatched = 0

    def __iter__(self) -> Any:
        from common.geometry import matrix_to_quat
        from common.messages import Transform
        from services.supervisor.flight import FlightReader

        unmatched = 0
        for rec in FlightReader(self.flight_path).records():
            if rec.topic == "scan":
                continue  # the simulator's own sweeps: not what the live map was built from
            if rec.topic != "scan/deskewed":
                yield rec  # map/update and event/map_saved set the replay's window
                continue
            try:
                scan = rec.message()
            except FlexhilError as exc:
                log.warning("truth map: skipped a recorded sweep: %s", exc)
                continue
            k = int(np.argmin(np.abs(self.est[:, 0] - scan.stamp))) if len(self.est) else -1
            T_gt = _truth_at(self.gt, scan.stamp)
            if k < 0 or abs(self.est[k, 0] - scan.stamp) > 1e-3 or T_gt is None \
                    or scan.sensor_pose is None:
                unmatched += 1
                yield _Reposed(rec, scan)  # counted as inserted all the same, as live
                continue
            # sensor_true = T_gt(t) T_est(t)^-1 sensor_est: the same LIDAR mount, true body.
            T_est = _matrix(self.est[k, 1:4], self.est[k, 4:8])
            T_s = _matrix(scan.sensor_pose.position, scan.sensor_pose.orientation)
            T = T_gt @ np.linalg.inv(T_est) @ T_s
            pose = Transform(position=tuple(float(v) for v in T[:3, 3]),
                             orientation=tuple(float(v) for v in matrix_to_quat(T[:3, :3])))
            yield _Reposed(rec, scan.model_copy(update={"sensor_pose": pose}))
        self.unmatched = unmatched


def truth_map(flight_path: Path, run_dir: Path, out_dir: Path) -> tuple[Any, dict[str, Any]]:
    """The map the live mapper would have built had SLAM been exact.

    The very sweeps the live map holds (``scan/deskewed``: SLAM's de-skewed points, with the
    same range filtering) are re-posed by truth (the estimate's error taken out of each sweep's
    sensor pose) and inserted by the mapper's own offline replay (its spec's ``replay``, with
    the run's recorded parameters and the live map's window of sweeps).  What differs from
    ``map.bt`` is then the estimate's doing, not the input's.

    Returns
    -------
    (OccupancyMap, dict)
        The map and the replay's counts.
    """
    from services.occupancy import OccupancyMap
    from services.registry import REGISTRY
    from services.supervisor.flight import FlightReader

    est = np.loadtxt(run_dir / "trajectory_est.tum", ndmin=2)
    gt = np.loadtxt(run_dir / "trajectory_gt.tum", ndmin=2)
    reader = FlightReader(flight_path)
    spec = REGISTRY.get("mapper")
    recorded = reader.info.profile.get("services", {}).get("mapper")
    if recorded is None or spec.params is None:
        raise EvaluationError(f"{flight_path}: no recorded mapper parameters")
    params = spec.params.model_validate(recorded.get("params", {}))
    records = _TruthPosedRecords(flight_path, est, gt)
    res = spec.load_replay()(records, params, out_dir)
    counts = {"truth_scans_inserted": res.get("scans_inserted"),
              "truth_scans_recorded": res.get("scans_recorded"),
              "truth_scans_unmatched": records.unmatched}
    return OccupancyMap.read_bt(res["map_bt"]), counts


def write_plot(path: Path, series: dict[str, np.ndarray], metrics_: dict[str, Any]) -> Path:
    """``evaluation.png``: APE over time (aligned and not) and both paths seen from above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axp) = plt.subplots(1, 2, figsize=(14, 5.2), dpi=110,
                                  gridspec_kw={"width_ratios": [1.6, 1]})
    t = series["t_s"]
    ax.plot(t, series["ape_unaligned_m"] * 100, color="tab:red", lw=1,
            label=f"unaligned (RMSE {metrics_['ate_unaligned_rmse_m'] * 100:.1f} cm)")
    if series["ape_aligned_m"] is not None:
        ax.plot(t, series["ape_aligned_m"] * 100, color="tab:blue", lw=1,
                label=f"SE(3)-aligned (RMSE {metrics_['ate_rmse_m'] * 100:.1f} cm)")
    ax.set_xlabel("time since first estimate [s]")
    ax.set_ylabel("position error [cm]")
    rpe = metrics_.get("rpe_trans_pct")
    ax.set_title("APE of the estimate against truth" +
                 (f"; RPE {rpe:.2f} % per metre" if rpe is not None else ""))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=9)
    gt, est = series["gt_xyz"], series["est_xyz"]
    axp.plot(gt[:, 0], gt[:, 1], color="black", lw=1.6, label="truth")
    axp.plot(est[:, 0], est[:, 1], color="tab:orange", lw=1.0, ls="--", label="estimate")
    axp.plot(*gt[0, :2], "o", color="black")
    axp.set_aspect("equal")
    axp.set_xlabel("x east [m]")
    axp.set_ylabel("y north [m]")
    axp.set_title("paths from above")
    axp.legend(loc="upper right", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def evaluate_run(run_dir: Path, with_map: bool = True) -> dict[str, Any]:
    """Evaluate a run directory; writes ``evaluation.json``/``.png``, updates ``summary.json``.

    Parameters
    ----------
    run_dir
        A run with ``trajectory_est.tum`` and ``trajectory_gt.tum`` (and, for the map,
        ``flight.mcap`` and ``map.bt``).
    with_map
        Also compute ``map_agreement`` (rebuilds the truth map: about as long as the mapper
        took live, without the waiting).

    Raises
    ------
    EvaluationError
        The trajectories are missing or do not overlap.
    """
    run_dir = Path(run_dir)
    m = trajectory_metrics(run_dir / "trajectory_est.tum", run_dir / "trajectory_gt.tum")
    series = m.pop("_series")
    summary_path = run_dir / "summary.json"
    summary: dict[str, Any] = {}
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except ValueError as exc:
            log.warning("%s unreadable (%s): writing a new one", summary_path, exc)
    if "slam_lost_s" in summary:
        m["slam_lost_s"] = summary["slam_lost_s"]
    flight, bt = run_dir / "flight.mcap", run_dir / "map.bt"
    m["map_agreement"] = None
    if with_map and flight.is_file() and bt.is_file():
        from services.occupancy import OccupancyMap

        est_map = OccupancyMap.read_bt(bt)
        with tempfile.TemporaryDirectory() as tmp:
            tmap, counts = truth_map(flight, run_dir, Path(tmp))
        m.update(counts)
        agreement = map_agreement(tmap.occupied_centers(), est_map.occupied_centers(),
                                  est_map.resolution)
        m["map_agreement"] = None if agreement is None else round(agreement, 4)
        m["map_cells_occupied_truth"] = int(tmap.occupied_count())
        m["map_cells_occupied_estimate"] = int(est_map.occupied_count())
    elif with_map:
        m["map_agreement_note"] = "no flight.mcap or map.bt in the run"
    write_plot(run_dir / "evaluation.png", series, m)
    (run_dir / "evaluation.json").write_text(json.dumps(m, indent=2))
    summary.update({k: m[k] for k in ("ate_rmse_m", "ate_max_m", "ate_unaligned_rmse_m",
                                      "rpe_trans_pct", "map_agreement") if k in m})
    summary.setdefault("slam_lost_s", m.get("slam_lost_s", 0.0))
    summary_path.write_text(json.dumps(summary, indent=2))
    log.info("evaluation: ATE %s m RMSE (unaligned %.3f m), RPE %s %%, map agreement %s",
             m["ate_rmse_m"], m["ate_unaligned_rmse_m"], m["rpe_trans_pct"],
             m["map_agreement"])
    return m
