"""Helpers of the mapper tests (``from mapper_support import make_scans``): synthetic scans
and exact map comparison."""

from __future__ import annotations

import math

import numpy as np

from common.geometry import quat_to_matrix
from common.messages import Scan, Transform
from services.mapper.mapper import Mapper
from services.mapper.params import Params
from services.occupancy import OccupancyMap
from services.occupancy import synthetic as syn


def make_scans(n: int, n_az: int = 240, seed: int = 5) -> list[Scan]:
    """Scans of a synthetic forest along a short path, points in the sensor frame."""
    forest = syn.make_forest(seed, size_m=60.0, density_per_m2=0.1)
    dirs = syn.vlp16_dirs(n_az)
    out = []
    for k in range(n):
        pos = np.array([0.4 * k, 0.15 * k, 1.8])
        yaw = 0.3 * k
        q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        world = syn.scan_points(forest, pos, dirs, 100.0)
        R = quat_to_matrix(q)
        sensor = (world - pos) @ R
        out.append(Scan(stamp=float(k), points=sensor.astype(np.float32),
                        times_s=np.zeros(len(sensor), np.float32),
                        sensor_pose=Transform(position=tuple(pos), orientation=q),
                        sensor_model="vlp16", max_range_m=100.0, seq=k))
    return out


def reference_map(scans: list[Scan], params: Params) -> Mapper:
    """A mapper without persistence that got exactly ``scans``, in order."""
    ref = Mapper(params)
    for s in scans:
        assert ref.handle_scan(s)
    return ref


def same_cells(a: OccupancyMap, b: OccupancyMap) -> None:
    """Assert both maps hold the same cells with bit-identical log-odds."""
    ka, va = a.to_arrays()
    kb, vb = b.to_arrays()
    oa, ob = np.lexsort(ka.T), np.lexsort(kb.T)
    assert np.array_equal(ka[oa], kb[ob])
    assert np.array_equal(va[oa], vb[ob])  # exact log-odds, not just classes
