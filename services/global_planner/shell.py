"""Bus helpers shared by the navigation service shells (explorer, planners)."""

from __future__ import annotations

import logging

from common.errors import BusTimeout, MapError
from common.messages import MapSnapshot
from common.runtime import ServiceContext
from services.global_planner.core.replica import MapReplica

log = logging.getLogger(__name__)


def sync_replica(ctx: ServiceContext, replica: MapReplica, timeout_s: float = 2.0) -> bool:
    """Start from the mapper's current map if it answers a ``get`` on ``map`` in time.

    Returns whether a snapshot was loaded; ``map/update`` messages fill in the rest either way.
    """
    try:
        if replica.track_states:
            snap = ctx.bus.get("map", MapSnapshot, timeout_s=timeout_s)
        else:
            # Occupied cells only: the free ones are most of a map's bytes.
            snap = ctx.bus.get("map", MapSnapshot, timeout_s=timeout_s, parameters="free=0")
    except BusTimeout as exc:
        log.info("no map snapshot yet (%s): starting from an empty map", exc)
        return False
    try:
        replica.load_snapshot(snap.occupied, snap.free, snap.resolution_m)
    except MapError as exc:
        log.warning("map snapshot rejected: %s", exc)
        return False
    log.info("synced map snapshot seq %d: %d occupied cells", snap.seq, len(snap.occupied))
    return True
