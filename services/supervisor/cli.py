"""CLI of the supervisor: ``flexhil up``, ``demo``, ``mission``, ``record``, ``replay``,
``evaluate`` and ``view``."""

from __future__ import annotations

import json
import socket
import time
from contextlib import nullcontext as _nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from common.cli import ConnectOpt, LogLevelOpt, ModeOpt, ProfileOpt, SetOpt, VehicleOpt, fail
from common.errors import ConfigError, FlexhilError
from common.runtime import install_stop_signals, setup_logging
from services.supervisor.mission import MissionResult, run_mission
from services.supervisor.recorder import Recorder
from services.supervisor.supervisor import Supervisor, run_dir_for

if TYPE_CHECKING:
    from services.supervisor.flight import FlightReader

console = Console(soft_wrap=True)

RouterOpt = Annotated[str | None, typer.Option(
    "--router", help="endpoint of the in-process Zenoh router (default: the profile's first "
    "connect endpoint, else a free loopback port)")]
RunDirOpt = Annotated[Path | None, typer.Option(
    "--out", "--run-dir", help="run directory (default: $FLEXHIL_RUNS_DIR/<stamp>-<profile>, "
    "else ./runs/<stamp>-<profile> under the current directory)")]
SpeedOpt = Annotated[float | None, typer.Option(
    "--speed", help="sim profiles: run the world K times faster than real time")]
NoRecordOpt = Annotated[bool, typer.Option(
    "--no-record", help="do not record the bus into <run dir>/flight.mcap")]
ViewOpt = Annotated[bool, typer.Option(
    "--view", help="also serve the live 3D view (flexhil view) and print its address")]
ViewPortOpt = Annotated[int, typer.Option(
    "--view-port", help="with --view: HTTP port of the page (0: a free one)")]
SigningOpt = Annotated[bool | None, typer.Option(
    "--mavlink-signing/--no-mavlink-signing", help="MAVLink 2 signing between the onboard and "
    "the autopilot (default: the profile's mavlink_signing.enabled, on in hil, hil-slam and "
    "autonomous); the key is created on first use")]


def _signing_sets(sets: list[str], signing: bool | None) -> list[str]:
    if signing is None:
        return sets
    return [*sets, f"mavlink_signing.enabled={'true' if signing else 'false'}"]


def _ensure_signing_key(prof: object) -> None:
    """Create the profile's MAVLink signing key on first use (mode 0600) when signing is on."""
    cfg = getattr(prof, "mavlink_signing", None)
    if cfg is None or not cfg.enabled:
        return
    from services.protocols.mavlink_signing import ensure_key, key_path

    path = key_path(prof)
    _, created = ensure_key(path)
    console.print(f"MAVLink signing on, key {path}" + (" (created)" if created else ""))


SecurityOpt = Annotated[str | None, typer.Option(
    "--security", help="off or mtls (default: the profile's security.mode); mtls creates "
    "the CA, certificates and access rules on first use")]


def _security_sets(mode: str | None) -> list[str]:
    if mode is None:
        return []
    if mode not in ("off", "mtls"):
        fail("--security must be 'off' or 'mtls'", 2)
    return [f"security.mode={mode}"]


_shown_views: set[str] = set()


def _show_view(sup: Supervisor) -> None:
    """Print the live view's address once, when it serves (flexhil up/demo --view)."""
    url = sup.view_url
    if url and url not in _shown_views:
        _shown_views.add(url)
        console.print(f"live view: [bold]{url}[/]")


def status_table(sup: Supervisor) -> Table:
    """The table ``flexhil up`` shows: one row per child (the router first) with its state,
    publication rates, restarts, what the watchdog did and its last error."""
    t = Table(title=f"flexhil up — profile {sup.profile.name}, mission: "
                    f"{sup.mission.last_state or '-'}, coverage "
                    f"{sup.mission.coverage * 100:.1f} %"
                    + (f" — [red]{sup.failure}[/]" if sup.failure else "")
                    + (f" — watchdog paused: {sup.router_suspect}" if sup.router_suspect
                       else ""))
    for col in ("service", "state", "rates (Hz)", "restarts", "watchdog", "last error"):
        t.add_column(col)
    for row in sup.status():
        colour = ("green" if row.state == "alive" else
                  "red" if row.state.startswith(("failed", "down")) else "yellow")
        rates = ", ".join(f"{k} {v:.0f}" for k, v in row.rates.items()) or "-"
        t.add_row(row.service, f"[{colour}]{row.state}[/]", rates, str(row.restarts),
                  row.watchdog or "-", row.last_error or "")
    return t


class StatusTableUI:
    """Live status table of ``flexhil up``: each child (the router first), its state, rates,
    restarts, what the watchdog did, its last error."""

    def __init__(self, enabled: bool) -> None:
        self.live = Live(console=console, refresh_per_second=2) if enabled else None
        if self.live:
            self.live.start()

    def update(self, sup: Supervisor, rec: Recorder) -> None:
        _show_view(sup)
        if not self.live:
            return
        self.live.update(status_table(sup))

    def close(self) -> None:
        if self.live:
            self.live.stop()


def progress_info(clock: str, stamp_s: float, first_stamp_s: float | None, wall_s: float,
                  coverage: float, state: str) -> str:
    """The text of the progress line: mission time, coverage, state; RTF on sim clocks only.

    Parameters
    ----------
    clock
        The profile's clock, ``sim`` or ``wall``.
    stamp_s, first_stamp_s
        Newest and first pose stamp seen (session clock, s); on a wall clock these are epoch
        seconds, so only their difference means anything to a person.
    wall_s
        Wall time since the run started, s.
    coverage
        Explorer coverage, 0..1.
    state
        Onboard state ('' before the first report).
    """
    mission = stamp_s - first_stamp_s if first_stamp_s is not None else 0.0
    parts = [f"mission {mission:6.1f} s", f"coverage {coverage * 100:5.1f} %"]
    if clock == "sim":
        # Sim time starts at 0 with the world, so stamp / wall is the real-time factor.
        parts.append(f"RTF {stamp_s / wall_s if wall_s > 0 else 0.0:4.1f}x")
    parts.append(state or "starting")
    return ", ".join(parts)


class LogUI:
    """Progress of ``flexhil mission`` as log lines (a container's output has no terminal):
    one line when the onboard state changes and at most one every ``period_s`` otherwise."""

    def __init__(self, sup: Supervisor, period_s: float = 10.0) -> None:
        self.period_s = period_s
        self.t0 = time.monotonic()
        self._next = 0.0
        self._state = ""
        self._alive: tuple[str, ...] = ()

    def update(self, sup: Supervisor, rec: Recorder) -> None:
        _show_view(sup)
        now = time.monotonic()
        alive = tuple(c.name for c in sup.children.values() if c.alive)
        state = sup.mission.last_state
        if now < self._next and state == self._state and alive == self._alive:
            return
        self._next, self._state, self._alive = now + self.period_s, state, alive
        info = progress_info(sup.profile.clock, rec.rec.sim_time_s, rec.rec.first_stamp_s,
                             now - self.t0, sup.mission.coverage, state)
        waiting = [c.name for c in sup.children.values() if not c.alive]
        console.print(info + (f"; waiting for {', '.join(waiting)}" if waiting else ""))

    def close(self) -> None:
        pass


class ProgressUI:
    """Progress bar of ``flexhil demo``: coverage, mission time, state, RTF on sim clocks."""

    def __init__(self, enabled: bool) -> None:
        self.progress = Progress(
            TextColumn("[bold]exploring"), BarColumn(), TextColumn("{task.percentage:>5.1f} %"),
            TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console,
            disable=not enabled,
        )
        self.task = self.progress.add_task("coverage", total=100.0, info="starting services")
        self.t0 = time.monotonic()
        self.progress.start()

    def update(self, sup: Supervisor, rec: Recorder) -> None:
        _show_view(sup)
        info = progress_info(sup.profile.clock, rec.rec.sim_time_s, rec.rec.first_stamp_s,
                             time.monotonic() - self.t0, sup.mission.coverage,
                             sup.mission.last_state)
        self.progress.update(self.task, completed=sup.mission.coverage * 100, info=info)

    def close(self) -> None:
        self.progress.stop()


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _router_for(router: str | None, prof_connect: list[str]) -> str:
    if router:
        return router
    for ep in prof_connect:
        if "127.0.0.1" in ep or "localhost" in ep:
            return ep
    return _free_endpoint()


def _run(profile: str, sets: list[str], router: str | None, run_dir: Path | None,
         speed: float | None, until: str, max_wall_s: float, ui_kind: str, log_level: str,
         record: bool = True, view_port: int | None = None) -> MissionResult:
    sup, out = _supervisor(profile, sets, router, run_dir, speed, log_level, record,
                           view_port=view_port)
    interactive = console.is_terminal
    ui = StatusTableUI(interactive) if ui_kind == "table" else ProgressUI(True)
    return run_mission(sup, out, ui=ui, max_wall_s=max_wall_s, until=until)


def _supervisor(profile: str, sets: list[str], router: str | None, run_dir: Path | None,
                speed: float | None, log_level: str, record: bool = True, spawn: bool = True,
                start_timeout_s: float = 60.0,
                view_port: int | None = None) -> tuple[Supervisor, Path]:
    from common.config import load_profile

    setup_logging(log_level)
    prof = load_profile(profile, sets=sets)
    out = run_dir_for(prof.name, run_dir).resolve()
    console.print(f"run directory: {out}")
    if spawn:
        _ensure_signing_key(prof)
    if spawn and "mapper" in prof.enabled_services():
        # Each run maps from scratch into its own directory (snapshots + crash journal).
        sets = [*sets, f"services.mapper.params.data_dir={out / 'mapper'}"]
    extra: dict[str, list[str]] = {}
    if speed is not None and "world" in prof.enabled_services():
        extra["world"] = ["--speed", str(speed)]
    endpoint = _router_for(router, prof.zenoh.connect) if spawn else (
        router or (prof.zenoh.connect[0] if prof.zenoh.connect else "tcp/127.0.0.1:7447"))
    sup = Supervisor(profile, router_listen=endpoint, run_dir=out, sets=sets, extra_args=extra,
                     record=out / "flight.mcap" if record else None, spawn=spawn,
                     start_timeout_s=start_timeout_s,
                     # The relay's port is free-picked: only the page's is the user's to choose.
                     view=None if view_port is None else ["--port", str(view_port),
                                                          "--grpc-port", "0"])
    install_stop_signals(sup.stop)
    return sup, out


def _report(res: MissionResult, profile: str, sets: list[str]) -> None:
    """Write ``report.png`` and print the mission's figures (demo, mission)."""
    from common.config import load_profile
    from services.supervisor.report import report_from_run

    png = report_from_run(res.run_dir, load_profile(profile, sets=sets), res.snapshot,
                          res.summary)
    s = res.summary
    console.print(f"[bold]mission {res.outcome}[/]: coverage {s.get('coverage', 0) * 100:.1f} %, "
                  f"flight {s.get('flight_time_s', 0):.0f} s, path "
                  f"{s.get('path_length_m', 0):.1f} m, collisions {s.get('collisions', 0)}, "
                  f"wall {s.get('wall_time_s', 0):.0f} s")
    console.print(f"run files: {res.run_dir} (report: {png})")
    _print_recording(s)


def _print_recording(summary: dict[str, object]) -> None:
    rec = summary.get("recorder")
    if not isinstance(rec, dict) or "file_bytes" not in rec:
        return
    missed = rec.get("missed") or {}
    console.print(f"recording: {rec['path']} ({rec['file_bytes'] / 1e6:.1f} MB, "
                  f"{rec['mb_per_min']:.1f} MB/min, recorder CPU "
                  f"{rec['cpu_percent_of_core']:.1f} % of a core"
                  + (f", [red]missed {missed}[/]" if missed else "") + ")")


#: ``flexhil demo`` runs the world this many times faster than real time unless the profile
#: sets the world's speed itself (sim-slam: SLAM needs the time) or ``--speed`` is given.
DEMO_SPEED = 2.0


def _demo_speed(profile: str, sets: list[str]) -> float:
    from common.config import load_profile

    prof = load_profile(profile, sets=sets)
    if "world" in prof.enabled_services():
        own = prof.service("world").params.get("speed")
        if own is not None:
            return float(own)
    return DEMO_SPEED


def up(
    profile: ProfileOpt = "sim",
    sets: SetOpt = None,
    router: RouterOpt = None,
    run_dir: RunDirOpt = None,
    speed: SpeedOpt = None,
    until: Annotated[str, typer.Option(
        "--until", help="'landed': stop when the mission is over; 'forever': until Ctrl-C")]
        = "forever",
    max_wall_s: Annotated[float, typer.Option("--max-wall-s", help="wall-time limit")] = 86400.0,
    no_record: NoRecordOpt = False,
    view: ViewOpt = False,
    view_port: ViewPortOpt = 9090,
    mavlink_signing: SigningOpt = None,
    security_mode: SecurityOpt = None,
    log_level: LogLevelOpt = "WARNING",
) -> None:
    """Start a profile's services (and a Zenoh router), supervise them, drive the mission."""
    if until not in ("landed", "forever"):
        fail("--until must be 'landed' or 'forever'", 2)
    sets = [*(sets or []), *_security_sets(security_mode)]
    try:
        res = _run(profile, [*_signing_sets(sets or [], mavlink_signing),
                             *_security_sets(security_mode)], router, run_dir, speed,
                   until, max_wall_s, "table", log_level, record=not no_record,
                   view_port=view_port if view else None)
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    except FlexhilError as exc:
        fail(str(exc), 1)
        return
    console.print(f"mission {res.outcome}; run files in {res.run_dir}")
    _print_recording(res.summary)
    console.print_json(json.dumps({k: res.summary[k] for k in (
        "coverage", "flight_time_s", "path_length_m", "collisions", "wall_time_s",
        "restarts", "watchdog", "failed") if k in res.summary}))
    if res.outcome == "collision" or res.outcome.startswith("failed"):
        raise typer.Exit(1)


def mission(
    profile: ProfileOpt = "sim",
    sets: SetOpt = None,
    connect: Annotated[str | None, typer.Option(
        "--connect", "-e", help="endpoint of the Zenoh router the services use (default: the "
        "profile's first connect endpoint)")] = None,
    run_dir: RunDirOpt = None,
    until: Annotated[str, typer.Option(
        "--until", help="'landed': stop when the mission is over; 'forever': until Ctrl-C")]
        = "landed",
    max_wall_s: Annotated[float, typer.Option("--max-wall-s", help="wall-time limit")] = 900.0,
    start_timeout_s: Annotated[float, typer.Option(
        "--start-timeout-s", help="how long to wait for every service's liveliness token")]
        = 180.0,
    no_record: NoRecordOpt = False,
    log_level: LogLevelOpt = "WARNING",
) -> None:
    """Drive a mission of services started elsewhere (docker compose): wait for every enabled
    service's liveliness, take off, explore, land, record; write the run directory as
    ``flexhil demo`` does.  Exit 0 when the mission is complete, 1 otherwise."""
    if until not in ("landed", "forever"):
        fail("--until must be 'landed' or 'forever'", 2)
    sup: Supervisor | None = None
    try:
        sup, out = _supervisor(profile, sets or [], connect, run_dir, None, log_level,
                               record=not no_record, spawn=False,
                               start_timeout_s=start_timeout_s)
        res = run_mission(sup, out, ui=LogUI(sup), max_wall_s=max_wall_s, until=until)
        _report(res, profile, sets or [])
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    except PermissionError as exc:
        import os

        fail(f"cannot write the run directory ({exc}) as uid {os.getuid()}: make it writable "
             "(in compose: chown that uid runs/, or set FLEXHIL_UID and FLEXHIL_GID)", 1)
        return
    except FlexhilError as exc:
        fail(str(exc), 1)
        return
    finally:
        if sup is not None:
            # Last: the services following this token (compose) stop once the run is written.
            sup.close()
    if res.outcome != "complete":
        raise typer.Exit(1)


def demo(
    profile: ProfileOpt = "sim",
    sets: SetOpt = None,
    router: RouterOpt = None,
    run_dir: RunDirOpt = None,
    speed: SpeedOpt = None,
    max_wall_s: Annotated[float, typer.Option("--max-wall-s", help="wall-time limit")] = 600.0,
    no_record: NoRecordOpt = False,
    view: ViewOpt = False,
    view_port: ViewPortOpt = 9090,
    mavlink_signing: SigningOpt = None,
    security_mode: SecurityOpt = None,
    log_level: LogLevelOpt = "WARNING",
) -> None:
    """The main job: explore the forest until done and landed; write ./runs/<stamp>-<profile>/."""
    sets = [*_signing_sets(sets or [], mavlink_signing), *_security_sets(security_mode)]
    try:
        if speed is None:
            speed = _demo_speed(profile, sets)
        res = _run(profile, sets, router, run_dir, speed, "landed", max_wall_s,
                   "progress", log_level, record=not no_record,
                   view_port=view_port if view else None)
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    except FlexhilError as exc:
        fail(str(exc), 1)
        return
    _report(res, profile, sets or [])
    if res.outcome != "complete":
        raise typer.Exit(1)


# ---------------------------------------------------------------------------- record / replay


def record(
    profile: ProfileOpt = "sim",
    sets: SetOpt = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="MCAP file to write (default: <run dir>/flight.mcap, the run dir as for "
        "flexhil up)")] = None,
    vehicle: VehicleOpt = None,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    duration_s: Annotated[float | None, typer.Option(
        "--duration", help="stop after this many seconds (default: until Ctrl-C/SIGTERM)")]
        = None,
    flush_s: Annotated[float, typer.Option(
        "--flush-s", help="close a chunk at least this often, s (what a crash can lose)")]
        = 1.0,
    compression: Annotated[str, typer.Option(
        "--compression", help="chunk compression: lz4 (less CPU) or zstd (smaller files)")]
        = "lz4",
    log_level: LogLevelOpt = "WARNING",
) -> None:
    """Record every topic of the vehicle into one MCAP file (Foxglove, Lichtblick, mcap CLI)."""
    import threading

    from common.bus import Bus
    from common.config import load_profile, profile_as_dict
    from common.runtime import secured_zenoh, zenoh_with_overrides
    from services.supervisor.record import run_recorder

    setup_logging(log_level)
    if compression not in ("lz4", "zstd", "none"):
        fail("--compression must be lz4, zstd or none", 2)
    try:
        prof = load_profile(profile, sets=sets or [])
        path = out or run_dir_for(prof.name) / "flight.mcap"
        meta = {"profile": {"name": prof.name, "json": json.dumps(profile_as_dict(prof)),
                            "sets": json.dumps(sets or [])}}
        stop = threading.Event()
        install_stop_signals(stop)
        # The recorder runs under the supervisor's identity (its spec's ``also_runs``).
        zcfg = secured_zenoh(prof, zenoh_with_overrides(prof.zenoh, mode, connect),
                             "supervisor", vehicle)
        with Bus(zcfg, vehicle=vehicle or prof.vehicle) as bus:
            console.print(f"recording flexhil/{bus.vehicle}/** to {path}")
            stats = run_recorder(bus, path, meta, stop, duration_s, flush_s, compression)
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    except FlexhilError as exc:
        fail(str(exc), 1)
        return
    console.print(f"{sum(stats['written'].values())} messages, {stats['file_bytes'] / 1e6:.1f} "
                  f"MB, {stats['mb_per_min']:.1f} MB/min, CPU {stats['cpu_percent_of_core']:.1f} "
                  f"% of a core -> {path}")


def replay(
    file: Annotated[Path, typer.Argument(help="a flight.mcap written by flexhil record/up/demo")],
    speed: Annotated[float, typer.Option(
        "--speed", help="replay K times real time (0: as fast as possible)")] = 1.0,
    step: Annotated[bool, typer.Option(
        "--step", help="one clock tick per Enter key press")] = False,
    only: Annotated[str | None, typer.Option(
        "--only", help="re-run this service offline, without a bus (e.g. mapper)")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="with --only or --resimulate: directory for what is written")] = None,
    resimulate: Annotated[bool, typer.Option(
        "--resimulate", help="HIL recording: cast the scans again from the recorded poses "
        "(same scene, seed and LIDAR unless --scene/--sensor) and rebuild the map, offline; "
        "writes DIR/flight.mcap, DIR/map.bt, DIR/resimulation.json")] = False,
    scene: Annotated[str | None, typer.Option(
        "--scene", help="with --resimulate: another scene (preset or file)")] = None,
    sensor: Annotated[str | None, typer.Option(
        "--sensor", help="with --resimulate: another LIDAR model (vlp16, hokuyo-slipring, "
        "generic)")] = None,
    skip: Annotated[list[str] | None, typer.Option(
        "--skip", help="topic not to publish (repeatable), e.g. one a live service produces")]
        = None,
    profile: ProfileOpt = "sim",
    sets: SetOpt = None,
    vehicle: VehicleOpt = None,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    log_level: LogLevelOpt = "WARNING",
) -> None:
    """Publish a recording back on the bus, or rebuild one service's output offline."""
    import sys
    import threading

    from services.supervisor.flight import FlightReader
    from services.supervisor.replay import replay_offline, replay_on_bus

    setup_logging(log_level)
    try:
        reader = FlightReader(file)
        if reader.info.truncated or not reader.info.finished:
            console.print(f"[yellow]{file} was not finished (a cut run): replaying what it "
                          "holds[/]")
        if resimulate:
            if out is None or only is not None:
                fail("--resimulate needs --out DIR (and no --only)", 2)
                return
            result = _resimulate(reader, out, scene, sensor)
            console.print_json(json.dumps(result))
            if not result.get("identical", True):
                raise typer.Exit(1)
            return
        if scene is not None or sensor is not None:
            fail("--scene and --sensor go with --resimulate", 2)
            return
        if only is not None:
            if out is None:
                fail("--only needs --out DIR", 2)
                return
            result = replay_offline(reader, only, out)
            console.print_json(json.dumps(result))
            if not result.get("consistent", True):
                raise typer.Exit(1)
            return
        from common.bus import Bus
        from common.config import load_profile
        from common.runtime import secured_zenoh, zenoh_with_overrides

        prof = load_profile(profile, sets=sets or [])
        stop = threading.Event()
        install_stop_signals(stop)

        def _step() -> bool:
            console.print("[dim]Enter: next tick, q: quit[/]", end="")
            return sys.stdin.readline().strip().lower() != "q"

        veh = vehicle or reader.info.metadata.get("flexhil", {}).get("vehicle", prof.vehicle)
        # Under mtls a replay speaks as the supervisor: the router drops what it may not put.
        with Bus(secured_zenoh(prof, zenoh_with_overrides(prof.zenoh, mode, connect),
                               "supervisor", veh), vehicle=veh) as bus:
            result = replay_on_bus(reader, bus, speed=speed, step=_step if step else None,
                                   stop=stop, skip=frozenset(skip or ()))
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    except FlexhilError as exc:
        fail(str(exc), 1)
        return
    console.print_json(json.dumps(result))


def _resimulate(reader: FlightReader, out: Path, scene: str | None, sensor: str | None
                ) -> dict[str, object]:
    """``replay --resimulate`` with a progress bar over the flight's seconds."""
    from services.supervisor.replay import resimulate_offline

    bar = Progress(TextColumn("[bold]re-simulating"), BarColumn(),
                   TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console,
                   disable=not console.is_terminal)
    task = bar.add_task("resim", total=1.0, info="")
    t0 = time.monotonic()

    def _progress(done_s: float, total_s: float) -> None:
        wall = time.monotonic() - t0
        bar.update(task, total=max(total_s, 1e-9), completed=done_s,
                   info=f"{done_s:6.1f} / {total_s:.1f} s flight, "
                        f"{done_s / wall if wall > 0 else 0.0:4.1f}x real time")

    def _status(text: str) -> None:
        bar.update(task, info=text)

    with bar:
        return resimulate_offline(reader, out, scene=scene, sensor=sensor, progress=_progress,
                                  status=_status)


# ---------------------------------------------------------------------------- evaluate


def evaluate(
    run_dir: Annotated[Path, typer.Argument(help="a run directory with trajectory_est.tum and "
                                            "trajectory_gt.tum (a flexhil up/demo run)")],
    no_map: Annotated[bool, typer.Option(
        "--no-map", help="skip map_agreement (it rebuilds the truth map from flight.mcap)")]
        = False,
    log_level: LogLevelOpt = "WARNING",
) -> None:
    """Judge a run's estimate against truth: APE/RPE with evo, map agreement, a plot."""
    setup_logging(log_level)
    try:
        from services.supervisor.accuracy import evaluate_run
    except ImportError as exc:
        fail(f"evaluate needs the ground extra ({exc}): pip install 'flexhil[ground]'", 3)
        return
    try:
        # The truth map's rebuild takes about as long as the mapper's work in the flight.
        with console.status("evaluating (rebuilding the truth map)", spinner="dots") \
                if not no_map and console.is_terminal else _nullcontext():
            m = evaluate_run(run_dir, with_map=not no_map)
    except FlexhilError as exc:
        fail(str(exc), 1)
        return
    console.print_json(json.dumps(m))
    console.print(f"plot: {Path(run_dir) / 'evaluation.png'}")


# ---------------------------------------------------------------------------- view


def view(
    recording: Annotated[Path | None, typer.Option(
        "--recording", help="draw this flight.mcap instead of the live bus")] = None,
    port: Annotated[int, typer.Option(
        "--port", help="HTTP port of the web viewer (0: a free one)")] = 9090,
    grpc_port: Annotated[int, typer.Option(
        "--grpc-port", help="port of the Rerun Relay the page streams from (0: a free one)")]
        = 9876,
    bind: Annotated[str, typer.Option(
        "--bind", help="address to listen on (0.0.0.0: also other machines)")] = "127.0.0.1",
    save: Annotated[Path | None, typer.Option(
        "--save", help="also write what is drawn to this .rrd file (rerun opens it)")] = None,
    no_serve: Annotated[bool, typer.Option(
        "--no-serve", help="do not serve a page (with --save: convert a recording)")] = False,
    speed: Annotated[float, typer.Option(
        "--speed", help="with --recording: K times the recorded rate (0: at once)")] = 0.0,
    memory_limit: Annotated[str, typer.Option(
        "--memory-limit", help="what the relay keeps for late viewers (e.g. 1GiB, 25%)")]
        = "1GiB",
    tile_m: Annotated[float, typer.Option(
        "--tile-m", help="map tile edge, m: a map delta resends the tiles it touches")] = 2.0,
    z_range: Annotated[tuple[float, float], typer.Option(
        "--z-range", help="heights (m) at the ends of the map's colour ramp")] = (0.0, 6.0),
    open_browser: Annotated[bool, typer.Option(
        "--open", help="open the page in this machine's browser")] = False,
    profile: ProfileOpt = "sim",
    sets: SetOpt = None,
    vehicle: VehicleOpt = None,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    duration_s: Annotated[float | None, typer.Option(
        "--duration", help="stop after this many seconds (default: until Ctrl-C/SIGTERM)")]
        = None,
    log_level: LogLevelOpt = "WARNING",
) -> None:
    """Live 3D view in the browser (rerun's web viewer, offline): map, vehicle, scan, paths."""
    import threading
    import webbrowser

    setup_logging(log_level)
    try:
        from services.supervisor.core.view import ViewModel, ViewParams
        from services.supervisor.view import (
            BusFeed,
            RerunSink,
            feed_recording,
            open_recording,
            pose_topic_of,
        )
    except ImportError as exc:
        fail(f"view needs the ground extra ({exc}): pip install 'flexhil[ground]'", 3)
        return
    if no_serve and save is None:
        fail("--no-serve needs --save FILE.rrd", 2)
    stop = threading.Event()
    install_stop_signals(stop)
    try:
        from common.config import load_profile

        prof = load_profile(profile, sets=sets or [])
        reader = open_recording(recording) if recording is not None else None
        pose_topic = (pose_topic_of(reader.info.profile, f"pose/{prof.pose_source}")
                      if reader is not None else f"pose/{prof.pose_source}")
        model = ViewModel(ViewParams(pose_topic=pose_topic, tile_m=tile_m,
                                     z_range_m=(float(z_range[0]), float(z_range[1]))))
        sink = RerunSink(serve=not no_serve, bind_ip=bind, web_port=port, grpc_port=grpc_port,
                         memory_limit=memory_limit, save=save,
                         added_window_s=model.p.added_window_s)
        if sink.url:
            # One line a script (or flexhil up --view) can find: the page to open.
            console.print(f"view: {sink.url}")
            if open_browser:
                webbrowser.open(sink.url)
        deadline = time.monotonic() + duration_s if duration_s else float("inf")
        if reader is not None:
            stats = feed_recording(reader, model, sink, speed=speed, stop=stop)
            console.print(f"drew {sum(stats['received'].values())} messages of {recording}: "
                          f"{stats['map_occupied_cells']} occupied cells in "
                          f"{stats['map_tiles']} tiles")
            while not no_serve and not stop.wait(0.2) and time.monotonic() < deadline:
                pass
        else:
            from common.bus import Bus
            from common.runtime import secured_zenoh, zenoh_with_overrides

            # Under mtls the view speaks as the supervisor: it subscribes and asks for `map`.
            zcfg = secured_zenoh(prof, zenoh_with_overrides(prof.zenoh, mode, connect),
                                 "supervisor", vehicle)
            with Bus(zcfg, vehicle=vehicle or prof.vehicle) as bus:
                feed = BusFeed(bus, model, sink).start()
                try:
                    while not stop.wait(0.2) and time.monotonic() < deadline:
                        pass
                finally:
                    stats = feed.stop()
            console.print(f"drew {sum(stats['received'].values())} messages; map "
                          f"{stats['map_bytes_per_update']} B per update, CPU "
                          f"{stats['cpu_percent_of_core']:.1f} % of a core")
        sink.close()
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    except FlexhilError as exc:
        fail(str(exc), 1)
        return
    console.print_json(json.dumps(stats))
