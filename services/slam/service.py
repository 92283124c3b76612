"""The ``slam`` service: the Zenoh shell around :class:`services.slam.core.pipeline.Slam`.

Subscribes ``scan`` (points in the sensor frame of their firing instants, per-point times) and
``imu``; publishes ``pose/estimate`` once per scan (body pose at the scan stamp, world
velocity, ``health`` and ``health_reason``; ``tracking_valid`` is false when ``lost``) and,
with ``publish_deskewed``, ``scan/deskewed``: the scan's points in the sensor frame at its
stamp, posed by the estimate, which the mapper inserts in the SLAM profiles.

The estimator has to start somewhere: the first estimate is seeded from ``pose/<seed_from>``
(the simulator's truth or the motion capture) at the first scan; from then on that pose is
never an input again, only the reference of the error the service reports (``Pose.error_m``
and the log), the evaluation the SLAM profiles are about.

With ``predict_rate_hz`` > 0 and IMU samples coming, ``pose/estimate`` also carries, between
scans, the last scan's estimate propagated on each newer IMU sample
(:class:`~services.slam.core.imu.PosePredictor`), at up to that rate and with that scan's
health: the pose an autopilot's EKF would output.  Every scan resets the prediction; a lost
scan ends it (the lost estimate is then published as it is).  Stamps on ``pose/estimate``
always increase: a scan estimate older than the last prediction published is not sent again.

Bus callbacks only queue (IMU samples into a buffer, scans into a short drop-oldest inbox: a
slow estimator then skips scans instead of lagging) or predict, so the estimator runs on the
service thread.  Bad input (malformed scans, IMU going back in time) is counted and logged at
a limited rate and never stops the service.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from common.errors import FlexhilError, SensorError
from common.geometry import compose
from common.messages import Imu, Pose, Scan, Transform
from common.runtime import ServiceContext
from services.slam.core.imu import PosePredictor
from services.slam.core.pipeline import Estimate, ImuBatch, Slam
from services.slam.params import Params

log = logging.getLogger(__name__)

#: Longest wait for a scan before the loop checks the stop flag and its timers (s, wall).
POLL_S = 0.05


class _Inbox:
    """Bounded FIFO of scans; ``put`` never blocks and drops the oldest when full."""

    def __init__(self, maxlen: int) -> None:
        self._items: deque[Scan] = deque()
        self._cond = threading.Condition()
        self.maxlen = maxlen
        self.dropped = 0

    def put(self, scan: Scan) -> None:
        with self._cond:
            if len(self._items) >= self.maxlen:
                self._items.popleft()
                self.dropped += 1
            self._items.append(scan)
            self._cond.notify()

    def get(self, timeout_s: float) -> Scan | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout_s)
            return self._items.popleft() if self._items else None


@dataclass
class SlamStats:
    """What the service did: counts, time per scan, error against the reference pose."""

    scans: int = 0
    health: Counter[str] = field(default_factory=Counter)
    bad: Counter[str] = field(default_factory=Counter)
    step_ms: list[float] = field(default_factory=list)
    error_m: list[float] = field(default_factory=list)
    predicted: int = 0
    superseded: int = 0

    def summary(self) -> dict[str, float | int | dict[str, int]]:
        """JSON-able figures: scans, health counts, ms per scan, error vs reference (m)."""
        ms = np.asarray(self.step_ms) if self.step_ms else np.zeros(1)
        err = np.asarray(self.error_m) if self.error_m else None
        return {
            "scans": self.scans, "health": dict(self.health), "bad": dict(self.bad),
            "ms_per_scan_p50": round(float(np.percentile(ms, 50)), 2),
            "ms_per_scan_p99": round(float(np.percentile(ms, 99)), 2),
            "error_rmse_m": None if err is None else round(float(np.sqrt(np.mean(err ** 2))), 4),
            "error_max_m": None if err is None else round(float(err.max()), 4),
            "error_samples": 0 if err is None else len(err),
            "predicted": self.predicted, "superseded": self.superseded,
        }


class SlamNode:
    """The service's state, free of Zenoh: feed it messages, it returns what to publish.

    Parameters
    ----------
    params
        Service parameters.
    """

    def __init__(self, params: Params) -> None:
        self.params = params
        self.slam: Slam | None = None
        self.stats = SlamStats()
        self._lock = threading.Lock()
        self._imu: deque[tuple[float, tuple[float, ...], tuple[float, ...]]] = deque()
        self._last_imu_s = -float("inf")
        self._taken_imu_s = -float("inf")
        # Reference poses (seed, then evaluation): (stamp, position, orientation, velocity).
        self._ref: deque[Pose] = deque(maxlen=2000)
        self._waiting_logged = False
        self._bad_logged = 0.0
        self._mount = (np.asarray(params.core.lidar_position_body_m, dtype=np.float64),
                       np.asarray(params.core.lidar_orientation_body, dtype=np.float64))
        self._predictor = PosePredictor(params.core.gravity_mps2, params.predict_horizon_s)
        self._predicted_from: Estimate | None = None
        self._next_prediction_s = -float("inf")
        #: Stamp of the newest pose handed out for publishing (both paths), s.
        self.last_published_s = -float("inf")

    # ------------------------------------------------------------------ inputs (callbacks)

    def on_imu(self, msg: Imu) -> Pose | None:
        """Buffer one IMU sample (bus thread); return the predicted pose to publish, if one
        is due (``predict_rate_hz``)."""
        with self._lock:
            if msg.stamp <= self._last_imu_s:
                self._bad("imu_order", f"IMU stamp {msg.stamp:.4f} s not after "
                          f"{self._last_imu_s:.4f} s: dropped")
                return None
            self._last_imu_s = msg.stamp
            self._imu.append((msg.stamp, msg.angular_velocity_radps,
                              msg.linear_acceleration_mps2))
            while self._imu and self._imu[0][0] < msg.stamp - self.params.imu_buffer_s:
                self._imu.popleft()
            if self.params.predict_rate_hz <= 0:
                return None
            state = self._predictor.add(msg.stamp, msg.angular_velocity_radps,
                                        msg.linear_acceleration_mps2)
            src = self._predicted_from
            if src is None or msg.stamp < self._next_prediction_s or \
                    msg.stamp <= self.last_published_s:
                return None
            if src.health.value == "lost":
                # Lost: say so at the same rate (the scan's own pose is older than the last
                # prediction, and would reach consumers as a stamp going backwards).
                est = Estimate(stamp_s=msg.stamp, position=src.position,
                               orientation=src.orientation, velocity=np.zeros(3),
                               health=src.health, reason=src.reason)
            elif state is None:
                return None  # beyond the horizon: nothing fresh to say
            else:
                est = Estimate(stamp_s=msg.stamp, position=state.position.copy(),
                               orientation=state.rotation.as_quat(),
                               velocity=state.velocity.copy(), health=src.health,
                               reason=src.reason)
            # A tenth of a period early still counts: IMU stamps jitter around their grid.
            self._next_prediction_s = msg.stamp + 0.9 / self.params.predict_rate_hz
            self.last_published_s = msg.stamp
            self.stats.predicted += 1
        return self.pose_of(est)

    def publishable(self, pose: Pose) -> bool:
        """Whether a scan's pose is newer than every pose handed out (then it counts as
        handed out); an older one would reach consumers as a stamp going backwards."""
        with self._lock:
            if pose.stamp <= self.last_published_s:
                self.stats.superseded += 1
                return False
            self.last_published_s = pose.stamp
            return True

    def _predict_from(self, est: Estimate) -> None:
        """Restart the prediction at a scan's estimate, replaying the IMU samples buffered
        after its stamp (they arrived while the scan was being registered)."""
        if self.params.predict_rate_hz <= 0 or self.slam is None:
            return
        lost = est.health.value == "lost"
        state = None if lost else self.slam.imu_state()
        with self._lock:
            self._predictor.reset(state)
            self._predicted_from = est if (state is not None or lost) else None
            if state is None:
                return
            for t, w, a in self._imu:
                if t > est.stamp_s:
                    self._predictor.add(t, w, a)

    def on_reference(self, msg: Pose) -> None:
        """Keep a truth / mocap pose: the seed, then the evaluation reference (bus thread)."""
        if not msg.tracking_valid or msg.frame != "world":
            return
        with self._lock:
            if self._ref and msg.stamp <= self._ref[-1].stamp:
                return
            self._ref.append(msg)

    # ------------------------------------------------------------------ processing

    def _bad(self, key: str, text: str) -> None:
        self.stats.bad[key] += 1
        now = time.monotonic()
        if now - self._bad_logged >= 5.0:
            self._bad_logged = now
            log.warning("%s (bad input so far: %s)", text, dict(self.stats.bad))

    def _reference_at(self, stamp_s: float, max_gap_s: float) -> Pose | None:
        """The reference pose at ``stamp_s``, interpolated in position; ``None`` when there
        is none within ``max_gap_s``."""
        with self._lock:
            refs = list(self._ref)
        if not refs:
            return None
        stamps = np.array([r.stamp for r in refs])
        i = int(np.searchsorted(stamps, stamp_s))
        if 0 < i < len(refs) and stamps[i] - stamps[i - 1] <= 2 * max_gap_s:
            a, b = refs[i - 1], refs[i]
            w = (stamp_s - a.stamp) / (b.stamp - a.stamp)
            pos = (1 - w) * np.asarray(a.position) + w * np.asarray(b.position)
            near = a if w < 0.5 else b
            return near.model_copy(update={"stamp": stamp_s, "position": tuple(pos)})
        j = min(max(i, 0), len(refs) - 1)
        if i > 0 and abs(stamps[i - 1] - stamp_s) < abs(stamps[j] - stamp_s):
            j = i - 1
        return refs[j] if abs(stamps[j] - stamp_s) <= max_gap_s else None

    def _take_imu(self, stamp_s: float) -> ImuBatch:
        with self._lock:
            rows = [r for r in self._imu if self._taken_imu_s < r[0] <= stamp_s]
            while self._imu and self._imu[0][0] <= stamp_s:
                self._imu.popleft()
        if rows:
            self._taken_imu_s = rows[-1][0]
        if not rows:
            return ImuBatch.empty()
        return ImuBatch(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                        np.array([r[2] for r in rows]))

    def _start(self, scan: Scan) -> bool:
        if self.params.seed_from == "none":
            seed: Pose | None = Pose(stamp=scan.stamp, position=(0.0, 0.0, 0.0),
                                     orientation=(0.0, 0.0, 0.0, 1.0), source="estimate")
        else:
            seed = self._reference_at(scan.stamp, self.params.seed_max_age_s)
        if seed is None:
            if not self._waiting_logged:
                log.info("waiting for a pose/%s pose near the scan stamps to start from",
                         self.params.seed_from)
                self._waiting_logged = True
            self.stats.bad["no_seed"] += 1
            return False
        self.slam = Slam(self.params.core, initial_position=seed.position,
                         initial_orientation=seed.orientation,
                         initial_velocity=seed.velocity_mps)
        log.info("estimator started at t=%.3f s from pose/%s (%.2f, %.2f, %.2f)", scan.stamp,
                 self.params.seed_from, *seed.position)
        # IMU samples before the first sweep are no motion of it.
        self._take_imu(scan.stamp - self.slam.params.max_point_time_s)
        return True

    def process(self, scan: Scan) -> tuple[Pose, Scan | None] | None:
        """One scan through the estimator: the pose (and de-skewed scan) to publish, or
        ``None`` when the scan was rejected (counted) or the estimator is not seeded yet."""
        if self.slam is None and not self._start(scan):
            return None
        assert self.slam is not None
        batch = self._take_imu(scan.stamp)
        t0 = time.perf_counter()
        try:
            est = self.slam.step(scan.points, scan.times_s, scan.stamp, batch)
        except SensorError as exc:
            self._bad("scan", f"scan {scan.seq} at t={scan.stamp:.3f} s rejected: {exc}")
            return None
        self.stats.step_ms.append(1e3 * (time.perf_counter() - t0))
        self.stats.scans += 1
        self.stats.health[est.health.value] += 1
        ref = self._reference_at(scan.stamp, 0.05)
        error = None
        if ref is not None:
            error = float(np.linalg.norm(est.position - np.asarray(ref.position)))
            self.stats.error_m.append(error)
        pose = self.pose_of(est, error)
        self._predict_from(est)
        deskewed = None
        if self.params.publish_deskewed and est.health.value != "lost":
            deskewed = self.deskewed_scan(scan, est)
        return pose, deskewed

    @staticmethod
    def pose_of(est: Estimate, error_m: float | None = None) -> Pose:
        """The ``pose/estimate`` message of an estimate."""
        lost = est.health.value == "lost"
        return Pose(stamp=est.stamp_s, position=tuple(est.position),
                    orientation=tuple(est.orientation), velocity_mps=tuple(est.velocity),
                    source="estimate", tracking_valid=not lost, health=est.health.value,
                    health_reason=est.reason, error_m=error_m)

    def deskewed_scan(self, scan: Scan, est: Estimate) -> Scan:
        """``scan`` with every point in the sensor frame at its stamp, posed by ``est``.

        No-return points keep their range, so de-skewing never brings one inside the sensor's
        range (it would mark a cell occupied where nothing was hit).
        """
        assert self.slam is not None
        raw = np.asarray(scan.points, dtype=np.float64)
        pts = self.slam.deskew_last(raw, scan.times_s)
        norm = np.linalg.norm(raw, axis=1)
        far = norm >= scan.max_range_m
        if far.any():
            n2 = np.maximum(np.linalg.norm(pts[far], axis=1), 1e-9)
            # 1 ppm beyond, as the world emits them: float32 rounding must not shorten one.
            pts[far] *= (norm[far] * (1.0 + 1e-6) / n2)[:, None]
        pos, q = compose(est.position, est.orientation, *self._mount)
        return Scan(stamp=scan.stamp, points=pts.astype(np.float32),
                    times_s=np.zeros(len(pts), np.float32), sensor_model=scan.sensor_model,
                    max_range_m=scan.max_range_m, rings=scan.rings, seq=scan.seq,
                    sensor_pose=Transform(position=tuple(pos), orientation=tuple(q)))


def run(ctx: ServiceContext) -> None:
    """Service body: returns when ``ctx.stop`` is set."""
    params = ctx.params
    assert isinstance(params, Params)
    node = SlamNode(params)
    inbox = _Inbox(params.queue_scans)
    bus = ctx.bus
    pose_pub = bus.publisher("pose/estimate")

    def on_imu(msg: Imu) -> None:
        predicted = node.on_imu(msg)
        if predicted is not None:
            pose_pub.put(predicted)

    bus.subscribe("imu", on_imu, Imu)
    bus.subscribe("scan", inbox.put, Scan)
    if params.seed_from == "mocap":
        bus.subscribe("pose/mocap", node.on_reference, Pose)
    elif params.seed_from == "truth":
        bus.subscribe("pose/truth", node.on_reference, Pose)
    scan_pub = bus.publisher("scan/deskewed") if params.publish_deskewed else None
    next_log = time.monotonic() + params.log_interval_s
    last_health = ""
    try:
        while not ctx.stop.is_set():
            scan = inbox.get(POLL_S)
            if scan is not None:
                try:
                    out = node.process(scan)
                except FlexhilError as exc:
                    node.stats.bad["step"] += 1
                    log.warning("scan %d at t=%.3f s failed: %s", scan.seq, scan.stamp, exc)
                    out = None
                if out is not None:
                    pose, deskewed = out
                    if node.publishable(pose):
                        pose_pub.put(pose)
                    if scan_pub is not None and deskewed is not None:
                        scan_pub.put(deskewed)
                    if pose.health != last_health:
                        log.info("health %s at t=%.2f s %s", pose.health, pose.stamp,
                                 pose.health_reason)
                        last_health = pose.health or ""
            if time.monotonic() >= next_log:
                next_log = time.monotonic() + params.log_interval_s
                log.info("slam: %s, dropped %d", json.dumps(node.stats.summary()),
                         inbox.dropped)
    finally:
        log.info("slam summary: %s", json.dumps({**node.stats.summary(),
                                                 "dropped": inbox.dropped}))
