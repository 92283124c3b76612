"""The mapper's state machine, free of Zenoh: scans in, map updates and snapshots out.

:class:`Mapper` validates a :class:`~common.messages.Scan`, moves its points from the sensor
frame to the world frame with ``sensor_pose``, journals it (when persistence is on) and inserts
it into the :class:`~services.occupancy.OccupancyMap`.  The service shell feeds it from the bus;
tests and tools can drive it directly.
"""

from __future__ import annotations

import errno
import logging
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.codec import decode, encode
from common.errors import DecodeError, MapError
from common.messages import Event, MapSnapshot, MapUpdate, Scan
from services.mapper.core.scans import ScanRejected, check_scan, scan_to_world
from services.mapper.params import Params
from services.mapper.store import Store
from services.occupancy import OccupancyMap, logodds
from services.occupancy._kernels.bricks import BCELLS, KEY_OFFSET
from services.occupancy.bt import encode as bt_encode

log = logging.getLogger(__name__)

def make_map(p: Params) -> OccupancyMap:
    """An empty map with the model of ``p``."""
    return OccupancyMap(p.resolution_m, p.prob_hit, p.prob_miss, p.clamp_min, p.clamp_max,
                        p.occupancy_threshold, bbx_min=p.bbx_min_m, bbx_max=p.bbx_max_m,
                        reserve_bricks=reserve_bricks(p.reserve_mb))


def reserve_bricks(reserve_mb: float) -> int:
    """Bricks of map memory in ``reserve_mb`` MiB (log-odds and versions: 4 KiB a brick)."""
    return int(reserve_mb * (1 << 20)) // (4 * BCELLS)


def _errno_name(exc: BaseException) -> str:
    """``ENOSPC``, ``EIO``... of an OSError (``error`` for anything else)."""
    err = getattr(exc, "errno", None)
    return errno.errorcode.get(err, "error") if isinstance(err, int) else "error"


class Mapper:
    """Map, counters, persistence.

    Parameters
    ----------
    params : the service parameters.
    data_dir : where snapshots and the journal live (``None``: no persistence).
    """

    def __init__(self, params: Params, data_dir: str | Path | None = None) -> None:
        self.params = params
        self.map = make_map(params)
        self.lock = self.map.lock
        self.scans_inserted = 0
        #: Stamps of the first and latest scan inserted (first: only into an empty map).
        self.first_scan_stamp: float | None = None
        self.last_scan_stamp: float | None = None
        self.seq = 0
        self.token = 0
        self.rejected: Counter[str] = Counter()
        self.insert_ms_last = 0.0
        self.store = Store(data_dir, params.fsync, params.write_bt) if data_dir else None
        # Keys stay inside OctoMap's 16-bit range with a ray's full length to spare.
        self.max_abs_coord_m = 32767 * params.resolution_m - max(params.max_range_m, 0.0) - 1.0
        self._dirty_since_snapshot = False
        self.scans_lost = 0
        self.storage_failures = 0
        self._degraded = False
        self._retry_s = params.storage_retry_s
        self._next_retry = 0.0
        self._scans_unpersisted = 0
        self._events: list[tuple[str, str, str, dict[str, float | int | str | bool]]] = []

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Open persistence: load the snapshot, replay the journal, open it for appends.

        Never fails on bad files: an unreadable snapshot is set aside and the map rebuilt from
        the previous generation and the journals (or started empty), damaged journal records
        are skipped, and each such finding becomes an ``event/storage`` (:meth:`take_events`).
        A full or failing disk leaves the mapper running in memory (see :meth:`maintain`).
        """
        if self.store is None:
            return
        self.store.open()
        if self.params.resume:
            try:
                self.scans_inserted, records = self.store.load(self.map)
                replayed = self._replay(records)
            except OSError as exc:
                # Unreadable files are set aside by the store; an OSError here means even the
                # renames failed.  Writing into that directory could overwrite data an
                # operator may still recover, so this run maps in memory only.
                log.error("cannot use %s (%s): persistence is OFF for this run, starting an "
                          "empty map in memory", self.store.dir, exc)
                self.map.clear()
                self.scans_inserted = 0
                self._report_store_faults()
                self._events.append(("persist_disabled", _errno_name(exc), f"cannot use "
                                     f"{self.store.dir}: {exc}; mapping in memory only",
                                     {"path": str(self.store.dir)}))
                self.store = None
                return
            self._report_store_faults()
            if self.scans_inserted:
                log.info("resumed: %d scans (%d replayed from the journal), %d known cells",
                         self.scans_inserted, replayed, self.map.known_count())
        else:
            self.store.set_aside("old")
        if self._degraded:
            return
        self._dirty_since_snapshot = bool(self.params.resume and self.scans_inserted)
        if self.store.needs_rotation:
            # The journal is damaged or of the old format: a snapshot makes everything replayed
            # durable and starts a clean journal.
            self.snapshot()
        else:
            try:
                self.store.open_journal()
            except (OSError, MapError) as exc:
                self._storage_failed("open journal", exc)

    def _replay(self, records: Iterator[tuple[int, bytes]]) -> int:
        """Insert journal records in seq order; a gap (damaged record) is counted, not fatal."""
        n = 0
        for seq, payload in records:
            if seq < self.scans_inserted:
                continue  # already in the snapshot (crash between snapshot and rotation)
            if seq > self.scans_inserted:
                lost = seq - self.scans_inserted
                self.scans_lost += lost
                log.warning("journal gap: record %d after %d scans (%d scan(s) lost to damage)",
                            seq, self.scans_inserted, lost)
                self.scans_inserted = seq
            try:
                scan = decode(payload, Scan)
                self._check(scan)
            except (DecodeError, ScanRejected) as exc:
                # Journalled scans passed these checks once; keep seq aligned by skipping.
                log.warning("journal record %d unusable (%s); skipped", seq, exc)
                self.scans_inserted += 1
                continue
            self._insert(scan)
            n += 1
        return n

    def close(self) -> None:
        """Final snapshot (when anything changed) and close the journal."""
        if self.store is None:
            return
        try:
            if self._dirty_since_snapshot and not self.snapshot():
                log.error("final snapshot failed: %d scan(s) since the last one were only in "
                          "memory and are lost", self._scans_unpersisted)
        finally:
            self.store.close()

    # ------------------------------------------------------------------ storage faults

    def _storage_failed(self, what: str, exc: BaseException) -> None:
        """Switch to memory-only mapping after a failed write; retried by :meth:`maintain`."""
        assert self.store is not None
        self.store.journal.close()
        reason = _errno_name(exc)
        now = time.monotonic()
        if not self._degraded:
            self._degraded = True
            self._retry_s = self.params.storage_retry_s
            log.error("storage %s failed (%s): mapping continues in memory, retrying every "
                      "%.0f..%.0f s", what, exc, self.params.storage_retry_s,
                      self.params.storage_retry_max_s)
            self._events.append(("persist_failed", reason, f"{what} failed: {exc}; mapping in "
                                 "memory until the disk works again", {"path": str(
                                     self.store.dir)}))
        else:
            self._retry_s = min(2 * self._retry_s, self.params.storage_retry_max_s)
            log.debug("storage retry failed (%s); next in %.1f s", exc, self._retry_s)
        self.storage_failures += 1
        self._next_retry = now + self._retry_s

    def maintain(self, now: float | None = None) -> bool:
        """Retry persistence when it failed and the backoff has passed; True if it works.

        The retry is a full snapshot: it holds every scan mapped in memory meanwhile, so once
        it succeeds nothing is lost, and journalling resumes after it.
        """
        if self.store is None:
            return False
        if not self._degraded:
            return True
        now = time.monotonic() if now is None else now
        if now < self._next_retry:
            return False
        return self.snapshot()

    @property
    def persisting(self) -> bool:
        """Scans reach the disk (persistence on and the last write worked)."""
        return self.store is not None and not self._degraded

    def _report_store_faults(self) -> None:
        assert self.store is not None
        for f in self.store.faults:
            self._events.append((f.action, f.reason, f.detail, dict(f.data)))
        self.store.faults.clear()
        if self.scans_lost and not any(a == "scans_lost" for a, *_ in self._events):
            self._events.append(("scans_lost", "damage", f"{self.scans_lost} journalled "
                                 "scan(s) lost to damaged records", {"scans": self.scans_lost}))

    def take_events(self, stamp: float) -> list[Event]:
        """Storage events since the last call, as ``event/storage`` messages (kind
        ``storage``; ``data`` has ``action`` and ``reason``, e.g. ``snapshot_set_aside`` /
        ``checksum``, ``persist_failed`` / ``ENOSPC``, ``persist_resumed``)."""
        out = []
        for action, reason, detail, data in self._events:
            out.append(Event(stamp=stamp, kind="storage", detail=detail,
                             data={"action": action, "reason": reason,
                                   "scans_inserted": self.scans_inserted, **data}))
        self._events.clear()
        return out

    # ------------------------------------------------------------------ scans

    def _check(self, scan: Scan) -> None:
        if scan.sensor_pose is None:
            raise ScanRejected("no_pose", f"scan from {scan.sensor_model} has no sensor pose "
                               "(a driver's sensor-frame scan: map from scan/deskewed)")
        check_scan(scan.points, scan.sensor_pose.position, scan.sensor_pose.orientation,
                   scan.max_range_m, self.params.max_scan_points, self.max_abs_coord_m)

    def _max_range(self, scan: Scan) -> float:
        own = self.params.max_range_m
        return float(scan.max_range_m) if own <= 0 else min(own, float(scan.max_range_m))

    def _insert(self, scan: Scan) -> None:
        pts, origin = scan_to_world(scan)
        t0 = time.perf_counter()
        with self.lock:
            self.map.insert_scan(pts, origin, self._max_range(scan))
            self.scans_inserted += 1
            if self.scans_inserted == 1:
                self.first_scan_stamp = scan.stamp
            self.last_scan_stamp = scan.stamp
        self.insert_ms_last = 1e3 * (time.perf_counter() - t0)

    def handle_scan(self, scan: Scan) -> bool:
        """Validate, journal and insert one scan; ``False`` (logged, counted) if rejected."""
        try:
            self._check(scan)
        except ScanRejected as exc:
            self.rejected[exc.reason] += 1
            log.warning("scan %d rejected: %s (map unchanged; %d rejected so far)", scan.seq,
                        exc, sum(self.rejected.values()))
            return False
        if self.store is not None and not self._degraded:
            try:
                self.store.journal.append(self.scans_inserted, encode(scan))
            except (OSError, MapError) as exc:
                self._storage_failed("journal append", exc)
        if self._degraded:
            self._scans_unpersisted += 1
        self._insert(scan)
        self._dirty_since_snapshot = True
        return True

    # ------------------------------------------------------------------ outputs

    def updates(self, stamp: float) -> list[MapUpdate]:
        """Cells changed since the previous call, as ``map/update`` messages (``[]`` when
        nothing changed).

        The first update after start is a full dump (``full=True``): replicas replace their
        map.  More than ``max_update_cells`` cells are split over several messages with
        consecutive ``seq`` numbers; only the first part of a full dump carries ``full``, so a
        replica applying the parts in order clears once and then adds.
        """
        with self.lock:
            full = self.seq == 0
            token, centers, states = self.map.changes_since(self.token)
            self.token = token
            if not full and len(states) == 0:
                return []
            step = self.params.max_update_cells
            out = []
            for k, start in enumerate(range(0, max(len(states), 1), step)):
                self.seq += 1
                out.append(MapUpdate(stamp=stamp, resolution_m=self.map.resolution,
                                     centers=centers[start:start + step],
                                     states=states[start:start + step], seq=self.seq,
                                     full=full and k == 0,
                                     scans_inserted=self.scans_inserted))
            return out

    def snapshot_message(self, stamp: float, include_free: bool | None = None) -> MapSnapshot:
        """The whole map: ``.bt`` bytes plus occupied (and free) centres, float32.

        Only copying the cells holds the map lock; encoding runs outside it so a large map does
        not stall scan insertion.
        """
        free = self.params.snapshot_include_free if include_free is None else include_free
        with self.lock:
            keys, vals = self.map.to_arrays()
            seq, n = self.seq, self.scans_inserted
            first, last = self.first_scan_stamp, self.last_scan_stamp
        res = self.map.resolution
        occ = vals >= logodds(self.params.occupancy_threshold)
        centres = ((keys.astype(np.float64) - KEY_OFFSET + 0.5) * res).astype(np.float32)
        return MapSnapshot(stamp=stamp, resolution_m=res, bt=bt_encode(keys, occ, res),
                           occupied=centres[occ], free=centres[~occ] if free else None,
                           seq=seq, scans_inserted=n, first_scan_stamp=first,
                           last_scan_stamp=last)

    def snapshot(self) -> bool:
        """Write the snapshot to disk now; False if the disk refused (see :meth:`maintain`).

        Call it from the thread that inserts scans: the journal is rotated afterwards, which is
        only right when no scan was journalled in between.  Without persistence: True.
        """
        if self.store is None:
            return True
        try:
            self.store.snapshot(self.map, self.scans_inserted, {"seq": self.seq,
                                                                "written_wall": time.time()})
        except (OSError, MapError) as exc:
            self._storage_failed("snapshot", exc)
            return False
        if self._degraded:
            log.warning("storage works again: snapshot of %d scans written (%d mapped only in "
                        "memory meanwhile), journalling resumes", self.scans_inserted,
                        self._scans_unpersisted)
            self._events.append(("persist_resumed", "ok", f"storage works again; "
                                 f"{self._scans_unpersisted} scan(s) mapped in memory meanwhile "
                                 "are in the new snapshot", {"scans": self._scans_unpersisted}))
            self._degraded = False
            self._scans_unpersisted = 0
        self._dirty_since_snapshot = False
        return True

    @property
    def dirty(self) -> bool:
        """Scans were inserted since the last snapshot."""
        return self._dirty_since_snapshot

    def stats(self) -> dict[str, Any]:
        return {"scans_inserted": self.scans_inserted, "known": self.map.known_count(),
                "occupied": self.map.occupied_count(), "rejected": dict(self.rejected),
                "seq": self.seq, "insert_ms_last": round(self.insert_ms_last, 2),
                "memory_bytes": self.map.memory_bytes(), "persisting": self.persisting,
                "storage_failures": self.storage_failures, "scans_lost": self.scans_lost}

