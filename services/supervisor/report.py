"""``report.png``: the paper's Fig. 4(a) top view, a Fig. 4(b)-like 3D map, and Fig. 7's paths."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


def _band_grid(free: np.ndarray, occ: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               res: float) -> np.ndarray:
    """2D explored mask of the altitude band: a column is explored when any cell is known."""
    nx = max(1, int(np.ceil((hi[0] - lo[0]) / res)))
    ny = max(1, int(np.ceil((hi[1] - lo[1]) / res)))
    grid = np.zeros((ny, nx), bool)
    for pts in (free, occ):
        if pts is None or not len(pts):
            continue
        band = pts[(pts[:, 2] >= lo[2]) & (pts[:, 2] <= hi[2])]
        ix = ((band[:, 0] - lo[0]) / res).astype(int)
        iy = ((band[:, 1] - lo[1]) / res).astype(int)
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        grid[iy[ok], ix[ok]] = True
    return grid


def write_report(
    path: Path,
    trajectory: np.ndarray,
    global_paths: list[np.ndarray],
    local_paths: list[np.ndarray],
    occupied: np.ndarray,
    free: np.ndarray | None,
    resolution_m: float,
    box_lo: np.ndarray,
    box_hi: np.ndarray,
    tree_tops: np.ndarray | None = None,
    trunks: np.ndarray | None = None,
    summary: dict[str, Any] | None = None,
    truth: np.ndarray | None = None,
) -> Path:
    """Draw the three views into ``path`` (PNG).

    Parameters
    ----------
    trajectory
        (N, 3) flown positions, m, ENU.
    global_paths, local_paths
        Lists of (K, 3) waypoint arrays as planned (purple) and reactively deformed (blue).
    occupied, free
        (M, 3) voxel centres of the final map.
    box_lo, box_hi
        (3,) exploration box; its z range is the altitude band of the top view.
    tree_tops
        (T, 3) rows ``x, y, crown_radius`` drawn as black discs (paper Fig. 4a).
    trunks
        (R, 3) rows ``x, y, radius`` of trunks for the paths view.
    truth
        (N, 3) true positions, m, ENU, when ``trajectory`` is an estimate (SLAM): drawn with
        it, and the title gives the estimate's error.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Circle

    fig = plt.figure(figsize=(18, 6.2), dpi=110)
    title = "flexhil mission"
    if summary:
        title += (f" — coverage {summary.get('coverage', 0) * 100:.1f} %, flight "
                  f"{summary.get('flight_time_s', 0):.0f} s, path "
                  f"{summary.get('path_length_m', 0):.0f} m, collisions "
                  f"{summary.get('collisions', 0)}")
        if summary.get("ate_rmse_m") is not None:
            title += f", ATE {summary['ate_rmse_m'] * 100:.1f} cm"
    fig.suptitle(title, fontsize=13)
    traj = np.asarray(trajectory).reshape(-1, 3)
    occ = np.asarray(occupied).reshape(-1, 3)
    fr = np.asarray(free).reshape(-1, 3) if free is not None else np.zeros((0, 3))
    extent = (box_lo[0], box_hi[0], box_lo[1], box_hi[1])

    # (a) Fig. 4(a): explored (clear) vs unexplored (dark) in the altitude band, tree tops black.
    ax = fig.add_subplot(1, 3, 1)
    grid = _band_grid(fr, occ, box_lo, box_hi, resolution_m)
    ax.imshow(grid, origin="lower", extent=extent, cmap=ListedColormap(["#555555", "#e6e6e6"]),
              vmin=0, vmax=1, interpolation="nearest")
    if tree_tops is not None:
        for x, y, r in np.asarray(tree_tops).reshape(-1, 3):
            ax.add_patch(Circle((x, y), r, color="black", alpha=0.35))
    if len(traj):
        ax.plot(traj[:, 0], traj[:, 1], color="tab:green", lw=1.5, label="trajectory")
        ax.plot(*traj[0, :2], "o", color="tab:green")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_title("top view: explored (clear) / unexplored (dark), tree tops")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")

    # (b) Fig. 4(b): the 3D occupancy map, coloured by height.
    ax3 = fig.add_subplot(1, 3, 2, projection="3d")
    if len(occ):
        show = occ if len(occ) <= 60000 else occ[np.random.default_rng(0).choice(
            len(occ), 60000, replace=False)]
        ax3.scatter(show[:, 0], show[:, 1], show[:, 2], c=show[:, 2], cmap="viridis", s=1.5,
                    marker="s", linewidths=0)
    if len(traj):
        ax3.plot(traj[:, 0], traj[:, 1], traj[:, 2], color="tab:green", lw=1)
    ax3.set_title(f"3D occupancy map ({len(occ)} occupied cells at {resolution_m} m)")
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.view_init(elev=35, azim=-60)

    # (c) Fig. 7: flown (green), planned (purple), reactive (blue).
    axp = fig.add_subplot(1, 3, 3)
    if trunks is not None:
        for x, y, r in np.asarray(trunks).reshape(-1, 3):
            axp.add_patch(Circle((x, y), r, color="#8b5a2b", alpha=0.9))
    for i, g in enumerate(global_paths):
        g = np.asarray(g).reshape(-1, 3)
        axp.plot(g[:, 0], g[:, 1], color="purple", lw=1, alpha=0.6,
                 label="planned (global)" if i == 0 else None)
    for i, g in enumerate(local_paths):
        g = np.asarray(g).reshape(-1, 3)
        axp.plot(g[:, 0], g[:, 1], color="tab:blue", lw=0.8, alpha=0.5,
                 label="reactive (local)" if i == 0 else None)
    if len(traj):
        axp.plot(traj[:, 0], traj[:, 1], color="tab:green", lw=1.8,
                 label="flown (estimate)" if truth is not None else "flown")
    if truth is not None and len(truth):
        tr = np.asarray(truth).reshape(-1, 3)
        axp.plot(tr[:, 0], tr[:, 1], color="black", lw=1.0, ls="--", label="flown (truth)")
    axp.set_xlim(extent[0], extent[1])
    axp.set_ylim(extent[2], extent[3])
    axp.set_aspect("equal")
    axp.legend(loc="upper right", fontsize=8)
    axp.set_title("paths: flown (green), planned (purple), reactive (blue)")
    axp.set_xlabel("x east [m]")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def report_from_run(run_dir: Path, profile: Any, snapshot: Any, summary: dict[str, Any]
                    ) -> Path | None:
    """Build ``run_dir/report.png`` from the recorded paths, the map snapshot and the scene."""
    from services.supervisor.evaluate import exploration_box, scene_of

    run_dir = Path(run_dir)
    data = np.load(run_dir / "paths.npz")
    traj = data["trajectory"]
    gl = [data[k] for k in sorted((k for k in data.files if k.startswith("global_")),
                                  key=lambda s: int(s.split("_")[1]))]
    lc = [data[k] for k in sorted((k for k in data.files if k.startswith("local_")),
                                  key=lambda s: int(s.split("_")[1]))]
    scene = None
    try:
        scene = scene_of(profile)
    except Exception as exc:  # the report is best effort; the run files are already written
        log.warning("report without scene: %s", exc)
    start = np.asarray(scene.start if scene is not None else (traj[0] if len(traj) else
                                                              np.zeros(3)), float)
    lo, hi = exploration_box(profile, (float(start[0]), float(start[1])))
    tops = trunks = None
    if scene is not None:
        tops = scene.tree_tops()
        tr = [o for o in scene.obstacles if getattr(o, "kind", "") in ("trunk", "pillar")]
        trunks = np.array([[o.position[0], o.position[1], o.radius_m] for o in tr]) \
            if tr else None
    occ = snapshot.occupied if snapshot is not None else np.zeros((0, 3))
    free = snapshot.free if snapshot is not None else None
    if snapshot is not None and free is None and snapshot.bt:
        try:
            from services.occupancy import OccupancyMap

            free = OccupancyMap.from_bt_bytes(snapshot.bt).free_centers()
        except Exception as exc:  # best effort: the top view then shows occupied cells only
            log.warning("cannot read free cells from the snapshot: %s", exc)
    res = snapshot.resolution_m if snapshot is not None else 0.1
    truth = None
    gt_file = run_dir / "trajectory_gt.tum"
    if gt_file.is_file():
        try:
            truth = np.loadtxt(gt_file, ndmin=2)[:, 1:4]
        except ValueError as exc:  # best effort, as above
            log.warning("report without the true path: %s", exc)
    return write_report(run_dir / "report.png", traj, gl, lc, occ, free, res, lo, hi, tops,
                        trunks, summary, truth)
