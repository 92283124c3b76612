"""``flexhil view`` against real traffic: a real mapper's deltas over real Zenoh on loopback.

The view runs as the CLI (a child process) serving rerun's web viewer and saving what it logs
to an ``.rrd``; the test publishes scans of a small forest (six trunks and the ground) to a
real ``flexhil mapper``, plus poses, paths, a goal and the onboard and explorer state.  Then:

- the ``.rrd`` is read back with rerun's own reader: every map tile, the vehicle, trail, scan,
  paths, goal and status are there, and map tiles were sent again only when they changed;
- (slow, needs Debian's ``chromium``) the page is loaded in headless Chromium (WebGL from
  SwiftShader), which connects to the relay; a screenshot, saved in the test's directory,
  shows the map's height colours and the vehicle's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.bus import Bus, Router
from common.config import ZenohConfig
from common.messages import (
    Clock,
    ExploreStatus,
    Goal,
    MapUpdate,
    OnboardState,
    Pose,
    Scan,
    Transform,
)
from common.messages import Path as PathMsg

pytestmark = [pytest.mark.integration]
pytest.importorskip("rerun", reason="flexhil view needs rerun-sdk: pip install 'flexhil[ground]'")

REPO = Path(__file__).resolve().parents[2]
TRUNKS = [(2.0, 1.0), (3.5, -1.5), (5.0, 2.0), (6.5, -0.5), (8.0, 1.5), (4.0, 3.5)]
TRUNK_R = 0.2
TRUNK_H = 4.0


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def _env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e["PYTHONUNBUFFERED"] = "1"
    return e


def forest_scan(i: int, x: float, y: float, z: float = 1.5) -> Scan:
    """What a sensor at (x, y, z), yaw 0, sees of :data:`TRUNKS` and the ground (sensor frame).

    Each trunk's half facing the sensor is sampled every 5 cm of height and 10 degrees of
    arc; the ground in a 6 m disc.  Not a ray caster: enough for a map with trunks."""
    rng = np.random.default_rng(i)
    pts = []
    for cx, cy in TRUNKS:
        facing = np.arctan2(y - cy, x - cx)
        a = facing + np.radians(np.arange(-80, 81, 10))
        h = np.arange(0.0, TRUNK_H, 0.05)
        A, H = np.meshgrid(a, h)
        pts.append(np.stack([cx + TRUNK_R * np.cos(A).ravel(), cy + TRUNK_R * np.sin(A).ravel(),
                             H.ravel()], axis=1))
    r = 6.0 * np.sqrt(rng.uniform(0, 1, 2000))
    t = rng.uniform(-np.pi, np.pi, 2000)
    pts.append(np.stack([x + r * np.cos(t), y + r * np.sin(t), np.full(2000, 0.02)], axis=1))
    world = np.concatenate(pts)
    local = (world - [x, y, z]).astype(np.float32)
    return Scan(stamp=10.0 + 0.2 * i, points=local, times_s=np.zeros(len(local), np.float32),
                sensor_pose=Transform(position=(x, y, z)), sensor_model="test",
                max_range_m=30.0, seq=i)


class LiveView:
    """A router, a real mapper and a ``flexhil view`` child; a test bus publishes."""

    def __init__(self, tmp: Path) -> None:
        from tests_support import free_port  # type: ignore[import-not-found]

        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
        self.rrd = tmp / "view.rrd"
        self.router = Router([self.endpoint]).__enter__()
        self.bus = Bus(ZenohConfig(mode="client", connect=[self.endpoint]), service="tester")
        self.bus.open()
        self.procs: list[subprocess.Popen[bytes]] = []
        self.view_log = tmp / "view.log"
        self.view = self._spawn(self.view_log, "view", "--profile", "sim", "--mode", "client",
                                "--connect", self.endpoint, "--port", "0", "--grpc-port", "0",
                                "--save", str(self.rrd), "--log-level", "INFO")
        self.updates: list[MapUpdate] = []
        try:
            if not self.bus.wait_alive("view", timeout_s=90.0):
                raise AssertionError("the view never declared alive/view:\n" + self.logs())
            # Subscribed before the mapper starts: its first update is the (empty) full dump.
            self.bus.subscribe("map/update", self.updates.append, MapUpdate)
            self.mapper = self._spawn(
                tmp / "mapper.log", "mapper", "--profile", "sim", "--mode", "client",
                "--connect", self.endpoint, "--fresh",
                "--set", f"services.mapper.params.data_dir={tmp / 'mapper'}",
                "--set", "services.mapper.params.reserve_mb=8",
                "--set", "services.mapper.params.queue_scans=1000")
            deadline = time.monotonic() + 90
            while not self.updates and time.monotonic() < deadline:
                time.sleep(0.05)
            assert self.updates, "the mapper never published its first map/update\n" \
                + self.logs()
        except BaseException:
            self.close()
            raise
        self.url = self._url()

    def _spawn(self, log: Path, *args: str) -> subprocess.Popen[bytes]:
        with log.open("wb") as f:
            p = subprocess.Popen(_cli(*args), cwd=self.tmp, env=_env(), stdout=f,
                                 stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        return p

    def _url(self) -> str:
        for line in self.view_log.read_text().splitlines():
            if line.startswith("view: http://"):
                return line.split(" ", 1)[1].strip()
        raise AssertionError("the view printed no URL:\n" + self.logs())

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
                         for p in sorted(self.tmp.glob("*.log")))

    def fly(self, steps: int = 12) -> list[MapUpdate]:
        """A short flight: scans to the mapper, the rest of the mission's traffic to the view."""
        updates = self.updates
        b = self.bus
        b.publish("onboard/state", OnboardState(stamp=9.0, state="HOVER", previous="TAKEOFF",
                                                armed=True, mode="OFFBOARD"))
        b.publish("explore/goal", Goal(stamp=9.0, goal_id=1, position=(9.0, 0.0, 1.5)))
        b.publish("path/global", PathMsg(stamp=9.0, waypoints=np.array(
            [[0.0, 0.0, 1.5], [4.5, 0.5, 1.5], [9.0, 0.0, 1.5]]), goal_id=1))
        for i in range(steps):
            x = 0.4 * i
            b.publish("scan", forest_scan(i, x, 0.0))
            for k in range(10):  # 50 Hz poses between scans
                t = 10.0 + 0.2 * i + 0.02 * k
                b.publish("clock", Clock(stamp=t, wall_time=time.time()))  # the mapper's time
                b.publish("pose/truth", Pose(stamp=t, position=(x + 0.04 * k, 0.0, 1.5),
                                             orientation=(0.0, 0.0, 0.0, 1.0),
                                             velocity_mps=(2.0, 0.0, 0.0)))
                time.sleep(0.02)
            b.publish("path/local", PathMsg(stamp=10.0 + 0.2 * i, source="local",
                                            waypoints=np.array([[x, 0.0, 1.5],
                                                                [x + 1.0, 0.2, 1.5]])))
            b.publish("explore/status", ExploreStatus(stamp=10.0 + 0.2 * i,
                                                      coverage=0.05 * i, candidates=12 - i))
        b.publish("onboard/state", OnboardState(stamp=12.5, state="FLIGHT", previous="HOVER",
                                                armed=True, mode="OFFBOARD", waypoint_index=1,
                                                waypoints_left=1))
        # Scans are drop-QoS: under load the link may lose one.  Wait until every scan is in,
        # or none has come for 3 s; the view is judged against the deltas the mapper sent.
        deadline = time.monotonic() + 60
        last, quiet_since = -1, time.monotonic()
        while time.monotonic() < deadline:
            now_in = updates[-1].scans_inserted
            if now_in >= steps:
                break
            if now_in != last:
                last, quiet_since = now_in, time.monotonic()
            elif time.monotonic() - quiet_since > 3.0:
                break
            time.sleep(0.1)
        assert updates[-1].scans_inserted >= steps - 2, self.logs()
        return updates

    def stop_view(self) -> dict[str, Any]:
        """SIGTERM the view (it flushes the .rrd) and return the stats it printed."""
        os.killpg(self.view.pid, signal.SIGTERM)
        rc = self.view.wait(timeout=60)
        out = self.view_log.read_text()
        assert rc == 0, self.logs()
        return json.loads(out[out.index("\n{") + 1:])

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
        self.bus.close()
        self.router.__exit__(None, None, None)


def rrd_rows(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Every row of a ``.rrd`` by entity path, read with rerun's own reader."""
    import rerun as rr

    store = rr.chunk.RrdReader(path).stream().collect()
    rows: dict[str, list[dict[str, Any]]] = {}
    for chunk in store.stream():
        batch = chunk.to_record_batch().to_pylist()
        rows.setdefault(str(chunk.entity_path), []).extend(batch)
    return rows


def _check_stream(rows: dict[str, list[dict[str, Any]]], updates: list[MapUpdate]) -> None:
    tiles = {p: r for p, r in rows.items() if p.startswith("/world/map/tiles/")}
    assert len(tiles) >= 4, sorted(rows)
    # The newest version of every tile holds the mapper's occupied cells of that tile.
    newest = {p: r[-1]["Boxes3D:centers"] for p, r in tiles.items()}
    drawn = np.concatenate([np.asarray(c, np.float32).reshape(-1, 3) for c in newest.values()
                            if c])
    occupied: dict[tuple[int, ...], bool] = {}
    for u in updates:
        if u.full:
            occupied.clear()
        for c, s in zip(np.floor(u.centers / u.resolution_m).astype(int), u.states):
            occupied[tuple(c)] = s == 1
    want = {k for k, v in occupied.items() if v}
    got = {tuple(k) for k in np.floor(drawn / updates[0].resolution_m).astype(int)}
    assert got == want and len(want) > 500
    # Incremental: far fewer tile sends than updates times tiles (a full resend each time).
    sends = sum(len(r) for r in tiles.values())
    assert sends < len(updates) * len(tiles)
    # Every height is there: trunks from the ground up to their 4 m.
    assert drawn[:, 2].min() < 0.2 and drawn[:, 2].max() > 3.5
    for path in ("/world/vehicle", "/world/trail", "/world/scan", "/world/path/global",
                 "/world/path/local", "/world/goal", "/status", "/log", "/plots/coverage_pct",
                 "/world/vehicle/body"):
        assert path in rows, (path, sorted(rows))
    # The vehicle is redrawn at 20 Hz: its last frame is one period (0.1 m at 2 m/s) behind
    # the last pose (4.76 m), a little more if the link dropped the last poses (drop-QoS).
    x, y = np.asarray(rows["/world/vehicle"][-1]["Transform3D:translation"]).ravel()[:2]
    assert 4.2 <= x <= 4.77 and abs(y) < 1e-6
    assert "FLIGHT" in str(rows["/status"][-1]["TextDocument:text"])


def test_the_view_streams_a_real_mappers_map_incrementally(tmp_path: Path) -> None:
    lv = LiveView(tmp_path)
    try:
        updates = lv.fly()
        time.sleep(1.0)  # the view's last draws
        stats = lv.stop_view()
    finally:
        lv.close()
    assert stats["map_updates"] == len(updates) and stats["decode_errors"] == {}
    assert stats["map_occupied_cells"] > 500
    rows = rrd_rows(lv.rrd)
    _check_stream(rows, updates)
    # Incremental: with each delta only its newly occupied cells went out (the added layer);
    # tiles followed once dirty for refresh_s.  Far less than the whole map per delta.
    added = sum(len(r["Boxes3D:centers"]) for r in rows["/world/map/added"])
    assert added == stats["cells_added"] > 0
    assert stats["map_update_bytes_p50"] < stats["map_full_bytes_now"] / 4
    assert stats["map_bytes_per_update"] < stats["map_full_bytes_now"]


# Colours the screenshot must show (RGB): the height ramp's (the ground is its low end, dark
# purple; trunks run up through blue and teal), the vehicle's body.
_MAP_RGB = [(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98)]
_VEHICLE_RGB = (255, 0, 200)


def _count_near(img: np.ndarray, rgb: tuple[int, int, int], tol: float = 60.0) -> int:
    d = np.linalg.norm(img[:, :, :3].astype(np.float64) - rgb, axis=2)
    return int(np.count_nonzero(d < tol))


@pytest.mark.slow
def test_headless_chromium_shows_the_map_and_the_vehicle(tmp_path: Path) -> None:
    from headless_chromium import (  # type: ignore[import-not-found]
        INSTALL_HINT,
        HeadlessChromium,
        chromium_binary,
    )

    if chromium_binary() is None:
        pytest.skip(f"no chromium: {INSTALL_HINT}")
    from PIL import Image

    lv = LiveView(tmp_path)
    shot = tmp_path / "view.png"
    try:
        lv.fly()
        with HeadlessChromium(tmp_path / "chromium") as browser:
            browser.open(lv.url)
            grpc = lv.url.split("%3A")[-1].split("%2F")[0]  # the relay's port
            assert browser.wait_console("Adding new log receiver", 90.0), browser.console[-20:]
            assert any(grpc in line for line in browser.console
                       if "log receiver" in line), browser.console[-20:]
            # Software rendering of a few thousand boxes takes a few frames: poll until the
            # map's and the vehicle's colours are on screen, or give up at the deadline.
            deadline = time.monotonic() + 120
            counts: dict[str, int] = {}
            while time.monotonic() < deadline:
                browser.pump(2.0)
                img = np.asarray(Image.open(browser.screenshot(shot)).convert("RGB"))
                counts = {"map": sum(_count_near(img, c, 40.0) for c in _MAP_RGB),
                          "vehicle": _count_near(img, _VEHICLE_RGB, 70.0)}
                if counts["map"] > 2000 and counts["vehicle"] > 30:
                    break
            assert counts["map"] > 2000 and counts["vehicle"] > 30, (counts, shot)
            assert not browser.exceptions, browser.exceptions[:3]
    finally:
        lv.close()
    print(f"screenshot: {shot}")


def test_view_of_a_recording_saves_every_entity_without_serving(tmp_path: Path) -> None:
    """``flexhil view --recording F --no-serve --save X.rrd``: a flight.mcap to rerun's file."""
    from common.messages import Event, MissionCmd
    from services.supervisor.flight import FlightWriter

    path = tmp_path / "flight.mcap"
    w = FlightWriter(path, "uav1", {"profile": {"json": json.dumps({"pose_source": "mocap"})}})
    cells = np.array([[0.05, 0.05, 0.05], [2.05, 0.05, 1.05], [0.05, 0.05, 3.95]], np.float32)
    w.write("map/update", MapUpdate(stamp=1.0, resolution_m=0.1, centers=cells,
                                    states=np.ones(3, np.int8), seq=1, full=True), 1.0)
    w.write("map/update", MapUpdate(stamp=1.2, resolution_m=0.1, centers=cells[:1],
                                    states=np.array([-1], np.int8), seq=2), 1.2)
    for i in range(50):  # mocap: the recorded profile's pose source drives the vehicle
        w.write("pose/mocap", Pose(stamp=1.0 + 0.1 * i, position=(0.1 * i, 0.0, 1.0),
                                   orientation=(0.0, 0.0, 0.0, 1.0), source="mocap"),
                1.0 + 0.1 * i)
    w.write("mission/cmd", MissionCmd(stamp=1.8e9, command="takeoff"), 1.1)
    w.write("event/collision", Event(stamp=3.0, kind="collision", detail="tree 1"), 3.0)
    w.close()
    rrd = tmp_path / "flight.rrd"
    res = subprocess.run(_cli("view", "--recording", str(path), "--no-serve", "--save", str(rrd)),
                         cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "view: http" not in res.stdout  # nothing served
    stats = json.loads(res.stdout[res.stdout.index("\n{") + 1:])
    assert stats["map_updates"] == 2 and stats["map_occupied_cells"] == 2
    rows = rrd_rows(rrd)
    # The full dump drew two tiles at once; the delta freed a cell, its tile redrawn at the end.
    tile = rows["/world/map/tiles/0_0"]
    assert len(tile[0]["Boxes3D:centers"]) == 2 and len(tile[-1]["Boxes3D:centers"]) == 1
    assert len(rows["/world/map/tiles/1_0"][-1]["Boxes3D:centers"]) == 1
    assert np.allclose(np.asarray(rows["/world/vehicle"][-1]["Transform3D:translation"]).ravel(),
                       [4.9, 0.0, 1.0], atol=1e-4)
    texts = " ".join(str(r["TextLog:text"]) for r in rows["/log"])
    assert "takeoff" in texts and "tree 1" in texts
    # One kind of time line: the wall-clock command did not turn the sim one into epoch time.
    assert "changed type" not in res.stderr


def test_the_supervisor_starts_the_view_before_the_services_and_stops_it(tmp_path: Path) -> None:
    """``flexhil up/demo --view``: the view is a child of the supervisor; its page is served
    (rerun's web viewer from the wheel) while the supervisor runs, and gone after."""
    import urllib.request

    from tests_support import free_port  # type: ignore[import-not-found]

    from services.supervisor.supervisor import Supervisor

    sup = Supervisor("sim", router_listen=f"tcp/127.0.0.1:{free_port('tcp')}",
                     run_dir=tmp_path / "run", services=[], drive_mission=False,
                     view=["--port", "0", "--grpc-port", "0"])
    try:
        sup.start()
        assert sup.view_url.startswith("http://127.0.0.1:"), list((tmp_path / "run").rglob("*"))
        with urllib.request.urlopen(sup.view_url, timeout=30) as page:
            html = page.read().decode(errors="replace")
        assert "rerun" in html.lower() and "wasm" in html.lower()
        assert sup.bus is not None and sup.bus.wait_alive("view", timeout_s=60.0)
    finally:
        sup.shutdown()
    assert sup.viewer is not None and not sup.viewer.running()


def test_a_taken_port_is_a_clear_error(tmp_path: Path) -> None:
    import socket

    from common.errors import SupervisorError
    from services.supervisor.view import RerunSink

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(SupervisorError, match="--port 0 picks a free port"):
            RerunSink(web_port=taken, grpc_port=0)
        with pytest.raises(SupervisorError, match="--grpc-port 0 picks a free port"):
            RerunSink(web_port=0, grpc_port=taken)
