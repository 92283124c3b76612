"""Closed-loop exploration in one process (no Zenoh): the harness ``bench/explore.py`` runs.

Scene + simulated LIDAR (world core), occupancy map (mapper core), the three navigation cores
(explorer, global planner, local planner) and a point-mass vehicle that tracks the local
waypoints with speed and acceleration limits.  Everything runs on a simulated clock at the
LIDAR rate, so results depend only on the seed, never on the machine's load (planning times
are measured, but they do not feed back into the simulation).  The cores read the harness's
own map directly (no replica, no bus): what is measured is the exploration, not the transport.

Coverage is measured against ground truth, as the supervisor does after a real mission
(:mod:`services.supervisor.core.coverage`): the *observable* cells are the voxels (map grid) of
the exploration box inside the altitude band whose centre is not inside solid geometry
(``scene.contains``); coverage is the fraction of them the map knows (free or occupied).
Collisions are counted as events: a rising edge of "the vehicle body cylinder overlaps solid
geometry" (body centre, rim and top/bottom points tested with ``scene.contains``).

Not a service and not a test: it lives with the benchmarks (the leading underscore keeps it out
of ``flexhil bench``'s list); the navigation tests import it from here.  Its names say what
it is (:func:`run_exploration`, :class:`ExplorationResult`, :class:`PointMassParams`) so that
they do not shadow the supervisor's real mission (``services.supervisor.mission``) or the
simulated vehicle's parameters (``services.world.vehicle_params``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from common.geometry import quat_from_yaw
from services.explorer.core.explorer import Explorer
from services.explorer.params import Params as ExplorerParams
from services.global_planner.core.planner import GlobalPlanner
from services.global_planner.params import Params as PlannerParams
from services.local_planner.core.reactive import LocalPlanner
from services.local_planner.params import Params as LocalParams
from services.navigation.core.collision import OccupiedIndex
from services.supervisor.core.coverage import coverage_fraction, observable_cells

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass
class PointMassParams:
    """Point-mass vehicle of the closed loop (m/s, m/s^2) and its body for collision counting
    (a vertical cylinder, m); ``accept_radius_m`` is when a waypoint counts as passed."""

    speed_mps: float = 1.0
    accel_mps2: float = 1.0
    body_radius_m: float = 0.3
    body_height_m: float = 0.25
    accept_radius_m: float = 0.3


@dataclass
class ExplorationConfig:
    """Everything a closed-loop exploration needs besides the scene.

    ``dt_s`` is the simulation step and LIDAR period (VLP-16 at 10 Hz); ``map_period_s`` the
    map-update period (the mapper publishes at most 5 Hz); ``insert_max_range_m`` the range up
    to which rays are inserted into the map; ``max_time_s`` ends a mission that never finishes;
    ``stop_coverage`` (optional) ends it early once reached.  ``azimuth_step_deg`` coarsens the
    VLP-16's 0.2 deg azimuth pattern (same 16 rings, same rate) to trade fidelity for speed.
    """

    explorer: ExplorerParams = field(default_factory=ExplorerParams)
    planner: PlannerParams = field(default_factory=PlannerParams)
    local: LocalParams = field(default_factory=LocalParams)
    vehicle: PointMassParams = field(default_factory=PointMassParams)
    resolution_m: float = 0.1
    dt_s: float = 0.1
    map_period_s: float = 0.2
    decide_period_s: float = 0.2
    coverage_period_s: float = 1.0
    insert_max_range_m: float = 10.0
    lidar: dict[str, Any] = field(default_factory=lambda: {"model": "vlp16"})
    azimuth_step_deg: float | None = None
    max_time_s: float = 900.0
    stop_coverage: float | None = None
    coverage_target: float = 0.95
    flight_altitude_m: float | None = None
    max_replans_per_tick: int = 8


@dataclass
class ExplorationResult:
    """Outcome of one closed-loop exploration.

    ``trajectory`` (T, 4): t (s), x, y, z (m ENU) every step; ``coverage`` (C, 2): t, fraction;
    ``global_paths`` / ``local_paths``: (t, goal_id, (M, 3) waypoints) whenever they changed
    (local paths only when deformed); ``plan_ms``: explorer + global planner time of every
    decision iteration that planned; ``goals``: (t, goal_id, kind, position).
    """

    seed: int
    strategy: str
    coverage_final: float
    time_to_target_s: float | None
    path_m: float
    collisions: int
    done: bool
    home_reached: bool
    sim_time_s: float
    wall_time_s: float
    trajectory: FloatArray
    coverage: FloatArray
    plan_ms: list[float]
    global_paths: list[tuple[float, int, FloatArray]] = field(default_factory=list)
    local_paths: list[tuple[float, int, FloatArray]] = field(default_factory=list)
    goals: list[tuple[float, int, str, FloatArray]] = field(default_factory=list)
    unreachable: list[tuple[float, int, str]] = field(default_factory=list)
    observable_cells: int = 0


@dataclass
class Tick:
    """What ``on_tick`` sees after every step (read-only view; arrays are not copies)."""

    t_s: float
    position: FloatArray
    velocity: FloatArray
    coverage: float
    goal: FloatArray | None
    global_path: FloatArray
    local_path: FloatArray
    occ_map: Any


class PointMass:
    """Point-mass vehicle with speed and acceleration limits, tracking a waypoint list."""

    def __init__(self, params: PointMassParams, position: npt.ArrayLike) -> None:
        self.p = params
        self.pos = np.asarray(position, dtype=np.float64).reshape(3).copy()
        self.vel = np.zeros(3)
        self.wps: FloatArray = np.zeros((0, 3))
        self.idx = 0

    def set_waypoints(self, wps: FloatArray) -> None:
        self.wps = np.asarray(wps, dtype=np.float64).reshape(-1, 3)
        self.idx = 0

    def step(self, dt: float) -> None:
        p = self.p
        target = None
        while self.idx < len(self.wps):
            w = self.wps[self.idx]
            last = self.idx == len(self.wps) - 1
            if not last and np.linalg.norm(w - self.pos) < p.accept_radius_m:
                self.idx += 1
                continue
            target = w
            break
        if target is None:
            v_des = np.zeros(3)
        else:
            d = target - self.pos
            dist = float(np.linalg.norm(d))
            # Brake for the last waypoint only; pass intermediate ones at speed.
            remaining = dist + float(
                np.sum(np.linalg.norm(np.diff(self.wps[self.idx :], axis=0), axis=1))
            )
            speed = min(p.speed_mps, math.sqrt(2.0 * p.accel_mps2 * max(remaining, 0.0)))
            v_des = d / dist * speed if dist > 1e-6 else np.zeros(3)
        dv = v_des - self.vel
        n = float(np.linalg.norm(dv))
        if n > p.accel_mps2 * dt:
            dv *= p.accel_mps2 * dt / n
        self.vel = self.vel + dv
        sp = float(np.linalg.norm(self.vel))
        if sp > p.speed_mps:
            self.vel *= p.speed_mps / sp
        self.pos = self.pos + self.vel * dt


class BodyChecker:
    """Ground-truth overlap of the vehicle body (a vertical cylinder) with the scene's solids.

    Vertical cylinders (trunks, pillars), spheres (crowns, bushes) and axis-aligned boxes are
    tested analytically (cylinder-cylinder, cylinder-sphere, cylinder-box, exact); meshes and
    the ground fall back to ``scene.contains`` on sample points of the body.
    """

    def __init__(self, scene: Any, radius_m: float, height_m: float) -> None:
        self.scene = scene
        self.r = radius_m
        self.h = height_m
        obs = list(getattr(scene, "obstacles", []))
        cyl = [o for o in obs if o.shape == "cylinder"]
        sph = [o for o in obs if o.shape == "sphere"]
        box = [o for o in obs if o.shape == "box"]
        self.other = any(o.shape not in ("cylinder", "sphere", "box") for o in obs)
        self.cyl = np.array([[*o.position[:2], o.radius_m, o.z_min, o.z_max] for o in cyl])
        self.sph = np.array([[*o.position, o.radius_m] for o in sph])
        self.box = np.array([[*o.position, *o.size_m] for o in box])
        self._pts = body_points(np.zeros(3), radius_m, height_m)

    def hits(self, position: FloatArray) -> bool:
        """Whether the body centred at ``position`` (3,) m overlaps solid geometry."""
        x, y, z = (float(v) for v in position)
        z0, z1 = z - self.h / 2.0, z + self.h / 2.0
        if len(self.cyl):
            c = self.cyl
            d = np.hypot(c[:, 0] - x, c[:, 1] - y)
            if np.any((d < c[:, 2] + self.r) & (c[:, 3] < z1) & (c[:, 4] > z0)):
                return True
        if len(self.sph):
            c = self.sph
            dh = np.maximum(np.hypot(c[:, 0] - x, c[:, 1] - y) - self.r, 0.0)
            dz = np.maximum(np.maximum(z0 - c[:, 2], c[:, 2] - z1), 0.0)
            if np.any(dh**2 + dz**2 < c[:, 3] ** 2):
                return True
        if len(self.box):
            b = self.box
            # closest point of each box's xy rectangle to the axis, then the vertical overlap
            qx = np.clip(x, b[:, 0] - b[:, 3] / 2, b[:, 0] + b[:, 3] / 2)
            qy = np.clip(y, b[:, 1] - b[:, 4] / 2, b[:, 1] + b[:, 4] / 2)
            vert = (b[:, 2] - b[:, 5] / 2 < z1) & (b[:, 2] + b[:, 5] / 2 > z0)
            if np.any((np.hypot(qx - x, qy - y) < self.r) & vert):
                return True
        gz = float(np.asarray(self.scene.ground_height(x, y)))
        if z0 < gz:
            return True
        if self.other:
            return bool(self.scene.contains(self._pts + np.asarray(position)).any())
        return False


def body_points(position: FloatArray, radius_m: float, height_m: float, n: int = 12) -> FloatArray:
    """Sample points of the vehicle body cylinder (centre, rim at 3 heights), ``(3n + 3, 3)``."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius_m * np.cos(a), radius_m * np.sin(a), np.zeros(n)], axis=1)
    out = [position + np.array([0.0, 0.0, dz]) for dz in (-height_m / 2, 0.0, height_m / 2)]
    rims = [ring + position + np.array([0.0, 0.0, dz]) for dz in (-height_m / 2, 0.0, height_m / 2)]
    return np.vstack([np.array(out), *rims])


def index_from_map(
    occ_map: Any, resolution_m: float, z_lo: float, z_hi: float,
    previous: OccupiedIndex | None = None,
) -> OccupiedIndex:
    """An :class:`OccupiedIndex` of the map's occupied voxels with ``z_lo <= z <= z_hi``
    (the planners never look outside the altitude band plus the robot's height).

    ``previous`` is returned as is when the occupied voxels did not change (saves the
    KD-tree build on most map updates once the surroundings are mapped)."""
    c = np.asarray(occ_map.occupied_centers(), dtype=np.float64).reshape(-1, 3)
    c = c[(c[:, 2] >= z_lo) & (c[:, 2] <= z_hi)]
    if previous is not None and previous.centers.shape == c.shape and np.array_equal(
        previous.centers, c
    ):
        return previous
    return OccupiedIndex(c, resolution_m)


def box_observable_cells(scene: Any, explorer: Explorer, resolution_m: float) -> FloatArray:
    """Observable cells ``(N, 3)`` (m, ENU) of ``explorer``'s box and altitude band in
    ``scene``: the ground truth coverage is measured on (a few seconds: reuse them)."""
    ep = explorer.params
    return observable_cells((*explorer.box_lo, ep.z_min_m), (*explorer.box_hi, ep.z_max_m),
                            resolution_m, scene.contains)


def run_exploration(
    scene: Any, config: ExplorationConfig | None = None, seed: int = 0,
    on_tick: Callable[[Tick], None] | None = None, map_factory: Callable[[], Any] | None = None,
    observable: FloatArray | None = None,
) -> ExplorationResult:
    """Fly one exploration mission in ``scene`` and measure it.

    Parameters
    ----------
    scene : services.scene.Scene
        The ground truth (mesh for the LIDAR, ``contains`` for coverage and collisions).
    config : ExplorationConfig, optional
        Parameters of every block; ``config.explorer.strategy`` picks the strategy.
    seed : int
        Seed of the LIDAR noise generator (the scene carries its own).
    on_tick : callable, optional
        Called with a :class:`Tick` after every simulation step.
    map_factory : callable, optional
        Builds the occupancy map (default: ``services.occupancy.OccupancyMap``).
    observable : (N, 3) array, optional
        Precomputed :func:`box_observable_cells` of this scene and box (they cost a few
        seconds; reuse them across strategies of one scene).

    Returns
    -------
    ExplorationResult
    """
    from services.world.core.lidar import Lidar, RayCaster, make_sensor

    cfg = config or ExplorationConfig()
    ep = cfg.explorer
    wall0 = time.perf_counter()
    if map_factory is None:
        from services.occupancy import OccupancyMap

        occ = OccupancyMap(resolution=cfg.resolution_m)
    else:
        occ = map_factory()
    model = make_sensor(cfg.lidar)
    if cfg.azimuth_step_deg is not None and model.name == "vlp16":
        from services.world.core.lidar import vlp16_pattern

        dirs, rings = vlp16_pattern(cfg.azimuth_step_deg)
        model = replace(model, dirs=dirs, rings=rings, fire_s=None,
                        info={**model.info, "azimuth_step_deg": cfg.azimuth_step_deg})
    lidar = Lidar(model, RayCaster(scene), np.random.default_rng(seed))

    alt = cfg.flight_altitude_m
    if alt is None:
        alt = (ep.z_min_m + ep.z_max_m) / 2.0
    start = np.array([scene.start[0], scene.start[1], alt], dtype=np.float64)
    explorer = Explorer(ep, start, voxel_m=cfg.resolution_m)
    pp = cfg.planner
    planner_params = pp.model_copy(update={"z_min_m": min(pp.z_min_m, ep.z_min_m),
                                           "z_max_m": max(pp.z_max_m, ep.z_max_m)})
    planner = GlobalPlanner(planner_params, explorer.box_lo, explorer.box_hi)
    local = LocalPlanner(cfg.local)
    veh = PointMass(cfg.vehicle, start)
    body = BodyChecker(scene, cfg.vehicle.body_radius_m, cfg.vehicle.body_height_m)
    if observable is None:
        observable = box_observable_cells(scene, explorer, cfg.resolution_m)
    obs = observable
    z_lo = min(ep.z_min_m, planner_params.z_min_m) - max(
        planner_params.robot_height_m, cfg.local.lookahead_height_m
    )
    z_hi = max(ep.z_max_m, planner_params.z_max_m) + max(
        planner_params.robot_height_m, cfg.local.lookahead_height_m
    )
    state_fn = occ.state
    # Compile the map's query kernels now, not inside the first timed planning iteration.
    state_fn(np.zeros((1, 3)))
    index = OccupiedIndex(np.zeros((0, 3)), cfg.resolution_m)
    level = quat_from_yaw(0.0)  # the point mass never rolls, pitches or turns

    res = ExplorationResult(
        seed=seed, strategy=ep.strategy, coverage_final=0.0, time_to_target_s=None, path_m=0.0,
        collisions=0, done=False, home_reached=False, sim_time_s=0.0, wall_time_s=0.0,
        trajectory=np.zeros((0, 4)), coverage=np.zeros((0, 2)), plan_ms=[],
        observable_cells=len(obs),
    )
    traj: list[tuple[float, float, float, float]] = []
    cov_rows: list[tuple[float, float]] = []
    gpath: FloatArray = np.zeros((0, 3))
    lpath: FloatArray = np.zeros((0, 3))
    goal: FloatArray | None = None
    goal_id = -1
    kind = "explore"
    in_collision = False
    cov = 0.0
    t = 0.0
    next_map = next_decide = next_cov = 0.0
    steps = round(cfg.max_time_s / cfg.dt_s)
    for _ in range(steps + 1):
        # --- sense and map (the LIDAR rotates at 10 Hz: one scan per step)
        pts, _rings = lidar.scan(veh.pos, level)
        occ.insert_scan(pts.astype(np.float64) + veh.pos, veh.pos.copy(), cfg.insert_max_range_m)
        map_tick = t >= next_map - 1e-9
        if map_tick:
            next_map += cfg.map_period_s
            index = index_from_map(occ, cfg.resolution_m, z_lo, z_hi, index)
        # --- decide and plan
        if t >= next_decide - 1e-9:
            next_decide += cfg.decide_period_s
            t0 = time.perf_counter()
            planned = False
            dec = explorer.step(veh.pos, t, state_fn, index)
            replans = 0
            need_plan = dec.new_goal
            if not need_plan and goal is not None and len(gpath) and map_tick:
                rem = local.remaining(veh.pos)
                if len(rem) > 1 and not planner.path_free(index, rem):
                    need_plan = True
            while need_plan and dec.goal is not None and replans < cfg.max_replans_per_tick:
                replans += 1
                planned = True
                if dec.new_goal:
                    res.goals.append((t, dec.goal_id, dec.kind, dec.goal.copy()))
                goal, goal_id, kind = dec.goal, dec.goal_id, dec.kind
                plan = planner.plan(index, veh.pos, goal, state_fn)
                if plan.ok:
                    gpath = plan.path
                    local.set_path(gpath, goal_id)
                    res.global_paths.append((t, goal_id, gpath.copy()))
                    need_plan = False
                else:
                    res.unreachable.append((t, goal_id, plan.reason))
                    if dec.done:
                        # Home is unreachable from here: hover; the mission ends.
                        gpath = np.zeros((0, 3))
                        local.clear()
                        break
                    dec = explorer.unreachable(goal_id, t, index)
                    need_plan = dec.new_goal
            if planned:
                res.plan_ms.append((time.perf_counter() - t0) * 1e3)
        if map_tick:
            lr = local.update(veh.pos, index)
            lpath = lr.waypoints
            veh.set_waypoints(lpath)
            if lr.deformed:
                res.local_paths.append((t, goal_id, lpath.copy()))
        # --- coverage
        if t >= next_cov - 1e-9:
            next_cov += cfg.coverage_period_s
            cov = coverage_fraction(state_fn(obs))
            cov_rows.append((t, cov))
            if res.time_to_target_s is None and cov >= cfg.coverage_target:
                res.time_to_target_s = t
        # --- ground-truth collisions
        hit = body.hits(veh.pos)
        if hit and not in_collision:
            res.collisions += 1
            log.warning("collision at t=%.1f s, position %s", t, np.round(veh.pos, 2).tolist())
        in_collision = hit
        traj.append((t, *veh.pos))
        if on_tick is not None:
            on_tick(Tick(t, veh.pos, veh.vel, cov, goal, gpath, lpath, occ))
        # --- end of mission
        if explorer.done and kind == "home" and goal is not None:
            res.done = True
            if np.linalg.norm(veh.pos - goal) < ep.goal_tolerance_m and np.linalg.norm(
                veh.vel
            ) < 0.2:
                res.home_reached = True
                break
            if not len(gpath):
                break
        if cfg.stop_coverage is not None and cov >= cfg.stop_coverage:
            break
        # --- move
        veh.step(cfg.dt_s)
        t += cfg.dt_s
    tr = np.array(traj, dtype=np.float64).reshape(-1, 4)
    res.trajectory = tr
    res.coverage = np.array(cov_rows, dtype=np.float64).reshape(-1, 2)
    cov = coverage_fraction(state_fn(obs))
    res.coverage_final = cov
    steps_m = np.linalg.norm(np.diff(tr[:, 1:], axis=0), axis=1) if len(tr) > 1 else np.zeros(0)
    res.path_m = float(np.sum(steps_m))
    res.sim_time_s = t
    res.wall_time_s = time.perf_counter() - wall0
    return res
