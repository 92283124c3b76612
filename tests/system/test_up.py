"""`flexhil up` end to end: every service a real process, a real router, real MAVLink and NatNet.

Short missions (a small exploration box) so the suite stays within CI's budget; the outcome is
read back from the run directory's ``summary.json``, ``trajectory.tum`` and ``map.bt``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tests_support import free_port  # type: ignore[import-not-found]

REPO = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _up(profile: str, run_dir: Path, sets: list[str], *extra: str, timeout_s: float = 600
        ) -> subprocess.CompletedProcess[str]:
    router = f"tcp/127.0.0.1:{free_port('tcp')}"
    argv = [sys.executable, "-m", "services.cli", "up", "--profile", profile, "--until",
            "landed", "--router", router, "--run-dir", str(run_dir), "--log-level", "INFO",
            *extra]
    for s in sets:
        argv += ["--set", s]
    # The profiles' own security defaults (hil: mTLS), not the test session's plain override.
    env = {k: v for k, v in os.environ.items() if k != "FLEXHIL_SECURITY__MODE"}
    return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
                          env=env)


def _logs(run_dir: Path) -> str:
    out = []
    for f in sorted((run_dir / "logs").glob("*.log")):
        lines = f.read_text(errors="replace").splitlines()
        out.append(f"== {f.name}\n" + "\n".join(lines[-15:]))
    return "\n".join(out)[-12000:]


def _mavlink_sets(service: str) -> list[str]:
    """Free UDP ports for the autopilot's onboard link and the onboard's end of it."""
    bind, remote = free_port("udp"), free_port("udp")
    links = (f"[{{bind_host: 127.0.0.1, bind_port: {bind}, remote_host: 127.0.0.1, "
             f"remote_port: {remote}, name: onboard}}]")
    return [f"services.{service}.params.vehicle.mavlink.links={links}",
            f"services.onboard.params.connection=udpin:127.0.0.1:{remote}"]


def _tum_file(path: Path) -> np.ndarray:
    rows = [list(map(float, line.split())) for line in path.read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    arr = np.asarray(rows)
    return arr[np.argsort(arr[:, 0], kind="stable")]


def _tum(run_dir: Path) -> np.ndarray:
    rows = [list(map(float, line.split())) for line in
            (run_dir / "trajectory.tum").read_text().splitlines() if line.strip()]
    arr = np.asarray(rows)
    assert arr.ndim == 2 and arr.shape[1] == 8, arr.shape
    assert np.all(np.diff(arr[:, 0]) > 0), "TUM stamps must increase"
    q = arr[:, 4:8]
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-3)
    return arr


def _octomap_cells(path: Path) -> tuple[int, np.ndarray]:
    import octomap

    tree = octomap.OcTree(0.1)
    assert tree.readBinary(str(path).encode()), f"octomap cannot read {path}"
    occ = []
    for it in tree.begin_leafs():
        if tree.isNodeOccupied(it):
            occ.append(it.getCoordinate())
    return tree.size(), np.asarray(occ).reshape(-1, 3)


def test_sim_short_mission(tmp_path: Path) -> None:
    run = tmp_path / "sim"
    sets = [*_mavlink_sets("world"),
            "services.explorer.params.world_size_m=[8.0, 8.0]",
            # No scan dropped from the mapper's inbox on a loaded machine: the map rebuilt from
            # the recording must hold the same scans (a dropped one is not identifiable).
            "services.mapper.params.queue_scans=1000"]
    res = _up("sim", run, sets, "--speed", "2", "--max-wall-s", "420")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:] + _logs(run)
    assert f"run directory: {run}" in res.stdout  # flexhil up says where its files go
    summary = json.loads((run / "summary.json").read_text())
    assert summary["outcome"] == "complete", (summary, _logs(run))
    assert summary["collisions"] == 0
    assert summary["coverage"] >= 0.9, summary
    assert summary["flight_time_s"] > 5 and summary["path_length_m"] > 2
    traj = _tum(run)
    assert traj[:, 3].max() > 1.0  # it flew
    assert summary["states"][-1] in ("LANDED", "DISARMED")
    size, occ = _octomap_cells(run / "map.bt")
    assert size > 1000 and len(occ) > 100  # trunks and ground in the map OctoMap reads
    _check_recording(run, summary)


def _check_recording(run: Path, summary: dict) -> None:
    """The run's flight.mcap (issue 17): every topic, nothing lost, the map rebuilt from it."""
    from services.occupancy import bt
    from services.supervisor.flight import FlightReader

    rec = summary["recorder"]
    assert rec["cpu_percent_of_core"] > 0 and rec["mb_per_min"] > 0, rec
    assert rec["dropped"] == {} and rec["decode_errors"] == {}, rec
    # Counts equal the publishers' own (each service logs them when it stops); a service killed
    # after the grace period leaves its topics out.  Scans are `drop` topics: Zenoh may drop
    # one on the publisher's side under congestion, before any subscriber sees it.
    published = rec["published"]
    assert {"clock", "pose/truth", "path/local", "onboard/state", "mission/cmd"} <= set(published)
    missed = dict(rec["missed"])
    # `drop` topics (scans, and poses since they are latest-value: issue 15) may lose samples
    # on a loaded 2-core machine before any subscriber sees them: the recorder's link dropped
    # 14 of 762 scans with a full suite beside it.  Every `block` topic must arrive whole.
    from common import topics

    missed_scans = missed.get("scan", 0)
    for name in [t for t in missed if (row := topics.find(t)) and row.qos.congestion == "drop"]:
        assert missed.pop(name) <= max(2, 0.05 * published.get(name, 0)), (name, rec)
    assert missed == {}, rec
    reader = FlightReader(run / "flight.mcap")
    assert reader.info.finished and not reader.info.truncated
    for topic in ("clock", "pose/truth", "scan", "map/update", "explore/goal",
                  "explore/status", "path/global", "path/local", "onboard/state", "mission/cmd",
                  "event/map_saved"):
        assert reader.info.counts.get(topic, 0) > 0, (topic, reader.info.counts)
    assert reader.info.counts == rec["written"]
    assert reader.info.profile["services"]["mapper"]["params"]["data_dir"].endswith("mapper")
    out = run / "rebuilt"
    res = subprocess.run([sys.executable, "-m", "services.cli", "replay",
                          str(run / "flight.mcap"), "--only", "mapper", "--out", str(out)],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert "{" in res.stdout, res.stdout[-3000:] + res.stderr[-3000:]
    rebuilt = json.loads(res.stdout[res.stdout.index("{"):res.stdout.rindex("}") + 1])
    # Exit 1 says the rebuild cannot equal the live map (the recording lacks scans it held).
    assert res.returncode == (0 if rebuilt["consistent"] else 1), (
        res.stdout[-3000:] + res.stderr[-3000:])
    res_a, keys_a, occ_a = bt.decode((run / "map.bt").read_bytes())
    res_b, keys_b, occ_b = bt.decode((out / "map.bt").read_bytes())
    assert res_a == res_b
    # The recorded scans are the ones the live mapper inserted (same count, same order), so the
    # goal is the same map cell for cell, which tests/supervisor/test_recording.py asserts on a
    # quiet mapper.  Under a loaded full mission the live map was seen to differ from a rebuild
    # in ~210 of 1.4 M cells (issue 17 note: the live map is not yet a pure function of its
    # scans); here the rebuild must agree on all but 0.1 % of the cells.  Scans are a drop
    # topic: when the recorder missed one the live map holds, the rebuild must say so
    # (consistent: false, one scan short) and may differ by that scan's cells (1 %).
    a = {tuple(k): o for k, o in zip(keys_a.tolist(), occ_a.tolist())}
    b = {tuple(k): o for k, o in zip(keys_b.tolist(), occ_b.tolist())}
    cells = set(a) | set(b)
    differ = sum(1 for k in cells if a.get(k) != b.get(k))
    short = rebuilt["scans_target"] - rebuilt["scans_inserted"]
    assert rebuilt["consistent"] == (short == 0) and 0 <= short <= missed_scans, rebuilt
    bound = 0.001 if short == 0 else 0.01
    assert len(cells) > 1000 and differ <= bound * len(cells), (
        f"rebuilt map differs from the run's in {differ} of {len(cells)} cells\n"
        + res.stdout[-2000:])


def _slam_summary(run_dir: Path) -> dict:
    """The slam service's final figures (its last ``slam summary: {json}`` log line)."""
    lines = [ln for ln in (run_dir / "logs" / "slam.log").read_text().splitlines()
             if "slam summary: " in ln]
    assert lines, "the slam service logged no summary"
    return json.loads(lines[-1].split("slam summary: ", 1)[1])


def test_sim_slam_short_mission(tmp_path: Path) -> None:
    # Navigation, mapping and the onboard fly on pose/estimate; the simulator's truth only
    # seeds SLAM at hand-off and measures its error.
    run = tmp_path / "sim-slam"
    sets = [*_mavlink_sets("world"),
            "services.explorer.params.world_size_m=[8.0, 8.0]"]
    res = _up("sim-slam", run, sets, "--speed", "0.5", "--max-wall-s", "600", timeout_s=720)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:] + _logs(run)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["outcome"] == "complete", (summary, _logs(run))
    assert summary["collisions"] == 0
    assert summary["coverage"] >= 0.9, summary
    traj = _tum(run)  # the estimate's trajectory: the profile's pose topic
    assert traj[:, 3].max() > 1.0
    slam = _slam_summary(run)
    assert slam["scans"] > 100 and slam["error_samples"] > 100, slam
    assert slam["health"].get("lost", 0) == 0, slam
    # Estimate vs truth at every scan stamp, no alignment (the start pose is handed over).
    assert slam["error_rmse_m"] < 0.10 and slam["error_max_m"] < 0.25, slam
    # flexhil evaluate's figures (evo, from the recorded TUM files) agree with the service's
    # own: two computations of one error, one of them the field's tool.
    assert (run / "trajectory_est.tum").is_file() and (run / "trajectory_gt.tum").is_file()
    assert summary["ate_unaligned_rmse_m"] == pytest.approx(slam["error_rmse_m"], abs=0.02), (
        summary, slam)
    assert summary["ate_rmse_m"] <= summary["ate_unaligned_rmse_m"] + 1e-3
    assert summary["rpe_trans_pct"] is not None and summary["rpe_trans_pct"] < 10.0
    # The demo target is 0.95 (issue 14); a short, loaded run erodes more thin trunks.
    assert summary["map_agreement"] >= 0.85, summary
    assert summary["slam_lost_s"] == 0.0
    assert (run / "evaluation.png").is_file()
    _, occ = _octomap_cells(run / "map.bt")
    assert len(occ) > 100  # the map, built from SLAM's de-skewed, estimate-posed scans


def _lab_sets(tmp_path: Path) -> list[str]:
    """A short mission through the lab stand-in on free loopback ports."""
    cmd_port = free_port("udp")
    return [*_mavlink_sets("labsim"),
            "services.labsim.params.multicast=false",
            f"services.labsim.params.command_port={cmd_port}",
            "services.labsim.params.data_port=0",
            # The bridge keeps the profile's connection (auto) and follows the stand-in's
            # advertised unicast stream, as it would a real Motive's.
            f"services.mocap.params.command_port={cmd_port}",
            # A corner of the lab with pillar-1 and pillar-2 between the start and the rest.
            "services.explorer.params.world_size_m=[3.5, 4.0]",
            "services.explorer.params.world_center_m=[-2.0, 0.0]",
            # The hil profiles are mtls by default: the material is created on first use.
            f"security.dir={tmp_path / 'security'}"]

def test_hil_short_mission_through_the_lab_stand_in(tmp_path: Path) -> None:
    run = tmp_path / "hil"
    res = _up("hil", run, _lab_sets(tmp_path), "--max-wall-s", "420")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:] + _logs(run)
    # The mission went through a real router process with TLS and the access rules on.
    router_log = (run / "logs" / "router.log").read_text()
    assert "tls/127.0.0.1:" in router_log and "access control on" in router_log, router_log
    assert (tmp_path / "security" / "keys" / "onboard.uav1.key").stat().st_mode & 0o077 == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["outcome"] == "complete", (summary, _logs(run))
    assert summary["collisions"] == 0
    # hil signs MAVLink by default (issue 15): both ends signed, and nothing either refused.
    assert "MAVLink signing on, key" in res.stdout
    onboard_log = (run / "logs" / "onboard.log").read_text()
    labsim_log = (run / "logs" / "labsim.log").read_text()
    assert "(px4, signed)" in onboard_log and "(signed)" in onboard_log, onboard_log[-2000:]
    assert ", signed" in labsim_log, labsim_log[-2000:]
    assert "MAVLink signing:" not in onboard_log + labsim_log
    traj = _tum(run)
    assert traj[:, 3].max() > 0.8
    # The map holds the pillars, though the lab is empty: scans were simulated at mocap poses.
    _, occ = _octomap_cells(run / "map.bt")
    for px, py in ((-1.0, 1.2), (-1.0, -1.2)):
        near = occ[(np.hypot(occ[:, 0] - px, occ[:, 1] - py) < 0.35) & (occ[:, 2] > 0.5)]
        assert len(near) > 5, f"pillar at ({px}, {py}) not in the map"
        # ... and the vehicle kept clear of them (body radius 0.35 m + pillar 0.15 m).
        assert np.hypot(traj[:, 1] - px, traj[:, 2] - py).min() > 0.5


def test_hil_slam_short_mission_through_the_lab_stand_in(tmp_path: Path) -> None:
    # The twin's LIDAR at the mocap pose, the autopilot's IMU over MAVLink, navigation on
    # SLAM's estimate; mocap is the ground truth it is judged against.
    run = tmp_path / "hil-slam"
    res = _up("hil-slam", run, _lab_sets(tmp_path), "--max-wall-s", "420")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:] + _logs(run)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["outcome"] == "complete", (summary, _logs(run))
    assert summary["collisions"] == 0
    assert summary["truth_topic"] == "pose/mocap"
    onboard_log = (run / "logs" / "onboard.log").read_text()
    assert "onboard: pose from pose/estimate" in onboard_log
    slam = _slam_summary(run)
    assert slam["scans"] > 50 and slam["health"].get("lost", 0) == 0, slam
    assert slam["predicted"] > slam["scans"], slam  # carried forward on the autopilot's IMU
    # The IMU came from the lab stand-in's autopilot, through the onboard, not a simulator.
    inputs = _inputs(run)
    assert inputs["slam"]["imu"] > 500, inputs["slam"]
    assert _published(run)["onboard"].get("imu", 0) >= inputs["slam"]["imu"]
    # Judged against mocap with evo.  Horizontally the walls and pillars hold the estimate
    # to centimetres; height is weakly observed by a level VLP-16 in a 3 m room (floor and
    # ceiling only at grazing angles beyond 4.5 m) and drifts by decimetres (issue 14 note),
    # so the horizontal error is the bound here.
    assert summary["ate_rmse_m"] is not None and summary["rpe_trans_pct"] is not None, summary
    est, gt = (_tum_file(run / f"trajectory_{k}.tum") for k in ("est", "gt"))
    inside = (est[:, 0] > gt[0, 0]) & (est[:, 0] < gt[-1, 0])
    err_xy = np.hypot(*(est[inside, i] - np.interp(est[inside, 0], gt[:, 0], gt[:, i])
                        for i in (1, 2)))
    assert inside.sum() > 100 and np.sqrt(np.mean(err_xy ** 2)) < 0.10, err_xy.max()
    assert summary["map_agreement"] is not None and summary["map_agreement"] >= 0.85, summary
    traj = _tum(run)
    assert traj[:, 3].max() > 0.8


def _tagged(run_dir: Path, tag: str) -> dict[str, dict[str, int]]:
    """Per service, the JSON after ``tag`` on its last tagged log line."""
    out: dict[str, dict[str, int]] = {}
    for f in (run_dir / "logs").glob("*.log"):
        lines = [ln for ln in f.read_text(errors="replace").splitlines() if tag in ln]
        if lines:
            out[f.stem] = json.loads(lines[-1].split(tag, 1)[1])
    return out


def _inputs(run_dir: Path) -> dict[str, dict[str, int]]:
    return _tagged(run_dir, "subscribed=")


def _published(run_dir: Path) -> dict[str, dict[str, int]]:
    return _tagged(run_dir, "published=")


def test_autonomous_navigation_hears_nothing_from_the_simulator(tmp_path: Path) -> None:
    # The simulator stands in for the VLP-16 (UDP packets) and the flight controller (signed
    # MAVLink) only: what every navigation service subscribed, and what reached it, proves
    # that no simulator topic fed the navigation.
    run = tmp_path / "autonomous"
    lidar_port = free_port("udp")
    sets = [*_mavlink_sets("world"),
            f"services.world.params.lidar.packets_port={lidar_port}",
            f"services.lidar.params.port={lidar_port}",
            f"security.dir={tmp_path / 'security'}"]
    res = _up("autonomous", run, sets, "--until", "forever", "--max-wall-s", "60",
              "--no-record")
    assert res.returncode in (0, 1), res.stdout[-3000:] + res.stderr[-3000:] + _logs(run)
    inputs, published = _inputs(run), _published(run)
    navigation = ("lidar", "slam", "mapper", "explorer", "global_planner", "local_planner",
                  "onboard")
    assert set(navigation) <= set(inputs), (sorted(inputs), _logs(run))
    simulator_only = {"pose/truth", "pose/mocap", "clock", "event/collision"}
    for name in navigation:
        heard = set(inputs[name])
        assert not heard & simulator_only, (name, inputs[name])
    # scan and imu are topics the world can publish too: here it published neither, so what
    # SLAM received came from the lidar driver and from the onboard's autopilot link.
    assert "scan" not in published["world"] and "imu" not in published["world"], published
    assert published["lidar"]["scan"] > 20 and 0 < inputs["slam"]["scan"] <= \
        published["lidar"]["scan"], (published, inputs["slam"])
    assert published["onboard"]["imu"] > 200 and inputs["slam"]["imu"] > 200, (
        published["onboard"], inputs["slam"])
    # SLAM started from the take-off point, not from a simulator pose.
    assert "from pose/none" in (run / "logs" / "slam.log").read_text()


def test_hil_mocap_stops_mid_flight_holds_then_lands(tmp_path: Path) -> None:
    run = tmp_path / "hil-outage"
    cmd_port = free_port("udp")
    sets = [*_mavlink_sets("labsim"),
            "services.labsim.params.multicast=false",
            f"services.labsim.params.command_port={cmd_port}",
            "services.labsim.params.data_port=0",
            "services.mocap.params.connection=unicast",
            f"services.mocap.params.command_port={cmd_port}",
            # The VLP-16 sees the whole small lab from the start, so exploration may end at
            # once: keep the drone hovering at home instead of landing, so that Motive going
            # silent 25 s after it started (take-off is at ~10 s) always happens in the air.
            "services.onboard.params.land_when_done=false",
            "services.labsim.params.outages_s=[[25.0, 100000.0]]"]
    res = _up("hil", run, sets, "--max-wall-s", "240")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:] + _logs(run)
    summary = json.loads((run / "summary.json").read_text())
    states = summary["states"]
    assert "FLIGHT" in states or "HOVER" in states
    assert "FAILSAFE_HOLD" in states, states
    assert states.index("FAILSAFE_HOLD") < len(states) - 1
    assert any(s in ("FAILSAFE_LAND", "LANDING") for s in states[states.index("FAILSAFE_HOLD"):])
    assert states[-1] in ("LANDED", "DISARMED"), states
    onboard_log = (run / "logs" / "onboard.log").read_text()
    assert "-> FAILSAFE_HOLD: pose stale" in onboard_log, _logs(run)
    assert summary["collisions"] == 0



def test_demo_writes_the_run_directory(tmp_path: Path) -> None:
    run = tmp_path / "demo"
    router = f"tcp/127.0.0.1:{free_port('tcp')}"
    argv = [sys.executable, "-m", "services.cli", "demo", "--router", router, "--run-dir",
            str(run), "--max-wall-s", "420", "--log-level", "INFO"]
    for s in _mavlink_sets("world"):
        argv += ["--set", s]
    res = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:] + _logs(run)
    summary = json.loads((run / "summary.json").read_text())
    for key in ("coverage", "flight_time_s", "path_length_m", "collisions", "wall_time_s"):
        assert key in summary
    assert summary["coverage_source"] == "ground truth"
    assert summary["coverage"] >= 0.95 and summary["collisions"] == 0, summary
    _tum(run)
    assert (run / "coverage.csv").read_text().startswith("stamp_s,coverage")
    png = (run / "report.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000
    _octomap_cells(run / "map.bt")


def test_demo_ends_on_a_collision_with_its_outcome(tmp_path: Path) -> None:
    # A board 1.2 m above the start: the take-off itself hits it.  The onboard holds after a
    # contact until an operator's `start`; the unattended demo must land and end at once
    # (outcome "collision", non-zero exit, run directory written), not wait for the wall limit.
    scene = tmp_path / "board.yaml"
    scene.write_text(
        "name: board\narea_m: [8.0, 8.0]\nbounds_height_m: 3.0\nstart: [0.0, 0.0]\n"
        "clear_radius_m: 0.0\nobjects:\n"
        "  - {name: board, kind: wall, shape: box, position: [0.0, 0.0, 1.2], "
        "size_m: [2.0, 2.0, 0.1]}\n")
    run = tmp_path / "demo"
    router = f"tcp/127.0.0.1:{free_port('tcp')}"
    argv = [sys.executable, "-m", "services.cli", "demo", "--router", router, "--run-dir",
            str(run), "--max-wall-s", "400", "--log-level", "INFO",
            "--set", f"services.world.params.scene={scene}",
            "--set", "services.explorer.params.world_size_m=[8.0, 8.0]"]
    for s in _mavlink_sets("world"):
        argv += ["--set", s]
    res = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 1, res.stdout[-3000:] + res.stderr[-3000:] + _logs(run)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["outcome"] == "collision", (summary, _logs(run))
    assert summary["collisions"] >= 1
    assert summary["collision_events"][0]["obstacle"] == "board"
    assert summary["states"][-1] in ("LANDED", "DISARMED"), summary["states"]
    assert "mission collision" in res.stdout
    assert (run / "trajectory.tum").exists() and (run / "report.png").exists()
