"""The shared map-following base without a bus: real mapper updates, one lost, a snapshot repair.

Every navigation node (explorer, global planner, local planner) is a
:class:`services.navigation.shell.MapFollowingNode`; these tests drive its handlers by hand
with the updates and snapshots of a real :class:`services.mapper.mapper.Mapper` (the bus
version is ``test_map_repair.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import quat_from_yaw
from common.messages import MapSnapshot, MapUpdate, Scan, Transform
from services.explorer.params import Params as ExplorerParams
from services.explorer.service import ExplorerNode
from services.global_planner.params import Params as PlannerParams
from services.global_planner.service import PlannerNode
from services.local_planner.params import Params as LocalParams
from services.local_planner.service import LocalNode
from services.mapper.mapper import Mapper
from services.mapper.params import Params as MapperParams
from services.navigation.shell import MapFollowingNode
from services.occupancy import synthetic as syn

RES = 0.1
NODES = {
    "explorer": lambda: ExplorerNode(ExplorerParams()),
    "global_planner": lambda: PlannerNode(PlannerParams()),
    "local_planner": lambda: LocalNode(LocalParams()),
}


@pytest.fixture(scope="module")
def scans() -> list[Scan]:
    forest = syn.make_forest(3, size_m=30.0, density_per_m2=0.1)
    dirs = syn.vlp16_dirs(60)
    level = tuple(quat_from_yaw(0.0))
    out = []
    for k in range(4):
        pos = np.array([1.5 * k, 0.0, 1.5])
        pts = syn.scan_points(forest, pos, dirs, 100.0) - pos
        out.append(Scan(stamp=float(k), points=pts.astype(np.float32),
                        times_s=np.zeros(len(pts), np.float32),
                        sensor_pose=Transform(position=tuple(pos), orientation=level),
                        sensor_model="vlp16", max_range_m=100.0, seq=k))
    return out


def _mapper() -> Mapper:
    return Mapper(MapperParams(persist=False, reserve_mb=0.0, max_range_m=8.0))


def _equal(node: MapFollowingNode, mapper: Mapper) -> bool:
    keys, _ = mapper.map.to_arrays()
    centres = (keys.astype(np.float64) - 32768 + 0.5) * RES
    truth = np.asarray(mapper.map.state(centres))
    if node.replica.track_states:
        return bool(np.array_equal(node.replica.state(centres), truth))
    want = {tuple(k) for k in np.floor(centres[truth == 1] / RES).astype(np.int64)}
    have = {tuple(k) for k in np.floor(node.replica.index().centers / RES).astype(np.int64)}
    return want == have


def _snapshot(mapper: Mapper, node: MapFollowingNode) -> MapSnapshot:
    # What the mapper answers to this node's request (occupied only without states).
    return mapper.snapshot_message(0.0, include_free=None if node.replica.track_states else False)


@pytest.mark.parametrize("name", list(NODES))
def test_a_lost_update_is_detected_and_a_snapshot_repairs_it(name: str, scans) -> None:
    node, mapper = NODES[name](), _mapper()
    updates: list[MapUpdate] = []
    for k, s in enumerate(scans[:3]):
        assert mapper.handle_scan(s)
        updates += mapper.updates(float(k))
    assert [u.seq for u in updates] == [1, 2, 3] and updates[0].full
    node.on_map(updates[0])
    node.on_map(updates[2])  # seq 2 lost
    assert node.feed.behind and node.feed.gaps == 1
    assert not _equal(node, mapper), "the lost update must leave a hole for this test to mean much"
    assert node.repair_due(0.0)
    node.begin_resync()
    snap = _snapshot(mapper, node)
    # An update sent after the snapshot arrives while it is on its way: held, then applied.
    assert mapper.handle_scan(scans[3])
    (late,) = mapper.updates(3.0)
    node.on_map(late)
    assert node.sync.resyncing and not _equal(node, mapper)
    assert node.end_resync(snap)
    assert not node.feed.behind and node.feed.last_seq == late.seq
    assert _equal(node, mapper)
    assert not node.repair_due(100.0)


@pytest.mark.parametrize("name", list(NODES))
def test_repairs_are_rate_limited(name: str, scans) -> None:
    node, mapper = NODES[name](), _mapper()
    for k, s in enumerate(scans[:3]):
        assert mapper.handle_scan(s)
        for u in mapper.updates(float(k)):
            if u.seq != 2:
                node.on_map(u)
    node.last_resync_s = 10.0
    assert not node.repair_due(10.0 + node.resync_period_s / 2)
    assert node.repair_due(10.0 + node.resync_period_s)


def test_no_full_map_is_repaired_by_the_planners_and_by_a_confirming_explorer() -> None:
    # Joined after the mapper's full dump: nothing seen before is in the replica.
    late = MapUpdate(stamp=0.0, resolution_m=RES, centers=np.zeros((0, 3), np.float32),
                     states=np.zeros(0, np.int8), seq=7)
    nodes = {name: make() for name, make in NODES.items()}
    for node in nodes.values():
        node.on_map(late)
        assert not node.feed.based and not node.feed.behind
    assert nodes["global_planner"].repair_due(0.0) and nodes["local_planner"].repair_due(0.0)
    assert not nodes["explorer"].repair_due(0.0)  # only when "no candidate" could end it


def test_snapshots_without_free_cells_only_where_free_cells_do_not_matter(scans) -> None:
    mapper = _mapper()
    assert mapper.handle_scan(scans[0])
    occ_only = mapper.snapshot_message(0.0, include_free=False)
    assert occ_only.free is None and len(occ_only.occupied)
    for name, make in NODES.items():
        node = make()
        node.begin_resync()
        loaded = node.end_resync(occ_only)
        # The explorer would take every free cell for unexplored space; the planners need the
        # obstacles (the global planner plans through unknown space by default).
        assert loaded == (name != "explorer"), name
        assert node.feed.based == loaded
