"""Parameters of the ``mapper`` service (``services.mapper.params`` in a profile)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class Params(BaseModel):
    """Mapper settings; the defaults are what the ``sim`` profile needs."""

    model_config = ConfigDict(extra="forbid")

    resolution_m: float = Field(0.1, gt=0.0, le=10.0, description="cell edge length, m")
    prob_hit: float = Field(0.7, gt=0.5, lt=1.0,
                            description="occupancy probability of a ray endpoint cell")
    prob_miss: float = Field(0.4, gt=0.0, lt=0.5,
                             description="occupancy probability of a cell a ray crosses")
    clamp_min: float = Field(0.1192, gt=0.0, lt=0.5, description="lower clamping probability")
    clamp_max: float = Field(0.971, gt=0.5, lt=1.0, description="upper clamping probability")
    occupancy_threshold: float = Field(0.5, gt=0.0, lt=1.0,
                                       description="a cell is occupied at or above this")
    max_range_m: float = Field(
        30.0, description="rays are integrated up to this range, m (<= 0: the sensor's own)")
    update_rate_hz: float = Field(5.0, gt=0.0, le=50.0,
                                  description="at most this many map/update messages a second")
    snapshot_period_s: float = Field(
        30.0, ge=0.0, description="write the map to disk this often, s (0: only on shutdown)")
    data_dir: str = Field(
        "runs/mapper", description="snapshots and the scan journal go to <data_dir>/<vehicle>/")
    persist: bool = Field(True, description="write snapshots and the journal at all")
    resume: bool = Field(True, description="on start, load the snapshot and replay the journal")
    fsync: bool = Field(True, description="fsync each journal record (crash-proof, slower)")
    write_bt: bool = Field(True, description="also write map.bt (OctoMap) with each snapshot")
    snapshot_include_free: bool = Field(
        True, description="MapSnapshot replies carry free cell centres too (large)")
    queue_scans: int = Field(64, ge=1, le=10_000,
                             description="scans waiting for insertion before new ones drop")
    max_scan_points: int = Field(2_000_000, ge=1, description="larger scans are rejected")

    @model_validator(mode="after")
    def _order(self) -> Params:
        if not self.clamp_min < self.occupancy_threshold <= self.clamp_max:
            raise ValueError("need clamp_min < occupancy_threshold <= clamp_max")
        return self
