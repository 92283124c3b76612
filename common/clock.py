"""Session clocks: wall time, or sim time driven by the world's ``clock`` topic.

Services never call ``time.time()`` for stamps or periods; they ask their :class:`Clock`, so the
same code runs K times faster than real time in simulation and at wall pace on a real vehicle.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Protocol

from common.messages import Clock as ClockMsg

log = logging.getLogger(__name__)


class Clock(Protocol):
    """What services need from a clock."""

    def now(self) -> float:
        """Seconds on the session clock."""
        ...

    def sleep_until(self, t: float, stop: threading.Event | None = None,
                    max_wall_s: float = 5.0) -> bool:
        """Block until ``now() >= t``; ``False`` if stopped or the wall deadline passed."""
        ...


class WallClock:
    """UNIX wall time; sleeps on a stop event so shutdown is prompt."""

    def now(self) -> float:
        return time.time()

    def sleep_until(self, t: float, stop: threading.Event | None = None,
                    max_wall_s: float = 5.0) -> bool:
        dt = min(t - time.time(), max_wall_s)
        if dt <= 0:
            return not (stop is not None and stop.is_set())
        if stop is None:
            time.sleep(dt)
            return time.time() >= t
        return not stop.wait(dt) and time.time() >= t - 1e-4


class SimClock:
    """Sim time from ``clock`` messages; ``now()`` is the latest tick received.

    Between ticks time stands still, which is what makes a paused or slowed world safe.
    """

    def __init__(self) -> None:
        self._t = 0.0
        self._started = False
        self._cond = threading.Condition()
        self.speed = 1.0

    def feed(self, msg: ClockMsg) -> None:
        """Advance to ``msg.stamp`` (ticks going backwards are ignored)."""
        with self._cond:
            if msg.stamp >= self._t or not self._started:
                self._t = msg.stamp
                self._started = True
                self.speed = msg.speed
                self._cond.notify_all()

    @property
    def started(self) -> bool:
        return self._started

    def now(self) -> float:
        with self._cond:
            return self._t

    def sleep_until(self, t: float, stop: threading.Event | None = None,
                    max_wall_s: float = 5.0) -> bool:
        deadline = time.monotonic() + max_wall_s
        with self._cond:
            while self._t < t:
                if stop is not None and stop.is_set():
                    return False
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
            return True


class ManualClock:
    """A clock the owner advances by hand (the world in simulation, and tests)."""

    def __init__(self, t0: float = 0.0) -> None:
        self._t = t0
        self._cond = threading.Condition()

    def advance(self, dt: float) -> float:
        with self._cond:
            self._t += dt
            self._cond.notify_all()
            return self._t

    def set(self, t: float) -> None:
        with self._cond:
            self._t = t
            self._cond.notify_all()

    def now(self) -> float:
        with self._cond:
            return self._t

    def sleep_until(self, t: float, stop: threading.Event | None = None,
                    max_wall_s: float = 5.0) -> bool:
        deadline = time.monotonic() + max_wall_s
        with self._cond:
            while self._t < t:
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                self._cond.wait(min(left, 0.05))
            return True


class RateLoop:
    """Keep a period on any clock: ``while loop.wait(stop): ...``.

    Ticks are scheduled on a fixed grid (``t0 + k / rate``) so jitter does not accumulate; after
    an overrun the loop skips to the next grid point instead of bursting to catch up.
    """

    def __init__(self, clock: Clock, rate_hz: float, max_wall_s: float = 5.0) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.clock = clock
        self.period_s = 1.0 / rate_hz
        self.max_wall_s = max_wall_s
        self._next: float | None = None
        self.overruns = 0

    def wait(self, stop: threading.Event | None = None) -> bool:
        """Sleep to the next tick; ``False`` when stopped (or the clock stalled too long)."""
        now = self.clock.now()
        if self._next is None:
            self._next = now
        self._next += self.period_s
        if self._next < now:
            self.overruns += 1
            skipped = int((now - self._next) / self.period_s) + 1
            self._next += skipped * self.period_s
        while True:
            ok = self.clock.sleep_until(self._next, stop, self.max_wall_s)
            if stop is not None and stop.is_set():
                return False
            if ok:
                return True
            # A stalled sim clock is not an error (the world may be paused); keep waiting
            # but let the caller see the stop flag at least every max_wall_s.
            if stop is None:
                return False


class OffsetEstimator:
    """A device's free-running clock mapped onto the session clock by its latency floor.

    A device (a LIDAR without GPS, a flight controller's boot clock) stamps its samples on its
    own clock; their arrival time on ours is that stamp plus a fixed offset plus a transport
    delay that is never negative.  The smallest ``arrival - stamp`` seen is the best offset
    estimate (the one-way counterpart of MAVLink TIMESYNC), so samples keep their own spacing
    instead of the host's arrival jitter, and a burst delivered late after a link stall keeps
    the times it was taken at.  A sample that comes *sooner* than the floor lowers it at once
    (a smaller delay is always nearer the truth; by more than ``resync_s`` it is counted as a
    re-anchoring: the device clock jumped ahead).  Samples that all come later than the floor
    by more than ``resync_s`` for ``resync_s`` of arrival time (the device rebooted, its clock
    stepped back) re-anchor it on the newest.

    Parameters
    ----------
    resync_s
        Largest tolerated disagreement, s, and how long a larger one must last.
    """

    def __init__(self, resync_s: float = 0.5) -> None:
        if not resync_s > 0:
            raise ValueError(f"resync_s must be > 0, got {resync_s}")
        self.resync_s = float(resync_s)
        #: Times re-anchored (after the first sample).
        self.resyncs = 0
        #: Session minus device seconds; None before the first sample.
        self.offset_s: float | None = None
        self._late_since: float | None = None

    def resolve(self, device_s: float, arrived_s: float) -> float:
        """Session-clock seconds of a sample stamped ``device_s`` that arrived at ``arrived_s``."""
        lag = arrived_s - device_s
        if self.offset_s is None:
            self.offset_s = lag
        elif lag <= self.offset_s:
            if self.offset_s - lag > self.resync_s:
                self._resynced(lag)
            self.offset_s = lag
            self._late_since = None
        elif lag - self.offset_s > self.resync_s:
            if self._late_since is None:
                self._late_since = arrived_s
            elif arrived_s - self._late_since >= self.resync_s:
                self._resynced(lag)
                self.offset_s = lag
                self._late_since = None
        else:
            self._late_since = None
        return device_s + self.offset_s

    def _resynced(self, lag: float) -> None:
        self.resyncs += 1
        assert self.offset_s is not None
        log.warning("device clock off the session clock by %.3f s: re-anchored",
                    lag - self.offset_s)


def make_clock(profile: Any, bus: Any) -> Clock:
    """The session clock of a profile: :class:`SimClock` fed from ``clock``, or wall time."""
    if getattr(profile, "clock", "wall") == "sim":
        clock = SimClock()
        bus.subscribe("clock", clock.feed, ClockMsg)
        return clock
    return WallClock()
