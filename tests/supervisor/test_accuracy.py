"""The estimate's scores (services/supervisor/accuracy.py) on trajectories with known error.

The expected figures come from geometry, not from evo: a rigid offset vanishes under SE(3)
alignment and is the whole unaligned error; a 1 % scale error is 1 % RPE per metre.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("evo")

from services.supervisor.accuracy import (
    EvaluationError,
    evaluate_run,
    map_agreement,
    trajectory_metrics,
)


def _write_tum(path: Path, t: np.ndarray, xyz: np.ndarray, yaw: np.ndarray | None = None
               ) -> Path:
    yaw = np.zeros(len(t)) if yaw is None else yaw
    with path.open("w") as f:
        for ti, p, y in zip(t, xyz, yaw, strict=True):
            f.write(f"{ti:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} 0 0 {math.sin(y / 2):.9f} "
                    f"{math.cos(y / 2):.9f}\n")
    return path


def _loop(t: np.ndarray) -> np.ndarray:
    """A 3 m radius circle at 1.5 m, with a gentle climb: not degenerate for alignment."""
    return np.c_[3 * np.cos(0.2 * t), 3 * np.sin(0.2 * t), 1.5 + 0.1 * np.sin(0.5 * t)]


def test_rigid_offset_is_removed_by_alignment_but_not_without(tmp_path: Path) -> None:
    t_gt = np.arange(0.0, 40.0, 0.01)  # truth at 100 Hz
    t_est = np.arange(0.0, 40.0, 0.1) + 0.003  # the estimate at 10 Hz, 3 ms off the grid
    gt = _write_tum(tmp_path / "gt.tum", t_gt, _loop(t_gt))
    est = _write_tum(tmp_path / "est.tum", t_est, _loop(t_est) + [0.12, -0.05, 0.0])
    m = trajectory_metrics(est, gt)
    assert m["matched_poses"] == len(t_est)
    assert m["ate_rmse_m"] < 0.01
    # The truth at the estimate's stamp is 3 ms older: up to 0.6 m/s x 3 ms of extra error.
    assert m["ate_unaligned_rmse_m"] == pytest.approx(math.hypot(0.12, 0.05), abs=0.005)
    assert m["align_translation_m"][0] == pytest.approx(-0.12, abs=0.01)


def test_scale_drift_shows_as_rpe_percent(tmp_path: Path) -> None:
    t = np.arange(0.0, 30.0, 0.05)
    line = np.c_[0.5 * t, np.zeros_like(t), np.full_like(t, 1.5)]  # 15 m straight
    gt = _write_tum(tmp_path / "gt.tum", t, line)
    drifted = line.copy()
    drifted[:, 0] *= 1.02  # the estimate thinks it went 2 % further
    est = _write_tum(tmp_path / "est.tum", t, drifted)
    m = trajectory_metrics(est, gt)
    # A straight line leaves the roll about it free: no alignment, and the report says so.
    assert m["ate_rmse_m"] is None and "alignment not possible" in m["alignment_note"]
    assert m["rpe_trans_pct"] == pytest.approx(2.0, abs=0.15)
    assert m["ate_unaligned_max_m"] == pytest.approx(0.02 * 15, abs=0.02)


def test_no_overlap_in_time_is_an_error(tmp_path: Path) -> None:
    t = np.arange(0.0, 10.0, 0.1)
    gt = _write_tum(tmp_path / "gt.tum", t, _loop(t))
    est = _write_tum(tmp_path / "est.tum", t + 100.0, _loop(t))
    with pytest.raises(EvaluationError, match=r"overlap|truth pose"):
        trajectory_metrics(est, gt)


def test_missing_or_malformed_files_are_errors(tmp_path: Path) -> None:
    with pytest.raises(EvaluationError, match="no trajectory"):
        trajectory_metrics(tmp_path / "nope.tum", tmp_path / "nope2.tum")
    bad = tmp_path / "bad.tum"
    bad.write_text("0 1 2\nnot numbers\n")
    with pytest.raises(EvaluationError, match=r"bad\.tum"):
        trajectory_metrics(bad, bad)


def test_map_agreement_counts_cells_within_one_voxel() -> None:
    res = 0.1
    g = np.stack(np.meshgrid(np.arange(20), np.arange(20), np.arange(5), indexing="ij"),
                 -1).reshape(-1, 3)
    truth = (g + 0.5) * res
    assert map_agreement(truth, truth, res) == 1.0
    assert map_agreement(truth, truth + [res, 0, 0], res) == 1.0  # one voxel off: near
    # Three voxels off along x: truth columns 2..19 still touch a shifted cell.
    assert map_agreement(truth, truth + [3 * res, 0, 0], res) == pytest.approx(18 / 20)
    assert map_agreement(truth, truth + [0, 0, 10 * res], res) == 0.0
    half = truth[truth[:, 0] < 1.0]
    assert map_agreement(truth, half, res) == pytest.approx(11 / 20)
    assert map_agreement(np.zeros((0, 3)), truth, res) is None
    assert map_agreement(truth, np.zeros((0, 3)), res) == 0.0


def test_evaluate_run_writes_files_and_updates_the_summary(tmp_path: Path) -> None:
    t = np.arange(0.0, 30.0, 0.05)
    _write_tum(tmp_path / "trajectory_gt.tum", t, _loop(t))
    rng = np.random.default_rng(1)
    _write_tum(tmp_path / "trajectory_est.tum", t[::2],
               _loop(t[::2]) + rng.normal(0.0, 0.02, (len(t[::2]), 3)))
    (tmp_path / "summary.json").write_text(json.dumps({"coverage": 0.97, "slam_lost_s": 1.5}))
    m = evaluate_run(tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["coverage"] == 0.97 and summary["slam_lost_s"] == 1.5
    # 2 cm per axis: 3.5 cm in 3D, a little less after alignment fits some of the noise.
    assert 0.025 < summary["ate_rmse_m"] < 0.04
    assert summary["ate_rmse_m"] == m["ate_rmse_m"]
    assert "map_agreement" in summary and m["map_agreement_note"]
    assert (tmp_path / "evaluation.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "evaluation.json").read_text())["matched_poses"] == len(t[::2])


def test_truth_pose_lookup_interpolates_and_refuses_outside_the_span() -> None:
    from services.supervisor.accuracy import _truth_at

    t = np.arange(0.0, 1.0, 0.01)
    gt = np.c_[t, 2 * t, np.zeros_like(t), np.ones_like(t), np.zeros((len(t), 3)),
               np.ones_like(t)]
    T = _truth_at(gt, 0.505)
    assert T is not None and T[0, 3] == pytest.approx(1.01) and T[2, 3] == 1.0
    assert np.allclose(T[:3, :3], np.eye(3))
    assert _truth_at(gt, 5.0) is None and _truth_at(gt, -1.0) is None
