"""``flexhil up``: start a profile's services as processes around a Zenoh router and keep them.

The supervisor holds the vehicle's lock (one supervisor per vehicle, :mod:`.lock`), starts the
router as a child process (``flexhil router``; under mTLS with the access rules), then every
enabled service of the profile (in the registry's start order) as ``python -m services.cli <svc>
--profile P --mode client --connect <router>`` in the caller's working directory.  It watches
their liveliness tokens and traffic, restarts a child that dies (the router too; exponential
backoff), and restarts one that hangs: its liveliness token gone, or its heartbeat topics (the
spec's ``heartbeat``) silent, for the spec's ``watchdog_s`` while the process still runs.
Restarts are bounded (``max_restarts`` within ``restart_window_s``); a child that exceeds them
is given up (``failed: restarted 5 times in 60 s``) and :attr:`Supervisor.failure` tells the
mission loop to land and end the run.  It optionally drives the mission (takeoff, then start,
once everything is alive), and shuts everything down on Ctrl-C, SIGTERM, or when the mission is
over.  Children do not outlive it, however it ends (:mod:`common.lifeline`).

With ``spawn=False`` (``flexhil mission``) the services run elsewhere (one container each under
``docker compose``, systemd units, another machine): the supervisor only connects to their router,
watches their liveliness tokens, drives and records the mission; restarting a dead service is
then the job of whoever started it (compose's ``restart: on-failure``).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from common import lifeline, security
from common.bus import Bus
from common.codec import decode
from common.config import Profile, ZenohConfig, load_profile
from common.errors import BusError, ConfigError, DecodeError, SupervisorError
from common.messages import Event, ExploreStatus, MissionCmd, OnboardState
from services.registry import REGISTRY
from services.supervisor.core.policy import Backoff, MissionTracker, RateMeter, RestartBudget
from services.supervisor.lock import VehicleLock

log = logging.getLogger(__name__)

#: Directory holding the ``common`` and ``services`` packages (a checkout or site-packages):
#: put on the children's PYTHONPATH so they run the same code as the supervisor.
PACKAGE_ROOT = Path(__file__).resolve().parents[2]
#: Start order: the registry's (producers before consumers, the vehicle side last).
START_ORDER: tuple[str, ...] = REGISTRY.names()
RUNS_DIR_ENV = "FLEXHIL_RUNS_DIR"
#: Services stopped first, and waited for, before the rest: the onboard lands the vehicle on
#: its way out, which needs the autopilot (simulated by the world or labsim) still there.
STOP_FIRST: tuple[str, ...] = ("onboard",)
#: How much later than a STOP_FIRST service the others start stopping when this supervisor
#: dies without a shutdown (common/lifeline.py): time for one COMMAND_ACK of the final land.
ORPHAN_STOP_DELAY_S = 0.3
#: After the router (re)starts, services are not judged for this long: a client whose link
#: broke retries with a growing delay (the world published again 2.5-7 s after a restart in
#: tests/supervisor/test_process_manager.py).
ROUTER_RECONNECT_GRACE_S = 20.0


def run_dir_for(profile_name: str, out: Path | str | None = None,
                env: Mapping[str, str] | None = None, cwd: Path | None = None,
                now: datetime | None = None) -> Path:
    """Where a run writes its files: where the user is, never inside the installed package.

    Parameters
    ----------
    profile_name
        Name of the profile, part of the directory name.
    out
        Explicit directory (``--out``): used as is.
    env
        Environment (default ``os.environ``): ``FLEXHIL_RUNS_DIR`` replaces ``./runs``.
    cwd
        Working directory (default the process's).
    now
        Time stamp of the run (default now, UTC).

    Returns
    -------
    Path
        ``out``, else ``$FLEXHIL_RUNS_DIR/<stamp>-<profile>``, else
        ``<cwd>/runs/<stamp>-<profile>`` (stamp ``YYYYmmdd-HHMMSS``, UTC).
    """
    if out is not None:
        return Path(out)
    env = os.environ if env is None else env
    root = Path(env[RUNS_DIR_ENV]) if env.get(RUNS_DIR_ENV) else (cwd or Path.cwd()) / "runs"
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%d-%H%M%S")
    return root / f"{stamp}-{profile_name}"


@dataclass
class Child:
    """One supervised service process."""

    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    backoff: Backoff = field(default_factory=Backoff)
    restart_at: float | None = None
    restarts: int = 0
    alive: bool = False
    last_error: str = ""
    exit_codes: list[int] = field(default_factory=list)
    #: Times the liveliness token came back after it had gone (a restart by someone else).
    token_returns: int = 0
    #: Restarts allowed within a window; past it the child is given up (:attr:`failed`).
    budget: RestartBudget = field(default_factory=RestartBudget)
    #: Final state of a child given up ("failed: restarted 5 times in 60 s"); '' while kept.
    failed: str = ""
    #: Topics whose silence means hung (the spec's ``heartbeat``), and how long is too long.
    heartbeat: tuple[str, ...] = ()
    watchdog_s: float = 5.0
    #: Whether the child declares a liveliness token (the router does not).
    has_token: bool = True
    #: Hangs the watchdog ended, and what it saw the last time.
    watchdog_kills: int = 0
    watchdog_last: str = ""
    #: Watch state of the current process: token seen/lost, last heartbeat sample.
    token_seen: bool = False
    token_lost_at: float | None = None
    last_beat: float | None = None
    _seen_gone: bool = False
    _log_pos: int = 0

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def hung(self, now: float, grace_from: float = 0.0) -> str:
        """Why the running process looks hung at ``now``, or '' if it does not.

        ``grace_from``: no silence counts from before this time (the router's last start:
        every token and sample pauses while clients reconnect).
        """
        if not self.running():
            return ""
        # The token counts only without heartbeat samples: while they flow the process is
        # not hung, whatever a late undeclaration of a previous process's token said.
        lost = self.token_lost_at
        if self.has_token and self.token_seen and not self.alive and self.last_beat is None \
                and lost is not None and now - max(lost, grace_from) > self.watchdog_s:
            return f"liveliness token gone for {now - lost:.0f} s"
        if self.last_beat is not None and \
                now - max(self.last_beat, grace_from) > self.watchdog_s:
            return f"no {', '.join(self.heartbeat)} for {now - self.last_beat:.0f} s"
        return ""

    def scan_log(self) -> None:
        """Remember the last error-looking line the service wrote."""
        try:
            with self.log_path.open("rb") as f:
                f.seek(self._log_pos)
                chunk = f.read()
                self._log_pos = f.tell()
        except OSError:
            return
        for line in chunk.decode(errors="replace").splitlines():
            if " ERROR " in line or " CRITICAL " in line or line.startswith(("error:", "Trace")):
                self.last_error = line.strip()[-160:]


@dataclass
class Status:
    """A row of the live status table.

    ``state`` is ``alive``, ``starting``, ``restarting in 2.0 s``, ``down`` or the final
    ``failed: ...``; ``watchdog`` says how often the watchdog ended a hang, and why last.
    """

    service: str
    running: bool
    alive: bool
    restarts: int
    rates: dict[str, float]
    last_error: str
    state: str = ""
    watchdog: str = ""


class Supervisor:
    """Start, watch, restart and stop a profile's services.

    Parameters
    ----------
    profile
        Profile name or path.
    router_listen
        Endpoint the in-process router listens on; services connect to it.
    run_dir
        Where service logs go (``<run_dir>/logs/<service>.log``; default
        :func:`run_dir_for` the profile).
    sets
        ``--set`` overrides passed to every service.
    extra_args
        Extra CLI arguments per service (e.g. ``{"world": ["--speed", "4"]}``).
    services
        Subset of the profile's enabled services to run (default: all enabled).
    drive_mission
        Send takeoff/start once all services are alive (default: the profile's
        ``mission.autostart``).
    record
        Record the bus into this MCAP file (``flexhil record`` as a child process, started
        before the services and stopped after them, so it sees every message); None: no
        recording.
    view
        Start ``flexhil view`` as a child process with these extra arguments (e.g.
        ``["--port", "9090"]``), before the services so it sees the map's first dump; None:
        no view.  :attr:`view_url` is the page to open once it serves.
    spawn
        True: take the vehicle's lock, start the router and the services as child processes.
        False: the services and the router run elsewhere; ``router_listen`` is then the
        endpoint to connect to, and the supervisor watches, drives and records only (a
        service's restarts are counted from its liveliness token coming back).
    max_restarts, restart_window_s
        A child restarted ``max_restarts`` times within ``restart_window_s`` is given up
        when it dies again.
    backoff_initial_s
        First restart delay; it doubles for a child that keeps dying (up to 20 s).
    watchdog_s
        Per-service watchdog timeouts replacing the specs' ``watchdog_s``.
    lock_dir
        Directory of the vehicle lock (default :func:`.lock.lock_dir`).

    Notes
    -----
    Call :meth:`start` and :meth:`poll` from one long-lived thread: the kernel sends a child
    its parent-death signal when the *thread* that started it ends.
    """

    def __init__(
        self,
        profile: str,
        router_listen: str = "tcp/127.0.0.1:7447",
        run_dir: Path | None = None,
        sets: Sequence[str] = (),
        extra_args: dict[str, list[str]] | None = None,
        services: Sequence[str] | None = None,
        drive_mission: bool | None = None,
        start_timeout_s: float = 60.0,
        env: dict[str, str] | None = None,
        record: Path | None = None,
        spawn: bool = True,
        view: Sequence[str] | None = None,
        max_restarts: int = 5,
        restart_window_s: float = 60.0,
        backoff_initial_s: float = 0.5,
        watchdog_s: Mapping[str, float] | None = None,
        lock_dir: Path | None = None,
    ) -> None:
        self.profile: Profile = load_profile(profile, sets=sets)
        self.profile_arg = profile
        self.sets = list(sets)
        self.secure = self.profile.security.mode == "mtls"
        if self.secure:
            # First use creates the CA, the certificates and the rules; later runs reuse them.
            security.ensure_material(self.profile, REGISTRY)
            router_listen = security.secure_endpoint(router_listen)
        self.router_listen = router_listen
        self.run_dir = Path(run_dir) if run_dir else run_dir_for(self.profile.name)
        # Children run where the user is, so relative paths (a --profile file, the mapper's
        # default data_dir) mean what they mean to the user, never the package directory.
        self.cwd = Path.cwd()
        self.extra_args = extra_args or {}
        enabled = self.profile.enabled_services()
        if services is not None:
            unknown = set(services) - set(enabled)
            if unknown:
                raise SupervisorError(f"services {sorted(unknown)} are not enabled in "
                                      f"profile {self.profile.name}")
            enabled = [s for s in enabled if s in services]
        self.names = [s for s in START_ORDER if s in enabled]
        self.drive_mission = (self.profile.mission.autostart if drive_mission is None
                              else drive_mission)
        self.start_timeout_s = start_timeout_s
        self.env = dict(env or os.environ)
        self.env["PYTHONPATH"] = (str(PACKAGE_ROOT) + os.pathsep
                                  + self.env.get("PYTHONPATH", ""))
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        # Every child ends when this process does (common/lifeline.py).
        self.env[lifeline.PARENT_PID_ENV] = str(os.getpid())
        self.max_restarts = max_restarts
        self.restart_window_s = restart_window_s
        self.backoff_initial_s = backoff_initial_s
        self.watchdog_overrides = dict(watchdog_s or {})
        self.lock = VehicleLock(self.profile.vehicle, lock_dir) if spawn else None
        #: First child given up, as "<name> failed: ..."; '' while every child is kept.
        self.failure = ""
        #: Monotonic time the router child last started (silences before it do not count).
        self._router_started = 0.0
        #: Why no service is judged hung right now ('' when they are): see _router_suspect.
        self.router_suspect = ""
        self.children: dict[str, Child] = {}
        #: Heartbeat topic -> the children it proves alive (filled by :meth:`start`).
        self._beats: dict[str, list[Child]] = {}
        self.rates: dict[str, RateMeter] = {}
        self.mission = MissionTracker()
        self.stop = threading.Event()
        self.bus: Bus | None = None
        #: The router process (``flexhil router``; mtls: with the access rules).
        self.router_child: Child | None = None
        self._lock = threading.Lock()
        self.listeners: list[Callable[[str, bytes], None]] = []
        self.mission_started = False
        self.outcome = ""
        self.record_path = Path(record) if record is not None else None
        self.recorder: Child | None = None
        self.recorder_alive = False
        self.spawn = spawn
        self.recorder_stats: dict[str, object] | None = None
        self.view_args = list(view) if view is not None else None
        self.viewer: Child | None = None
        #: The live view's page, once ``flexhil view`` serves it ('' before, or without one).
        self.view_url = ""
        #: After shutdown: messages per topic the services (and this bus) published, from
        #: their last log lines (topics of a service that did not say are absent).
        self.published: dict[str, int] | None = None

    # ------------------------------------------------------------------ processes

    def _argv(self, name: str) -> list[str]:
        argv = [sys.executable, "-m", "services.cli", name, "--profile", self.profile_arg,
                "--mode", "client", "--connect", self.router_listen]
        for s in self.sets:
            argv += ["--set", s]
        return argv + list(self.extra_args.get(name, []))

    def _new_child(self, name: str, argv: list[str], has_token: bool = True) -> Child:
        try:
            spec = REGISTRY.get(name)
            heartbeat, timeout = spec.heartbeat, spec.watchdog_s
        except ConfigError:
            heartbeat, timeout = (), 5.0
        return Child(name, argv, self.run_dir / "logs" / f"{name}.log",
                     backoff=Backoff(initial_s=self.backoff_initial_s),
                     budget=RestartBudget(self.max_restarts, self.restart_window_s),
                     heartbeat=heartbeat,
                     watchdog_s=self.watchdog_overrides.get(name, timeout),
                     has_token=has_token)

    def _spawn(self, child: Child) -> None:
        child.log_path.parent.mkdir(parents=True, exist_ok=True)
        logf = child.log_path.open("ab")
        env = self.env
        if child.name not in STOP_FIRST:
            env = {**env, lifeline.DELAY_ENV: str(ORPHAN_STOP_DELAY_S)}
        try:
            # A session of its own: a Ctrl-C at the terminal reaches only the supervisor,
            # which stops the services in order; the child's life is tied to ours by
            # common/lifeline.py instead.
            child.proc = subprocess.Popen(child.argv, stdout=logf, stderr=subprocess.STDOUT,
                                          cwd=self.cwd, env=env, start_new_session=True)
        finally:
            logf.close()
        now = time.monotonic()
        child.backoff.started(now)
        child.restart_at = None
        child.token_seen = False
        child.token_lost_at = None
        child.last_beat = None
        if child is self.router_child:
            self._router_started = now
        log.info("started %s (pid %d)", child.name, child.proc.pid)

    def _client_zenoh(self) -> ZenohConfig:
        from common.runtime import secured_zenoh

        return secured_zenoh(self.profile, ZenohConfig(mode="client",
                                                       connect=[self.router_listen]),
                             "supervisor")

    def _start_router(self) -> None:
        """``flexhil router`` as a supervised child (restarted like a service when it dies);
        under mtls with the access rules, its log (``logs/router.log``) reporting every
        denial."""
        argv = [sys.executable, "-m", "services.cli", "router", "--profile", self.profile_arg,
                "--listen", self.router_listen, "--alive-for", self.profile.vehicle,
                "--log-level", "INFO"]
        for s in self.sets:
            argv += ["--set", s]
        self.router_child = self._new_child("router", argv)
        self._spawn(self.router_child)

    def _open_bus(self, timeout_s: float = 30.0) -> Bus:
        """The supervisor's bus; retried until the router (a child under mtls) listens."""
        deadline = time.monotonic() + timeout_s
        while True:
            bus = Bus(self._client_zenoh(), vehicle=self.profile.vehicle, service="supervisor")
            try:
                return bus.open()
            except BusError as exc:
                if time.monotonic() > deadline or (self.router_child is not None
                                                   and not self.router_child.running()):
                    raise SupervisorError(
                        f"cannot reach the router at {self.router_listen}: {exc}"
                        + (f" (see {self.router_child.log_path})" if self.router_child else "")
                    ) from None
                time.sleep(0.2)

    def start(self) -> None:
        """Open the router and the supervisor's bus, then start every service.

        Without ``spawn``, connect to the router at ``router_listen`` and only register the
        services to watch.
        """
        if self.spawn:
            assert self.lock is not None
            # First: a refused second supervisor must not have started anything.
            self.lock.acquire()
            self.run_dir.mkdir(parents=True, exist_ok=True)  # the router child's log is there
            self._start_router()
        self.bus = self._open_bus()
        # After the bus: services that follow this token (FLEXHIL_EXIT_WITH) also stop when
        # the run directory cannot be made.
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for name in self.names:
            # Registered before the liveliness subscription, whose history reports the
            # tokens of services that are already up.
            self.children[name] = self._new_child(name, self._argv(name) if self.spawn else [])
        for child in self.children.values():
            for topic in child.heartbeat:
                self._beats.setdefault(topic, []).append(child)
        self.bus.on_liveliness(self._on_liveliness)
        self.bus.subscribe_raw(self._on_traffic)
        if self.record_path is not None:
            self._start_recorder(self.record_path)
        if self.view_args is not None:
            self._start_view(self.view_args)
        if self.spawn:
            for child in self.children.values():
                self._spawn(child)

    def _start_recorder(self, path: Path, timeout_s: float = 30.0) -> None:
        """Start ``flexhil record`` and wait for its token: then it has subscribed."""
        from services.supervisor.record import RECORDER

        argv = [sys.executable, "-m", "services.cli", "record", "--profile", self.profile_arg,
                "--mode", "client", "--connect", self.router_listen, "--out", str(path),
                "--vehicle", self.profile.vehicle, "--log-level", "INFO"]
        for s in self.sets:
            argv += ["--set", s]
        self.recorder = Child(RECORDER, argv, self.run_dir / "logs" / f"{RECORDER}.log")
        self._spawn(self.recorder)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            if self.recorder_alive:
                return
            if not self.recorder.running():
                break
            time.sleep(0.05)
        # A recording is an output, not part of the mission: fly without it rather than not.
        log.warning("the recorder did not come up within %.0f s (see %s); flying without "
                    "a recording", timeout_s, self.recorder.log_path)

    def _start_view(self, args: list[str], timeout_s: float = 30.0) -> None:
        """Start ``flexhil view`` and wait (bounded) for the page's address in its log."""
        argv = [sys.executable, "-m", "services.cli", "view", "--profile", self.profile_arg,
                "--mode", "client", "--connect", self.router_listen,
                "--vehicle", self.profile.vehicle, "--log-level", "INFO", *args]
        for s in self.sets:
            argv += ["--set", s]
        self.viewer = Child("view", argv, self.run_dir / "logs" / "view.log")
        self._spawn(self.viewer)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            try:
                for line in self.viewer.log_path.read_text(errors="replace").splitlines():
                    if line.startswith("view: http"):
                        self.view_url = line.split(" ", 1)[1].strip()
                        return
            except OSError:
                pass
            if not self.viewer.running():
                break
            time.sleep(0.1)
        # A view is for a person watching, not part of the mission: fly without it.
        log.warning("the view did not come up within %.0f s (see %s); flying without it",
                    timeout_s, self.viewer.log_path)

    def stop_view(self, grace_s: float = 10.0) -> None:
        """SIGTERM the view (its page goes); SIGKILL after ``grace_s``."""
        v = self.viewer
        if v is None or v.proc is None or not v.running():
            return
        try:
            os.killpg(v.proc.pid, signal.SIGTERM)
            v.proc.wait(timeout=grace_s)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(v.proc.pid, signal.SIGKILL)
            v.proc.wait(timeout=5)

    def stop_recorder(self, grace_s: float = 60.0) -> dict[str, object] | None:
        """SIGTERM the recorder (it finishes the file) and return its stats, if any."""
        import json

        from services.supervisor.record import stats_path

        rec = self.recorder
        if rec is None or rec.proc is None or self.record_path is None:
            return None
        if rec.running():
            try:
                os.killpg(rec.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                rec.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                log.warning("the recorder did not finish within %.0f s; killing it "
                            "(the file stays readable up to its last chunk)", grace_s)
                os.killpg(rec.proc.pid, signal.SIGKILL)
                rec.proc.wait(timeout=5)
        try:
            return json.loads(stats_path(self.record_path).read_text())
        except (OSError, ValueError) as exc:
            log.warning("no recorder stats: %s", exc)
            return None

    def _published_counts(self) -> dict[str, int]:
        """Messages per topic the services published, from the ``published=`` line each
        writes when it stops (restarts summed), plus this bus's own.

        Topics of a service that wrote no such line (killed after the grace period) are left
        out: their count is unknown, not zero.
        """
        import json

        from common.runtime import PUBLISHED_TAG, published_counts

        total: Counter[str] = Counter()
        unknown: set[str] = set()
        for child in self.children.values():
            found = False
            try:
                lines = child.log_path.read_text(errors="replace").splitlines()
            except OSError:
                lines = []
            for line in lines:
                if PUBLISHED_TAG in line:
                    try:
                        total.update(json.loads(line.split(PUBLISHED_TAG, 1)[1]))
                        found = True
                    except ValueError:
                        continue
            if not found:
                if self.spawn:
                    log.info("%s reported no publication counts", child.name)
                unknown.update(REGISTRY.get(child.name).publishes)
        if self.bus is not None:
            total.update(published_counts(self.bus))
        return {t: n for t, n in total.items() if t not in unknown}

    def _on_liveliness(self, service: str, alive: bool) -> None:
        if self.recorder is not None and service == self.recorder.name:
            self.recorder_alive = alive
            return
        with self._lock:
            child = self.children.get(service)
            if child is None and service == "router":
                child = self.router_child
            if child is None:
                return
            if alive and child._seen_gone:
                child.token_returns += 1
                child._seen_gone = False
            elif not alive and child.alive:
                child._seen_gone = True
                child.token_lost_at = time.monotonic()
                if not self.stop.is_set():
                    log.warning("%s lost its liveliness token", service)
            if alive:
                child.token_seen = True
                child.token_lost_at = None
            child.alive = alive

    def _on_traffic(self, topic: str, payload: bytes) -> None:
        now = time.monotonic()
        with self._lock:
            self.rates.setdefault(topic, RateMeter()).tick(now)
            for child in self._beats.get(topic, ()):
                child.last_beat = now
        if topic == "onboard/state":
            try:
                st = decode(payload, OnboardState)
                self.mission.on_state(st.state, st.reason, now)
            except DecodeError:
                pass
        elif topic == "event/collision":
            try:
                ev = decode(payload, Event)
                self.mission.on_collision(str(ev.data.get("obstacle", ev.detail)))
            except DecodeError:
                pass
        elif topic == "explore/status":
            try:
                es = decode(payload, ExploreStatus)
                self.mission.on_status(es.coverage, es.done)
            except DecodeError:
                pass
        for fn in self.listeners:
            try:
                fn(topic, payload)
            except Exception:
                log.exception("traffic listener failed")

    def wait_all_alive(self, timeout_s: float | None = None) -> bool:
        """Wait until every service's liveliness token is up (or the deadline)."""
        deadline = time.monotonic() + (timeout_s or self.start_timeout_s)
        while time.monotonic() < deadline and not self.stop.is_set() and not self.failure:
            self.poll()
            with self._lock:
                if all(c.alive for c in self.children.values()):
                    return True
            time.sleep(0.1)
        return False

    def supervised(self) -> list[Child]:
        """The children this supervisor keeps running: the router first, then the services."""
        head = [self.router_child] if self.router_child is not None else []
        return [*head, *self.children.values()]

    def poll(self) -> None:
        """Kill hung children, reap dead ones, and restart them when their backoff has passed
        (or give them up when they have used their restart budget)."""
        if not self.spawn:
            return
        now = time.monotonic()
        rc = self.router_child
        suspect = self.router_suspect = self._router_suspect(now)
        for child in self.supervised():
            child.scan_log()
            if child.failed:
                continue
            # Services are judged only through a working router: without one every token and
            # sample stops, and restarting them would not help.  The router is judged alone.
            if not self.stop.is_set() and (child is rc or not suspect):
                with self._lock:
                    why = child.hung(now, self._router_started)
                if why:
                    self._kill_hung(child, why)
            if child.proc is not None and child.proc.poll() is not None and \
                    child.restart_at is None:
                code = child.proc.returncode
                child.exit_codes.append(code)
                child.alive = False
                if self.stop.is_set():
                    continue
                child.last_error = child.last_error or f"exited with status {code}"
                if not child.budget.allow(now):
                    child.failed = child.budget.verdict()
                    child.proc = None
                    log.error("%s %s (last: %s); giving it up", child.name, child.failed,
                              child.last_error)
                    self.failure = self.failure or f"{child.name} {child.failed}"
                    continue
                delay = child.backoff.next_delay(now)
                child.restart_at = now + delay
                log.warning("%s exited with status %s; restarting in %.1f s", child.name, code,
                            delay)
            if child.restart_at is not None and now >= child.restart_at and \
                    not self.stop.is_set():
                child.restarts += 1
                self._spawn(child)

    def _router_suspect(self, now: float) -> str:
        """Why the router may be what silences the services ('' if there is no reason).

        Down or restarting; its token gone (our session's lease gave it up); its process
        stopped; or every service with a heartbeat silent at once (a frozen router does that
        about 10 s before its lease expires; two services hanging together is less likely).
        """
        rc = self.router_child
        if rc is None:
            return ""
        if not rc.running():
            return "router not running"
        if rc.restarts and now - self._router_started < ROUTER_RECONNECT_GRACE_S:
            return "router restarted, clients reconnecting"
        if rc.token_seen and not rc.alive:
            return "router token gone"
        if rc.proc is not None and _process_state(rc.proc.pid) in ("T", "t"):
            return "router process stopped"
        with self._lock:
            beating = [c for c in self.children.values()
                       if c.running() and c.last_beat is not None]
            silent = [c for c in beating
                      if now - max(c.last_beat or 0.0, self._router_started) > c.watchdog_s]
        if len(beating) >= 2 and len(silent) == len(beating):
            return "every heartbeat silent"
        return ""

    def _kill_hung(self, child: Child, why: str) -> None:
        """SIGKILL a hung child's process group; the exit path of :meth:`poll` restarts it.

        SIGKILL, not SIGTERM: a stopped (SIGSTOP) or deadlocked process never runs its
        handler, and a hang that a stop path could end is not a hang.
        """
        assert child.proc is not None
        child.watchdog_kills += 1
        child.watchdog_last = f"{why}: killed at {datetime.now(UTC):%H:%M:%S}"
        child.last_error = f"watchdog: {why}"
        log.warning("%s (pid %d) looks hung (%s): killing it", child.name, child.proc.pid, why)
        try:
            os.killpg(child.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            child.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            log.error("%s (pid %d) survived SIGKILL for 5 s", child.name, child.proc.pid)

    def restarts_of(self, child: Child) -> int:
        """Restarts of a service: by this supervisor, or seen as its token coming back."""
        return child.restarts if self.spawn else child.token_returns

    # ------------------------------------------------------------------ mission

    def send(self, command: str, altitude_m: float | None = None) -> None:
        """Publish a mission command (takeoff, start, land, abort)."""
        assert self.bus is not None
        self.bus.publish("mission/cmd", MissionCmd(stamp=time.time(), command=command,
                                                   altitude_m=altitude_m, origin="supervisor"))
        log.info("mission command: %s", command)

    def start_mission(self, timeout_s: float = 60.0) -> bool:
        """Take off, wait for HOVER, then start waypoint flight."""
        alt = self.profile.mission.takeoff_altitude_m
        deadline = time.monotonic() + timeout_s
        next_send = 0.0
        # Repeat the takeoff command until the state machine reacts: a command sent before the
        # onboard has subscribed would otherwise be lost.
        while time.monotonic() < deadline and not self.stop.is_set():
            if self.mission.last_state in ("HOVER", "FLIGHT"):
                break
            if self.mission.collision:
                return False  # a contact during take-off: the caller ends the mission
            if self.failure:
                return False  # a child given up: the caller lands and ends the mission
            if self.mission.last_state in ("DISARMED", "LANDED", "") and \
                    time.monotonic() >= next_send:
                self.send("takeoff", alt)
                next_send = time.monotonic() + 3.0
            self.poll()
            time.sleep(0.1)
        else:
            return False
        self.send("start")
        self.mission_started = True
        return True

    def status(self) -> list[Status]:
        """One row per supervised child (the router first), for the live table."""
        now = time.monotonic()
        with self._lock:
            rates = {t: m.rate_hz(now) for t, m in self.rates.items()}
            rows = []
            for c in self.supervised():
                running = c.running() or (not self.spawn and c.alive)
                # The router has no token: its process running is all there is to see.
                alive = c.alive if c.has_token else running
                rows.append(Status(c.name, running, alive, self.restarts_of(c),
                                   _rates_of(c.name, rates), c.last_error,
                                   _state_of(c, running, alive, now),
                                   f"{c.watchdog_kills}x: {c.watchdog_last}"
                                   if c.watchdog_kills else ""))
        return rows

    # ------------------------------------------------------------------ shutdown

    def shutdown(self, grace_s: float = 10.0) -> None:
        """SIGTERM every service, vehicle side first, then SIGKILL stragglers, then stop the
        recorder (it records to the end) and close the bus.  The recorder's stats are in
        :attr:`recorder_stats`.

        The :data:`STOP_FIRST` services (the onboard) are stopped and waited for (up to half of
        ``grace_s``) before the others: an onboard stopping in flight commands a land, and the
        autopilot that must acknowledge it is the world's (or labsim's) in simulation.
        """
        self.stop.set()
        if self.spawn:
            order = list(reversed(self.names))
            first = [n for n in order if n in STOP_FIRST]
            self._terminate([self.children[n] for n in first if n in self.children], grace_s / 2)
            self._terminate([self.children[n] for n in order if n not in STOP_FIRST
                             and n in self.children], grace_s)
        self.recorder_stats = self.stop_recorder()
        self.stop_view()
        self.published = self._published_counts()
        if self.spawn:
            self.close()
        # Without spawn the bus stays open until close(): its liveliness token is what the
        # services of a compose run follow (FLEXHIL_EXIT_WITH), and they should stop only once
        # the run directory is written.

    def _terminate(self, children: Sequence[Child], grace_s: float) -> None:
        """SIGTERM ``children``, wait up to ``grace_s`` for them, SIGKILL the rest."""
        for child in children:
            if child.running():
                assert child.proc is not None
                try:
                    os.killpg(child.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for child in children:
            if child.proc is None:
                continue
            # A stopped or hung process never runs its SIGTERM handler: no point waiting.
            hung = bool(child.hung(time.monotonic(), self._router_started))
            try:
                child.proc.wait(timeout=0.1 if hung else max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s ignored SIGTERM; killing", child.name)
                try:
                    os.killpg(child.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                child.proc.wait(timeout=5)

    def close(self) -> None:
        """Close the bus (its liveliness token goes), stop the router child and release the
        vehicle's lock; idempotent."""
        self.stop.set()  # no restart of the router from here on
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        rc = self.router_child
        if rc is not None and rc.proc is not None and rc.running():
            try:
                os.killpg(rc.proc.pid, signal.SIGTERM)
                rc.proc.wait(timeout=10)
            except ProcessLookupError:
                pass
            except subprocess.TimeoutExpired:
                os.killpg(rc.proc.pid, signal.SIGKILL)
                rc.proc.wait(timeout=5)
        if self.lock is not None:
            # Last: a next supervisor may start only once nothing of this one runs.
            self.lock.release()


def _process_state(pid: int) -> str:
    """The kernel's one-letter state of ``pid`` (``R``, ``S``, ``T`` stopped, ...), '' if
    unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rsplit(")", 1)[-1].split()[0]


def _state_of(c: Child, running: bool, alive: bool, now: float) -> str:
    if c.failed:
        return c.failed
    if c.restart_at is not None:
        return f"restarting in {max(0.0, c.restart_at - now):.1f} s"
    if alive:
        return "alive"
    if running:
        if c.token_lost_at is not None:
            return f"token lost {now - c.token_lost_at:.0f} s ago"
        return "starting"
    return "down"


def _rates_of(service: str, rates: dict[str, float]) -> dict[str, float]:
    # The rate column shows what the service publishes, as its spec declares.
    try:
        produces = REGISTRY.get(service).publishes
    except ConfigError:
        return {}
    return {t: rates[t] for t in produces if rates.get(t)}
