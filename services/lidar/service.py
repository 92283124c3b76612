"""The ``lidar`` service: a Velodyne VLP-16 driver publishing ``scan``.

Binds a UDP socket to ``host:port`` (the sensor's destination, 0.0.0.0:2368 by default), hands
each datagram with its receive time on the session clock to the pure
:class:`~services.lidar.core.driver.LidarDriver`, and publishes every whole sweep as a
:class:`~common.messages.Scan`: points in the sensor frame (FLU) at their firing instants,
``times_s`` relative to the sweep's last firing (the stamp), ``rings`` by elevation, and no
``sensor_pose`` (a driver does not know where the sensor is; SLAM poses its scans and
publishes them as ``scan/deskewed``).  Every receive waits at most ``recv_timeout_s``; refused
datagrams are counted by reason and reported in the periodic stats line.

Runs on base dependencies only (numpy, pydantic, zenoh): no scipy, numba or pybullet.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from common.messages import Scan
from common.runtime import ServiceContext
from services.lidar.core.driver import LidarDriver
from services.lidar.params import Params
from services.protocols.velodyne import Sweep
from services.protocols.velodyne.layout import PACKET_BYTES

log = logging.getLogger(__name__)

#: The model name scans carry (the world's simulated VLP-16 uses the same).
SENSOR_MODEL = "vlp16"
#: Receive buffer per datagram: larger than a data packet, so an oversized one is seen whole.
_RECV_BYTES = 4096


def make_driver(params: Params) -> LidarDriver:
    """The pure driver configured from the service parameters."""
    offsets = (None if params.vertical_offset_mm is None
               else 1e-3 * np.asarray(params.vertical_offset_mm, dtype=np.float64))
    return LidarDriver(
        stamp_source=params.stamp_source, resync_s=params.resync_s,
        cut_azimuth_deg=params.cut_azimuth_deg, max_range_m=params.max_range_m,
        no_return_points=params.no_return_points, dual_return=params.dual_return,
        max_gap_s=params.max_gap_s, publish_incomplete=params.publish_incomplete,
        min_points=params.min_points, vertical_offset_m=offsets)


def scan_message(sweep: Sweep, seq: int, max_range_m: float) -> Scan:
    """The bus :class:`Scan` of a sweep (sensor frame, no sensor pose)."""
    return Scan(stamp=sweep.stamp_s, points=sweep.points, times_s=sweep.times_s,
                rings=sweep.rings, sensor_pose=None, sensor_model=SENSOR_MODEL,
                max_range_m=max_range_m, seq=seq)


class PacketSocket:
    """The data socket: bound UDP, every receive with a deadline.

    Parameters
    ----------
    host, port
        Local address to bind (port 0: any free port, see :attr:`port`).
    timeout_s
        Longest wait of :meth:`recv`.
    recv_buffer_bytes
        SO_RCVBUF requested (the kernel may grant less; :attr:`recv_buffer_granted`).
    """

    def __init__(self, host: str, port: int, timeout_s: float,
                 recv_buffer_bytes: int = 1 << 21) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer_bytes)
            self.sock.bind((host, port))
            self.sock.settimeout(timeout_s)
        except OSError:
            self.sock.close()
            raise
        self.port: int = self.sock.getsockname()[1]
        self.recv_buffer_granted = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def recv(self) -> bytes | None:
        """One datagram, or None when none arrived within the timeout."""
        try:
            data, _ = self.sock.recvfrom(_RECV_BYTES)
        except TimeoutError:
            return None
        return data

    def close(self) -> None:
        self.sock.close()


def drive(params: Params, sock: PacketSocket, publish: Callable[[Scan], None],
          now: Callable[[], float], stop: threading.Event,
          driver: LidarDriver | None = None) -> LidarDriver:
    """The receive loop, bus-free: datagrams from ``sock`` to ``publish`` until ``stop``.

    Parameters
    ----------
    now
        Session clock (s) for the receive stamps.

    Returns
    -------
    The driver, whose :attr:`~LidarDriver.stats` say what happened.
    """
    driver = driver or make_driver(params)
    seq = 0
    next_stats = time.monotonic() + params.stats_period_s
    while not stop.is_set():
        data = sock.recv()
        if data is not None:
            for sweep in driver.feed(data, now()):
                try:
                    publish(scan_message(sweep, seq, params.max_range_m))
                except Exception:
                    log.exception("publishing scan %d failed", seq)
                seq += 1
        if time.monotonic() >= next_stats:
            next_stats += params.stats_period_s
            log.info("lidar: %s", json.dumps(driver.stats.as_dict()))
            if data is None and driver.stats.packets == 0:
                log.info("lidar: no VLP-16 packets on %s:%d yet", params.host, sock.port)
    return driver


def run(ctx: ServiceContext) -> None:
    """Service body (see the module doc); returns when ``ctx.stop`` is set."""
    params: Params = ctx.params
    sock = PacketSocket(params.host, params.port, params.recv_timeout_s,
                        params.recv_buffer_bytes)
    log.info("lidar: VLP-16 packets (%d bytes) on udp %s:%d, stamps from the %s, "
             "receive buffer %d bytes", PACKET_BYTES, params.host, sock.port,
             params.stamp_source, sock.recv_buffer_granted)
    try:
        driver = drive(params, sock, lambda m: ctx.bus.publish("scan", m), ctx.clock.now,
                       ctx.stop)
    finally:
        sock.close()
    log.info("lidar done: %s", json.dumps(driver.stats.as_dict()))
