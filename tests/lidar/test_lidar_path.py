"""The autonomous configuration's LIDAR path as real processes on loopback: ``flexhil world
--lidar-output packets`` stands in for the VLP-16 and ``flexhil lidar`` is the only publisher
of ``scan``; and, from the specs, nothing on that path reads a simulator topic."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.bus import Bus, Router
from common.config import ZenohConfig
from common.messages import Clock, Scan
from services.registry import REGISTRY

REPO = Path(__file__).resolve().parents[2]


def _free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cli(args: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _dump(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.terminate()
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=5)
    return out[-3000:] if out else ""


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_world_packets_through_the_lidar_driver_are_the_only_scans(zenoh_endpoint, procs,
                                                                     env) -> None:
    packets_port, mav_bind, mav_remote = _free_udp(), _free_udp(), _free_udp()
    links = (f"[{{bind_host: 127.0.0.1, bind_port: {mav_bind}, remote_host: 127.0.0.1, "
             f"remote_port: {mav_remote}, name: onboard}}]")
    with Router([zenoh_endpoint]):
        world = _cli(["world", "--profile", "sim", "--connect", zenoh_endpoint, "--speed", "1",
                      "--lidar-output", "packets", "--lidar-dest", f"127.0.0.1:{packets_port}",
                      "--set", f"services.world.params.vehicle.mavlink.links={links}"], env)
        procs.append(world)
        # On sim time: the world's packets carry sim time, the session clock of this profile.
        lidar = _cli(["lidar", "--profile", "sim", "--connect", zenoh_endpoint, "--host",
                      "127.0.0.1", "--port", str(packets_port), "--stamp-source", "sensor"],
                     env)
        procs.append(lidar)
        cfg = ZenohConfig(mode="client", connect=[zenoh_endpoint])
        with Bus(cfg, service="probe") as bus:
            scans: list[Scan] = []
            clocks: list[Clock] = []
            lock = threading.Lock()

            def on_scan(m: Scan) -> None:
                with lock:
                    scans.append(m)

            bus.subscribe("scan", on_scan, Scan)
            bus.subscribe("clock", clocks.append, Clock)
            assert bus.wait_alive("world", timeout_s=60), _dump(world)
            assert bus.wait_alive("lidar", timeout_s=60), _dump(lidar)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and len(scans) < 5:
                time.sleep(0.1)
            with lock:
                got = list(scans)
            assert len(got) >= 5, _dump(lidar) + _dump(world)
    for s in got:
        # Every scan is the driver's: no pose, the VLP-16's whole sweep, on sim time.
        assert s.sensor_pose is None and s.sensor_model == "vlp16"
        assert len(s.points) == 28800 and s.times_s.max() == 0.0
        assert abs(s.stamp - round(s.stamp, 1)) < 1e-4
    assert [s.seq for s in got] == list(range(got[0].seq, got[0].seq + len(got)))
    assert clocks and abs(clocks[-1].stamp - got[-1].stamp) < 2.0


NAVIGATION = ("slam", "mapper", "explorer", "global_planner", "local_planner", "onboard")


def test_the_lidar_path_reads_no_simulator_topic() -> None:
    """The driver subscribes nothing; ``scan``'s only publishers are the world and the driver,
    so with ``lidar.output: packets`` every ``scan`` a navigation service reads is the
    driver's (the process test above shows the world then publishes none)."""
    lidar = REGISTRY.get("lidar")
    assert lidar.subscribes == () and lidar.publishes == ("scan",)
    assert set(REGISTRY.roles("scan")["publishes"]) == {"world", "lidar"}
    readers = set(REGISTRY.roles("scan")["subscribes"])
    assert readers & set(NAVIGATION) == {"slam", "mapper"}
