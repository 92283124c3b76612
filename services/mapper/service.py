"""The ``mapper`` service: the Zenoh shell around :class:`services.mapper.mapper.Mapper`.

Subscribes ``scan``; publishes ``map/update`` (cells whose class changed, at most
``update_rate_hz`` times a second; the first one after start is a full dump); answers ``get`` on
``map`` with a :class:`~common.messages.MapSnapshot`; snapshots to ``<data_dir>/<vehicle>/``
every ``snapshot_period_s`` and on shutdown, journalling every scan in between.

Scans are inserted on the service thread, not in Zenoh's callback: the callback only queues
(bounded; overflow is counted and logged), so a slow insertion never stalls the session.
"""

from __future__ import annotations

import logging
import queue
import time
from pathlib import Path

from common.messages import MapSnapshot, Scan
from common.runtime import ServiceContext
from services.mapper.core import warmup
from services.mapper.mapper import Mapper
from services.mapper.params import Params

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
    inbox: queue.Queue[Scan] = queue.Queue(maxsize=params.queue_scans)
    dropped = 0

    def on_scan(scan: Scan) -> None:
        nonlocal dropped
        try:
            inbox.put_nowait(scan)
        except queue.Full:
            dropped += 1
            log.warning("scan %d dropped: %d scans already waiting (%d dropped so far)",
                        scan.seq, params.queue_scans, dropped)

    def on_get(parameters: str) -> MapSnapshot:
        include_free = None
        if "free=0" in parameters or "free=false" in parameters:
            include_free = False
        return mapper.snapshot_message(ctx.clock.now(), include_free)

    ctx.bus.subscribe("scan", on_scan, Scan)
    ctx.bus.queryable("map", on_get)
    update_pub = ctx.bus.publisher("map/update")
    update_period = 1.0 / params.update_rate_hz
    next_update = time.monotonic()
    next_snapshot = (time.monotonic() + params.snapshot_period_s
                     if params.snapshot_period_s > 0 else float("inf"))
    next_status = time.monotonic() + 10.0
    try:
        while not ctx.stop.is_set():
            now = time.monotonic()
            wait = max(0.0, min(POLL_S, next_update - now))
            try:
                scan = inbox.get(timeout=wait) if wait > 0 else inbox.get_nowait()
            except queue.Empty:
                scan = None
            if scan is not None:
                mapper.handle_scan(scan)
            now = time.monotonic()
            if now >= next_update:
                # wall-time cadence: the limit protects bandwidth, which is wall-time bound
                next_update = max(next_update + update_period, now)
                msg = mapper.update(ctx.clock.now())
                if msg is not None:
                    update_pub.put(msg)
            if now >= next_snapshot:
                next_snapshot = now + params.snapshot_period_s
                if mapper.dirty:
                    mapper.snapshot()
            if now >= next_status:
                next_status = now + 10.0
                log.info("mapper: %s, queue %d, dropped %d", mapper.stats(), inbox.qsize(),
                         dropped)
    finally:
        # Scans already queued were acknowledged by nobody; insert them so none is lost.
        while True:
            try:
                mapper.handle_scan(inbox.get_nowait())
            except queue.Empty:
                break
        mapper.close()
        log.info("mapper stopped: %s", mapper.stats())
