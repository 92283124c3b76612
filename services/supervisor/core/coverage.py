"""Coverage against ground truth: known cells / observable cells of the exploration box."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt


def observable_cells(
    lo: npt.ArrayLike, hi: npt.ArrayLike, resolution_m: float,
    solid: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Centres of the grid cells in the box ``[lo, hi]`` (m, ENU) that are not solid.

    Parameters
    ----------
    lo, hi
        (3,) corners of the exploration box (altitude band in z), metres.
    resolution_m
        Cell edge, metres; centres sit on the OctoMap grid (``(k + 0.5) * res``).
    solid
        ``solid(points (M,3)) -> (M,) bool`` ground-truth occupancy (e.g. ``Scene.contains``).

    Returns
    -------
    (K, 3) float64 cell centres.
    """
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    axes = [
        (np.arange(np.floor(a / resolution_m), np.ceil(b / resolution_m)) + 0.5) * resolution_m
        for a, b in zip(lo, hi)
    ]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if solid is not None and len(grid):
        grid = grid[~np.asarray(solid(grid), bool)]
    return grid


def coverage_fraction(states: npt.ArrayLike) -> float:
    """Fraction of cells whose state is known (non-zero in -1 free / 0 unknown / 1 occupied)."""
    s = np.asarray(states)
    return float(np.count_nonzero(s) / len(s)) if len(s) else 0.0
