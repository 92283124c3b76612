"""Global path planner of paper §II-B-2 (Fig. 3).

The algorithm, as the paper describes it and as implemented here:

1. Plan the straight path from the robot to the goal.
2. Sweep the robot, a vertical cylinder, along it.  At the first collision, the first and last
   colliding poses of that contiguous run along the line ("the initial and final locations of
   the obstacle in the path line") and the occupied voxels the robot touches there make the
   *collision box*, expressed in a frame aligned with the segment (``u`` along it, ``v``
   horizontal across it, ``z`` up).
3. Search free poses *parallel to the box's longest horizontal side*, on each side of the box
   (left, right, and over/under within the Z limits), out to ``offside_m`` beyond the box
   edge.  The side with the most free poses wins; the middle (mean) of its free poses becomes a
   new waypoint (if the mean itself is blocked, the free pose closest to it).
4. Repeat on the new path until it is free; after ``max_iterations`` boxes, or when no side has
   a free pose (even with twice the offside distance), the goal is unreachable.

Additions the paper leaves open, with the reasons:

* Goals outside the world bounds or the altitude band, or whose robot cylinder touches an
  occupied voxel, are rejected up front with a reason (never a path into an obstacle).
* A start pose that touches an occupied voxel (map noise, a trunk seen late) would make every
  path collide at its first sample; the planner first steps to the nearest free pose within
  ``escape_radius_m``.
* A start below the altitude band (on the ground, taking off) begins with the vertical climb
  into it, unchecked: the LIDAR maps the floor under the vehicle, which every climb touches.
* A final shortcut pass drops waypoints whose neighbours see each other freely: the paper's
  single path around each box often leaves detours that are no longer needed.
* Unknown space: free by default (``unknown_is_free``).  Exploration goals sit on the frontier,
  so a conservative planner would reject most of them; trunks are seen by the LIDAR metres
  before the robot gets close, the local planner deforms the path on every map update and the
  global planner replans when a new obstacle blocks the path.  With ``unknown_is_free=False``
  a pose whose voxel is unknown counts as blocked (needs ``state_fn``).
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from services.global_planner.params import Params
from services.navigation.core.collision import OccupiedIndex

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
StateFn = Callable[[FloatArray], npt.NDArray[np.int8]]


@dataclass
class PlanResult:
    """Outcome of one planning request.

    ``path`` is ``(M, 3)`` float64 waypoints (m, ENU) starting at the robot, ending at the goal,
    when ``ok``; otherwise empty and ``reason`` says why.  ``boxes`` are the collision boxes
    met, each ``(8, 3)`` corners (for visualisation), ``elapsed_s`` the CPU time spent.
    """

    ok: bool
    path: FloatArray
    reason: str = ""
    iterations: int = 0
    boxes: list[FloatArray] = field(default_factory=list)
    elapsed_s: float = 0.0


class GlobalPlanner:
    """Straight-line + collision-box planner.

    Parameters
    ----------
    params : Params
        Robot size, altitude band, offside distance, iteration limit.
    bounds_lo, bounds_hi : (2,) array_like
        x, y corners (m, ENU) of the world area goals and waypoints must stay in (before
        ``params.bounds_margin_m``).
    """

    def __init__(self, params: Params, bounds_lo: npt.ArrayLike, bounds_hi: npt.ArrayLike) -> None:
        self.p = params
        self.lo = np.asarray(bounds_lo, dtype=np.float64).reshape(2)
        self.hi = np.asarray(bounds_hi, dtype=np.float64).reshape(2)

    # ------------------------------------------------------------------ helpers

    def in_bounds(
        self, points: npt.ArrayLike, margin_m: float | None = None
    ) -> npt.NDArray[np.bool_]:
        """Which points (N, 3) lie in the world box (plus margin) and the altitude band."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        m = self.p.bounds_margin_m if margin_m is None else margin_m
        eps = 1e-9
        return (
            np.all(pts[:, :2] >= self.lo - m - eps, axis=1)
            & np.all(pts[:, :2] <= self.hi + m + eps, axis=1)
            & (pts[:, 2] >= self.p.z_min_m - eps)
            & (pts[:, 2] <= self.p.z_max_m + eps)
        )

    def _blocked(
        self, index: OccupiedIndex, pts: FloatArray, state_fn: StateFn | None
    ) -> npt.NDArray[np.bool_]:
        hit = index.cylinder_hits(pts, self.p.robot_radius_m, self.p.robot_height_m)
        if not self.p.unknown_is_free and state_fn is not None and len(pts):
            hit |= np.asarray(state_fn(pts)) == 0
        return hit

    def _segment(
        self, index: OccupiedIndex, a: FloatArray, b: FloatArray, state_fn: StateFn | None
    ) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        step = min(index.resolution_m / 2.0, self.p.robot_radius_m / 4.0)
        pts, s = index.segment_samples(a, b, step)
        return pts, s, self._blocked(index, pts, state_fn)

    def segment_free(
        self, index: OccupiedIndex, a: npt.ArrayLike, b: npt.ArrayLike,
        state_fn: StateFn | None = None,
    ) -> bool:
        """Whether the robot cylinder swept from ``a`` to ``b`` (m, ENU) is free."""
        _, _, hits = self._segment(
            index, np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), state_fn
        )
        return not bool(hits.any())

    def path_free(
        self, index: OccupiedIndex, path: npt.ArrayLike, state_fn: StateFn | None = None
    ) -> bool:
        """Whether the whole polyline ``(N, 3)`` is free for the robot cylinder."""
        w = np.asarray(path, dtype=np.float64).reshape(-1, 3)
        return all(self.segment_free(index, a, b, state_fn) for a, b in itertools.pairwise(w))

    def check_goal(
        self, index: OccupiedIndex, goal: npt.ArrayLike, state_fn: StateFn | None = None
    ) -> str:
        """Reason the goal (3,) is unacceptable, or ``""`` when it is fine."""
        g = np.asarray(goal, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(g)):
            return f"goal {g.tolist()} is not finite"
        if not self.in_bounds(g[None])[0]:
            return (
                f"goal ({g[0]:.2f}, {g[1]:.2f}, {g[2]:.2f}) is outside the world bounds "
                f"x [{self.lo[0]:.1f}, {self.hi[0]:.1f}], y [{self.lo[1]:.1f}, {self.hi[1]:.1f}]"
                f" (margin {self.p.bounds_margin_m:.1f} m), z [{self.p.z_min_m:.1f}, "
                f"{self.p.z_max_m:.1f}]"
            )
        if index.any_in_cylinder(g, self.p.robot_radius_m, self.p.robot_height_m):
            return (
                f"goal ({g[0]:.2f}, {g[1]:.2f}, {g[2]:.2f}) is inside an obstacle: the robot "
                f"cylinder (r={self.p.robot_radius_m} m) there touches occupied voxels"
            )
        return ""

    # ------------------------------------------------------------------ planning

    def plan(
        self, index: OccupiedIndex, start: npt.ArrayLike, goal: npt.ArrayLike,
        state_fn: StateFn | None = None,
    ) -> PlanResult:
        """Plan a free path from ``start`` to ``goal``.

        Parameters
        ----------
        index : OccupiedIndex
            Occupied voxels of the current map.
        start, goal : (3,) array_like
            Robot position and goal (m, ENU).
        state_fn : callable, optional
            ``(N, 3) -> (N,) int8`` voxel states (-1 free, 0 unknown, 1 occupied); only used
            with ``unknown_is_free=False``.

        Returns
        -------
        PlanResult
            ``path`` ``(M, 3)`` from start to goal, or ``ok=False`` with a reason.
        """
        t0 = time.perf_counter()
        res = self._plan(index, start, goal, state_fn)
        res.elapsed_s = time.perf_counter() - t0
        return res

    def _plan(
        self, index: OccupiedIndex, start: npt.ArrayLike, goal: npt.ArrayLike,
        state_fn: StateFn | None,
    ) -> PlanResult:
        s = np.asarray(start, dtype=np.float64).reshape(3)
        g = np.asarray(goal, dtype=np.float64).reshape(3)
        empty = np.zeros((0, 3))
        if not np.all(np.isfinite(s)):
            return PlanResult(False, empty, f"start {s.tolist()} is not finite")
        reason = self.check_goal(index, g, state_fn)
        if reason:
            return PlanResult(False, empty, reason)
        path = [s]
        first = s.copy()
        first[2] = float(np.clip(first[2], self.p.z_min_m, self.p.z_max_m))
        if self._blocked(index, first[None], None)[0]:
            esc = self._escape(index, first)
            if esc is None:
                return PlanResult(
                    False, empty,
                    f"start ({s[0]:.2f}, {s[1]:.2f}, {s[2]:.2f}) is blocked and no free pose "
                    f"lies within {self.p.escape_radius_m} m",
                )
            path.append(esc)
        elif np.linalg.norm(first - s) > 1e-6:
            path.append(first)
        path.append(g)
        boxes: list[FloatArray] = []
        for it in range(self.p.max_iterations):
            i = self._first_colliding(index, path, state_fn)
            if i is None:
                out = np.array(path)
                if self.p.shortcut:
                    out = self._shortcut(index, out, state_fn)
                return PlanResult(True, out, "", it, boxes)
            a, b = path[i], path[i + 1]
            wp, box = self._around(index, a, b, state_fn)
            if box is not None:
                boxes.append(box)
            if wp is None:
                return PlanResult(
                    False, empty,
                    f"no free side around the obstacle between ({a[0]:.2f}, {a[1]:.2f}) and "
                    f"({b[0]:.2f}, {b[1]:.2f}) within {2 * self.p.offside_m:.1f} m offside",
                    it + 1, boxes,
                )
            path.insert(i + 1, wp)
        return PlanResult(
            False, empty,
            f"no free path after {self.p.max_iterations} collision boxes", self.p.max_iterations,
            boxes,
        )

    def _first_colliding(
        self, index: OccupiedIndex, path: list[FloatArray], state_fn: StateFn | None
    ) -> int | None:
        # A blocked start's first segment (start -> escape pose) necessarily collides: the
        # escape pose was checked free when it was found, so that segment is skipped.  So is
        # the climb from below the altitude band (a vehicle on the ground or taking off): it
        # starts on the mapped floor, and it is the take-off's vertical, not a path to plan.
        for i in range(0, len(path) - 1):
            if not self.segment_free(index, path[i], path[i + 1], state_fn):
                if i == 0 and len(path) > 2 and (
                        self._start_blocked(index, path[0])
                        or path[0][2] < self.p.z_min_m - 1e-9):
                    continue
                return i
        return None

    def _start_blocked(self, index: OccupiedIndex, p: FloatArray) -> bool:
        q = p.copy()
        q[2] = float(np.clip(q[2], self.p.z_min_m, self.p.z_max_m))
        return bool(self._blocked(index, q[None], None)[0])

    def _escape(self, index: OccupiedIndex, p: FloatArray) -> FloatArray | None:
        step = self.p.search_step_m
        for rad in np.arange(step, self.p.escape_radius_m + 1e-9, step):
            n = max(8, int(2 * np.pi * rad / step))
            ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
            ring = np.stack(
                [p[0] + rad * np.cos(ang), p[1] + rad * np.sin(ang), np.full(n, p[2])], axis=1
            )
            ok = ~self._blocked(index, ring, None) & self.in_bounds(ring)
            if ok.any():
                return ring[np.flatnonzero(ok)[0]]
        return None

    def _around(
        self, index: OccupiedIndex, a: FloatArray, b: FloatArray, state_fn: StateFn | None
    ) -> tuple[FloatArray | None, FloatArray | None]:
        """One collision box on segment a-b and the waypoint that goes around it."""
        p = self.p
        pts, _s, hits = self._segment(index, a, b, state_fn)
        k0 = int(np.flatnonzero(hits)[0])
        k1 = k0
        while k1 + 1 < len(hits) and hits[k1 + 1]:
            k1 += 1
        d = b - a
        length = float(np.linalg.norm(d))
        u = d / length if length > 1e-9 else np.array([1.0, 0.0, 0.0])
        uh = np.array([u[0], u[1], 0.0])
        if np.linalg.norm(uh) < 1e-6:
            uh = np.array([1.0, 0.0, 0.0])
        uh /= np.linalg.norm(uh)
        v = np.array([-uh[1], uh[0], 0.0])
        z = np.array([0.0, 0.0, 1.0])
        # Voxels the robot touches along the colliding run make the box.
        cells = [
            index.cells_in_cylinder(q, p.robot_radius_m, p.robot_height_m) for q in pts[k0 : k1 + 1]
        ]
        occ = np.concatenate([c for c in cells if len(c)] or [np.zeros((0, 3))])
        mid = pts[(k0 + k1) // 2]
        if len(occ):
            rel = occ - mid
            cu, cv, cz = rel @ uh, rel @ v, rel[:, 2]
            half = index.resolution_m / 2.0
            u0, u1 = float(cu.min()) - half, float(cu.max()) + half
            v0, v1 = float(cv.min()) - half, float(cv.max()) + half
            z0, z1 = float(cz.min()) - half, float(cz.max()) + half
        else:  # unknown-space collision: the colliding run itself is the box
            su = (pts[k0 : k1 + 1] - mid) @ uh
            u0, u1 = float(su.min()) - p.robot_radius_m, float(su.max()) + p.robot_radius_m
            v0, v1 = -p.robot_radius_m, p.robot_radius_m
            z0, z1 = -p.robot_height_m / 2.0, p.robot_height_m / 2.0
        box = _box_corners(mid, uh, v, z, (u0, u1), (v0, v1), (z0, z1))
        for offside in (p.offside_m, 2.0 * p.offside_m):
            wp = self._free_side(index, mid, uh, v, (u0, u1), (v0, v1), (z0, z1), offside, state_fn)
            if wp is not None:
                return wp, box
        return None, box

    def _free_side(
        self, index: OccupiedIndex, mid: FloatArray, uh: FloatArray, v: FloatArray,
        ur: tuple[float, float], vr: tuple[float, float], zr: tuple[float, float],
        offside: float, state_fn: StateFn | None,
    ) -> FloatArray | None:
        """Free-space search on each side of the box; the middle of the best side's free poses."""
        p = self.p
        step = p.search_step_m
        r = p.robot_radius_m
        zaxis = np.array([0.0, 0.0, 1.0])
        # Poses line up parallel to the box's longest horizontal side (u for a trunk crossed
        # lengthwise, v for a wall across the path); the offsets grow away from the box edge.
        long_is_u = (ur[1] - ur[0]) >= (vr[1] - vr[0])
        along = np.arange(ur[0], ur[1] + 1e-9, step) if long_is_u else np.array([0.0])
        if len(along) == 0:
            along = np.array([(ur[0] + ur[1]) / 2.0])
        offs = np.arange(0.0, offside + 1e-9, step)
        sides: list[FloatArray] = []
        for sign in (+1.0, -1.0):
            edge = vr[1] if sign > 0 else -vr[0]
            o = edge + r + offs
            uu, oo = np.meshgrid(along, o, indexing="ij")
            sides.append(mid + uu.reshape(-1, 1) * uh + sign * oo.reshape(-1, 1) * v)
        for sign in (+1.0, -1.0):
            edge = zr[1] if sign > 0 else -zr[0]
            o = edge + p.robot_height_m / 2.0 + offs
            uu, oo = np.meshgrid(along, o, indexing="ij")
            sides.append(mid + uu.reshape(-1, 1) * uh + sign * oo.reshape(-1, 1) * zaxis)
        best: FloatArray | None = None
        best_n = 0
        for cand in sides:
            cand = cand[self.in_bounds(cand)]
            if not len(cand):
                continue
            free = cand[~self._blocked(index, cand, state_fn)]
            if len(free) > best_n:
                best_n, best = len(free), free
        if best is None:
            return None
        centre = best.mean(axis=0)
        if not self._blocked(index, centre[None], state_fn)[0]:
            return centre
        return best[int(np.argmin(np.linalg.norm(best - centre, axis=1)))]

    def _shortcut(
        self, index: OccupiedIndex, path: FloatArray, state_fn: StateFn | None
    ) -> FloatArray:
        out = [path[0]]
        i = 0
        while i < len(path) - 1:
            j = len(path) - 1
            while j > i + 1 and not self.segment_free(index, path[i], path[j], state_fn):
                j -= 1
            out.append(path[j])
            i = j
        return np.array(out)


def _box_corners(
    mid: FloatArray, uh: FloatArray, v: FloatArray, z: FloatArray,
    ur: tuple[float, float], vr: tuple[float, float], zr: tuple[float, float],
) -> FloatArray:
    return np.array(
        [mid + a * uh + b * v + c * z for a in ur for b in vr for c in zr], dtype=np.float64
    )
