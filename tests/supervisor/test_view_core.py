"""The view's pure conversion: messages to entities, the map drawn tile by tile from deltas."""

from __future__ import annotations

import numpy as np
import pytest

from common.messages import (
    Event,
    ExploreStatus,
    Goal,
    MapSnapshot,
    MapUpdate,
    OnboardState,
    Pose,
    Scan,
    Transform,
    Unreachable,
)
from common.messages import Path as PathMsg
from services.supervisor.core.view import (
    Boxes,
    Frame,
    Lines,
    LogLine,
    MapTiles,
    Points,
    Scalar,
    Text,
    ViewModel,
    ViewParams,
    height_colors,
    tile_path,
)

RES = 0.1


def _centers(ijk: list[tuple[int, int, int]]) -> np.ndarray:
    return ((np.asarray(ijk, np.float64) + 0.5) * RES).astype(np.float32)


def _update(seq: int, occ: list[tuple[int, int, int]], free: list[tuple[int, int, int]] = (),
            full: bool = False, stamp: float | None = None) -> MapUpdate:
    cells = list(occ) + list(free)
    return MapUpdate(stamp=float(seq) if stamp is None else stamp, resolution_m=RES,
                     centers=_centers(cells).reshape(-1, 3),
                     states=np.asarray([1] * len(occ) + [-1] * len(free), np.int8),
                     seq=seq, full=full)


def _by_path(ents: list) -> dict[str, object]:
    return {e.path: e for e in ents}


def test_height_colors_run_from_the_low_to_the_high_end_and_clamp() -> None:
    c = height_colors(np.array([-1.0, 0.0, 3.0, 6.0, 9.0]), 0.0, 6.0)
    assert c.dtype == np.uint8 and c.shape == (5, 4)
    assert (c[:, 3] == 255).all()
    assert np.array_equal(c[0], c[1]) and np.array_equal(c[3], c[4])  # clamped
    assert tuple(c[1, :3]) == (68, 1, 84) and tuple(c[3, :3]) == (253, 231, 37)
    assert not np.array_equal(c[1], c[2])


def test_a_delta_sends_its_new_cells_at_once_and_its_tiles_later() -> None:
    m = ViewModel(ViewParams(tile_m=2.0, refresh_s=3.0))
    # A first (full) dump with cells in three tiles, (0,0), (1,0) and (-1,-1): drawn at once.
    first = m.ingest("map/update", _update(1, [(1, 1, 5), (2, 1, 5), (25, 3, 10), (-3, -4, 2)],
                                           full=True))
    assert sorted(e.path for e in first) == sorted(
        tile_path(t) for t in [(0, 0), (1, 0), (-1, -1)])
    # A delta at t=2: one new cell in tile (0,0), one already there, free space elsewhere
    # (not drawn).  Only the new cell goes out now, in the added layer.
    ents = m.ingest("map/update", _update(2, [(3, 3, 7), (1, 1, 5)],
                                          free=[(i, 50, 5) for i in range(40)]))
    assert [e.path for e in ents] == ["world/map/added"]
    (added,) = ents
    assert isinstance(added, Boxes) and added.half_size_m == pytest.approx(RES / 2)
    assert np.allclose(added.centers, _centers([(3, 3, 7)]))
    assert np.array_equal(added.colors, height_colors(added.centers[:, 2], 0.0, 6.0))
    # Any message moves the clock: before refresh_s the tile waits, then it is redrawn whole.
    pose = Pose(stamp=4.9, position=(0.0, 0.0, 1.0), orientation=(0.0, 0.0, 0.0, 1.0))
    assert not [e for e in m.ingest("pose/truth", pose) if isinstance(e, Boxes)]
    pose.stamp = 5.0
    tiles = [e for e in m.ingest("pose/truth", pose) if isinstance(e, Boxes)]
    assert [e.path for e in tiles] == [tile_path((0, 0))]
    want = {tuple(np.round(c, 4)) for c in _centers([(1, 1, 5), (2, 1, 5), (3, 3, 7)])}
    assert {tuple(np.round(c, 4)) for c in tiles[0].centers} == want
    # Cells turning free send nothing new; their tiles are redrawn when due, an emptied one
    # empty (the shell clears it).
    assert m.ingest("map/update", _update(3, [], free=[(25, 3, 10), (1, 1, 5)],
                                          stamp=6.0)) == []
    ents = _by_path(m.ingest("map/update", _update(4, [], stamp=9.0)))
    assert set(ents) == {tile_path((1, 0)), tile_path((0, 0))}
    assert len(ents[tile_path((1, 0))].centers) == 0
    assert len(ents[tile_path((0, 0))].centers) == 2
    assert m.map.occupied == 3 and m.counters.map_updates == 4
    assert m.counters.cells_added == 1 and not m.needs_snapshot
    # Stopping draws what still waits.
    m.ingest("map/update", _update(5, [(9, 9, 9)], stamp=10.0))
    assert [e.path for e in m.flush()] == [tile_path((0, 0))]
    assert m.flush() == []


def test_an_update_that_changes_nothing_drawn_sends_nothing() -> None:
    m = ViewModel()
    m.ingest("map/update", _update(1, [(1, 1, 5)], full=True))
    assert m.ingest("map/update", _update(2, [(1, 1, 5)], free=[(9, 9, 9)])) == []


def test_a_full_dump_replaces_the_map_and_clears_tiles_gone() -> None:
    m = ViewModel()
    m.ingest("map/update", _update(1, [(1, 1, 5), (40, 40, 5)], full=True))
    ents = _by_path(m.ingest("map/update", _update(1, [(1, 1, 6)], full=True)))
    assert set(ents) == {tile_path((0, 0)), tile_path((2, 2))}
    assert len(ents[tile_path((2, 2))].centers) == 0
    assert m.map.occupied == 1


def test_a_seq_gap_asks_for_a_snapshot_which_replaces_the_map() -> None:
    m = ViewModel()
    m.ingest("map/update", _update(5, [(1, 1, 5)]))  # joined mid-flight: no full dump seen
    assert m.needs_snapshot
    snap = MapSnapshot(stamp=5.5, resolution_m=RES, occupied=_centers([(1, 1, 5), (30, 1, 5)]),
                       seq=6)
    ents = _by_path(m.ingest("map", snap))
    assert not m.needs_snapshot and m.counters.resyncs == 1
    assert len(ents[tile_path((1, 0))].centers) == 1
    assert m.ingest("map/update", _update(6, [(2, 2, 2)])) == []  # already in the snapshot
    (added,) = m.ingest("map/update", _update(7, [(2, 2, 2)]))  # the next delta applies
    assert added.path == "world/map/added"
    assert not m.needs_snapshot
    m.ingest("map/update", _update(9, [(3, 3, 3)]))  # 8 missed
    assert m.needs_snapshot


def test_map_tiles_survive_float32_centres_and_negative_coordinates() -> None:
    t = MapTiles(tile_m=1.0)
    ijk = [(-1, -1, -1), (-10, 5, 0), (9, -10, 30), (1000, -1000, 7)]
    changed, added = t.apply(_centers(ijk), np.ones(len(ijk), np.int8), RES)
    assert t.occupied == 4 and len(changed) == 4
    assert np.allclose(np.sort(added, axis=0), np.sort(_centers(ijk), axis=0), atol=1e-5)
    got = np.concatenate([t.boxes(k).centers for k in t.tiles])
    assert np.allclose(np.sort(got, axis=0), np.sort(_centers(ijk), axis=0), atol=1e-5)


def _pose(stamp: float, x: float, topic_source: str = "truth") -> Pose:
    return Pose(stamp=stamp, position=(x, 0.0, 1.5), orientation=(0.0, 0.0, 0.0, 1.0),
                velocity_mps=(1.0, 0.0, 0.0), source=topic_source)


def test_the_vehicle_and_its_trail_are_rate_limited_on_the_session_clock() -> None:
    m = ViewModel(ViewParams(pose_topic="pose/truth", pose_hz=10.0, trail_hz=1.0))
    frames, trails = [], []
    for i in range(200):  # 2 s of 100 Hz poses, 1 cm apart
        for e in m.ingest("pose/truth", _pose(i * 0.01, i * 0.01)):
            (frames if isinstance(e, Frame) else trails if isinstance(e, Lines) else []).append(e)
    assert 19 <= len(frames) <= 21 and 2 <= len(trails) <= 3
    assert frames[-1].path == "world/vehicle" and frames[-1].quaternion == (0, 0, 0, 1)
    # The trail gains a point per 5 cm moved, not per pose (last drawn at 1 s: 1 m).
    assert 18 <= len(trails[-1].strips[0]) <= 22
    # Another pose source is a marker, not the vehicle.
    other = m.ingest("pose/mocap", _pose(5.0, 3.0, "mocap"))
    assert [e.path for e in other] == ["world/pose/mocap"]


def test_the_trail_stays_bounded_and_keeps_its_newest_points() -> None:
    m = ViewModel(ViewParams(trail_max_points=100, trail_step_m=0.01, trail_hz=1e6))
    last = None
    for i in range(1000):
        for e in m.ingest("pose/truth", _pose(i * 0.01, i * 0.02)):
            if isinstance(e, Lines):
                last = e
    pts = last.strips[0]
    assert len(pts) <= 100
    assert pts[-1][0] == pytest.approx(999 * 0.02, abs=1e-4)
    assert np.all(np.diff(pts[:, 0]) > 0)


def test_a_scan_is_drawn_in_the_world_frame_thinned_without_no_returns() -> None:
    m = ViewModel(ViewParams(scan_max_points=100, scan_hz=2.0))
    pts = np.zeros((1000, 3), np.float32)
    pts[:, 0] = 2.0  # 2 m ahead
    pts[::10, 0] = 30.0  # no returns at max range
    q = (0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4))  # yaw 90 deg: ahead is +y
    s = Scan(stamp=1.0, points=pts, times_s=np.zeros(1000, np.float32),
             sensor_pose=Transform(position=(1.0, 2.0, 1.5), orientation=q),
             sensor_model="t", max_range_m=30.0)
    (e,) = m.ingest("scan", s)
    assert isinstance(e, Points) and e.path == "world/scan"
    assert 0 < len(e.positions) <= 100
    assert np.allclose(e.positions, [1.0, 4.0, 1.5], atol=1e-5)
    assert m.ingest("scan", s.model_copy(update={"stamp": 1.1})) == []  # 2 Hz
    no_pose = s.model_copy(update={"stamp": 5.0, "sensor_pose": None})
    assert m.ingest("scan", no_pose) == []


def test_paths_goals_status_and_log() -> None:
    m = ViewModel()
    (g,) = m.ingest("path/global", PathMsg(stamp=1.0, waypoints=np.zeros((4, 3))))
    (lo,) = m.ingest("path/local", PathMsg(stamp=1.0, waypoints=np.ones((3, 3)),
                                           source="local"))
    assert g.path == "world/path/global" and lo.path == "world/path/local"
    assert len(g.strips[0]) == 4 and g.color != lo.color
    ents = _by_path(m.ingest("explore/goal", Goal(stamp=2.0, goal_id=1, position=(1, 2, 1.5))))
    assert ents["world/goal"].labels == ("goal 1 (explore)",)
    ents = _by_path(m.ingest("explore/goal", Goal(stamp=3.0, goal_id=2, position=(4, 2, 1.5))))
    assert np.allclose(ents["world/goals/past"].positions, [[1, 2, 1.5]])
    ents = _by_path(m.ingest("explore/unreachable",
                             Unreachable(stamp=3.5, goal_id=2, position=(4, 2, 1.5),
                                         reason="blocked")))
    assert "world/goals/unreachable" in ents and ents["log"].level == "WARN"
    ents = m.ingest("explore/status", ExploreStatus(stamp=4.0, coverage=0.42, candidates=7))
    scal = {e.path: e.value for e in ents if isinstance(e, Scalar)}
    assert scal == {"plots/coverage_pct": 42.0, "plots/candidates": 7.0}
    ents = _by_path(m.ingest("onboard/state", OnboardState(
        stamp=4.0, state="FLIGHT", previous="HOVER", armed=True, mode="OFFBOARD",
        waypoint_index=2, waypoints_left=3)))
    assert isinstance(ents["log"], LogLine) and "HOVER -> FLIGHT" in ents["log"].text
    status = ents["status"]
    assert isinstance(status, Text)
    for want in ("FLIGHT", "42.0 %", "7 candidates", "goal 2", "waypoint 2"):
        assert want in status.markdown
    # An unchanged state is not logged again.
    again = m.ingest("onboard/state", OnboardState(stamp=4.1, state="FLIGHT"))
    assert not any(isinstance(e, LogLine) for e in again)
    (ev,) = m.ingest("event/collision", Event(stamp=5.0, kind="collision", detail="tree 3"))
    assert ev.level == "WARN" and "tree 3" in ev.text


def test_a_stamp_on_another_clock_does_not_move_the_time_line() -> None:
    from common.messages import MissionCmd

    m = ViewModel(ViewParams(refresh_s=3.0))
    m.ingest("pose/truth", _pose(1.0, 0.0))
    m.ingest("map/update", _update(1, [(1, 1, 1)], full=True, stamp=1.0))
    m.ingest("map/update", _update(2, [(2, 2, 2)], stamp=1.5))
    # The supervisor's wall-clock command in a sim run: logged, but no tile comes due.
    ents = m.ingest("mission/cmd", MissionCmd(stamp=1.8e9, command="takeoff"))
    assert [type(e) for e in ents] == [LogLine] and "takeoff" in ents[0].text
    assert [e.path for e in m.ingest("pose/truth", _pose(4.5, 0.0)) if isinstance(e, Boxes)] \
        == [tile_path((0, 0))]
