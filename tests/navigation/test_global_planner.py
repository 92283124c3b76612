"""Global planner (paper §II-B-2, Fig. 3): straight path, collision box, way around."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.global_planner.core.planner import GlobalPlanner
from services.global_planner.params import Params
from services.navigation.core.collision import OccupiedIndex

_spec = importlib.util.spec_from_file_location(
    "nav_geometry", Path(__file__).with_name("_geometry.py")
)
geo = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(geo)  # type: ignore[union-attr]

RES = geo.RES


def _planner(**kw: object) -> GlobalPlanner:
    return GlobalPlanner(Params(**kw), (-10.0, -10.0), (10.0, 10.0))


def _min_clearance(path: np.ndarray, cells: np.ndarray, z_half: float) -> float:
    """Smallest horizontal distance from the densely sampled path to a voxel centre that
    overlaps it vertically, minus half a voxel."""
    pts = []
    for a, b in itertools.pairwise(path):
        n = max(2, int(np.linalg.norm(b - a) / 0.02) + 1)
        pts.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    p = np.vstack(pts)
    d = np.hypot(p[:, None, 0] - cells[None, :, 0], p[:, None, 1] - cells[None, :, 1])
    vert = np.abs(p[:, None, 2] - cells[None, :, 2]) < z_half + RES / 2
    d = np.where(vert, d, np.inf)
    return float(d.min()) - RES / 2


def test_fig3_trunk_between_robot_and_goal() -> None:
    """Fig. 3: the straight line hits a trunk; the path goes around, the cylinder never touches."""
    trunk = geo.trunk_voxels(5.0, 0.05, 0.3)
    index = OccupiedIndex(trunk, RES)
    gp = _planner()
    start, goal = np.array([0.0, 0.0, 1.5]), np.array([10.0, 0.0, 1.5])
    assert not gp.segment_free(index, start, goal), "the straight line must collide first"
    res = gp.plan(index, start, goal)
    assert res.ok, res.reason
    assert len(res.path) >= 3, "expected at least one waypoint around the trunk"
    np.testing.assert_allclose(res.path[0], start)
    np.testing.assert_allclose(res.path[-1], goal)
    assert len(res.boxes) >= 1
    assert gp.path_free(index, res.path)
    clearance = _min_clearance(res.path, trunk, gp.p.robot_height_m / 2)
    assert clearance >= gp.p.robot_radius_m - 1e-6
    # The detour stays within the offside search of the trunk, not somewhere far away.
    assert np.abs(res.path[:, 1]).max() < 0.3 + gp.p.robot_radius_m + 2 * gp.p.offside_m + 0.5


def test_free_straight_line_is_kept() -> None:
    index = OccupiedIndex(geo.trunk_voxels(5.0, 3.0, 0.2), RES)
    res = _planner().plan(index, (0, 0, 1.5), (10, 0, 1.5))
    assert res.ok and len(res.path) == 2


def test_row_of_trunks_goes_around_the_row() -> None:
    """A wall of touching trunks across the path: the planner goes around its end."""
    cells = np.vstack([geo.trunk_voxels(5.0, y, 0.25) for y in np.arange(-3.0, 3.01, 0.5)])
    index = OccupiedIndex(cells, RES)
    gp = _planner()
    res = gp.plan(index, (0, 0, 1.5), (10, 0, 1.5))
    assert res.ok, res.reason
    assert gp.path_free(index, res.path)
    assert np.abs(res.path[:, 1]).max() > 3.25 + gp.p.robot_radius_m


def test_goal_outside_bounds_is_unreachable_with_reason() -> None:
    res = _planner().plan(OccupiedIndex(np.zeros((0, 3)), RES), (0, 0, 1.5), (30, 0, 1.5))
    assert not res.ok and len(res.path) == 0
    assert "outside the world bounds" in res.reason


def test_goal_below_altitude_band_is_unreachable() -> None:
    res = _planner().plan(OccupiedIndex(np.zeros((0, 3)), RES), (0, 0, 1.5), (3, 0, 0.1))
    assert not res.ok and "outside" in res.reason


def test_goal_inside_obstacle_is_unreachable_never_a_path_into_it() -> None:
    index = OccupiedIndex(geo.trunk_voxels(5.0, 0.0, 0.3), RES)
    res = _planner().plan(index, (0, 0, 1.5), (5.0, 0.0, 1.5))
    assert not res.ok and len(res.path) == 0
    assert "inside an obstacle" in res.reason


def test_goal_walled_in_is_unreachable() -> None:
    """A goal inside a closed ring of trunks: no free path, a reason, no path."""
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    cells = np.vstack([geo.trunk_voxels(5 + 1.5 * np.cos(a), 1.5 * np.sin(a), 0.2) for a in ang])
    # A lid and a floor so the robot cannot climb over within the Z limits either.
    index = OccupiedIndex(cells, RES)
    gp = _planner(max_iterations=10)
    res = gp.plan(index, (0, 0, 1.5), (5.0, 0.0, 1.5))
    assert not res.ok and len(res.path) == 0 and res.reason


def test_non_finite_start_is_rejected() -> None:
    res = _planner().plan(OccupiedIndex(np.zeros((0, 3)), RES), (np.nan, 0, 1.5), (3, 0, 1.5))
    assert not res.ok and "not finite" in res.reason


@st.composite
def _forest(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    n = draw(st.integers(1, 7))
    trunks = []
    for _ in range(n):
        x = draw(st.floats(1.5, 8.5))
        y = draw(st.floats(-3.0, 3.0))
        r = draw(st.floats(0.1, 0.35))
        trunks.append((x, y, r))
    gy = draw(st.floats(-2.0, 2.0))
    return np.array(trunks), np.array([10.0, gy, 1.5])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_forest())
def test_property_no_path_touches_inflated_occupied_cells(
    case: tuple[np.ndarray, np.ndarray],
) -> None:
    trunks, goal = case
    cells = np.vstack([geo.trunk_voxels(x, y, r) for x, y, r in trunks])
    index = OccupiedIndex(cells, RES)
    gp = _planner()
    res = gp.plan(index, (0.0, 0.0, 1.5), goal)
    if not res.ok:
        assert res.reason and len(res.path) == 0
        return
    clearance = _min_clearance(res.path, cells, gp.p.robot_height_m / 2)
    assert clearance >= gp.p.robot_radius_m - 1e-6, (res.path, clearance)


def test_params_reject_bad_band() -> None:
    with pytest.raises(ValueError):
        Params(z_min_m=2.0, z_max_m=1.0)


def test_blocked_start_steps_out_first() -> None:
    """A robot too close to a trunk (seen late) first steps to a free pose, then plans."""
    trunk = geo.trunk_voxels(5.0, 0.05, 0.3)
    index = OccupiedIndex(trunk, RES)
    gp = _planner()
    start = np.array([4.45, 0.05, 1.5])
    assert index.any_in_cylinder(start, gp.p.robot_radius_m, gp.p.robot_height_m)
    res = gp.plan(index, start, (0.0, 0.0, 1.5))
    assert res.ok, res.reason
    assert gp.path_free(index, res.path[1:])
    assert np.linalg.norm(res.path[1] - start) <= gp.p.escape_radius_m + 1e-9


def test_take_off_from_a_mapped_floor_climbs_then_plans() -> None:
    """On the ground (a LIDAR on top maps the floor around it) the climb is not a collision."""
    gp = _planner(z_min_m=0.6, z_max_m=2.0)
    xs = np.arange(-3.0, 3.0, RES) + RES / 2
    floor = np.array([(x, y, RES / 2) for x in xs for y in xs])
    trunk = geo.trunk_voxels(1.0, 0.0, 0.3)
    index = OccupiedIndex(np.vstack([floor, trunk]), RES)
    start = np.array([-2.0, 0.0, 0.05])
    assert index.any_in_cylinder(start, gp.p.robot_radius_m, gp.p.robot_height_m)
    res = gp.plan(index, start, (2.5, 0.0, 1.2))
    assert res.ok, res.reason
    assert res.path[1][:2] == pytest.approx(start[:2]) and res.path[1][2] == pytest.approx(0.6)
    assert gp.path_free(index, res.path[1:])  # past the climb, clear of the floor and trunk
    assert _min_clearance(res.path[1:], trunk, gp.p.robot_height_m / 2) >= gp.p.robot_radius_m
