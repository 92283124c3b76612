"""The world standing in for a real VLP-16: its sweeps as UDP data packets.

With ``lidar.output: packets`` the world does not publish ``scan``: each sweep of the
manual-fired VLP-16 model (:func:`services.world.core.lidar.vlp16_manual_model`) is encoded
into the 1206-byte packets of the VLP-16 user manual (:mod:`services.protocols.velodyne`) and
sent to ``packets_host:packets_port``, paced over the next sweep period as the sensor sends
them (at ``speed`` times real time; flat out when ``speed`` is 0), so the ``lidar`` driver
meets what it would meet on a vehicle.  Timestamps are the sim time's microseconds past the
hour.
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time

import numpy as np

from common.errors import LidarError, SensorError
from services.protocols.velodyne import LASERS, encode_firings
from services.world.core.lidar import SensorModel, Sweep

log = logging.getLogger(__name__)


class PacketSink:
    """Encodes sweeps to VLP-16 packets and sends them, paced, from its own thread.

    Parameters
    ----------
    model
        The manual-fired VLP-16 model the sweeps come from (``info["sequences"]`` firing
        sequences a turn, rays sequence-major, laser-id-minor).
    host, port
        Destination of the packets.
    speed
        Real-time factor of the sim (0: send as fast as possible).
    """

    def __init__(self, model: SensorModel, host: str, port: int, speed: float) -> None:
        if model.info.get("firing") != "vlp16-manual":
            raise SensorError("packet output needs the manual-fired VLP-16 model")
        self.model = model
        self.sequences = int(model.info["sequences"])
        self.dest = (host, port)
        self.speed = float(speed)
        self.sent = 0
        self.sweeps = 0
        self.errors = 0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._q: queue.Queue[list[bytes] | None] = queue.Queue(2)
        self._stop = threading.Event()
        self._closing = False
        self._thread = threading.Thread(target=self._loop, name="vlp16-packets", daemon=True)
        self._thread.start()

    def packets(self, sweep: Sweep, stamp_s: float) -> list[bytes]:
        """The packets of one sweep ending at ``stamp_s`` (sim time, s)."""
        m = self.model
        if sweep.ray_index is None or sweep.ranges_m is None:
            raise SensorError("packet output needs sweeps with their ray indices and ranges")
        d = np.zeros(m.rays)
        r = np.where(np.isfinite(sweep.ranges_m) & (sweep.ranges_m < m.max_range_m),
                     sweep.ranges_m, 0.0)
        d[sweep.ray_index] = r
        seq_s = m.period_s / self.sequences
        az = np.arange(self.sequences) * (360.0 / self.sequences)
        start_us = (stamp_s - m.period_s) * 1e6
        return encode_firings(az, d.reshape(self.sequences, LASERS), start_us, seq_s * 1e6)

    def submit(self, sweep: Sweep, stamp_s: float) -> None:
        """Encode one sweep and queue it for sending (the oldest waiting one goes if full)."""
        try:
            pk = self.packets(sweep, stamp_s)
        except (LidarError, SensorError) as exc:
            self.errors += 1
            log.warning("sweep at t=%.3f not sent: %s", stamp_s, exc)
            return
        while True:
            try:
                self._q.put_nowait(pk)
                return
            except queue.Full:
                if self._closing:
                    return
                try:
                    self._q.get_nowait()
                    log.debug("packet sender behind: a sweep dropped")
                except queue.Empty:
                    pass

    def _loop(self) -> None:
        period_wall = self.model.period_s / self.speed if self.speed > 0 else 0.0
        while not self._stop.is_set():
            try:
                pk = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            if pk is None:
                return
            gap = period_wall / len(pk)
            start = time.monotonic()
            for i, p in enumerate(pk):
                # Pace like the sensor; with the next sweep waiting (or closing), catch up.
                delay = start + i * gap - time.monotonic()
                if delay > 0 and self._q.empty() and not self._closing and \
                        self._stop.wait(delay):
                    return
                try:
                    self._sock.sendto(p, self.dest)
                    self.sent += 1
                except OSError as exc:
                    self.errors += 1
                    if self.errors == 1 or self.errors % 1000 == 0:
                        log.warning("sending VLP-16 packets to %s:%d failed (%d): %s",
                                    *self.dest, self.errors, exc)
            self.sweeps += 1

    def close(self, timeout_s: float = 2.0) -> None:
        """Send what is queued (unpaced, within ``timeout_s``), stop, close the socket."""
        self._closing = True
        try:
            self._q.put(None, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout_s)
        self._stop.set()
        self._thread.join(timeout_s)
        self._sock.close()
