"""Pure core of the `mapper` service: numpy in, numpy out; no I/O libraries."""

from __future__ import annotations

from common.errors import MapError
from services.mapper.core.occupancy import OccupancyMap, logodds, warmup

__all__ = ["MapError", "OccupancyMap", "logodds", "warmup"]
