"""Offline map rebuild from a flight recording (``flexhil replay FILE --only mapper``).

The live mapper saw a subset of the recorded scans: not those published before it subscribed
(the world starts first), not those after the run's snapshot was taken.  Both ends are in the
recording, so the rebuild inserts exactly the scans the live map held:

- start: the first ``map/update`` goes out in the loop's first pass, right after the
  subscription, and carries ``scans_inserted`` (k0): the scans recorded before it, less k0,
  were never seen by the mapper;
- end: ``event/map_saved`` (the supervisor, when it saved the run's ``map.bt``) carries the
  snapshot's ``scans_inserted`` N; without it, the last ``map/update``'s count.

Reception order at the recorder is not the mapper's: under load a big scan published before
the mapper subscribed can reach the recorder after the small first ``map/update`` (a hil run
on a loaded machine: 12 skipped where 10 were right, and a map that differed).  So
``event/map_saved`` also carries the stamps of the first and the latest scan the snapshot
holds, and where it does the window is the recorded scans between those two stamps.

Scans go through :meth:`Mapper.handle_scan`, with the same validation as live (a rejected scan
is not counted by either), so N inserted scans in the same order give the same map cell for
cell.  What this cannot repair: scans the live mapper dropped from its inbox under load (its log
says ``dropped``); the result then differs and ``consistent`` says so where it can tell.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from common.errors import DecodeError
from common.messages import Event, MapUpdate, Scan
from services.mapper.mapper import Mapper
from services.mapper.params import Params

log = logging.getLogger(__name__)

#: ``event/<kind>`` the supervisor publishes when it writes the run's ``map.bt``.
MAP_SAVED = "event/map_saved"


@dataclass(frozen=True)
class LiveWindow:
    """Which recorded scans the live map held: the ``target`` after the first ``skip``.

    Attributes
    ----------
    skip
        Recorded scans published before the live mapper subscribed.
    target
        Scans the saved map held (from ``source``).
    source
        Where ``target`` comes from: ``event/map_saved``, the last ``map/update``, or every
        recorded scan.
    scans_recorded
        Scan records in the file.
    undecodable
        ``map/update`` and ``event/map_saved`` records that did not decode.
    last
        Index of the last recorded scan the map held, when the stamps say it.
    """

    skip: int
    target: int
    source: str
    scans_recorded: int
    undecodable: int = 0
    #: Index of the last recorded scan inside the window (None: up to ``target`` inserted).
    last: int | None = None


def live_window(records: Iterable[Any]) -> LiveWindow:
    """Find the window of the recorded scans the live map held (no scan is decoded).

    Parameters
    ----------
    records
        The recording in reception order; items have ``topic``, ``log_time_s`` and
        ``message()``.
    """
    scan_times: list[float] = []
    scan_stamps: list[float] = []
    first_update: tuple[float, int] | None = None
    last_update_count: int | None = None
    saved: int | None = None
    span: tuple[float, float] | None = None
    bad = 0
    for rec in records:
        if rec.topic not in ("scan", "map/update", MAP_SAVED):
            continue
        if rec.topic == "scan":
            scan_times.append(rec.log_time_s)
            scan_stamps.append(rec.publish_time_s)
            continue
        try:
            msg = rec.message()
        except DecodeError as exc:
            bad += 1
            log.warning("skipped a recorded %s: %s", rec.topic, exc)
            continue
        if isinstance(msg, MapUpdate):
            if first_update is None:
                first_update = (rec.log_time_s, msg.scans_inserted)
            last_update_count = msg.scans_inserted
        elif isinstance(msg, Event):
            saved = int(msg.data.get("scans_inserted", 0))
            a, b = msg.data.get("first_scan_stamp"), msg.data.get("last_scan_stamp")
            span = (float(a), float(b)) if a is not None and b is not None else None
    if saved is not None and span is not None:
        found = _stamp_window(scan_stamps, *span)
        if found is not None:
            return LiveWindow(found[0], saved, MAP_SAVED + " stamps", len(scan_times), bad,
                              found[1])
    skip = 0
    if first_update is not None:
        t0, k0 = first_update
        skip = max(0, sum(1 for t in scan_times if t < t0) - k0)
    if saved is not None:
        target, source = saved, MAP_SAVED
    elif last_update_count is not None:
        target, source = last_update_count, "last map/update"
    else:
        target, source = len(scan_times) - skip, "every recorded scan"
    return LiveWindow(skip, target, source, len(scan_times), bad)


def _stamp_window(stamps: list[float], first: float, last: float) -> tuple[int, int] | None:
    """Indexes of the first scan stamped ``first`` and of the next one stamped ``last``
    (``publish_time_s`` is the stamp rounded to the ns: matched to a microsecond)."""
    tol = 1e-6
    # Scans are a drop topic: the recorder may have missed the very first (or last) scan the
    # map holds, so the window is the recorded scans stamped within the span, not only one
    # that starts on its exact first stamp (the count then says the rebuild is short).
    start = next((i for i, t in enumerate(stamps) if t >= first - tol), None)
    if start is None or stamps[start] > last + tol:
        return None
    # Two scans cast at one pose share a stamp: the window ends after the last of them.
    end = max(i for i in range(start, len(stamps)) if stamps[i] <= last + tol)
    return start, end


class MapRebuild:
    """The live map rebuilt scan by scan: offer every recorded scan in order.

    Parameters
    ----------
    params
        The mapper parameters of the recorded run (persistence is ignored).
    window
        The recorded scans to insert (:func:`live_window`); ``None``: every scan offered.
    """

    def __init__(self, params: BaseModel, window: LiveWindow | None = None) -> None:
        p = params if isinstance(params, Params) else Params.model_validate(params.model_dump())
        self.window = window
        self.mapper = Mapper(p, data_dir=None)
        self.offered = 0
        self.undecodable = 0
        #: Stamps (s) of the first and last scan inserted.
        self.first_stamp_s: float | None = None
        self.last_stamp_s: float | None = None

    def wants(self) -> bool:
        """Whether the next offered scan would be inserted (after the skip, before the end)."""
        w = self.window
        return w is None or (self.offered >= w.skip and self.mapper.scans_inserted < w.target
                             and (w.last is None or self.offered <= w.last))

    def offer(self, scan: Scan | None) -> bool:
        """The next recorded scan (``None``: one that did not decode); ``True`` if inserted."""
        wanted = self.wants()
        self.offered += 1
        if scan is None:
            self.undecodable += wanted
            return False
        if not wanted:
            return False
        before = self.mapper.scans_inserted
        self.mapper.handle_scan(scan)
        if self.mapper.scans_inserted == before:
            return False
        self.first_stamp_s = scan.stamp if self.first_stamp_s is None else self.first_stamp_s
        self.last_stamp_s = scan.stamp
        return True

    def done(self) -> bool:
        """The window is full: no later scan would be inserted."""
        w = self.window
        return w is not None and (self.mapper.scans_inserted >= w.target
                                  or (w.last is not None and self.offered > w.last))

    def write(self, out_dir: Path) -> dict[str, Any]:
        """Write ``out_dir/map.bt``; returns its path, the counts and the map's size."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        bt_path = out_dir / "map.bt"
        m = self.mapper
        bt_path.write_bytes(m.snapshot_message(0.0, include_free=False).bt)
        return {"map_bt": str(bt_path), "scans_inserted": m.scans_inserted,
                "rejected": dict(m.rejected), "known_cells": m.map.known_count(),
                "occupied_cells": m.map.occupied_count()}


def rebuild(records: Iterable[Any], params: BaseModel, out_dir: Path,
            resensed: Iterable[Scan] | None = None) -> dict[str, Any]:
    """Rebuild ``out_dir/map.bt`` from the recorded scans with the run's mapper ``params``.

    Parameters
    ----------
    records
        The recording in reception order, iterable twice (a first pass finds the window, the
        second inserts it, so a long flight's scans are never all in memory); items have
        ``topic``, ``log_time_s`` and ``message()``.
    params
        The mapper parameters of the recorded run (persistence is ignored: no bus, no disk
        besides ``map.bt``).
    out_dir
        Directory for ``map.bt``.
    resensed
        Scans of the same flight sensed again with another LIDAR or in another scene
        (``flexhil replay --resimulate --sensor``), in stamp order: instead of the recorded
        scans, those whose stamps lie within the span of the ones the live map held.

    Returns
    -------
    dict
        ``map_bt`` path, scans recorded/skipped/inserted, the target count and its source.
    """
    window = live_window(records)
    if resensed is not None:
        return _rebuild_resensed(records, window, params, out_dir, resensed)
    build = MapRebuild(params, window)
    for rec in records:
        if rec.topic != "scan":
            continue
        if build.done():
            break
        scan: Scan | None = None
        if build.wants():
            try:
                msg = rec.message()
                scan = msg if isinstance(msg, Scan) else None
            except DecodeError as exc:
                log.warning("skipped a recorded scan: %s", exc)
        build.offer(scan)
    written = build.write(out_dir)
    result = {
        "map_bt": written["map_bt"],
        "scans_recorded": window.scans_recorded,
        "scans_skipped_before_subscription": window.skip,
        "scans_inserted": written["scans_inserted"],
        "scans_target": window.target,
        "target_from": window.source,
        "rejected": written["rejected"],
        "undecodable": window.undecodable + build.undecodable,
        "consistent": written["scans_inserted"] == window.target,
        "known_cells": written["known_cells"],
        "occupied_cells": written["occupied_cells"],
    }
    if not result["consistent"]:
        log.warning("the recording holds %d usable scans after the first %d, the live map had "
                    "%d: the rebuilt map cannot equal it", written["scans_inserted"],
                    window.skip, window.target)
    return result


def _rebuild_resensed(records: Iterable[Any], window: LiveWindow, params: BaseModel,
                      out_dir: Path, resensed: Iterable[Scan]) -> dict[str, Any]:
    """The map of ``resensed`` over the span of stamps the live map's scans covered."""
    stamps = [rec.publish_time_s for rec in records if rec.topic == "scan"]
    end = window.last + 1 if window.last is not None else window.skip + window.target
    inside = stamps[window.skip:end]
    # publish_time_s is the stamp rounded to the nanosecond: widen the span by that.
    span = (min(inside) - 1e-6, max(inside) + 1e-6) if inside else None
    build = MapRebuild(params, None)
    offered = 0
    for scan in resensed:
        if span is not None and span[0] <= scan.stamp <= span[1]:
            offered += 1
            build.offer(scan)
    written = build.write(out_dir)
    return {
        "map_bt": written["map_bt"],
        "scans_recorded": window.scans_recorded,
        "window_s": list(span) if span is not None else None,
        "scans_offered": offered,
        "scans_inserted": written["scans_inserted"],
        "rejected": written["rejected"],
        "known_cells": written["known_cells"],
        "occupied_cells": written["occupied_cells"],
    }
