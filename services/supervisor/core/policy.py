"""Restart backoff and budget, message-rate meters and mission tracking: plain logic, no
processes."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass
class Backoff:
    """Exponential restart delay that resets after a service has stayed up long enough.

    ``next_delay(now)`` is called when a service dies; it returns how long to wait (s) before
    restarting it.  A service that ran for ``reset_after_s`` before dying starts again from
    ``initial_s``; one that keeps dying waits ``initial_s * factor**k``, capped at ``max_s``.
    """

    initial_s: float = 0.5
    factor: float = 2.0
    max_s: float = 20.0
    reset_after_s: float = 30.0
    _failures: int = 0
    _started_at: float | None = None

    def started(self, now: float) -> None:
        self._started_at = now

    def next_delay(self, now: float) -> float:
        if self._started_at is not None and now - self._started_at >= self.reset_after_s:
            self._failures = 0
        delay = min(self.max_s, self.initial_s * self.factor**self._failures)
        self._failures += 1
        return delay

    @property
    def failures(self) -> int:
        return self._failures


@dataclass
class RestartBudget:
    """At most ``max_restarts`` restarts of one service within ``window_s`` seconds.

    A service that crashes (or hangs) again and again would otherwise be restarted forever,
    with the mission flying on a system that does not work.  :meth:`allow` is asked before
    each restart: False means the service has used its budget and should be given up,
    with :meth:`verdict` as its final state.
    """

    max_restarts: int = 5
    window_s: float = 60.0
    _times: deque[float] = field(default_factory=deque)

    def allow(self, now: float) -> bool:
        """Whether one more restart at ``now`` is within the budget (recorded if so)."""
        while self._times and self._times[0] <= now - self.window_s:
            self._times.popleft()
        if len(self._times) >= self.max_restarts:
            return False
        self._times.append(now)
        return True

    def verdict(self) -> str:
        """The final state of a service that ran out of restarts."""
        times = "time" if self.max_restarts == 1 else "times"
        return f"failed: restarted {self.max_restarts} {times} in {self.window_s:.0f} s"


@dataclass
class RateMeter:
    """Messages per second over a sliding window of ``window_s`` seconds (wall clock)."""

    window_s: float = 2.0
    _stamps: deque[float] = field(default_factory=deque)

    def tick(self, now: float) -> None:
        self._stamps.append(now)
        self._trim(now)

    def rate_hz(self, now: float) -> float:
        self._trim(now)
        return len(self._stamps) / self.window_s

    def _trim(self, now: float) -> None:
        while self._stamps and self._stamps[0] < now - self.window_s:
            self._stamps.popleft()


@dataclass
class MissionTracker:
    """Follows ``onboard/state`` and ``explore/status`` to decide when a mission is over.

    The mission is *complete* when the explorer has said done and the vehicle has landed after
    having flown; it *failed* when the onboard ends in a failsafe landing before that.  A
    collision (``event/collision``) fails the mission at once: ``collision`` names the first
    contact and ``collisions`` counts the events; the caller decides how to end the flight.
    ``hold_since`` is the wall time (caller's clock) the onboard entered FAILSAFE_HOLD, or
    ``None`` outside a hold.
    """

    explore_done: bool = False
    flew: bool = False
    landed_after_flight: bool = False
    failsafe: str = ""
    last_state: str = ""
    coverage: float = 0.0
    states_seen: list[str] = field(default_factory=list)
    collision: str = ""
    collisions: int = 0
    hold_since: float | None = None
    hold_reason: str = ""

    AIRBORNE = ("TAKEOFF", "HOVER", "FLIGHT", "FAILSAFE_HOLD")
    GROUNDED = ("LANDED", "DISARMED")

    def on_state(self, state: str, reason: str = "", now: float | None = None) -> None:
        if state != self.last_state:
            self.states_seen.append(state)
        if state == "FAILSAFE_HOLD":
            if self.last_state != "FAILSAFE_HOLD" or self.hold_since is None:
                self.hold_since = now
            self.hold_reason = reason or self.hold_reason
        else:
            self.hold_since = None
        self.last_state = state
        if state in self.AIRBORNE:
            self.flew = True
        if state.startswith("FAILSAFE"):
            self.failsafe = f"{state}: {reason}" if reason else state
        if self.flew and state in self.GROUNDED:
            self.landed_after_flight = True

    def on_collision(self, detail: str) -> None:
        self.collisions += 1
        if not self.collision:
            self.collision = detail or "collision"

    def held_for(self, now: float) -> float:
        """How long (caller's clock) the onboard has been in FAILSAFE_HOLD; 0 outside a hold."""
        return 0.0 if self.hold_since is None else max(0.0, now - self.hold_since)

    def on_status(self, coverage: float, done: bool) -> None:
        self.coverage = coverage
        self.explore_done = self.explore_done or done

    @property
    def complete(self) -> bool:
        return self.explore_done and self.landed_after_flight

    @property
    def over(self) -> bool:
        """Complete, or landed for good without finishing (failsafe or manual land)."""
        return self.landed_after_flight
