"""The ``mapper`` service: the Zenoh shell around :class:`services.mapper.mapper.Mapper`.

Subscribes ``scan`` (``scan/deskewed`` from SLAM when the profile's pose source is
``estimate``); publishes ``map/update`` (cells whose class changed, at most
``update_rate_hz`` times a second; the first one after start is a full dump); answers ``get`` on
``map`` with a :class:`~common.messages.MapSnapshot`; snapshots to ``<data_dir>/<vehicle>/``
every ``snapshot_period_s`` and on shutdown, journalling every scan in between.

Scans are inserted on the service thread, not in Zenoh's callback: the callback only queues
into a short :class:`~services.mapper.inbox.DropOldestQueue` (``queue_scans``; when insertion
falls behind the OLDEST waiting scan is dropped, counted and reported at a limited rate), so a
slow insertion never stalls the session and the map never lags the vehicle by a backlog.
Dropped scans are never journalled; only inserted ones are.  Updates larger than
``max_update_cells`` go out as several messages with consecutive ``seq``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from common.messages import MapSnapshot, Scan
from common.runtime import ServiceContext
from services.mapper.inbox import DropOldestQueue
from services.mapper.mapper import Mapper
from services.mapper.params import Params
from services.occupancy import warmup

log = logging.getLogger(__name__)

#: Longest wait for a scan before the loop checks its timers and the stop flag.
POLL_S = 0.05


def data_dir_for(params: Params, vehicle: str) -> Path:
    """``<data_dir>/<vehicle>`` (relative paths are relative to the working directory)."""
    return Path(params.data_dir).expanduser() / vehicle


def run(ctx: ServiceContext) -> None:
    """Run the mapper until ``ctx.stop`` is set."""
    params = ctx.params
    assert isinstance(params, Params)
    t0 = time.monotonic()
    warmup()
    log.info("kernels ready in %.1f s", time.monotonic() - t0)
    mapper = Mapper(params, data_dir_for(params, ctx.vehicle) if params.persist else None)
    mapper.start()
    inbox: DropOldestQueue[Scan] = DropOldestQueue(params.queue_scans,
                                                   params.drop_log_interval_s)

    def on_scan(scan: Scan) -> None:
        inbox.put(scan)

    def on_get(parameters: str) -> MapSnapshot:
        include_free = None
        if "free=0" in parameters or "free=false" in parameters:
            include_free = False
        return mapper.snapshot_message(ctx.clock.now(), include_free)

    def publish_events() -> None:
        # The store and mapper decide; the shell only announces (e.g. to the supervisor).
        for ev in mapper.take_events(ctx.clock.now()):
            log.warning("storage event: %s (%s)", ev.detail, ev.data.get("action"))
            ctx.bus.publish("event/storage", ev)

    if getattr(getattr(ctx, "profile", None), "pose_source", "truth") == "estimate":
        # SLAM profiles: the scans SLAM de-skewed and posed, never the simulator's pose.
        ctx.bus.subscribe("scan/deskewed", on_scan, Scan)
    else:
        ctx.bus.subscribe("scan", on_scan, Scan)
    ctx.bus.queryable("map", on_get)
    update_pub = ctx.bus.publisher("map/update")
    update_period = 1.0 / params.update_rate_hz
    next_update = time.monotonic()
    next_snapshot = (time.monotonic() + params.snapshot_period_s
                     if params.snapshot_period_s > 0 else float("inf"))
    next_status = time.monotonic() + 10.0
    publish_events()  # what start() found: a snapshot set aside, a damaged journal
    try:
        while not ctx.stop.is_set():
            now = time.monotonic()
            wait = max(0.0, min(POLL_S, next_update - now))
            scan = inbox.get(wait)
            if scan is not None:
                mapper.handle_scan(scan)
            now = time.monotonic()
            if now >= next_update:
                # wall-time cadence: the limit protects bandwidth, which is wall-time bound
                next_update = max(next_update + update_period, now)
                for msg in mapper.updates(ctx.clock.now()):
                    update_pub.put(msg)
            if now >= next_snapshot:
                next_snapshot = now + params.snapshot_period_s
                if mapper.dirty and mapper.persisting:
                    mapper.snapshot()
            mapper.maintain(now)  # after a disk fault: retry with backoff
            publish_events()
            if now >= next_status:
                next_status = now + 10.0
                log.info("mapper: %s, queue %d, dropped %d", mapper.stats(), len(inbox),
                         inbox.dropped)
    finally:
        # Scans already queued were acknowledged by nobody; insert them so none is lost.
        for scan in inbox.drain():
            mapper.handle_scan(scan)
        mapper.close()
        try:
            publish_events()
        except Exception as exc:  # the session may be closing; the log has it anyway
            log.debug("cannot publish final storage events: %s", exc)
        log.info("mapper stopped: %s", mapper.stats())
