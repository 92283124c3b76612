"""``flexhil record`` and ``flexhil replay`` over real Zenoh on loopback, read back with ``mcap``.

The recorder and the mapper run as real processes (the CLI), the test is the publisher set:
every topic of the table, with known counts, so the file can be checked message for message.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import topics
from common.bus import Bus, Router
from common.config import ZenohConfig
from common.errors import RecordingError
from common.messages import (
    Clock,
    Event,
    ExploreStatus,
    Goal,
    Imu,
    MapSnapshot,
    MapUpdate,
    Message,
    MissionCmd,
    OnboardState,
    Pose,
    Scan,
    Setpoint,
    Transform,
    Unreachable,
)
from common.messages import Path as PathMsg

pytestmark = [pytest.mark.integration]

REPO = Path(__file__).resolve().parents[2]
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _cli(*args: str) -> list[str]:
    import sys

    return [sys.executable, "-m", "services.cli", *args]


def _env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e["PYTHONUNBUFFERED"] = "1"
    return e


def _scan(i: int, n: int = 600, x: float = 0.0) -> Scan:
    rng = np.random.default_rng(i)
    az = rng.uniform(-np.pi, np.pi, n)
    el = rng.uniform(-0.3, 0.3, n)
    r = np.where(np.arange(n) % 7 == 0, 30.0, rng.uniform(3.0, 6.0, n))  # some no-returns
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)],
                   axis=1).astype(np.float32)
    return Scan(stamp=10.0 + i * 0.2, points=pts,
                times_s=np.linspace(-0.2, 0.0, len(pts)).astype(np.float32),
                sensor_pose=Transform(position=(x, 0.1 * i, 1.5)), sensor_model="test",
                max_range_m=30.0, rings=(np.arange(n) % 16).astype(np.uint8), seq=i)


def _samples() -> dict[str, list[Message]]:
    """Messages per topic, every message type of the table, arrays included."""
    pose = [Pose(stamp=1.0 + 0.01 * i, position=(0.1 * i, 0.0, 1.0),
                 orientation=(0.0, 0.0, float(np.sin(0.01 * i)), float(np.cos(0.01 * i))),
                 velocity_mps=(1.0, 0.0, 0.0), source="truth") for i in range(40)]
    return {
        "clock": [Clock(stamp=1.0 + 0.01 * i, wall_time=time.time()) for i in range(40)],
        "pose/truth": pose,
        "pose/mocap": [p.model_copy(update={"source": "mocap", "latency_s": 0.004})
                       for p in pose[:20]],
        "imu": [Imu(stamp=1.0 + 0.005 * i, angular_velocity_radps=(0.0, 0.0, 0.1),
                    linear_acceleration_mps2=(0.0, 0.0, 9.81)) for i in range(40)],
        "scan": [_scan(i) for i in range(6)],
        "map/update": [MapUpdate(stamp=2.0 + i, resolution_m=0.1,
                                 centers=np.full((5 + i, 3), 0.05 * i, np.float32),
                                 states=np.ones(5 + i, np.int8), seq=i + 1, full=i == 0)
                       for i in range(4)],
        "map": [MapSnapshot(stamp=3.0, resolution_m=0.1, bt=b"# Octomap\x00\x01\xff",
                            occupied=np.zeros((3, 3), np.float32))],
        "explore/goal": [Goal(stamp=2.0 + i, goal_id=i, position=(1.0, float(i), 1.5))
                         for i in range(3)],
        "explore/status": [ExploreStatus(stamp=2.0 + i, coverage=0.1 * i, candidates=4 - i)
                           for i in range(4)],
        "explore/unreachable": [Unreachable(stamp=2.5, goal_id=1, position=(1.0, 1.0, 1.5),
                                            reason="blocked")],
        "path/global": [PathMsg(stamp=2.0, waypoints=np.zeros((4, 3)), goal_id=1)],
        "path/local": [PathMsg(stamp=2.0 + 0.1 * i, waypoints=np.ones((3, 3)) * i,
                               source="local", yaw_rad=np.zeros(3), seq=i) for i in range(5)],
        "onboard/state": [OnboardState(stamp=2.0, state="HOVER", previous="TAKEOFF",
                                       last_setpoint=Setpoint(velocity_mps=(0.5, 0.0, 0.0)))],
        "mission/cmd": [MissionCmd(stamp=1.5, command="takeoff", altitude_m=1.5)],
        "event/collision": [Event(stamp=4.0, kind="collision", detail="tree 3",
                                  data={"obstacle": "tree 3", "depth_m": 0.02})],
    }


class Recording:
    """A router on loopback, a ``flexhil record`` child, and a test bus to publish from."""

    def __init__(self, tmp: Path, *record_args: str) -> None:
        from tests_support import free_port  # type: ignore[import-not-found]

        self.endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
        self.path = tmp / "flight.mcap"
        self.router = Router([self.endpoint]).__enter__()
        self.bus = Bus(ZenohConfig(mode="client", connect=[self.endpoint]), service="tester")
        self.bus.open()
        self.proc = subprocess.Popen(
            _cli("record", "--profile", "sim", "--mode", "client", "--connect", self.endpoint,
                 "--out", str(self.path), "--log-level", "INFO", *record_args),
            cwd=tmp, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            start_new_session=True)
        if not self.bus.wait_alive("recorder", timeout_s=60.0):
            self.close()
            raise AssertionError("the recorder never declared alive/recorder:\n"
                                 + self.output())

    def output(self) -> str:
        if self.proc.poll() is None:
            return ""
        return (self.proc.stdout.read() if self.proc.stdout else b"").decode(errors="replace")

    def stop(self, sig: int = signal.SIGTERM) -> int:
        os.killpg(self.proc.pid, sig)
        return self.proc.wait(timeout=60)

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        self.bus.close()
        self.router.__exit__(None, None, None)


def _publish(bus: Bus, samples: dict[str, list[Message]]) -> None:
    # Interleaved, like a live system, and paced so that nothing is congestion-dropped.
    longest = max(len(v) for v in samples.values())
    for i in range(longest):
        for topic, msgs in samples.items():
            if i < len(msgs):
                bus.publish(topic, msgs[i])
        time.sleep(0.005)


def _lossy(topic: str) -> bool:
    """Latest-value topics (poses) are dropped, not queued, when the link is busy."""
    return topics.lookup(topic).qos.congestion == "drop"


def _check_delivered(got: dict[str, list[Any]], sent: dict[str, list[Any]]) -> None:
    """Every topic arrived whole and in order, but a latest-value one may miss a few samples
    (at most a quarter: more is a recorder that cannot keep up, not the link)."""
    assert set(got) == set(sent), f"topics: got {sorted(got)}, sent {sorted(sent)}"
    for topic, msgs in sent.items():
        have = got[topic]
        if not _lossy(topic):
            assert have == msgs, f"{topic}: {len(have)} of {len(msgs)}, or out of order"
            continue
        it = iter(msgs)
        assert all(any(h == m for m in it) for h in have), f"{topic}: not a subsequence"
        assert len(have) >= 0.75 * len(msgs), f"{topic}: {len(have)} of {len(msgs)}"


def _mcap_messages(path: Path) -> tuple[Any, list[tuple[Any, Any, Any]]]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = list(reader.iter_messages())
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return (summary, meta), msgs


def test_record_every_topic_and_read_it_back_with_mcap(tmp_path: Path) -> None:
    jsonschema = pytest.importorskip("jsonschema")

    from services.supervisor.flight import from_json

    rec = Recording(tmp_path, "--flush-s", "0.2")
    samples = _samples()
    try:
        _publish(rec.bus, samples)
        rec.bus.put_raw("imu", b"\x93garbage")  # received, counted, not recorded
        time.sleep(1.0)
        assert rec.stop() == 0, rec.output()
        out = rec.output()
    finally:
        rec.close()
    assert rec.path.read_bytes()[:8] == MCAP_MAGIC
    (summary, meta), msgs = _mcap_messages(rec.path)
    # Indexed and compressed: a summary with chunk indexes, lz4 chunks (the default).
    assert summary is not None and summary.chunk_indexes, "no chunk index"
    assert {c.compression for c in summary.chunk_indexes} == {"lz4"}
    by_topic: dict[str, list[Any]] = {}
    validators: dict[int, Any] = {}
    for schema, channel, message in msgs:
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        v = validators.setdefault(schema.id, jsonschema.Draft202012Validator(
            json.loads(schema.data)))
        data = json.loads(message.data)
        errors = list(v.iter_errors(data))
        assert not errors, f"{channel.topic}: {errors[0].message}"
        by_topic.setdefault(channel.topic, []).append((schema, channel, data))
    view = {t for t in by_topic if t.startswith("/view/")}
    assert view == {"/view/pose/truth", "/view/pose/mocap"}
    assert by_topic["/view/pose/truth"][0][0].name == "foxglove.PoseInFrame"
    counts = {t: len(v) for t, v in by_topic.items() if t not in view}
    assert len(by_topic["/view/pose/truth"]) == counts["pose/truth"]
    assert len(by_topic["/view/pose/mocap"]) == counts["pose/mocap"]
    # Every recorded message decodes back to exactly what was published.
    decoded: dict[str, list[Any]] = {}
    for topic, rows in by_topic.items():
        if topic in view:
            continue
        cls = topics.lookup(topic).message
        assert [r[1].metadata["type"] for r in rows] == [cls.__name__] * len(rows)
        assert rows[0][0].name == f"flexhil.{cls.__name__}"
        decoded[topic] = [from_json(data, cls) for _, _, data in rows]
    _check_delivered(decoded, samples)
    # Metadata: the resolved profile (with every service's params) and the recorder's load.
    profile = json.loads(meta["profile"]["json"])
    assert profile["name"] == "sim"
    assert profile["services"]["mapper"]["params"]["resolution_m"] > 0
    assert meta["flexhil"]["vehicle"] == "uav1"
    stats = json.loads((tmp_path / "flight.mcap.stats.json").read_text())
    assert stats["decode_errors"] == {"imu": 1}
    assert stats["written"] == counts and stats["dropped"] == {}
    assert stats["cpu_percent_of_core"] >= 0 and stats["mb_per_min"] > 0
    assert "MB/min" in out


def test_a_killed_recorder_leaves_a_readable_file(tmp_path: Path) -> None:
    from mcap.reader import NonSeekingReader

    from services.supervisor.flight import FlightReader

    rec = Recording(tmp_path, "--flush-s", "0.2")
    try:
        sent = 0
        for i in range(100):
            rec.bus.publish("pose/truth", Pose(stamp=float(i), position=(i, 0.0, 1.0),
                                                orientation=(0.0, 0.0, 0.0, 1.0)))
            sent += 1
            time.sleep(0.01)
        rec.bus.publish("scan", _scan(0))
        time.sleep(1.0)  # several flush periods: every message is in a closed chunk
        rec.stop(signal.SIGKILL)
    finally:
        rec.close()
    # The plain mcap library reads the unfinished file with its non-seeking (streaming) reader.
    got = 0
    with rec.path.open("rb") as f:
        try:
            for _schema, channel, _msg in NonSeekingReader(f).iter_messages(
                    log_time_order=False):
                got += channel.topic == "pose/truth"
        except Exception as exc:  # the file ends without summary and footer
            assert "EndOfFile" in type(exc).__name__ or "footer" in str(exc).lower() \
                or "magic" in str(exc).lower(), exc
    assert got == sent
    reader = FlightReader(rec.path)
    assert not reader.info.finished
    assert reader.info.counts == {"pose/truth": sent, "scan": 1}
    assert reader.info.profile["name"] == "sim"
    assert [r.message().stamp for r in reader.records() if r.topic == "pose/truth"] == \
        [float(i) for i in range(sent)]


def test_a_corrupt_file_is_a_recording_error(tmp_path: Path) -> None:
    from services.supervisor.flight import FlightReader

    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        FlightReader(bad)
    with pytest.raises(RecordingError, match="no recording"):
        FlightReader(tmp_path / "missing.mcap")
    res = subprocess.run(_cli("replay", str(bad)), cwd=tmp_path, env=_env(),
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "not an MCAP file" in res.stderr + res.stdout


def _octomap_cells(path: Path) -> set[tuple[float, float, float, bool]]:
    import octomap

    tree = octomap.OcTree(0.1)
    assert tree.readBinary(str(path).encode()), f"octomap cannot read {path}"
    return {(*np.round(it.getCoordinate(), 4).tolist(), bool(tree.isNodeOccupied(it)))
            for it in tree.begin_leafs()}


@pytest.mark.slow
def test_replay_only_mapper_rebuilds_the_live_map_cell_for_cell(tmp_path: Path) -> None:
    from services.occupancy import bt

    sets = ["--set", f"services.mapper.params.data_dir={tmp_path / 'mapper'}",
            "--set", "services.mapper.params.reserve_mb=8",
            "--set", "services.mapper.params.queue_scans=1000"]
    rec = Recording(tmp_path, "--flush-s", "0.5", *sets)
    mapper = None
    try:
        for i in range(3):  # published before the mapper subscribes: not in its map
            rec.bus.publish("scan", _scan(100 + i, x=-3.0))
            time.sleep(0.1)
        updates: list[MapUpdate] = []
        rec.bus.subscribe("map/update", updates.append, MapUpdate)
        mapper = subprocess.Popen(
            _cli("mapper", "--profile", "sim", "--mode", "client", "--connect", rec.endpoint,
                 "--fresh", *sets), cwd=tmp_path, env=_env(), stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 120
        while not updates and time.monotonic() < deadline:
            time.sleep(0.05)
        assert updates, "the mapper never published its first map/update"
        for i in range(12):
            rec.bus.publish("scan", _scan(i, x=0.3 * i))
            time.sleep(0.15)
        deadline = time.monotonic() + 60
        while (not updates or updates[-1].scans_inserted < 12) and \
                time.monotonic() < deadline:
            time.sleep(0.1)
        snap = rec.bus.get("map", MapSnapshot, timeout_s=30.0, parameters="free=0")
        assert snap.scans_inserted == 12
        live_bt = tmp_path / "map.bt"
        live_bt.write_bytes(snap.bt)
        # What the supervisor publishes when it saves the run's map.bt.
        rec.bus.publish("event/map_saved", Event(
            stamp=snap.stamp, kind="map_saved",
            data={"scans_inserted": snap.scans_inserted, "seq": snap.seq}))
        for i in range(3):  # after the save: in the recording, not in the saved map
            rec.bus.publish("scan", _scan(200 + i, x=5.0))
            time.sleep(0.1)
        time.sleep(0.5)
        os.killpg(mapper.pid, signal.SIGTERM)
        mapper.wait(timeout=60)
        assert rec.stop() == 0, rec.output()
    finally:
        if mapper is not None and mapper.poll() is None:
            os.killpg(mapper.pid, signal.SIGKILL)
        rec.close()
    out = tmp_path / "rebuilt"
    res = subprocess.run(_cli("replay", str(rec.path), "--only", "mapper", "--out", str(out)),
                         cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    result = json.loads(res.stdout[res.stdout.index("{"):])
    assert result["scans_recorded"] == 18
    assert result["scans_skipped_before_subscription"] == 3
    assert result["scans_inserted"] == 12 and result["consistent"]
    rebuilt = out / "map.bt"
    # Cell for cell, by our reader and by OctoMap's own.
    res_a, keys_a, occ_a = bt.decode(live_bt.read_bytes())
    res_b, keys_b, occ_b = bt.decode(rebuilt.read_bytes())
    assert res_a == res_b and len(keys_a) > 1000
    order_a, order_b = np.lexsort(keys_a.T), np.lexsort(keys_b.T)
    assert np.array_equal(keys_a[order_a], keys_b[order_b])
    assert np.array_equal(occ_a[order_a], occ_b[order_b])
    assert _octomap_cells(live_bt) == _octomap_cells(rebuilt)
    # The test can fail: the map with the late scans (the mapper's own final map.bt) differs.
    final = tmp_path / "mapper" / "uav1" / "map.bt"
    assert final.exists() and _octomap_cells(final) != _octomap_cells(rebuilt)


@pytest.mark.slow
def test_replay_on_the_bus_republishes_every_message(tmp_path: Path) -> None:
    rec = Recording(tmp_path, "--flush-s", "0.2")
    samples = _samples()
    try:
        _publish(rec.bus, samples)
        time.sleep(0.8)
        assert rec.stop() == 0, rec.output()
    finally:
        rec.close()
    from tests_support import free_port  # type: ignore[import-not-found]

    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    got: dict[str, list[float]] = {}
    with Router([endpoint]), Bus(ZenohConfig(mode="client", connect=[endpoint])) as bus:
        for topic in samples:
            bus.subscribe(topic, lambda m, t=topic: got.setdefault(t, []).append(m.stamp))
        time.sleep(0.5)
        t0 = time.monotonic()
        res = subprocess.run(_cli("replay", str(rec.path), "--speed", "1", "--mode", "client",
                                  "--connect", endpoint), cwd=tmp_path, env=_env(),
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
        # The replay has ended: wait for the last samples in flight (a few latest-value ones
        # may never come), until all are in or nothing more arrives for 2 s.
        seen, quiet_since = -1, time.monotonic()
        while sum(map(len, got.values())) < sum(map(len, samples.values())) and \
                time.monotonic() - t0 < 60 and time.monotonic() - quiet_since < 2.0:
            n = sum(map(len, got.values()))
            if n != seen:
                seen, quiet_since = n, time.monotonic()
            time.sleep(0.1)
    _check_delivered(got, {t: [m.stamp for m in v] for t, v in samples.items()})
