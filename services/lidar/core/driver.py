"""The VLP-16 driver's core: datagrams in, counted drops, whole sweeps out.

Bytes and the session-clock time they arrived at go in (:meth:`LidarDriver.feed`); every
datagram that is not a VLP-16 data packet is dropped and counted under the reason the parser
names (``length``, ``flag``, ``product``, ``return_mode``, ``azimuth``, ``timestamp``);
packets are placed on the session clock (:class:`~services.protocols.velodyne.PacketClock`)
and assembled into sweeps (:class:`~services.protocols.velodyne.SweepAssembler`).  Sweeps that
did not cover a whole turn, or hold too few points, are dropped and counted unless asked for.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from common.errors import LidarError
from services.protocols.velodyne import (
    Calibration,
    PacketClock,
    Sweep,
    SweepAssembler,
    parse_packet,
)
from services.protocols.velodyne.sweep import DualReturn, StampSource

log = logging.getLogger(__name__)

#: Longest reason text kept per drop reason (the last one, for the stats line).
_DETAIL_CHARS = 200


@dataclass
class DriverStats:
    """What the driver did.

    Attributes
    ----------
    datagrams : datagrams fed.
    packets : accepted VLP-16 data packets.
    dropped : datagrams refused, by reason.
    last_drop : the last refusal's text, by reason.
    sweeps : sweeps handed out.
    sweeps_dropped : sweeps withheld, by reason (``incomplete``, ``few_points``).
    points : points handed out.
    missing_s : stream time lost to dropped or missing packets inside handed-out sweeps, s.
    decode_s : CPU time spent parsing and assembling, s.
    """

    datagrams: int = 0
    packets: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    last_drop: dict[str, str] = field(default_factory=dict)
    sweeps: int = 0
    sweeps_dropped: Counter[str] = field(default_factory=Counter)
    points: int = 0
    missing_s: float = 0.0
    decode_s: float = 0.0

    def as_dict(self) -> dict[str, object]:
        """JSON-able figures."""
        return {"datagrams": self.datagrams, "packets": self.packets,
                "dropped": dict(self.dropped), "sweeps": self.sweeps,
                "sweeps_dropped": dict(self.sweeps_dropped), "points": self.points,
                "missing_s": round(self.missing_s, 6),
                "decode_us_per_packet": round(1e6 * self.decode_s / self.packets, 1)
                if self.packets else None}


class LidarDriver:
    """Datagrams to sweeps (see the module doc).

    Parameters
    ----------
    stamp_source, resync_s
        How packet times map onto the session clock (:class:`PacketClock`).
    cut_azimuth_deg, max_range_m, no_return_points, dual_return, max_gap_s
        Sweep assembly (:class:`SweepAssembler`).
    publish_incomplete
        Hand out sweeps that did not cover a whole turn too.
    min_points
        Withhold sweeps with fewer points.
    vertical_offset_m
        (16,) vertical corrections by laser id, m; None: the manual's.
    """

    def __init__(
        self, stamp_source: StampSource = "host", resync_s: float = 0.5,
        cut_azimuth_deg: float = 0.0, max_range_m: float = 100.0,
        no_return_points: bool = True, dual_return: DualReturn = "last",
        max_gap_s: float = 0.05, publish_incomplete: bool = False, min_points: int = 1000,
        vertical_offset_m: np.ndarray | None = None,
    ) -> None:
        calib = Calibration() if vertical_offset_m is None else Calibration(
            vertical_offset_m=np.asarray(vertical_offset_m, dtype=np.float64))
        self.clock = PacketClock(stamp_source, resync_s)
        self.assembler = SweepAssembler(calib, cut_azimuth_deg, max_range_m, no_return_points,
                                        dual_return, max_gap_s)
        self.publish_incomplete = publish_incomplete
        self.min_points = min_points
        self.max_range_m = max_range_m
        self.stats = DriverStats()

    def feed(self, data: bytes, now_s: float) -> list[Sweep]:
        """One datagram received at ``now_s`` (session clock): the sweeps it completed.

        Never raises for bad input: a refused datagram is logged at debug level and counted.
        """
        self.stats.datagrams += 1
        t0 = time.process_time()
        try:
            pkt = parse_packet(data)
        except LidarError as exc:
            first = exc.reason not in self.stats.dropped
            self.stats.dropped[exc.reason] += 1
            self.stats.last_drop[exc.reason] = str(exc)[:_DETAIL_CHARS]
            (log.warning if first else log.debug)("datagram dropped (%s): %s", exc.reason, exc)
            return []
        self.stats.packets += 1
        self.clock.resolve(pkt.timestamp_us, now_s)
        # Assembled on the sensor's own clock, so that the firing times within a sweep (what
        # deskewing uses) never bend with the host's arrival jitter; only the stamp is moved
        # onto the session clock, by the offset at the sweep's end.
        sweeps = [replace(s, stamp_s=s.stamp_s + self.clock.offset_s)
                  for s in self.assembler.add(pkt, self.clock.sensor_s)]
        self.stats.decode_s += time.process_time() - t0
        return self._keep(sweeps)

    def flush(self) -> list[Sweep]:
        """The sweep in progress (at shutdown), if incomplete sweeps are wanted."""
        return self._keep(self.assembler.flush())

    def _keep(self, sweeps: list[Sweep]) -> list[Sweep]:
        out = []
        for s in sweeps:
            if not s.complete and not self.publish_incomplete:
                self.stats.sweeps_dropped["incomplete"] += 1
                continue
            if len(s.points) < self.min_points:
                self.stats.sweeps_dropped["few_points"] += 1
                continue
            self.stats.sweeps += 1
            self.stats.points += len(s.points)
            self.stats.missing_s += s.missing_s
            out.append(s)
        return out
