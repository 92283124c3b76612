"""When may the explorer say "done"?  Guards around the paper's "no candidate left" rule.

The paper (§II-B-1) ends the exploration when no frontier candidate is left.  In a running
system the explorer decides on a *replica* of the map fed by ``map/update`` messages, so "no
candidate" can be a statement about the replica rather than about the forest: before the first
scan is integrated, while a large update is half applied, or after an update was lost.  One
such decision used to send the vehicle home at 17 % coverage (issue 8).  Two guards, both pure:

* :class:`MapFeed` follows what the replica has received (``seq``, ``full``,
  ``scans_inserted`` of each update, snapshots) and says whether the replica can be trusted to
  end the mission: it must hold the start of the map (a full dump or a snapshot), at least one
  inserted scan, and no update may have gone missing since (a ``seq`` gap) unless a snapshot
  repaired it.
* :class:`DoneConfirmation` turns "no candidate" into "done" only once the condition has held
  for ``decisions`` consecutive decisions *and* ``window_s`` of session time, on a trusted map.
  Any decision that finds a candidate, or an untrusted map, starts the window again.  A map
  that stays untrusted for ``untrusted_give_up_s`` of "no candidate" (the mapper never answers
  a snapshot request, say) is taken as it is, so that the mission still ends.

Neither changes which goal is chosen while candidates exist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class MapFeed:
    """Bookkeeping of the ``map/update`` stream a replica was built from.

    Attributes
    ----------
    based : bool
        A full dump (``full=True``) or a snapshot is in: the replica holds the map's beginning.
    last_seq : int or None
        ``seq`` of the last accepted update (or of the loaded snapshot).
    scans_inserted : int
        Scans in the mapper's map as of the last accepted update or snapshot.
    gaps : int
        ``seq`` gaps seen so far (lost or reordered updates).
    behind : bool
        A gap was seen since the last full dump or snapshot: cells may be missing.
    floor_seq : int or None
        Updates up to this ``seq`` are already contained in the loaded snapshot.
    """

    based: bool = False
    last_seq: int | None = None
    scans_inserted: int = 0
    gaps: int = 0
    behind: bool = False
    floor_seq: int | None = None

    def accept(self, seq: int, full: bool, scans_inserted: int) -> bool:
        """Record an update before it is applied.

        Returns
        -------
        bool
            False for an update the loaded snapshot already contains (skip it: applying an
            older delta on a newer snapshot would revert cells); True otherwise.
        """
        if full:
            self.based, self.behind, self.floor_seq = True, False, None
        else:
            if self.floor_seq is not None and seq <= self.floor_seq:
                return False
            if self.last_seq is not None and seq != self.last_seq + 1:
                self.gaps += 1
                self.behind = True
        self.last_seq = seq
        # A full dump starts a new map (a restarted mapper): its count replaces the old one.
        n = int(scans_inserted)
        self.scans_inserted = n if full else max(self.scans_inserted, n)
        return True

    def on_snapshot(self, seq: int, scans_inserted: int) -> None:
        """A ``MapSnapshot`` (the whole map as of ``seq``) replaced the replica."""
        self.based, self.behind = True, False
        self.last_seq = self.floor_seq = int(seq)
        self.scans_inserted = int(scans_inserted)

    @property
    def needs_resync(self) -> bool:
        """Only a snapshot can make this replica trustworthy again."""
        return not self.based or self.behind

    def trusted(self) -> tuple[bool, str]:
        """Whether "no candidate" on this replica may end the exploration, and why not."""
        if not self.based:
            return False, "no full map received yet"
        if self.behind:
            return False, f"map updates missing ({self.gaps} seq gap(s)), waiting for a resync"
        if self.scans_inserted <= 0:
            return False, "the map holds no scan yet"
        return True, ""


@dataclass
class DoneConfirmation:
    """Debounce of the "no candidate left" condition.

    Parameters
    ----------
    decisions : int
        Consecutive decisions without a candidate needed (>= 1; 1 with ``window_s=0`` is the
        paper's immediate rule).
    window_s : float
        Session time (s) the condition must have held, from the first such decision.
    untrusted_give_up_s : float
        Session time (s) of "no candidate" on an untrusted map after which the map is taken
        as trusted (inf = never).
    """

    decisions: int = 5
    window_s: float = 2.0
    untrusted_give_up_s: float = math.inf
    count: int = 0
    since_s: float = math.nan
    untrusted_since_s: float = math.nan

    def __post_init__(self) -> None:
        if self.decisions < 1 or not self.window_s >= 0.0 or not self.untrusted_give_up_s >= 0:
            raise ValueError(f"need decisions >= 1, window_s >= 0 and untrusted_give_up_s >= 0, "
                             f"got {self.decisions}, {self.window_s}, {self.untrusted_give_up_s}")

    def reset(self) -> None:
        """A candidate was found: the window starts again."""
        self.count, self.since_s, self.untrusted_since_s = 0, math.nan, math.nan

    def no_candidate(self, now_s: float, map_trusted: bool = True) -> bool:
        """Record one decision without a candidate; True once the exploration is done."""
        if not map_trusted:
            if math.isnan(self.untrusted_since_s):
                self.untrusted_since_s = now_s
            if now_s - self.untrusted_since_s < self.untrusted_give_up_s:
                self.count, self.since_s = 0, math.nan
                return False
        elif self.count == 0:
            self.untrusted_since_s = math.nan
        if self.count == 0:
            self.since_s = now_s
        self.count += 1
        return self.count >= self.decisions and now_s - self.since_s >= self.window_s

    def progress(self, now_s: float, map_trusted: bool = True) -> str:
        """Human-readable state of the window after a :meth:`no_candidate` call, for logs."""
        if self.count == 0:
            return f"map not trusted for {now_s - self.untrusted_since_s:.1f} s"
        held = now_s - self.since_s
        out = (f"{self.count}/{self.decisions} decisions, {held:.1f}/{self.window_s:.1f} s "
               "without a candidate")
        if not map_trusted:
            out += f", map still not trusted after {self.untrusted_give_up_s:.1f} s: taken as is"
        return out
