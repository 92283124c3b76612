"""``flexhil replay FILE --resimulate``: a HIL flight's scans cast again, bit for bit (issue 17).

Two recordings: one written here without a bus, by the world's own :class:`Twin` fed a lab
trajectory, with the losses a live run has (poses the recorder or the twin missed, a scan the
recorder missed, scans at irregular wall-clock ticks); and one of a real short HIL flight
through the lab stand-in (``flexhil up --profile hil``: labsim, NatNet, mocap, twin, mapper).
Both are re-simulated by the CLI and compared with the recorded scans field by field, bit for
bit, and with the recorded ``map.bt`` cell for cell (ours and OctoMap's reader); another
LIDAR or scene on the same poses must give other scans.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.config import load_profile, profile_as_dict
from common.messages import Pose, Scan
from services.supervisor.flight import FlightReader, FlightWriter

REPO = Path(__file__).resolve().parents[2]


def _env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e["PYTHONUNBUFFERED"] = "1"
    return e


def _replay(*args: str, timeout_s: float = 600) -> tuple[subprocess.CompletedProcess[str],
                                                         dict[str, Any]]:
    res = subprocess.run([sys.executable, "-m", "services.cli", "replay", *args], cwd=REPO,
                         env=_env(), capture_output=True, text=True, timeout=timeout_s)
    out = res.stdout
    result = json.loads(out[out.index("{"):]) if "{" in out else {}
    return res, result


def _scans(path: Path) -> list[Scan]:
    return [r.message() for r in FlightReader(path).records() if r.topic == "scan"]


def _bitwise(a: Scan, b: Scan) -> bool:
    from services.world.resim import scan_differences

    return not scan_differences(a, b)


def _octomap_cells(path: Path) -> set[tuple[float, float, float, bool]]:
    import octomap

    tree = octomap.OcTree(0.1)
    assert tree.readBinary(str(path).encode()), f"octomap cannot read {path}"
    return {(*np.round(it.getCoordinate(), 4).tolist(), bool(tree.isNodeOccupied(it)))
            for it in tree.begin_leafs()}


def _assert_same_map(a: Path, b: Path) -> None:
    from services.occupancy import bt

    res_a, keys_a, occ_a = bt.decode(a.read_bytes())
    res_b, keys_b, occ_b = bt.decode(b.read_bytes())
    assert res_a == res_b
    oa, ob = np.lexsort(keys_a.T), np.lexsort(keys_b.T)
    assert np.array_equal(keys_a[oa], keys_b[ob]) and np.array_equal(occ_a[oa], occ_b[ob])
    assert _octomap_cells(a) == _octomap_cells(b)


# --------------------------------------------------------------------------- a lab flight
# written by the twin itself, without a bus


def _lab_poses(n: int, t0: float = 1.8e9) -> list[Pose]:
    """A 240 Hz mocap stream: a climbing, turning arc in the lab, wall-clock-like stamps."""
    out = []
    for k in range(n):
        t = k / 240.0
        yaw = 0.4 * t
        out.append(Pose(stamp=t0 + t, position=(-3.0 + 0.5 * t, 0.3 * math.sin(t), 0.2 + 0.3 * t),
                        orientation=(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)),
                        source="mocap"))
    return out


def _write_lab_flight(path: Path, restart_at: int | None = None
                      ) -> tuple[list[Scan], dict[str, Any]]:
    """Fly the twin along :func:`_lab_poses` and record what a lossy live run records.

    Returns the scans the twin published (the recorded ones are those minus one) and the
    profile recorded.  With ``restart_at`` the world restarts at that pose (a new twin, as
    the supervisor would start it after a crash).
    """
    from services.mapper.params import Params as MapperParams
    from services.mapper.replay import MapRebuild
    from services.scene import load_scene
    from services.world.params import Params
    from services.world.service import Twin

    prof = profile_as_dict(load_profile("hil"))
    params = Params.model_validate(prof["services"]["world"]["params"])
    writer = FlightWriter(path, "uav1", {"profile": {"name": "hil", "json": json.dumps(prof)}})
    lock = threading.Lock()
    published: list[Scan] = []

    def publish(topic: str, msg: Any) -> None:
        with lock:
            if topic == "scan":
                published.append(msg)
                if msg.seq == 7 and len(published) < 10:
                    return  # the recorder lost this scan
            writer.write(topic, msg, msg.stamp + 0.01)

    twin = Twin(params, load_scene(params.scene, params.scene_seed), publish)
    rng = np.random.default_rng(3)
    stop = threading.Event()
    next_scan = 24
    try:
        for k, pose in enumerate(_lab_poses(240 * 3)):
            if k == restart_at:
                twin.close()
                twin = Twin(params, load_scene(params.scene, params.scene_seed), publish)
            if k % 53 != 11:  # the twin lost this pose
                twin.on_pose(pose)
            if k % 37 != 5:  # the recorder lost this one
                with lock:
                    writer.write("pose/mocap", pose, pose.stamp + 0.004)
            if k == next_scan:
                # Wall-clock ticks: any pose may be the latest, now and then one twice.
                twin.scan_latest(stop)
                if k % 5 == 0:
                    twin.scan_latest(stop)
                next_scan += int(rng.integers(20, 29))
        twin.worker.drain()
    finally:
        twin.close()
        writer.close()
    # The run's map.bt: every recorded scan (no map/update in this file: the mapper's rebuild
    # then takes them all).
    live = MapRebuild(MapperParams.model_validate(prof["services"]["mapper"]["params"]))
    for s in _scans(path):
        live.offer(s)
    live.write(path.parent)
    return published, prof


def test_track_rows_rebuild_the_same_sweep() -> None:
    from services.scene import load_scene
    from services.world.core.lidar import Lidar, RayCaster, make_sensor
    from services.world.core.trajectory import PoseHistory, PoseTrack

    scene = load_scene("lab-pillars")
    h = PoseHistory(1.0)
    for p in _lab_poses(40):
        h.append(p.stamp, p.position, p.orientation)
    track = h.track(_lab_poses(40)[-1].stamp - 0.1, _lab_poses(40)[-1].stamp)
    again = PoseTrack.from_rows(track.rows())
    assert again.rows().tobytes() == track.rows().tobytes()
    caster = RayCaster(scene, threads=1)
    try:
        sweeps = [Lidar(make_sensor({"model": "vlp16"}), caster,
                        np.random.default_rng([0, 1])).sweep(t, t.stamps_s[-1])
                  for t in (track, again)]
    finally:
        caster.close()
    assert sweeps[0].points.tobytes() == sweeps[1].points.tobytes()


def test_resimulate_reproduces_a_lossy_lab_recording_bit_for_bit(tmp_path: Path) -> None:
    flight = tmp_path / "run" / "flight.mcap"
    published, _ = _write_lab_flight(flight)
    recorded = _scans(flight)
    assert len(published) >= 30 and len(recorded) == len(published) - 1
    assert len({s.stamp for s in recorded}) < len(recorded)  # some poses scanned twice
    out = tmp_path / "resim"
    res, result = _replay(str(flight), "--resimulate", "--out", str(out))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert result["mode"] == "reproduce" and result["identical"], result
    assert result["scans_identical"] == len(recorded) and result["scans_different"] == 0
    assert result["lost_scans_recast"] == 1  # seq 7, cast and dropped: the noise in step
    assert result["tracks_from_scan"] > 0  # the poses either side lost
    assert json.loads((out / "resimulation.json").read_text())["identical"]
    again = _scans(out / "flight.mcap")
    assert len(again) == len(recorded)
    assert all(_bitwise(a, b) for a, b in zip(again, recorded, strict=True))
    assert result["map"]["vs_recorded_map"]["equal"]
    _assert_same_map(flight.parent / "map.bt", out / "map.bt")
    # The re-sensed file says what it was re-simulated with.
    info = FlightReader(out / "flight.mcap").info
    assert info.metadata["flexhil"]["resimulated_from"] == str(flight)
    assert info.profile["services"]["world"]["params"]["scene"] == "lab-pillars"


def test_resimulate_follows_a_world_restart(tmp_path: Path) -> None:
    flight = tmp_path / "run" / "flight.mcap"
    published, _ = _write_lab_flight(flight, restart_at=400)
    recorded = _scans(flight)
    seqs = [s.seq for s in recorded]
    assert seqs.index(0, 1) > 0  # seq began again after the restart
    res, result = _replay(str(flight), "--resimulate", "--out", str(tmp_path / "resim"))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert result["identical"] and result["world_restarts"] == 1, result
    assert result["scans_identical"] == len(recorded) == len(published) - 1


def test_resimulate_with_another_sensor_or_scene_senses_the_same_poses(tmp_path: Path) -> None:
    flight = tmp_path / "run" / "flight.mcap"
    _write_lab_flight(flight)
    recorded = _scans(flight)
    # Another LIDAR at the recorded rate: the same instants and poses, other points.
    res, result = _replay(str(flight), "--resimulate", "--sensor", "generic", "--out",
                          str(tmp_path / "generic"))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert result["mode"] == "re-sensed" and result["sensor"] == "generic"
    other = _scans(tmp_path / "generic" / "flight.mcap")
    assert [s.stamp for s in other] == [s.stamp for s in recorded]
    assert all(a.sensor_track.tobytes() == b.sensor_track.tobytes()
               for a, b in zip(other, recorded, strict=True))
    assert all(a.sensor_model == "generic" and a.points.tobytes() != b.points.tobytes()
               for a, b in zip(other, recorded, strict=True))
    assert (tmp_path / "generic" / "map.bt").is_file()
    # Another scene: the empty lab, fewer hits on the same poses.
    res, result = _replay(str(flight), "--resimulate", "--scene", "lab", "--out",
                          str(tmp_path / "lab"))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    empty = _scans(tmp_path / "lab" / "flight.mcap")
    assert [s.stamp for s in empty] == [s.stamp for s in recorded]
    assert sum(not _bitwise(a, b) for a, b in zip(empty, recorded, strict=True)) == len(empty)
    assert not result["map"]["vs_recorded_map"]["equal"]
    for path, pillar in ((flight.parent / "map.bt", True), (tmp_path / "lab" / "map.bt", False)):
        occ = np.array([c[:3] for c in _octomap_cells(path) if c[3]])
        near = np.hypot(occ[:, 0] + 1.0, occ[:, 1] - 1.2) < 0.3  # pillar-1 of lab-pillars
        assert (np.count_nonzero(near & (occ[:, 2] > 0.5)) > 5) == pillar, path
    # Another rate (the 4.5 s slip-ring sweep): ticks along the pose stream.
    res, result = _replay(str(flight), "--resimulate", "--sensor", "hokuyo-slipring", "--out",
                          str(tmp_path / "hokuyo"))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert result["scans_resimulated"] == 1  # one 4.5 s sweep in a 3 s flight
    assert result["rate_hz"] == pytest.approx(40.0 / 180.0)


def test_resimulate_refuses_a_sim_recording(tmp_path: Path) -> None:
    prof = profile_as_dict(load_profile("sim"))
    path = tmp_path / "flight.mcap"
    writer = FlightWriter(path, "uav1", {"profile": {"name": "sim", "json": json.dumps(prof)}})
    writer.write("pose/truth", _lab_poses(1)[0], 1.0)
    writer.close()
    res, _ = _replay(str(path), "--resimulate", "--out", str(tmp_path / "out"))
    assert res.returncode == 2 and "not a HIL recording" in res.stdout + res.stderr


# --------------------------------------------------------------------------- a real HIL flight


def _fly_hil(run: Path) -> subprocess.CompletedProcess[str]:
    """A short ``flexhil up --profile hil`` mission through the lab stand-in (security off:
    the session's FLEXHIL_SECURITY__MODE), recorded to ``run/flight.mcap``."""
    from tests_support import free_port  # type: ignore[import-not-found]

    bind, remote, cmd = free_port("udp"), free_port("udp"), free_port("udp")
    links = (f"[{{bind_host: 127.0.0.1, bind_port: {bind}, remote_host: 127.0.0.1, "
             f"remote_port: {remote}, name: onboard}}]")
    sets = [f"services.labsim.params.vehicle.mavlink.links={links}",
            f"services.onboard.params.connection=udpin:127.0.0.1:{remote}",
            "services.labsim.params.multicast=false",
            f"services.labsim.params.command_port={cmd}", "services.labsim.params.data_port=0",
            f"services.mocap.params.command_port={cmd}",
            "services.explorer.params.world_size_m=[3.5, 4.0]",
            "services.explorer.params.world_center_m=[-2.0, 0.0]",
            # No scan dropped from the mapper's inbox: the run's map.bt must hold the
            # recorded scans (the --only mapper rebuild's condition, too).
            "services.mapper.params.queue_scans=1000"]
    argv = [sys.executable, "-m", "services.cli", "up", "--profile", "hil", "--until", "landed",
            "--router", f"tcp/127.0.0.1:{free_port('tcp')}", "--run-dir", str(run),
            "--max-wall-s", "240", "--log-level", "INFO"]
    for s in sets:
        argv += ["--set", s]
    return subprocess.run(argv, cwd=REPO, env=_env(), capture_output=True, text=True,
                          timeout=400)


@pytest.mark.integration
@pytest.mark.slow
def test_resimulate_a_real_hil_flight_bit_for_bit(tmp_path: Path) -> None:
    run = tmp_path / "hil"
    fly = _fly_hil(run)
    assert fly.returncode == 0, fly.stdout[-3000:] + fly.stderr[-3000:]
    flight = run / "flight.mcap"
    recorded = _scans(flight)
    assert len(recorded) > 50, len(recorded)
    out = tmp_path / "resim"
    res, result = _replay(str(flight), "--resimulate", "--out", str(out))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert result["mode"] == "reproduce" and result["identical"], result
    assert result["scans_identical"] == len(recorded), result
    # The map held scans (a mapper that started too late under load would make this vacuous).
    assert result["map"]["scans_target"] > 10, result["map"]
    again = _scans(out / "flight.mcap")
    assert len(again) == len(recorded)
    assert all(_bitwise(a, b) for a, b in zip(again, recorded, strict=True))
    _assert_same_map(run / "map.bt", out / "map.bt")
    # The same real trajectory sensed by another LIDAR: same instants and poses, other scans.
    res, result = _replay(str(flight), "--resimulate", "--sensor", "generic", "--out",
                          str(tmp_path / "generic"))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    other = _scans(tmp_path / "generic" / "flight.mcap")
    assert [s.stamp for s in other] == [s.stamp for s in recorded]
    assert not any(_bitwise(a, b) for a, b in zip(other, recorded, strict=True))
    assert not result["map"]["vs_recorded_map"]["equal"]


def test_the_live_window_comes_from_the_saved_stamps_not_reception_order() -> None:
    from types import SimpleNamespace

    from common.messages import Event, MapUpdate
    from services.mapper.replay import MAP_SAVED, live_window

    def scan(t: float) -> Any:
        return SimpleNamespace(topic="scan", log_time_s=t, publish_time_s=t)

    first = MapUpdate(stamp=0.0, resolution_m=0.1, centers=np.zeros((0, 3), np.float32),
                      states=np.zeros(0, np.int8), scans_inserted=0)
    saved = Event(stamp=9.0, kind="map_saved",
                  data={"scans_inserted": 5, "first_scan_stamp": 3.0, "last_scan_stamp": 7.0})
    # The mapper subscribed before scan 3.0 went out and its empty first update reached the
    # recorder after that big scan: the reception order says the mapper missed 3.0.
    records = [scan(1.0), scan(2.0), scan(3.0),
               SimpleNamespace(topic="map/update", log_time_s=3.5, message=lambda: first),
               scan(4.0), scan(5.0), scan(6.0), scan(7.0), scan(8.0),
               SimpleNamespace(topic=MAP_SAVED, log_time_s=9.0, message=lambda: saved)]
    w = live_window(records)
    assert (w.skip, w.last, w.target) == (2, 6, 5) and w.source == MAP_SAVED + " stamps"
    # Without the stamps (older recordings) the reception-order guess is off by one.
    saved.data.pop("first_scan_stamp")
    w = live_window(records)
    assert (w.skip, w.last, w.target) == (3, None, 5)
