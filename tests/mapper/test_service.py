"""The mapper service: validation, journal + snapshot recovery, and a real process over Zenoh."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mapper_support import make_scans, reference_map, same_cells  # type: ignore[import-not-found]

from common.bus import Bus, Router
from common.codec import encode
from common.config import ZenohConfig
from common.errors import BusTimeout
from common.messages import MapSnapshot, MapUpdate, Scan, Transform
from services.mapper.mapper import Mapper
from services.mapper.params import Params
from services.mapper.store import JOURNAL_NAME
from services.occupancy import OccupancyMap

# --------------------------------------------------------------------------- in process


def test_bad_scans_are_rejected_and_the_map_is_unchanged(caplog) -> None:
    m = Mapper(Params())
    good = make_scans(1, n_az=60)[0]
    assert m.handle_scan(good)
    before = m.map.to_arrays()
    nan_pts = good.points.copy()
    nan_pts[7] = np.nan
    bad = [
        Scan.model_construct(**{**dict(good), "points": nan_pts}),
        Scan.model_construct(**{**dict(good), "points": np.zeros((0, 3), np.float32)}),
        Scan.model_construct(**{**dict(good), "sensor_pose": Transform.model_construct(
            position=(0.0, 0.0, 1.0), orientation=(0.0, 0.0, 0.5, 0.5))}),
        Scan.model_construct(**{**dict(good), "sensor_pose": Transform.model_construct(
            position=(float("nan"), 0.0, 1.0), orientation=(0.0, 0.0, 0.0, 1.0))}),
        Scan.model_construct(**{**dict(good), "sensor_pose": Transform.model_construct(
            position=(1e6, 0.0, 1.0), orientation=(0.0, 0.0, 0.0, 1.0))}),
    ]
    with caplog.at_level("WARNING"):
        for s in bad:
            assert not m.handle_scan(s)
    assert m.rejected == {"nan_points": 1, "empty": 1, "bad_pose": 3}
    assert "1 of" in caplog.text and "no points" in caplog.text and "unit" in caplog.text
    after = m.map.to_arrays()
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
    assert m.scans_inserted == 1


def test_sensor_frame_scan_lands_in_the_world_frame() -> None:
    # one point 2 m ahead of a sensor yawed +90 deg at (1, 1, 1): world (1, 3, 1)
    q = (0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))
    s = Scan(stamp=0.0, points=np.array([[2.0, 0.0, 0.0]], np.float32),
             times_s=np.zeros(1, np.float32),
             sensor_pose=Transform(position=(1.0, 1.0, 1.0), orientation=q),
             sensor_model="test", max_range_m=50.0)
    m = Mapper(Params())
    assert m.handle_scan(s)
    assert m.map.state([[1.0, 3.0, 1.0]])[0] == 1
    assert m.map.state([[1.0, 2.0, 1.0]])[0] == -1


def test_scan_range_limit_is_the_smaller_of_sensor_and_mapper() -> None:
    # sensor range 10 m: a point at 10 m is a no-return; it must not mark anything
    s = Scan(stamp=0.0, points=np.array([[10.0, 0.0, 0.0]], np.float32),
             times_s=np.zeros(1, np.float32),
             sensor_pose=Transform(position=(0.05, 0.05, 0.05)), sensor_model="test",
             max_range_m=10.0)
    m = Mapper(Params(max_range_m=30.0))
    assert m.handle_scan(s)
    assert m.map.occupied_count() == 0 and m.map.state([[5.0, 0.05, 0.05]])[0] == -1


def test_updates_carry_changes_and_rebuild_a_replica() -> None:
    scans = make_scans(3, n_az=90)
    m = Mapper(Params())
    replica = OccupancyMap(0.1)
    (first,) = m.updates(0.0)
    assert first.full and len(first.states) == 0
    assert m.updates(0.0) == []  # nothing changed
    for s in scans:
        m.handle_scan(s)
        msgs = m.updates(1.0)
        assert msgs
        for u in msgs:
            assert not u.full and u.scans_inserted == m.scans_inserted
            replica.set_states(u.centers, u.states)
    keys, _ = m.map.to_arrays()
    centres = (keys.astype(np.float64) - 32768 + 0.5) * 0.1
    assert np.array_equal(replica.state(centres), m.map.state(centres))
    snap = m.snapshot_message(2.0)
    assert len(snap.occupied) == m.map.occupied_count()
    assert snap.free is not None and len(snap.free) + len(snap.occupied) == m.map.known_count()
    assert OccupancyMap.from_bt_bytes(snap.bt).known_count() == m.map.known_count()


def test_large_updates_split_into_consecutive_seqs(caplog) -> None:
    from services.navigation.core.replica import MapReplica  # a real consumer
    from services.navigation.core.sync import MapSync

    scans = make_scans(3, n_az=120)
    m = Mapper(Params(max_update_cells=1000))
    m.handle_scan(scans[0])  # the first (full) dump already holds many cells
    replica = MapReplica(0.1)
    sync = MapSync(replica)
    seqs = []
    for k in range(3):
        if k:
            m.handle_scan(scans[k])
        msgs = m.updates(float(k))
        assert len(msgs) > 2
        assert all(len(u.states) <= 1000 for u in msgs)
        assert [u.full for u in msgs] == [k == 0] + [False] * (len(msgs) - 1)
        for u in msgs:
            assert sync.update(u) == "applied"
            seqs.append(u.seq)
    assert seqs == list(range(1, len(seqs) + 1))
    assert "jumped" not in caplog.text and sync.feed.gaps == 0
    keys, _ = m.map.to_arrays()
    centres = (keys.astype(np.float64) - 32768 + 0.5) * 0.1
    assert np.array_equal(replica.state(centres), m.map.state(centres))


def test_bbx_params_bound_the_map() -> None:
    scans = make_scans(2, n_az=120)
    unbounded = reference_map(scans, Params())
    boxed = reference_map(scans, Params(bbx_min_m=(-10.0, -10.0, -0.5),
                                        bbx_max_m=(10.0, 10.0, 5.0)))
    b = boxed.map.bounds()
    assert b is not None and b[1][2] <= 5.1 + 1e-9 and b[0][2] >= -0.6 - 1e-9
    assert 0 < boxed.map.known_count() < 0.75 * unbounded.map.known_count()
    for bad in ({"bbx_min_m": (0.0, 0.0, 0.0)},
                {"bbx_min_m": (1.0, 0.0, 0.0), "bbx_max_m": (0.0, 1.0, 1.0)},
                {"bbx_min_m": (0.0, 0.0, 0.0), "bbx_max_m": (1.0, 1.0, float("inf"))}):
        with pytest.raises(ValueError, match="bbx"):
            Params(**bad)


def test_inbox_drops_the_oldest_and_reports_at_a_limited_rate(caplog) -> None:
    from services.mapper.inbox import DropOldestQueue

    q: DropOldestQueue[int] = DropOldestQueue(4, log_interval_s=60.0)
    evicted = [q.put(i) for i in range(10)]
    assert evicted == [None] * 4 + [0, 1, 2, 3, 4, 5]
    assert q.dropped == 6 and len(q) == 4
    assert caplog.text.count("dropped the oldest") == 1  # rate-limited, not one per scan
    assert [q.get(0.01) for _ in range(4)] == [6, 7, 8, 9]
    t0 = time.monotonic()
    assert q.get(0.05) is None and time.monotonic() - t0 >= 0.04
    threading.Timer(0.05, q.put, args=(42,)).start()
    assert q.get(5.0) == 42  # a waiting get wakes up on put
    assert q.drain() == []


def test_dropped_scans_are_never_journalled(tmp_path) -> None:
    from services.mapper.inbox import DropOldestQueue

    params = Params(snapshot_period_s=0, queue_scans=2)
    scans = make_scans(5, n_az=90)
    a = Mapper(params, tmp_path)
    a.start()
    inbox: DropOldestQueue[Scan] = DropOldestQueue(params.queue_scans)
    for s in scans:  # insertion stalled while all five arrive
        inbox.put(s)
    for s in inbox.drain():
        assert a.handle_scan(s)
    assert inbox.dropped == 3 and a.scans_inserted == 2
    b = Mapper(params, tmp_path)  # "crash" and restart: exactly the two newest scans
    b.start()
    assert b.scans_inserted == 2
    same_cells(a.map, b.map)
    same_cells(reference_map(scans[3:], params).map, b.map)
    b.close()


def test_journal_and_snapshot_recover_exactly(tmp_path) -> None:
    params = Params(snapshot_period_s=0)
    scans = make_scans(5, n_az=90)
    a = Mapper(params, tmp_path)
    a.start()
    for s in scans[:2]:
        a.handle_scan(s)
    a.snapshot()
    for s in scans[2:]:
        a.handle_scan(s)
    # "crash": no close(); the journal holds scans 2..4, the snapshot scans 0..1
    b = Mapper(params, tmp_path)
    b.start()
    assert b.scans_inserted == 5
    same_cells(a.map, b.map)
    same_cells(reference_map(scans, params).map, b.map)
    b.close()
    # a torn last record (crash mid-append) is dropped, earlier ones survive
    c = Mapper(params, tmp_path)
    c.start()
    c.handle_scan(make_scans(6, n_az=90)[5])
    with open(tmp_path / JOURNAL_NAME, "ab") as f:
        f.write(b"\x10\x00\x00\x00garbage")
    d = Mapper(params, tmp_path)
    d.start()
    assert d.scans_inserted == 6
    same_cells(c.map, d.map)
    # a snapshot with other model parameters is set aside, not mixed in
    d.close()
    e = Mapper(Params(resolution_m=0.2), tmp_path)
    e.start()
    assert e.scans_inserted == 0 and e.map.known_count() == 0
    assert any(".bad-params-" in p.name for p in tmp_path.iterdir())
    e.handle_scan(scans[0])
    e.close()
    # --fresh (resume off) keeps the old files aside and starts empty
    f = Mapper(Params(resolution_m=0.2, resume=False), tmp_path)
    f.start()
    assert f.map.known_count() == 0
    assert any(p.name.endswith(".old0") for p in tmp_path.iterdir())
    f.close()


def test_cli_rejects_bad_parameters(env) -> None:
    out = subprocess.run([sys.executable, "-m", "services.mapper.cli", "--set",
                          "services.mapper.params.update_rate_hz=-1"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "update_rate_hz" in out.stderr + out.stdout


# --------------------------------------------------------------------------- real process


def _mapper_proc(endpoint: str, data_dir: Path, env: dict[str, str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.mapper.cli", "--profile", "sim", "--connect",
           endpoint, "--data-dir", str(data_dir), "--log-level", "INFO",
           "--set", "services.mapper.params.snapshot_period_s=1.0",
           "--set", "services.mapper.params.update_rate_hz=5"]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _wait_scans(bus: Bus, n: int, timeout_s: float) -> MapSnapshot:
    deadline = time.monotonic() + timeout_s
    last: MapSnapshot | None = None
    while time.monotonic() < deadline:
        try:
            last = bus.get("map", MapSnapshot, timeout_s=10.0, parameters="free=0")
        except BusTimeout:
            continue
        if last.scans_inserted >= n:
            return last
        time.sleep(0.2)
    raise AssertionError(f"mapper has {last.scans_inserted if last else '?'} scans, not {n}")


def _send_paced(bus: Bus, scans: list[Scan], have: int) -> None:
    """Publish scans one by one, each once the mapper counted the previous one.

    ``scan`` is best-effort (dropped under congestion) like a real sensor stream, so a scan the
    mapper has not counted after a generous delay is sent again.
    """
    pub = bus.publisher("scan")
    for s in scans:
        for _attempt in range(3):
            pub.put(s)
            try:
                snap = _wait_scans(bus, have + 1, 15)
                break
            except AssertionError:
                continue
        else:
            raise AssertionError(f"scan {s.seq} never reached the mapper")
        assert snap.scans_inserted == have + 1
        have += 1


def _output(p: subprocess.Popen) -> str:
    if p.poll() is None:
        p.kill()
    try:
        out, _ = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        return ""
    return (out or "")[-4000:]


@pytest.mark.integration
@pytest.mark.slow
def test_sigkill_and_restart_keeps_every_cell(zenoh_endpoint, procs, env, tmp_path) -> None:
    from common.config import load_profile

    # The reference is built with the parameters the service runs with (the sim profile's).
    params = load_profile("sim").params_for("mapper")
    assert isinstance(params, Params)
    scans = make_scans(6, n_az=180)
    updates: list[tuple[float, MapUpdate]] = []
    lock = threading.Lock()

    def on_update(u: MapUpdate) -> None:
        with lock:
            updates.append((time.monotonic(), u))

    with Router([zenoh_endpoint]), Bus(ZenohConfig(mode="client", connect=[zenoh_endpoint]),
                                        service="probe") as bus:
        bus.subscribe("map/update", on_update, MapUpdate)
        m1 = _mapper_proc(zenoh_endpoint, tmp_path, env)
        procs.append(m1)
        assert bus.wait_alive("mapper", timeout_s=90), _output(m1)
        # alive comes with the session; the subscriber is declared just before the queryable
        _wait_scans(bus, 0, 90)
        time.sleep(0.5)
        pub = bus.publisher("scan")
        _send_paced(bus, scans[:3], 0)
        time.sleep(2.5)  # a periodic snapshot happens; the rest lives only in the journal
        # bad input over the wire: NaN points (decode fails) and an impossible pose
        nan_pts = scans[3].points.copy()
        nan_pts[0] = np.nan
        bus.put_raw("scan", encode(Scan.model_construct(**{**dict(scans[3]),
                                                           "points": nan_pts})))
        far = Scan(**{**dict(scans[3]), "sensor_pose": Transform(position=(9e5, 0.0, 1.0))})
        pub.put(far)
        _send_paced(bus, scans[3:], 3)
        before = _wait_scans(bus, 6, 60)
        assert before.scans_inserted == 6  # neither bad scan was inserted
        os.kill(m1.pid, signal.SIGKILL)
        m1.wait(timeout=10)
        log1 = _output(m1)
        assert "rejected: bad_pose" in log1, log1

        m2 = _mapper_proc(zenoh_endpoint, tmp_path, env)
        procs.append(m2)
        assert bus.wait_alive("mapper", timeout_s=90), _output(m2)
        after = _wait_scans(bus, 6, 60)
        full = bus.get("map", MapSnapshot, timeout_s=20.0)
        m2.send_signal(signal.SIGTERM)
        assert m2.wait(timeout=30) == 0, _output(m2)
        log2 = _output(m2)
        assert "resumed: 6 scans" in log2, log2

    ref = reference_map(scans, params)
    got = OccupancyMap.from_bt_bytes(full.bt)
    assert after.scans_inserted == 6
    assert full.bt == ref.map.to_bt_bytes()
    occ = ref.map.occupied_centers().astype(np.float32)
    free = ref.map.free_centers().astype(np.float32)
    for want, have in ((occ, full.occupied), (free, full.free)):
        assert have is not None and len(have) == len(want)
        assert np.array_equal(want[np.lexsort(want.T)], have[np.lexsort(have.T)])
    assert got.known_count() == ref.map.known_count()
    # updates flowed (they are best effort: DROP under congestion) and kept to <= 5 Hz
    with lock:
        assert any(u.full for _, u in updates) and any(not u.full for _, u in updates)
        times = [t for t, u in updates if not u.full]
    if len(times) > 1:
        assert len(times) <= 5 * (times[-1] - times[0]) + 2
