"""From a stream of VLP-16 packets to full 360 deg sweeps, on the session clock.

:class:`PacketClock` turns a packet's "microseconds past the hour" into session-clock seconds;
:class:`SweepAssembler` collects the points of consecutive firing sequences and cuts a sweep
where the azimuth passes ``cut_azimuth_deg`` (a new turn), each point with its firing instant
relative to the sweep's last firing, as :class:`common.messages.Scan` carries them.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from common.clock import OffsetEstimator
from common.errors import LidarError
from services.protocols.velodyne.layout import LASERS, US_PER_HOUR
from services.protocols.velodyne.reader import Calibration, Packet, packet_points

log = logging.getLogger(__name__)

#: Relative overshoot of a no-return point past ``max_range_m`` (so that float32 rounding never
#: brings it below the limit, the convention of :class:`common.messages.Scan`).
NO_RETURN_SCALE = 1.0 + 1e-6

StampSource = Literal["sensor", "host"]
DualReturn = Literal["last", "strongest", "both"]


class PacketClock:
    """Session-clock time of packet timestamps (microseconds past the top of the hour).

    Parameters
    ----------
    source
        ``sensor``: the sensor's clock is the session clock modulo an hour (a VLP-16 synced to
        GPS/PPS, or the simulator on sim time): the hour is the one that puts the packet
        nearest to ``now``.  ``host``: the sensor's clock free-runs (a VLP-16 without GPS):
        its time is unwrapped across hours and offset onto the session clock by the smallest
        ``now - sensor`` seen (the transport latency floor); re-anchored when the two drift
        apart by more than ``resync_s``.  Packets must come at the sensor's own pace: a source
        running faster than real time (the simulator at ``speed`` > 1) needs ``sensor``.
    resync_s
        ``host``: largest tolerated disagreement, s.
    """

    def __init__(self, source: StampSource = "host", resync_s: float = 0.5) -> None:
        if source not in ("sensor", "host"):
            raise LidarError("config", f"stamp source {source!r} is not 'sensor' or 'host'")
        self.source = source
        self.resync_s = float(resync_s)
        self._floor = OffsetEstimator(resync_s)
        self._hours = 0
        self._last_us: int | None = None
        #: Sensor-clock seconds of the last resolved packet (unwrapped across hours; for
        #: ``sensor`` stamps, the session-clock time itself).
        self.sensor_s = 0.0
        #: Session-clock minus sensor-clock seconds for the last resolved packet, s.
        self.offset_s = 0.0

    def resolve(self, timestamp_us: int, now_s: float) -> float:
        """Session-clock seconds of ``timestamp_us`` received at ``now_s``."""
        if self.source == "sensor":
            hour = math.floor(now_s / 3600.0) * 3600.0
            t = hour + timestamp_us * 1e-6
            if t - now_s > 1800.0:
                t -= 3600.0
            elif now_s - t > 1800.0:
                t += 3600.0
            self.sensor_s, self.offset_s = t, 0.0
            return t
        if self._last_us is not None and self._last_us - timestamp_us > US_PER_HOUR // 2:
            self._hours += 1  # the hour rolled over
        self._last_us = timestamp_us
        sensor = self._hours * 3600.0 + timestamp_us * 1e-6
        t = self._floor.resolve(sensor, now_s)
        self.sensor_s, self.offset_s = sensor, t - sensor
        return t

    @property
    def resyncs(self) -> int:
        """Times the host-stamped clock was re-anchored."""
        return self._floor.resyncs


@dataclass(frozen=True)
class Sweep:
    """One turn of the sensor.

    Attributes
    ----------
    stamp_s : session-clock time of the sweep's last firing, s.
    points : (N, 3) float32, m, sensor frame FLU, each at its own firing instant.
    times_s : (N,) float32, s, firing instant relative to ``stamp_s`` (<= 0).
    rings : (N,) uint8 laser rank by elevation (0 the lowest beam).
    reflectivity : (N,) uint8.
    returns : points with a return (the others are no-return rays at ``max_range_m``).
    packets : packets that contributed.
    missing_s : time the stream skipped within the sweep (lost packets), s.
    complete : the sweep began and ended at the cut azimuth (the first sweep after start, or
        one cut short by a gap in the stream, is not).
    """

    stamp_s: float
    points: npt.NDArray[np.float32]
    times_s: npt.NDArray[np.float32]
    rings: npt.NDArray[np.uint8]
    reflectivity: npt.NDArray[np.uint8]
    returns: int
    packets: int
    complete: bool
    missing_s: float = 0.0


class SweepAssembler:
    """Packets in, sweeps out (see the module doc).

    Parameters
    ----------
    calibration
        Laser geometry (default: the manual's).
    cut_azimuth_deg
        Azimuth (deg, clockwise from forward) where one sweep ends and the next begins.
    max_range_m
        Range of a no-return ray (a record with distance 0) when ``no_return_points``.
    no_return_points
        Emit no-return rays at ``max_range_m`` (consumers clear free space along them) instead
        of dropping them.
    dual_return
        In dual-return mode: keep the ``last`` return, the ``strongest`` or ``both``.
    max_gap_s
        A jump in packet time larger than this (lost packets, a restarted sensor) ends the
        sweep in progress (incomplete) and starts a new one.
    max_sweep_s
        A sweep that has not reached the cut azimuth after this long (a stalled rotor) is
        closed, incomplete.
    """

    def __init__(
        self, calibration: Calibration | None = None, cut_azimuth_deg: float = 0.0,
        max_range_m: float = 100.0, no_return_points: bool = True,
        dual_return: DualReturn = "last", max_gap_s: float = 0.05, max_sweep_s: float = 0.5,
    ) -> None:
        if not (math.isfinite(max_range_m) and max_range_m > 0):
            raise LidarError("config", f"max_range_m {max_range_m} must be > 0")
        if dual_return not in ("last", "strongest", "both"):
            raise LidarError("config", f"dual_return {dual_return!r} is not last, strongest "
                             "or both")
        self.calibration = calibration or Calibration()
        self.cut_deg = float(cut_azimuth_deg) % 360.0
        self.max_range_m = float(max_range_m)
        self.no_return_points = no_return_points
        self.dual_return = dual_return
        self.max_gap_s = max_gap_s
        self.max_sweep_s = max_sweep_s
        self.sweeps = 0
        self._reset()
        self._prev_beta: float | None = None
        self._prev_t: float | None = None
        self._step_s: float | None = None
        self._started_at_cut = False

    def _reset(self) -> None:
        self._chunks: list[tuple[np.ndarray, ...]] = []
        self._packets = 0
        self._missing_s = 0.0
        self._t_first: float | None = None

    def add(self, pkt: Packet, t_packet_s: float) -> list[Sweep]:
        """Add one packet whose timestamp is ``t_packet_s``, s, on one steady clock.

        The sweeps' stamps are on that clock too: the session clock, or the sensor's own
        (the driver's choice, which then moves the stamps onto the session clock).

        Returns the sweeps it completed (usually none, at most a couple).
        """
        out: list[Sweep] = []
        if self._prev_t is not None and (t_packet_s - self._prev_t > self.max_gap_s
                                         or t_packet_s < self._prev_t - 1e-3):
            log.debug("packet time jumped %.4f s: sweep cut short", t_packet_s - self._prev_t)
            out += self._close(complete=False)
            self._prev_beta = None
        if self._prev_t is not None and self._step_s is not None:
            # More than 1.5 packet periods since the last one: packets were lost.
            dt = t_packet_s - self._prev_t
            if dt > 1.5 * self._step_s:
                self._missing_s += dt - self._step_s
            else:
                self._step_s = dt
        elif self._prev_t is not None:
            self._step_s = t_packet_s - self._prev_t
        self._prev_t = t_packet_s
        pp = packet_points(pkt, self.calibration)
        keep = np.ones(len(pp.valid), dtype=bool)
        if pkt.dual and self.dual_return != "both":
            keep = pp.last_return if self.dual_return == "last" else ~pp.last_return
        seq = pp.sequence
        first = keep & (pp.laser == 0)
        seq_ids = seq[first]
        beta = np.mod(pp.azimuth_deg[first] - self.cut_deg, 360.0)
        if self._prev_beta is None and not self._chunks:
            # A stream that begins within a degree past the cut begins a whole turn.
            self._started_at_cut = bool(beta[0] < 1.0)
        # A sequence whose azimuth (from the cut) fell by more than half a turn starts a turn.
        prev = np.concatenate([[np.nan if self._prev_beta is None else self._prev_beta],
                               beta[:-1]])
        wraps = seq_ids[prev - beta > 180.0]
        self._prev_beta = float(beta[-1])
        t_abs = t_packet_s + pp.time_us * 1e-6
        xyz = pp.xyz
        if self.no_return_points:
            miss = ~pp.valid
            if miss.any():
                omega = np.radians(self.calibration.elevation_deg)[pp.laser[miss]]
                alpha = np.radians(pp.azimuth_deg[miss])
                r = self.max_range_m * NO_RETURN_SCALE
                xyz = xyz.copy()
                xyz[miss] = np.column_stack([r * np.cos(omega) * np.cos(alpha),
                                             -r * np.cos(omega) * np.sin(alpha),
                                             r * np.sin(omega)])
            use = keep
        else:
            use = keep & pp.valid
        cuts = [int(s) for s in wraps]
        bounds = [-1, *cuts, 1 << 30]
        for i in range(len(bounds) - 1):
            lo, hi = bounds[i], bounds[i + 1]
            part = keep & (seq >= max(lo, 0)) & (seq < hi)
            if i > 0:
                out += self._close(complete=self._started_at_cut)
                self._started_at_cut = True
            if not part.any():
                continue
            sel = part & use
            if self._t_first is None:
                self._t_first = float(t_abs[part].min())
            self._chunks.append((xyz[sel], t_abs[sel], pp.ring[sel], pp.reflectivity[sel],
                                 pp.valid[sel], np.array([t_abs[part].max()])))
        self._packets += 1
        if self._t_first is not None and t_packet_s - self._t_first > self.max_sweep_s:
            out += self._close(complete=False)
        return out

    def flush(self) -> list[Sweep]:
        """Close the sweep in progress (incomplete), e.g. at shutdown."""
        return self._close(complete=False)

    def _close(self, complete: bool) -> list[Sweep]:
        chunks, packets, missing = self._chunks, self._packets, self._missing_s
        self._reset()
        if not complete:
            self._started_at_cut = False
        if not chunks:
            return []
        xyz = np.concatenate([c[0] for c in chunks])
        t = np.concatenate([c[1] for c in chunks])
        stamp = float(max(c[5][0] for c in chunks))
        self.sweeps += 1
        return [Sweep(stamp_s=stamp, points=xyz.astype(np.float32),
                      times_s=(t - stamp).astype(np.float32),
                      rings=np.concatenate([c[2] for c in chunks]).astype(np.uint8),
                      reflectivity=np.concatenate([c[3] for c in chunks]).astype(np.uint8),
                      returns=int(sum(int(c[4].sum()) for c in chunks)), packets=packets,
                      complete=complete, missing_s=missing)]


#: Points of one full single-return VLP-16 sweep at 10 Hz (about 1808 sequences x 16).
POINTS_PER_SWEEP_10HZ = 1808 * LASERS
