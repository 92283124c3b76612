"""The supervisor as a process manager (issue 16 item 1), with real processes on loopback.

Its children die with it, one supervisor per vehicle, a hung (SIGSTOPped) service is restarted
by the watchdog, and a service that keeps crashing ends in the bounded final state.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from tests_support import free_port  # type: ignore[import-not-found]

from common.errors import SupervisorError
from services.supervisor.cli import status_table
from services.supervisor.core.policy import RestartBudget
from services.supervisor.lock import VehicleLock
from services.supervisor.mission import run_mission
from services.supervisor.supervisor import Child, Supervisor

REPO = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.integration]


def _world_sets() -> list[str]:
    """Free UDP ports for the simulated autopilot and the onboard's end of its link."""
    bind, remote = free_port("udp"), free_port("udp")
    links = (f"[{{bind_host: 127.0.0.1, bind_port: {bind}, remote_host: 127.0.0.1, "
             f"remote_port: {remote}, name: onboard}}]")
    return [f"services.world.params.vehicle.mavlink.links={links}",
            f"services.onboard.params.connection=udpin:127.0.0.1:{remote}"]


#: No planner runs in these tests, so no ``path/local``: the onboard's ground-link failsafe
#: (hold after 5 s, land after 15 s without ground traffic) is off, and any landing is ours.
NO_GROUND_FAILSAFE = ["services.onboard.params.ground_hold_timeout_s=0",
                      "services.onboard.params.ground_land_timeout_s=0"]


def _router() -> str:
    return f"tcp/127.0.0.1:{free_port('tcp')}"


def _wait(cond, timeout_s: float, what: str, sup: Supervisor | None = None) -> float:  # type: ignore[no-untyped-def]
    """Poll ``cond`` (and the supervisor) until true; the time it took, or fail."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if sup is not None:
            sup.poll()
        if cond():
            return time.monotonic() - t0
        time.sleep(0.05)
    raise AssertionError(f"{what} within {timeout_s:.0f} s")


def _gone(pid: int) -> bool:
    """No such process, or a zombie nobody reaped yet (it runs no code)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def _descendants(pid: int) -> set[int]:
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(k) for k in (task / "children").read_text().split()]
            except OSError:
                continue
            for k in kids:
                if k not in out:
                    out.add(k)
                    todo.append(k)
    return out


def _table_text(sup: Supervisor) -> str:
    from rich.console import Console

    con = Console(record=True, width=250, file=open(os.devnull, "w"))  # noqa: SIM115
    con.print(status_table(sup))
    return " ".join(con.export_text().split())  # a long title wraps


def _name(pid: int) -> str:
    """The service a ``python -m services.cli <name> ...`` process runs."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        return argv[argv.index(b"services.cli") + 1].decode()
    except (OSError, ValueError, IndexError):
        return str(pid)


def _kill_all(pids: set[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


# ---------------------------------------------------------------------------- pure logic


def test_restart_budget_counts_within_its_window() -> None:
    b = RestartBudget(max_restarts=3, window_s=60.0)
    assert [b.allow(t) for t in (0.0, 1.0, 2.0)] == [True, True, True]
    assert not b.allow(3.0)  # a 4th within 60 s
    assert b.allow(60.5)  # the first has left the window
    assert b.verdict() == "failed: restarted 3 times in 60 s"


class _Running:
    """Stands for a live Popen."""

    pid = 1

    def poll(self) -> None:
        return None


def test_hung_needs_a_silence_longer_than_the_timeout_after_the_router_start() -> None:
    c = Child("world", [], Path("/dev/null"), proc=_Running(),  # type: ignore[arg-type]
              heartbeat=("clock",), watchdog_s=5.0)
    assert c.hung(100.0) == ""  # no heartbeat seen yet: still starting
    c.last_beat = 100.0
    assert c.hung(105.0) == ""
    assert c.hung(105.5) == "no clock for 6 s"
    assert c.hung(105.5, grace_from=103.0) == ""  # the router restarted at 103
    # A token gone while heartbeats flow is not a hang (a late undeclaration).
    c.token_seen, c.alive, c.token_lost_at, c.last_beat = True, False, 90.0, 104.0
    assert c.hung(106.0) == ""
    quiet = Child("mapper", [], Path("/dev/null"), proc=_Running(),  # type: ignore[arg-type]
                  watchdog_s=2.0)
    quiet.token_seen, quiet.alive, quiet.token_lost_at = True, False, 10.0
    assert quiet.hung(11.0) == "" and quiet.hung(12.5) == "liveliness token gone for 2 s"
    quiet.proc = None
    assert quiet.hung(50.0) == ""  # not running: the exit path handles it


def test_vehicle_lock_is_exclusive_names_the_holder_and_dies_with_it(tmp_path: Path) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; "
         "from services.supervisor.lock import VehicleLock; "
         f"VehicleLock('uav 1', Path({str(tmp_path)!r})).acquire(); print('held', flush=True);"
         " time.sleep(60)"], cwd=REPO, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(SupervisorError, match=f"already supervised by PID {holder.pid}"):
            VehicleLock("uav 1", tmp_path).acquire()
        VehicleLock("uav2", tmp_path).acquire()  # another vehicle is not blocked
        holder.kill()
        holder.wait(timeout=10)
        lock = VehicleLock("uav 1", tmp_path)
        lock.acquire()  # SIGKILL released it: no stale lock
        assert lock.held
        lock.release()
    finally:
        holder.kill()
        holder.wait(timeout=10)


# ---------------------------------------------------------------------------- processes


def test_second_up_for_the_same_vehicle_is_refused(tmp_path: Path) -> None:
    """``flexhil up`` exits 1 naming the holder's PID, and starts nothing."""
    lock = VehicleLock("uav1", tmp_path / "locks")
    lock.acquire()
    try:
        run = tmp_path / "run"
        res = subprocess.run(
            [sys.executable, "-m", "services.cli", "up", "--profile", "sim", "--router",
             _router(), "--run-dir", str(run), "--no-record", "--until", "landed"],
            cwd=REPO, capture_output=True, text=True, timeout=120,
            env={**os.environ, "FLEXHIL_RUNTIME_DIR": str(tmp_path / "locks")})
    finally:
        lock.release()
    assert res.returncode == 1, res.stdout + res.stderr
    assert f"vehicle 'uav1' is already supervised by PID {os.getpid()}" in res.stderr, (
        res.stdout + res.stderr)
    assert not (run / "logs").exists(), "a refused supervisor started something"


def test_sigstopped_service_is_restarted_by_the_watchdog(tmp_path: Path) -> None:
    timeout_s = 4.0
    sup = Supervisor("sim", router_listen=_router(), run_dir=tmp_path, sets=_world_sets(),
                     services=["world"], drive_mission=False, watchdog_s={"world": timeout_s},
                     lock_dir=tmp_path / "locks")
    stopped: int | None = None
    try:
        sup.start()
        world = sup.children["world"]
        assert sup.wait_all_alive(120), world.last_error
        _wait(lambda: world.last_beat is not None, 60, "world's clock/pose seen", sup)
        stopped = world.proc.pid  # type: ignore[union-attr]
        os.kill(stopped, signal.SIGSTOP)
        t_stop = time.monotonic()
        _wait(lambda: world.watchdog_kills == 1, timeout_s + 10, "watchdog kill", sup)
        took = time.monotonic() - t_stop
        print(f"SIGSTOP -> watchdog kill: {took:.2f} s (timeout {timeout_s} s)")
        # Not before its timeout (a healthy world is never killed), not long after it.
        assert timeout_s <= took <= timeout_s + 3.0, took
        assert _gone(stopped)
        assert "no clock, pose/truth" in world.watchdog_last, world.watchdog_last
        _wait(lambda: world.restarts == 1 and world.running() and world.alive, 120,
              "world restarted and alive again", sup)
        assert world.proc is not None and world.proc.pid != stopped
        _wait(lambda: world.last_beat is not None, 60, "restarted world publishing", sup)
        row = next(r for r in sup.status() if r.service == "world")
        assert row.state == "alive" and row.restarts == 1 and row.watchdog.startswith("1x: ")
        assert next(r for r in sup.status()).service == "router"
        table = _table_text(sup)  # what `flexhil up` shows
        print(table)
        assert "watchdog" in table and "1x: no clock, pose/truth for 4 s: killed at" in table, (
            table)
    finally:
        sup.shutdown()
        if stopped is not None:
            _kill_all({stopped})


@pytest.mark.slow
def test_sigstopped_service_without_heartbeat_is_restarted_when_its_token_goes(
        tmp_path: Path) -> None:
    """The mapper publishes only what its input asks for, so only its token is watched: the
    router drops a frozen session's token when its lease (10 s) expires."""
    timeout_s, lease_s = 2.0, 10.0
    sets = [*_world_sets(), f"services.mapper.params.data_dir={tmp_path / 'mapper'}"]
    sup = Supervisor("sim", router_listen=_router(), run_dir=tmp_path, sets=sets,
                     services=["mapper"], drive_mission=False,
                     watchdog_s={"mapper": timeout_s}, lock_dir=tmp_path / "locks")
    stopped: int | None = None
    try:
        sup.start()
        mapper = sup.children["mapper"]
        assert sup.wait_all_alive(120), mapper.last_error
        stopped = mapper.proc.pid  # type: ignore[union-attr]
        os.kill(stopped, signal.SIGSTOP)
        t_stop = time.monotonic()
        _wait(lambda: mapper.watchdog_kills == 1, lease_s + timeout_s + 20, "watchdog kill",
              sup)
        took = time.monotonic() - t_stop
        print(f"SIGSTOP -> token gone -> watchdog kill: {took:.2f} s (timeout {timeout_s} s)")
        assert took >= timeout_s, took
        assert "liveliness token gone" in mapper.watchdog_last, mapper.watchdog_last
        _wait(lambda: mapper.restarts == 1 and mapper.alive, 120, "mapper back", sup)
    finally:
        sup.shutdown()
        if stopped is not None:
            _kill_all({stopped})


def test_crash_looping_service_ends_in_the_bounded_final_state(tmp_path: Path) -> None:
    sup = Supervisor("sim", router_listen=_router(), run_dir=tmp_path, sets=_world_sets(),
                     services=["world"], extra_args={"world": ["--no-such-option"]},
                     max_restarts=3, restart_window_s=60.0, backoff_initial_s=0.1,
                     lock_dir=tmp_path / "locks", start_timeout_s=120)
    with pytest.raises(SupervisorError,
                       match="world failed: restarted 3 times in 60 s before the mission"):
        run_mission(sup, tmp_path, max_wall_s=120)
    world = sup.children["world"]
    assert world.restarts == 3 and len(world.exit_codes) == 4, world
    assert all(c != 0 for c in world.exit_codes)
    assert world.failed == "failed: restarted 3 times in 60 s"
    row = next(r for r in sup.status() if r.service == "world")
    assert row.state == world.failed and not row.running
    assert "world failed: restarted 3 times in 60 s" in _table_text(sup)
    # Given up means given up: no further start however long we poll.
    sup.stop.clear()
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        sup.poll()
        time.sleep(0.05)
    assert world.restarts == 3 and world.proc is None
    assert not sup.lock.held  # type: ignore[union-attr]


def test_killed_router_is_restarted_and_shown(tmp_path: Path) -> None:
    sup = Supervisor("sim", router_listen=_router(), run_dir=tmp_path, sets=_world_sets(),
                     services=["world"], drive_mission=False, lock_dir=tmp_path / "locks")
    try:
        sup.start()
        world = sup.children["world"]
        assert sup.wait_all_alive(120), world.last_error
        router = sup.router_child
        assert router is not None and router.proc is not None
        old = router.proc.pid
        os.kill(old, signal.SIGKILL)
        _wait(lambda: router.restarts == 1 and router.running(), 30, "router restarted", sup)
        # The clients reconnect to the new router: the world's token and clock come back.
        back = _wait(lambda: world.alive and (world.last_beat or 0) > sup._router_started
                     and router.alive, 60, "world and the router's token back", sup)
        print(f"router SIGKILLed: world publishing again after {back:.2f} s")
        assert world.restarts == 0 and world.watchdog_kills == 0, world
        row = sup.status()[0]
        assert (row.service, row.state, row.restarts) == ("router", "alive", 1)
    finally:
        sup.shutdown()


@pytest.mark.slow
def test_sigstopped_router_is_restarted_and_no_service_blamed(tmp_path: Path) -> None:
    """A frozen router silences the world's heartbeat at once; the supervisor asks the router
    before blaming the world, and restarts the router once its token goes (lease 10 s)."""
    sup = Supervisor("sim", router_listen=_router(), run_dir=tmp_path, sets=_world_sets(),
                     services=["world"], drive_mission=False, watchdog_s={"world": 3.0},
                     lock_dir=tmp_path / "locks")
    stopped: int | None = None
    try:
        sup.start()
        world = sup.children["world"]
        router = sup.router_child
        assert router is not None and router.proc is not None
        assert sup.wait_all_alive(120), world.last_error
        _wait(lambda: world.last_beat is not None and router.alive, 60,
              "world publishing, router token seen", sup)
        stopped = router.proc.pid
        os.kill(stopped, signal.SIGSTOP)
        t_stop = time.monotonic()
        _wait(lambda: sup.router_suspect == "router process stopped", 10, "router suspect", sup)
        assert "watchdog paused: router process stopped" in _table_text(sup)
        _wait(lambda: router.watchdog_kills == 1, 40, "router watchdog kill", sup)
        print(f"SIGSTOP router -> watchdog kill: {time.monotonic() - t_stop:.2f} s")
        assert "liveliness token gone" in router.watchdog_last, router.watchdog_last
        assert world.watchdog_kills == 0 and world.restarts == 0, world.watchdog_last
        back = _wait(lambda: router.restarts == 1 and router.alive and world.alive
                     and (world.last_beat or 0) > sup._router_started, 90,
                     "router restarted, world back on it", sup)
        print(f"router killed by the watchdog: world publishing again after {back:.2f} s")
        assert world.watchdog_kills == 0 and world.restarts == 0, world.watchdog_last
    finally:
        sup.shutdown()
        if stopped is not None:
            _kill_all({stopped})


@pytest.mark.slow
def test_service_given_up_in_flight_lands_and_ends_the_mission(tmp_path: Path) -> None:
    """The mapper SIGKILLed each time it comes up, the vehicle airborne: with a budget of one
    restart the second death gives it up, and the mission lands and ends ``failed``."""
    sets = [*_world_sets(), *NO_GROUND_FAILSAFE,
            f"services.mapper.params.data_dir={tmp_path / 'mapper'}"]
    sup = Supervisor("sim", router_listen=_router(), run_dir=tmp_path, sets=sets,
                     services=["world", "mapper", "onboard"], max_restarts=1,
                     restart_window_s=60.0, backoff_initial_s=0.1, lock_dir=tmp_path / "locks",
                     start_timeout_s=180)
    done = threading.Event()
    kills: list[int] = []

    def _killer() -> None:
        deadline = time.monotonic() + 400
        while not done.is_set() and time.monotonic() < deadline:
            mapper = sup.children.get("mapper")
            airborne = sup.mission.last_state in ("HOVER", "FLIGHT")
            if mapper is not None and airborne and mapper.alive and mapper.proc is not None \
                    and mapper.proc.pid not in kills and len(kills) < 2:
                kills.append(mapper.proc.pid)
                os.kill(mapper.proc.pid, signal.SIGKILL)
            time.sleep(0.1)

    t = threading.Thread(target=_killer, daemon=True)
    t.start()
    try:
        res = run_mission(sup, tmp_path, max_wall_s=400, until="forever")
    finally:
        done.set()
        t.join(timeout=5)
    assert len(kills) == 2, kills
    assert res.outcome == "failed: mapper failed: restarted 1 time in 60 s", (
        res.outcome, sup.mission.states_seen)
    # It landed on the supervisor's command (no failsafe of its own), and that ended the run.
    states = sup.mission.states_seen
    assert sup.mission.landed_after_flight, states
    assert "LANDING" in states and not any(s.startswith("FAILSAFE") for s in states), states
    assert res.summary["failed"] == {"mapper": "failed: restarted 1 time in 60 s"}
    assert res.summary["restarts"]["mapper"] == 1


@pytest.mark.slow
def test_sigkilled_supervisor_leaves_no_child_and_the_onboard_lands(tmp_path: Path) -> None:
    """The vehicle airborne, ``flexhil up`` SIGKILLed: 2 s later none of its processes runs,
    and the onboard's last act was to command a land."""
    run = tmp_path / "run"
    argv = [sys.executable, "-m", "services.cli", "up", "--profile", "sim", "--router",
            _router(), "--run-dir", str(run), "--no-record", "--until", "forever",
            "--log-level", "INFO"]
    # Only what a take-off needs: the simulated vehicle and the onboard.
    for s in [*_world_sets(), *NO_GROUND_FAILSAFE, *(f"services.{n}.enabled=false" for n in
                                ("mapper", "explorer", "global_planner", "local_planner"))]:
        argv += ["--set", s]
    err = (tmp_path / "up.err").open("w")
    sup = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err,
                           env={**os.environ, "FLEXHIL_RUNTIME_DIR": str(tmp_path / "locks")})
    kids: set[int] = set()
    try:
        # The supervisor says `start` once the onboard reports HOVER: the vehicle flies.
        _wait(lambda: "mission command: start" in (tmp_path / "up.err").read_text()
              or sup.poll() is not None, 240, "take-off to HOVER")
        assert sup.poll() is None, (tmp_path / "up.err").read_text()[-3000:]
        time.sleep(1.0)  # flying on, past the start command
        kids = _descendants(sup.pid)
        assert len(kids) >= 3, kids  # router, world, onboard
        names = {p: _name(p) for p in kids}
        sup.kill()
        t_kill = time.monotonic()
        alive, went = set(kids), {}
        while alive and time.monotonic() - t_kill < 2.0:
            for p in [p for p in alive if _gone(p)]:
                went[names[p]] = round(time.monotonic() - t_kill, 2)
                alive.discard(p)
            time.sleep(0.02)
        print(f"{len(kids)} children, gone after (s): {went}; survivors at 2 s: "
              f"{[names[p] for p in alive]}")
        assert not alive, f"survived the supervisor by 2 s: {alive}"
        onboard = (run / "logs" / "onboard.log").read_text(errors="replace")
        print("onboard's last lines:\n" + "\n".join(onboard.splitlines()[-6:]))
        assert "onboard stopping in" in onboard, onboard[-3000:]
        # What it did from there on: report the land, command it, and nothing else.
        after = onboard.split("onboard stopping in", 1)[1]
        assert after.split("\n", 1)[0].endswith(": land"), after
        assert "land accepted" in after or "final land command failed" in after, after
        assert "takeoff" not in after.lower() and "arming" not in after.lower(), after
    finally:
        err.close()
        if sup.poll() is None:
            sup.kill()
            sup.wait(timeout=10)
        _kill_all({p for p in kids if not _gone(p)})
