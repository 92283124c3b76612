"""Supervisor logic: restart backoff, rates, mission outcome, coverage."""

from __future__ import annotations

import numpy as np

from services.supervisor.core.coverage import coverage_fraction, observable_cells
from services.supervisor.core.policy import Backoff, MissionTracker, RateMeter


def test_backoff_grows_caps_and_resets() -> None:
    b = Backoff(initial_s=0.5, factor=2, max_s=4, reset_after_s=10)
    b.started(0.0)
    assert [b.next_delay(1.0) for _ in range(5)] == [0.5, 1.0, 2.0, 4.0, 4.0]
    b.started(100.0)
    assert b.next_delay(111.0) == 0.5  # it stayed up past reset_after_s


def test_rate_meter() -> None:
    m = RateMeter(window_s=2.0)
    for i in range(40):
        m.tick(i * 0.05)
    assert abs(m.rate_hz(2.0) - 20.0) < 1.0
    assert m.rate_hz(10.0) == 0.0


def test_mission_tracker_complete_only_after_flight_and_done() -> None:
    t = MissionTracker()
    t.on_state("DISARMED")
    assert not t.over
    for s in ("ARMING", "TAKEOFF", "HOVER", "FLIGHT"):
        t.on_state(s)
    t.on_status(0.5, False)
    t.on_state("LANDING")
    t.on_state("LANDED")
    assert t.over and not t.complete
    t2 = MissionTracker()
    for s in ("TAKEOFF", "HOVER", "FLIGHT"):
        t2.on_state(s)
    t2.on_status(0.97, True)
    t2.on_state("LANDED")
    assert t2.complete and t2.coverage == 0.97


def test_mission_tracker_records_failsafe() -> None:
    t = MissionTracker()
    t.on_state("FLIGHT")
    t.on_state("FAILSAFE_HOLD", "pose stale 0.6 s")
    t.on_state("FAILSAFE_LAND", "pose stale 2.1 s")
    t.on_state("LANDED")
    assert t.over and not t.complete
    assert "FAILSAFE_LAND" in t.failsafe


def test_mission_tracker_records_collisions_and_hold_time() -> None:
    t = MissionTracker()
    t.on_state("FLIGHT", now=10.0)
    assert not t.collision and t.held_for(11.0) == 0.0
    t.on_collision("tree-0025/trunk")
    t.on_collision("tree-0025/trunk")
    t.on_collision("tree-0003/trunk")
    assert t.collision == "tree-0025/trunk" and t.collisions == 3
    t.on_state("FAILSAFE_HOLD", "collision: hold", now=12.0)
    t.on_state("FAILSAFE_HOLD", "collision: hold", now=12.5)  # the periodic repeat
    assert t.held_for(20.0) == 8.0 and t.hold_reason == "collision: hold"
    assert not t.over and not t.complete
    t.on_state("LANDING", now=21.0)
    assert t.held_for(30.0) == 0.0
    t.on_state("LANDED", now=22.0)
    assert t.over and not t.complete


def test_observable_cells_exclude_solid_and_sit_on_grid() -> None:
    def solid(p: np.ndarray) -> np.ndarray:
        return np.hypot(p[:, 0] - 1.0, p[:, 1] - 1.0) < 0.5

    cells = observable_cells((0, 0, 1.0), (2, 2, 1.2), 0.1, solid)
    assert cells.shape[1] == 3
    assert not solid(cells).any()
    full = observable_cells((0, 0, 1.0), (2, 2, 1.2), 0.1)
    assert len(full) == 20 * 20 * 2
    assert np.allclose((full / 0.1 - 0.5) % 1.0, 0.0, atol=1e-6)
    assert len(cells) < len(full)
    assert coverage_fraction(np.array([0, 1, -1, 0])) == 0.5
