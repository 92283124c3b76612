"""Synthetic voxel geometry shared by the navigation tests (trunks, walls as voxel centres)."""

from __future__ import annotations

import numpy as np

RES = 0.1


def snap(v: float, res: float = RES) -> float:
    """Centre of the voxel containing coordinate ``v`` (centres at (k + 0.5) res)."""
    return (np.floor(v / res) + 0.5) * res


def trunk_voxels(
    cx: float, cy: float, radius_m: float, z0: float = 0.0, z1: float = 4.0,
    res: float = RES, shell_m: float = 0.15,
) -> np.ndarray:
    """Occupied voxel centres of a trunk's surface shell (what a LIDAR marks), ``(K, 3)``."""
    k = np.arange(np.floor((cx - radius_m) / res) - 1, np.ceil((cx + radius_m) / res) + 1)
    j = np.arange(np.floor((cy - radius_m) / res) - 1, np.ceil((cy + radius_m) / res) + 1)
    zz = np.arange(np.floor(z0 / res), np.ceil(z1 / res))
    X, Y, Z = np.meshgrid((k + 0.5) * res, (j + 0.5) * res, (zz + 0.5) * res, indexing="ij")
    p = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    d = np.hypot(p[:, 0] - cx, p[:, 1] - cy)
    return p[(d <= radius_m) & (d > radius_m - shell_m)]
