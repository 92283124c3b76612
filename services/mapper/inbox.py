"""The mapper's scan inbox: a short queue that drops its OLDEST scan when full.

Navigation wants the newest data: a deep backlog makes the map lag the vehicle by seconds,
which is unsafe for the reactive planner, so when insertion falls behind the stale scans go
first.  Drops are counted and reported at most once per ``log_interval_s`` (not one warning per
scan).  A dropped scan never reaches :meth:`Mapper.handle_scan`, so it is never journalled:
the journal holds exactly the inserted scans and SIGKILL recovery stays exact.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Generic, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")


class DropOldestQueue(Generic[T]):
    """Bounded FIFO; :meth:`put` never blocks and evicts the oldest item when full.

    Parameters
    ----------
    maxlen : int
        Items kept (>= 1).
    log_interval_s : float
        Minimum seconds between two drop warnings.
    what : str
        Item name for the log ("scan").
    """

    def __init__(self, maxlen: int, log_interval_s: float = 5.0, what: str = "scan") -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        self.maxlen = int(maxlen)
        self.log_interval_s = float(log_interval_s)
        self.what = what
        self._items: deque[T] = deque()
        self._cond = threading.Condition()
        self.dropped = 0
        self._dropped_logged = 0
        self._last_log = -float("inf")

    def put(self, item: T) -> T | None:
        """Append ``item``; returns the evicted oldest item, if one was."""
        evicted = None
        with self._cond:
            if len(self._items) >= self.maxlen:
                evicted = self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()
            if evicted is not None:
                now = time.monotonic()
                if now - self._last_log >= self.log_interval_s:
                    recent = self.dropped - self._dropped_logged
                    self._dropped_logged = self.dropped
                    self._last_log = now
                    log.warning("insertion falls behind: dropped the oldest waiting %s %d "
                                "time(s) since the last report (%d in total, queue of %d)",
                                self.what, recent, self.dropped, self.maxlen)
        return evicted

    def get(self, timeout_s: float) -> T | None:
        """The oldest item, waiting at most ``timeout_s`` (``None`` if none came)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while not self._items:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self._items.popleft()

    def drain(self) -> list[T]:
        """Remove and return every waiting item, oldest first."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)
