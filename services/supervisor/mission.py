"""Run one mission under the supervisor: start, take off, explore, land, record, shut down."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from common.errors import FlexhilError, SupervisorError
from common.messages import Event, MapSnapshot
from services.supervisor.evaluate import ground_truth_coverage
from services.supervisor.recorder import Recorder
from services.supervisor.supervisor import Supervisor

log = logging.getLogger(__name__)


class MissionUI(Protocol):
    """What the mission loop shows a person (a status table, a progress bar, or nothing)."""

    def update(self, sup: Supervisor, rec: Recorder) -> None: ...

    def close(self) -> None: ...


class NullUI:
    """No display (tests, non-interactive runs)."""

    def update(self, sup: Supervisor, rec: Recorder) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass
class MissionResult:
    """Outcome of :func:`run_mission`."""

    outcome: str
    summary: dict[str, Any]
    run_dir: Path
    snapshot: MapSnapshot | None = None


def run_mission(
    sup: Supervisor,
    run_dir: Path,
    ui: MissionUI | None = None,
    max_wall_s: float = 600.0,
    until: str = "landed",
    hold_limit_s: float = 30.0,
) -> MissionResult:
    """Start ``sup``'s services (or, without ``sup.spawn``, wait for them), fly the mission
    and write ``run_dir``.

    ``until``: ``landed`` ends when the vehicle has flown and landed (mission complete or a
    failsafe landing), and also, after commanding a land, on a collision (outcome
    ``"collision"``) or a failsafe hold lasting over ``hold_limit_s`` of wall time (holds that
    only an operator's ``start`` clears); ``forever`` runs until Ctrl-C/SIGTERM or
    ``max_wall_s``.  Under either, a child the supervisor gave up (it used its restart
    budget, :attr:`Supervisor.failure`) lands the vehicle and ends the run with outcome
    ``"failed: <service> failed: restarted N times in W s"``.
    """
    ui = ui or NullUI()
    rec = Recorder(sup.profile.pose_topic, run_dir, truth_topic_of(sup.profile.enabled_services()))
    sup.listeners.append(rec.on_traffic)
    outcome = "stopped"
    snap: MapSnapshot | None = None
    summary: dict[str, Any] = {}
    t0 = time.monotonic()
    try:
        sup.start()
        if not sup.wait_all_alive():
            if sup.failure:
                raise SupervisorError(f"{sup.failure} before the mission started")
            missing = [f"{c.name} ({c.last_error or 'no liveliness token'})"
                       for c in sup.children.values() if not c.alive]
            raise SupervisorError(f"services not alive after {sup.start_timeout_s:.0f} s: "
                                  + ", ".join(missing))
        if sup.drive_mission and not sup.start_mission(timeout_s=min(120.0, max_wall_s)) \
                and not sup.mission.collision and not sup.failure:
            raise SupervisorError(f"take-off did not reach HOVER (onboard state: "
                                  f"{sup.mission.last_state or 'none'})")
        while not sup.stop.is_set():
            sup.poll()
            ui.update(sup, rec)
            m = sup.mission
            if sup.failure:
                # A child given up: the system no longer works as a whole, whatever `until`
                # says.  Land if the onboard can still hear us; shutdown's SIGTERM to the
                # onboard (its own finally path lands) covers the case it cannot.
                outcome = f"failed: {sup.failure}"
                log.error("%s: landing and ending the mission", sup.failure)
                if m.flew and not m.over:
                    _land(sup)
                break
            if until == "landed" and sup.mission_started and m.over:
                outcome = "complete" if m.complete else (
                    f"landed early ({m.failsafe or 'not done'})")
                break
            if until == "landed" and m.collision:
                # The onboard holds after a contact until an operator says `start`; an
                # unattended mission has no operator, so it ends here, on the ground.
                outcome = "collision"
                log.warning("collision with %s: landing and ending the mission", m.collision)
                _land(sup)
                break
            if until == "landed" and m.held_for(time.monotonic()) > hold_limit_s:
                outcome = f"failsafe hold for over {hold_limit_s:.0f} s ({m.hold_reason})"
                log.warning("%s: landing and ending the mission", outcome)
                _land(sup)
                break
            if time.monotonic() - t0 > max_wall_s:
                outcome = f"wall-time limit {max_wall_s:.0f} s reached"
                log.warning(outcome)
                if sup.mission_started:
                    _land(sup)
                break
            time.sleep(0.2)
        ui.update(sup, rec)
        mapper = sup.children.get("mapper")
        # A mapper given up answers no query: asking would only wait out the deadline.
        snap = rec.fetch_map(sup.bus) if sup.bus is not None and mapper is not None \
            and not mapper.failed else None
        if snap is not None and sup.bus is not None:
            # Tells a replay which of the recorded scans the saved map.bt holds
            # (services/mapper/replay.py).
            span = {k: v for k, v in (("first_scan_stamp", snap.first_scan_stamp),
                                      ("last_scan_stamp", snap.last_scan_stamp))
                    if v is not None}
            sup.bus.publish("event/map_saved", Event(
                stamp=snap.stamp, kind="map_saved", detail=str(run_dir / "map.bt"),
                data={"scans_inserted": snap.scans_inserted, "seq": snap.seq, **span}))
        coverage, cov_detail = ground_truth_coverage(sup.profile, snap)
        summary = rec.write(
            extra={"outcome": outcome, "profile": sup.profile.name,
                   "restarts": {c.name: sup.restarts_of(c) for c in sup.supervised()},
                   "watchdog": {c.name: c.watchdog_kills for c in sup.supervised()
                                if c.watchdog_kills},
                   "failed": {c.name: c.failed for c in sup.supervised() if c.failed},
                   **cov_detail},
            coverage=coverage,
        )
    finally:
        ui.close()
        sup.shutdown()
    if sup.record_path is not None and summary:
        summary = _add_recording(summary, sup, Path(run_dir))
    if rec.truth_topic is not None and summary:
        summary = _add_evaluation(summary, Path(run_dir))
    return MissionResult(outcome, summary, Path(run_dir), snap)


def _add_recording(summary: dict[str, Any], sup: Supervisor, run_dir: Path) -> dict[str, Any]:
    """Put the recorder's load (CPU, MB per minute) and counts into ``summary.json``."""
    st = sup.recorder_stats
    if not st:
        summary["recorder"] = {"path": str(sup.record_path), "error": "no stats (see "
                               "logs/recorder.log)"}
    else:
        keep = ("path", "wall_s", "cpu_s", "cpu_percent_of_core", "file_bytes", "mb_per_min",
                "written", "dropped", "decode_errors")
        summary["recorder"] = {k: st[k] for k in keep if k in st}
        # Against what the publishers say they sent (their last log lines): a difference is a
        # sample the recorder never received.
        received: dict[str, int] = st.get("received", {})  # type: ignore[assignment]
        published = sup.published or {}
        summary["recorder"]["published"] = published
        summary["recorder"]["missed"] = {
            t: n - received.get(t, 0) for t, n in sorted(published.items())
            if n != received.get(t, 0)}
        log.info("recorder: %.2f %% of a core, %.2f MB/min, %d messages",
                 float(st.get("cpu_percent_of_core", 0.0)),  # type: ignore[arg-type]
                 float(st.get("mb_per_min", 0.0)),  # type: ignore[arg-type]
                 sum(st.get("written", {}).values()))  # type: ignore[union-attr]
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def truth_topic_of(services: list[str]) -> str:
    """What an estimate is judged against: the motion capture when there is one, else the
    simulator's truth."""
    return "pose/mocap" if "mocap" in services else "pose/truth"


def _add_evaluation(summary: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """Score the estimate against truth (:mod:`services.supervisor.accuracy`) into the summary.

    Best effort: a run whose estimate cannot be scored (evo missing, no overlap) still has its
    files; the reason goes into ``summary.json``.
    """
    try:
        from services.supervisor.accuracy import evaluate_run

        evaluate_run(run_dir)
        return json.loads((run_dir / "summary.json").read_text())
    except (FlexhilError, ImportError, OSError, ValueError) as exc:
        log.warning("estimate not evaluated: %s", exc)
        summary["evaluation_error"] = str(exc)
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary


def _land(sup: Supervisor, timeout_s: float = 30.0) -> bool:
    """Command a land and wait (bounded) until the onboard reports the vehicle on the ground."""
    sup.send("land")
    deadline = time.monotonic() + timeout_s
    while not sup.mission.over and time.monotonic() < deadline:
        sup.poll()
        time.sleep(0.2)
    if not sup.mission.over:
        log.warning("no landing reported within %.0f s of the land command", timeout_s)
    return sup.mission.over
