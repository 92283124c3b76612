"""Parameters of the ``lidar`` service (``services.lidar.params`` in a profile)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from common.config import ipv4_address


class Params(BaseModel):
    """The VLP-16 driver: where packets arrive, how sweeps are cut and stamped."""

    model_config = ConfigDict(extra="forbid")

    host: str = Field("0.0.0.0", description="local IPv4 address the data socket binds to "
                      "(0.0.0.0: every interface, as the sensor sends to its destination IP)")
    port: int = Field(2368, ge=1, le=65535, description="UDP port of the data packets (the "
                      "VLP-16's default destination port)")
    recv_timeout_s: float = Field(0.2, gt=0.0, le=5.0, description="longest wait for a packet "
                                  "before the loop checks the stop flag and its timers, s")
    recv_buffer_bytes: int = Field(1 << 21, ge=65536, description="socket receive buffer "
                                   "(SO_RCVBUF) requested; a sweep is ~90 kB of packets")
    stamp_source: Literal["host", "sensor"] = Field(
        "host", description="'host': the sensor's clock free-runs, packets are placed on the "
        "session clock by the receive time (latency floor); 'sensor': the sensor's "
        "microseconds past the hour are the session clock's (GPS/PPS sync, or the simulator)")
    resync_s: float = Field(0.5, gt=0.0, description="host stamps: re-anchor the sensor clock "
                            "when it disagrees with the receive time by more than this, s")
    cut_azimuth_deg: float = Field(0.0, ge=0.0, lt=360.0, description="azimuth (deg, "
                                   "clockwise from forward) where a sweep ends")
    max_range_m: float = Field(100.0, gt=0.0, le=131.0, description="the scans' max_range_m; "
                               "no-return rays are emitted at it")
    no_return_points: bool = Field(True, description="emit no-return rays at max_range_m (the "
                                   "mapper clears free space along them) instead of dropping "
                                   "them")
    dual_return: Literal["last", "strongest", "both"] = Field(
        "last", description="dual-return mode: which returns make the scan")
    publish_incomplete: bool = Field(False, description="also publish sweeps that did not "
                                     "cover a whole turn (the first one, or one cut by a gap)")
    max_gap_s: float = Field(0.05, gt=0.0, description="a jump in packet time larger than "
                             "this ends the sweep in progress, s")
    min_points: int = Field(1000, ge=1, description="sweeps with fewer points are dropped "
                            "(counted)")
    vertical_offset_mm: tuple[float, ...] | None = Field(
        None, description="16 vertical corrections by laser id, mm (default: the manual's)")
    stats_period_s: float = Field(10.0, gt=0.0, description="period of the counters log line")

    @field_validator("host")
    @classmethod
    def _ipv4(cls, v: str) -> str:
        return ipv4_address(v)

    @field_validator("vertical_offset_mm")
    @classmethod
    def _sixteen(cls, v: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if v is not None and len(v) != 16:
            raise ValueError(f"vertical_offset_mm needs 16 values (one per laser), got {len(v)}")
        return v
