"""Run one mission under the supervisor: start, take off, explore, land, record, shut down."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from common.errors import SupervisorError
from common.messages import MapSnapshot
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
) -> MissionResult:
    """Start ``sup``'s services, fly the mission and write ``run_dir``.

    ``until``: ``landed`` ends when the vehicle has flown and landed (mission complete or a
    failsafe landing); ``forever`` runs until Ctrl-C/SIGTERM or ``max_wall_s``.
    """
    ui = ui or NullUI()
    rec = Recorder(sup.profile.pose_topic, run_dir)
    sup.listeners.append(rec.on_traffic)
    outcome = "stopped"
    snap: MapSnapshot | None = None
    summary: dict[str, Any] = {}
    t0 = time.monotonic()
    try:
        sup.start()
        if not sup.wait_all_alive():
            missing = [f"{c.name} ({c.last_error or 'no liveliness token'})"
                       for c in sup.children.values() if not c.alive]
            raise SupervisorError(f"services not alive after {sup.start_timeout_s:.0f} s: "
                                  + ", ".join(missing))
        if sup.drive_mission and not sup.start_mission(timeout_s=min(120.0, max_wall_s)):
            raise SupervisorError(f"take-off did not reach HOVER (onboard state: "
                                  f"{sup.mission.last_state or 'none'})")
        while not sup.stop.is_set():
            sup.poll()
            ui.update(sup, rec)
            if until == "landed" and sup.mission_started and sup.mission.over:
                outcome = "complete" if sup.mission.complete else (
                    f"landed early ({sup.mission.failsafe or 'not done'})")
                break
            if time.monotonic() - t0 > max_wall_s:
                outcome = f"wall-time limit {max_wall_s:.0f} s reached"
                log.warning(outcome)
                if sup.mission_started:
                    sup.send("land")
                    deadline = time.monotonic() + 30
                    while not sup.mission.over and time.monotonic() < deadline:
                        sup.poll()
                        time.sleep(0.2)
                break
            time.sleep(0.2)
        ui.update(sup, rec)
        snap = rec.fetch_map(sup.bus) if sup.bus is not None and "mapper" in sup.names \
            else None
        coverage, cov_detail = ground_truth_coverage(sup.profile, snap)
        summary = rec.write(
            extra={"outcome": outcome, "profile": sup.profile.name,
                   "restarts": {c.name: c.restarts for c in sup.children.values()},
                   **cov_detail},
            coverage=coverage,
        )
    finally:
        ui.close()
        sup.shutdown()
    return MissionResult(outcome, summary, Path(run_dir), snap)
