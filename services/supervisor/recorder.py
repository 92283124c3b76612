"""Record a mission from the bus and write the run directory.

Files: ``trajectory.tum`` (TUM: ``t x y z qx qy qz qw``, as evo reads), ``coverage.csv``,
with an estimated pose also ``trajectory_est.tum`` (every estimate) and ``trajectory_gt.tum``
(the truth it is judged against, full rate),
``paths.npz`` (planned and reactive paths), ``map.bt`` (the mapper's snapshot), ``summary.json``
(``coverage``, ``flight_time_s``, ``path_length_m``, ``collisions``, ``wall_time_s`` and more).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import Bus
from common.codec import decode
from common.errors import BusTimeout, DecodeError
from common.messages import Event, ExploreStatus, MapSnapshot, OnboardState, Pose
from common.messages import Path as PathMsg

log = logging.getLogger(__name__)

#: Collision events of one obstacle closer together than this (s) belong to one contact.
CONTACT_GAP_S = 2.0


@dataclass
class Recording:
    """What the recorder has seen so far (session-clock stamps)."""

    poses: list[tuple[float, ...]] = field(default_factory=list)
    coverage: list[tuple[float, float, int]] = field(default_factory=list)
    global_paths: list[np.ndarray] = field(default_factory=list)
    local_paths: list[np.ndarray] = field(default_factory=list)
    collisions: list[dict[str, Any]] = field(default_factory=list)
    states: list[tuple[float, str, str]] = field(default_factory=list)
    sim_time_s: float = 0.0
    first_stamp_s: float | None = None
    explore_done: bool = False
    airborne_since: float | None = None
    flight_time_s: float = 0.0
    estimates: list[tuple[float, ...]] = field(default_factory=list)
    truth: list[tuple[float, ...]] = field(default_factory=list)
    lost_s: float = 0.0
    last_estimate: tuple[float, bool] | None = None  # (stamp, lost)


class Recorder:
    """Listens to raw traffic (``on_traffic(topic, payload)``) and writes the run files."""

    def __init__(self, pose_topic: str, run_dir: Path, truth_topic: str | None = None) -> None:
        self.pose_topic = pose_topic
        # With an estimate, truth is recorded too (never used by navigation) to judge it.
        self.truth_topic = truth_topic if pose_topic == "pose/estimate" else None
        self.run_dir = Path(run_dir)
        self.rec = Recording()
        self._lock = threading.Lock()
        self._last_local: bytes = b""
        self._last_contact: dict[str, float] = {}
        self.wall_start = time.monotonic()

    def on_traffic(self, topic: str, payload: bytes) -> None:
        try:
            self._handle(topic, payload)
        except DecodeError as exc:
            log.debug("recorder ignored %s: %s", topic, exc)

    def _handle(self, topic: str, payload: bytes) -> None:
        r = self.rec
        if topic == self.truth_topic:
            p = decode(payload, Pose)
            if p.tracking_valid:
                with self._lock:
                    r.truth.append((p.stamp, *p.position, *p.orientation))
            return
        if topic == self.pose_topic:
            p = decode(payload, Pose)
            with self._lock:
                if self.truth_topic is not None:
                    lost = p.health == "lost"
                    if r.last_estimate is not None and r.last_estimate[1]:
                        r.lost_s += max(0.0, p.stamp - r.last_estimate[0])
                    r.last_estimate = (p.stamp, lost)
                    r.estimates.append((p.stamp, *p.position, *p.orientation))
                # Keep ~20 Hz: enough for the report and TUM, small files at 240 Hz mocap.
                if not r.poses or p.stamp - r.poses[-1][0] >= 0.05:
                    r.poses.append((p.stamp, *p.position, *p.orientation))
                r.sim_time_s = max(r.sim_time_s, p.stamp)
                if r.first_stamp_s is None:
                    r.first_stamp_s = p.stamp
        elif topic == "explore/status":
            s = decode(payload, ExploreStatus)
            with self._lock:
                r.coverage.append((s.stamp, s.coverage, s.candidates))
                r.explore_done = r.explore_done or s.done
        elif topic == "path/global":
            m = decode(payload, PathMsg)
            with self._lock:
                r.global_paths.append(m.waypoints.copy())
        elif topic == "path/local":
            if payload == self._last_local:
                return  # the local planner republishes unchanged paths as a heartbeat
            self._last_local = payload
            m = decode(payload, PathMsg)
            with self._lock:
                r.local_paths.append(m.waypoints.copy())
        elif topic == "event/collision":
            e = decode(payload, Event)
            with self._lock:
                # The world repeats the event while a contact lasts: count contacts, not
                # repeats (a new contact is another obstacle, or the same after a gap).
                obstacle = str(e.data.get("obstacle", e.detail))
                last = self._last_contact.get(obstacle)
                self._last_contact[obstacle] = e.stamp
                if last is None or e.stamp - last > CONTACT_GAP_S:
                    r.collisions.append({"stamp": e.stamp, "detail": e.detail, **e.data})
        elif topic == "onboard/state":
            s = decode(payload, OnboardState)
            with self._lock:
                if not r.states or r.states[-1][1] != s.state:
                    r.states.append((s.stamp, s.state, s.reason))
                airborne = s.state in ("TAKEOFF", "HOVER", "FLIGHT", "FAILSAFE_HOLD",
                                       "LANDING", "FAILSAFE_LAND", "AUTOPILOT_CONTROL")
                if airborne and r.airborne_since is None:
                    r.airborne_since = s.stamp
                if not airborne and r.airborne_since is not None:
                    r.flight_time_s += s.stamp - r.airborne_since
                    r.airborne_since = None

    # ------------------------------------------------------------------ outputs

    def fetch_map(self, bus: Bus, timeout_s: float = 60.0) -> MapSnapshot | None:
        """Ask the mapper for its snapshot; ``None`` when it does not answer."""
        # Without the free-cell centres (the .bt has them): a 20 x 20 m forest has ~2 M free
        # cells, tens of MB a router may not forward within its query timeout.
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                snap = bus.get("map", MapSnapshot, timeout_s=min(20.0, timeout_s),
                               parameters="free=0")
                break
            except BusTimeout as exc:
                if time.monotonic() > deadline:
                    log.warning("no map snapshot: %s", exc)
                    return None
                log.info("map snapshot not there yet (%s): asking again", exc)
                # With no mapper at all the get returns at once: do not spin on it.
                time.sleep(0.5)
        (self.run_dir / "map.bt").write_bytes(snap.bt)
        return snap

    def path_length_m(self) -> float:
        with self._lock:
            if len(self.rec.poses) < 2:
                return 0.0
            xyz = np.asarray([p[1:4] for p in self.rec.poses])
        return float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())

    def write(self, extra: dict[str, Any] | None = None,
              coverage: float | None = None) -> dict[str, Any]:
        """Write trajectory, coverage, paths and summary; return the summary."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        r = self.rec
        with self._lock:
            poses = list(r.poses)
            cov = list(r.coverage)
            flight = r.flight_time_s
            if r.airborne_since is not None:
                flight += r.sim_time_s - r.airborne_since
        _write_tum(self.run_dir / "trajectory.tum", poses)
        if self.truth_topic is not None:
            with self._lock:
                est, gt, lost_s = list(r.estimates), list(r.truth), r.lost_s
            _write_tum(self.run_dir / "trajectory_est.tum", est)
            _write_tum(self.run_dir / "trajectory_gt.tum", gt)
        with (self.run_dir / "coverage.csv").open("w") as f:
            f.write("stamp_s,coverage,candidates\n")
            for t, c, n in cov:
                f.write(f"{t:.3f},{c:.5f},{n}\n")
        np.savez_compressed(
            self.run_dir / "paths.npz",
            trajectory=np.asarray([p[1:4] for p in poses]).reshape(-1, 3),
            **{f"global_{i}": g for i, g in enumerate(r.global_paths)},
            **{f"local_{i}": g for i, g in enumerate(r.local_paths)},
        )
        summary: dict[str, Any] = {
            "coverage": round(float(coverage if coverage is not None
                                    else (cov[-1][1] if cov else 0.0)), 5),
            "coverage_explorer": round(cov[-1][1], 5) if cov else 0.0,
            "flight_time_s": round(flight, 3),
            "path_length_m": round(self.path_length_m(), 3),
            "collisions": len(r.collisions),
            "wall_time_s": round(time.monotonic() - self.wall_start, 3),
            "sim_time_s": round(r.sim_time_s, 3),
            "explore_done": r.explore_done,
            "states": [s[1] for s in r.states],
            "collision_events": r.collisions[:20],
        }
        if self.truth_topic is not None:
            summary["slam_lost_s"] = round(lost_s, 3)
            summary["truth_topic"] = self.truth_topic
        summary.update(extra or {})
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary


def _write_tum(path: Path, poses: list[tuple[float, ...]]) -> None:
    """Rows ``t x y z qx qy qz qw``, as evo and the TUM tools read them."""
    with path.open("w") as f:
        for p in poses:
            f.write(" ".join(f"{v:.6f}" for v in p) + "\n")
