"""A dropped ``map/update`` is repaired from a ``map`` snapshot by all three navigation services.

The explorer, the global planner and the local planner run their real service bodies
(``services/<name>/service.py: run``) in this process, each on its own Zenoh session, clients
of a router on loopback.  The test plays the mapper's shell around a real
:class:`services.mapper.mapper.Mapper`: it inserts synthetic LIDAR scans, publishes the
updates the mapper produces on ``map/update`` -- except one, dropped on purpose -- and answers
``get`` on ``map`` with the mapper's snapshot, as ``services/mapper/service.py`` does.  Then
every service's replica must equal the mapper's map.  The same run with the repair switched off
must leave holes in every replica: without that control the first case would prove nothing.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from common.bus import Bus, Router
from common.config import ZenohConfig
from common.geometry import quat_from_yaw
from common.messages import MapSnapshot, Scan, Transform
from common.runtime import run_service
from services.explorer import service as explorer_service
from services.global_planner import service as global_service
from services.local_planner import service as local_service
from services.mapper.mapper import Mapper
from services.mapper.params import Params as MapperParams
from services.navigation.shell import MapFollowingNode
from services.occupancy import synthetic as syn

pytestmark = [pytest.mark.integration, pytest.mark.slow]

RES = 0.1
#: Repair period of every service in this test (s): short, so that the test is.
PERIOD_S = 0.5
SERVICES = {
    "explorer": (explorer_service, "ExplorerNode"),
    "global_planner": (global_service, "PlannerNode"),
    "local_planner": (local_service, "LocalNode"),
}


def _scans(n: int) -> list[Scan]:
    """Scans of a synthetic forest along a line: each one sees ground the previous did not."""
    forest = syn.make_forest(11, size_m=40.0, density_per_m2=0.08)
    dirs = syn.vlp16_dirs(90)
    level = quat_from_yaw(0.0)  # sensor frame = world frame: points are world minus origin
    out = []
    for k in range(n):
        pos = np.array([2.0 * k, 0.5 * k, 1.5])
        pts = syn.scan_points(forest, pos, dirs, 100.0) - pos
        out.append(Scan(stamp=float(k), points=pts.astype(np.float32),
                        times_s=np.zeros(len(pts), np.float32),
                        sensor_pose=Transform(position=tuple(pos), orientation=tuple(level)),
                        sensor_model="vlp16", max_range_m=100.0, seq=k))
    return out


def _profile(tmp_path: Path, endpoint: str) -> Path:
    prof = {
        "name": "map-repair-test",
        "pose_source": "truth",
        "clock": "wall",
        "zenoh": {"mode": "client", "connect": [endpoint]},
        "services": {
            "explorer": {"params": {"map_resync_period_s": PERIOD_S}},
            "global_planner": {"params": {}},
            "local_planner": {"params": {}},
        },
    }
    p = tmp_path / "map-repair-test.yaml"
    p.write_text(yaml.safe_dump(prof))
    return p


def _wait(pred: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def _differences(node: MapFollowingNode, mapper: Mapper) -> str:
    """'' when the node's replica equals the mapper's map, else what differs."""
    with mapper.lock:
        keys, _ = mapper.map.to_arrays()
        known = mapper.map.known_count()
        centres = (keys.astype(np.float64) - 32768 + 0.5) * RES
        truth = np.asarray(mapper.map.state(centres))
    rep = node.replica
    if rep.track_states:
        got = rep.state(centres)
        bad = int(np.count_nonzero(got != truth))
        assert rep.map is not None
        if bad or rep.map.known_count() != known:
            return (f"{bad} of {len(centres)} cells differ, {rep.map.known_count()} known "
                    f"instead of {known}")
        return ""
    # Occupied voxels only (the local planner): compare them as grid keys.
    want = {tuple(k) for k in np.floor(centres[truth == 1] / RES).astype(np.int64)}
    have = {tuple(k) for k in np.floor(rep.index().centers / RES).astype(np.int64)}
    if want != have:
        return f"{len(want - have)} occupied cells missing, {len(have - want)} extra"
    return ""


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, MapFollowingNode]]:
    """The node each service body builds, kept for inspection (and with a short period)."""
    nodes: dict[str, MapFollowingNode] = {}
    for name, (module, cls_name) in SERVICES.items():
        base = getattr(module, cls_name)

        def make(base: type = base, name: str = name) -> type:
            class Captured(base):  # type: ignore[misc, valid-type]
                def __init__(self, *a: Any, **kw: Any) -> None:
                    super().__init__(*a, **kw)
                    self.resync_period_s = PERIOD_S
                    nodes[name] = self

            return Captured

        monkeypatch.setattr(module, cls_name, make())
    yield nodes


@pytest.mark.parametrize("repair", [True, False], ids=["repair", "control-without-repair"])
def test_services_repair_a_dropped_update_from_a_snapshot(
    tmp_path: Path, zenoh_endpoint: str, captured: dict[str, MapFollowingNode],
    monkeypatch: pytest.MonkeyPatch, repair: bool,
) -> None:
    if not repair:
        monkeypatch.setattr(MapFollowingNode, "repair_due", lambda self, now_s: False)
    mapper = Mapper(MapperParams(persist=False, reserve_mb=0.0, max_range_m=10.0))
    scans = _scans(5)
    # Scan 0 is in the map before the services start: they get it from their start-up
    # snapshot (the full dump, seq 1, is never published).
    assert mapper.handle_scan(scans[0])
    (first,) = mapper.updates(0.0)
    assert first.full and first.seq == 1

    def on_get(parameters: str) -> MapSnapshot:
        # As services/mapper/service.py answers a get on `map`.
        include_free = False if "free=0" in parameters else None
        return mapper.snapshot_message(time.time(), include_free)

    profile = _profile(tmp_path, zenoh_endpoint)
    stop = threading.Event()
    errors: list[BaseException] = []
    threads: list[threading.Thread] = []
    cfg = ZenohConfig(mode="client", connect=[zenoh_endpoint])
    with Router([zenoh_endpoint]), Bus(cfg, service="mapper") as bus:
        bus.queryable("map", on_get)
        pub = bus.publisher("map/update")
        for name, (module, _) in SERVICES.items():
            def body(name: str = name, module: Any = module) -> None:
                try:
                    run_service(name, module.run, profile=str(profile), stop=stop)
                except BaseException as exc:  # surfaced by the assertions below
                    errors.append(exc)

            th = threading.Thread(target=body, name=f"svc-{name}", daemon=True)
            th.start()
            threads.append(th)
        try:
            assert _wait(lambda: len(captured) == len(SERVICES)
                         and all(n.feed.last_seq == 1 for n in captured.values()), 60.0), (
                {k: (n.feed, n.replica.version) for k, n in captured.items()}, errors)
            published = []
            for k, scan in enumerate(scans[1:], start=1):
                assert mapper.handle_scan(scan)
                for msg in mapper.updates(float(k)):
                    if msg.seq == 3:
                        continue  # the update lost on the way
                    pub.put(msg)
                    published.append(msg.seq)
                if k == 1:
                    # Everyone has seq 2 before seq 3 goes missing: the gap is the only loss.
                    assert _wait(lambda: all(n.feed.last_seq == 2 for n in captured.values()),
                                 20.0), {k: n.feed for k, n in captured.items()}
            assert published == [2, 4, 5]
            last = mapper.seq
            assert _wait(lambda: all(n.feed.last_seq == last for n in captured.values()), 20.0)
            if repair:
                assert _wait(lambda: not any(_differences(n, mapper)
                                             for n in captured.values()), 30.0), {
                    k: (_differences(n, mapper), n.feed) for k, n in captured.items()}
                for name, node in captured.items():
                    assert node.feed.gaps >= 1 and not node.feed.behind, (name, node.feed)
            else:
                time.sleep(4 * PERIOD_S)  # time enough for a repair, had one been allowed
                for name, node in captured.items():
                    assert node.feed.behind, (name, node.feed)
                    assert _differences(node, mapper), f"{name}: the dropped update left no hole"
        finally:
            stop.set()
            for th in threads:
                th.join(timeout=15)
    assert not errors, errors
    assert not any(th.is_alive() for th in threads)
