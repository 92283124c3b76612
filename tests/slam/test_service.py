"""The slam service's node, without Zenoh: world-style sweeps and IMU in, poses out.

The sweeps come from the world's own LIDAR model (:meth:`Lidar.sweep`, each ray cast from the
pose at its firing instant) over the synthetic forest, the IMU from the known motion: the same
messages the world publishes in ``sim-slam``.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.codec import decode, encode
from common.geometry import compose
from common.messages import Imu, Pose, Scan, Transform
from services.slam.params import Params
from services.slam.service import SlamNode
from services.world.core.lidar import Lidar, make_sensor
from services.world.core.trajectory import PoseTrack
from tests.slam.synth import Motion, forest

MOUNT = (np.array([0.0, 0.0, -0.15]), np.array([0.0, 0.0, 0.0, 1.0]))
MOTION = Motion(vx=1.0, lateral_amp=0.5, lateral_w=1.0, yaw_rate0=0.3)


def _sensor_track(t0: float, t1: float) -> PoseTrack:
    ts = np.arange(t0, t1 + 1e-9, 0.004)  # the world's physics step
    pos, quat = zip(*(compose(MOTION.position(np.array([t]))[0], MOTION.orientation(t), *MOUNT)
                      for t in ts), strict=True)
    return PoseTrack(ts, np.array(pos), np.array(quat))


def _messages(scans: int) -> list[tuple[str, object]]:
    """Bus traffic in publication order: truth at 50 Hz, IMU at 100 Hz, a sweep at 10 Hz."""
    scene = forest()
    lidar = Lidar(make_sensor({"model": "vlp16"}), scene, np.random.default_rng(3))
    out: list[tuple[str, object]] = []
    imu = MOTION.imu(0.0, 0.1 * scans, rate_hz=100.0, gyro_noise=0.002, accel_noise=0.02)
    for k in range(1, 10 * scans + 1):
        t = 0.01 * k
        if k % 2 == 0:
            p = MOTION.position(np.array([t]))[0]
            out.append(("pose/truth", Pose(stamp=t, position=tuple(p),
                                           orientation=tuple(MOTION.orientation(t)),
                                           velocity_mps=tuple(MOTION.velocity(np.array([t]))[0]))))
        i = k - 1
        out.append(("imu", Imu(stamp=float(imu.stamps_s[i]),
                               angular_velocity_radps=tuple(imu.angular_velocity_radps[i]),
                               linear_acceleration_mps2=tuple(imu.linear_acceleration_mps2[i]))))
        if k % 10 == 0:
            sw = lidar.sweep(_sensor_track(t - 0.12, t), t)
            scan = Scan(stamp=t, points=sw.points, times_s=sw.times_s, rings=sw.rings,
                        sensor_model="vlp16", max_range_m=100.0, seq=k // 10,
                        sensor_pose=Transform(position=tuple(sw.position),
                                              orientation=tuple(sw.orientation)))
            out.append(("scan", decode(encode(scan), Scan)))
    return out


@pytest.fixture(scope="module")
def traffic() -> list[tuple[str, object]]:
    return _messages(20)


def _feed(node: SlamNode, traffic: list[tuple[str, object]]) -> list[tuple[Pose, Scan | None]]:
    outs = []
    for topic, msg in traffic:
        if topic == "imu":
            node.on_imu(msg)  # type: ignore[arg-type]
        elif topic == "pose/truth":
            node.on_reference(msg)  # type: ignore[arg-type]
        else:
            out = node.process(msg)  # type: ignore[arg-type]
            if out is not None:
                outs.append(out)
    return outs


def test_distorted_world_sweeps_track_within_5_cm(traffic) -> None:
    node = SlamNode(Params())
    outs = _feed(node, traffic)
    assert len(outs) == 20
    poses = [p for p, _ in outs]
    assert all(p.source == "estimate" and p.tracking_valid for p in poses)
    assert all(p.health in ("tracking", "degraded") for p in poses)
    assert sum(p.health == "tracking" for p in poses) >= 18, [p.health_reason for p in poses]
    errors = [p.error_m for p in poses]
    assert all(e is not None for e in errors)
    assert max(errors) < 0.05, errors  # type: ignore[type-var]
    v_true = MOTION.velocity(np.array([poses[-1].stamp]))[0]
    assert np.linalg.norm(np.asarray(poses[-1].velocity_mps) - v_true) < 0.2
    s = node.stats.summary()
    assert s["scans"] == 20 and s["error_samples"] == 20


def test_deskewed_scan_lies_on_the_scene(traffic) -> None:
    node = SlamNode(Params())
    outs = _feed(node, traffic)
    scene = forest()
    _pose, scan = outs[-1]
    assert scan is not None and not np.any(scan.times_s)
    scan = decode(encode(scan), Scan)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(scan.sensor_pose.orientation)
    pts = R.apply(scan.points.astype(np.float64)) + np.asarray(scan.sensor_pose.position)
    hit = np.linalg.norm(scan.points, axis=1) < 60.0
    d = scene.distance(pts[hit])
    # VLP-16 range noise is 2 cm (sigma); the pose error a few cm at most.
    assert np.median(d) < 0.03 and np.percentile(d, 90) < 0.08
    # No-return rays keep their range: nothing falls inside the sensor's reach.
    norm = np.linalg.norm(scan.points, axis=1)
    far = norm > 99.5  # the ground beyond 60 m is a return; the sky is not
    assert far.sum() > 1000 and np.all(norm[far] >= 100.0)


def test_waits_for_the_seed_and_survives_bad_input(traffic) -> None:
    node = SlamNode(Params())
    first_scan = next(m for t, m in traffic if t == "scan")
    assert node.process(first_scan) is None  # type: ignore[arg-type]
    assert node.stats.bad["no_seed"] == 1 and node.slam is None
    outs = _feed(node, traffic[:60])
    assert outs
    # A scan whose per-point times are beyond the sweep: rejected, counted, no crash.
    last = next(m for t, m in reversed(traffic[:60]) if t == "scan")
    bad = last.model_copy(update={"stamp": last.stamp + 0.1,  # type: ignore[attr-defined]
                                  "times_s": np.full(len(last.times_s), -3.0, np.float32)})
    assert node.process(bad) is None
    assert node.stats.bad["scan"] == 1
    # An IMU sample back in time: dropped, counted.
    node.on_imu(Imu(stamp=0.001, angular_velocity_radps=(0, 0, 0),
                    linear_acceleration_mps2=(0, 0, 9.8)))
    assert node.stats.bad["imu_order"] == 1
    # The node goes on with the rest of the traffic.
    more = _feed(node, traffic[60:])
    assert more and more[-1][0].tracking_valid


def test_a_lost_estimate_is_no_pose_for_navigation() -> None:
    from services.slam.core.health import Health
    from services.slam.core.pipeline import Estimate

    est = Estimate(stamp_s=1.0, position=np.zeros(3), orientation=np.array([0, 0, 0, 1.0]),
                   velocity=np.zeros(3), health=Health.LOST, reason="too few correspondences")
    pose = decode(encode(SlamNode.pose_of(est)), Pose)
    assert pose.health == "lost" and not pose.tracking_valid
    assert pose.health_reason == "too few correspondences"


def test_prediction_carries_the_estimate_between_scans_at_imu_rate(traffic) -> None:
    node = SlamNode(Params(predict_rate_hz=50.0))
    published: list[Pose] = []
    for topic, msg in traffic:
        if topic == "imu":
            p = node.on_imu(msg)  # type: ignore[arg-type]
            if p is not None:
                published.append(p)
        elif topic == "pose/truth":
            node.on_reference(msg)  # type: ignore[arg-type]
        else:
            out = node.process(msg)  # type: ignore[arg-type]
            if out is not None and node.publishable(out[0]):
                published.append(out[0])
    stamps = np.array([p.stamp for p in published])
    assert np.all(np.diff(stamps) > 0)  # one increasing stream, whichever path made a pose
    predicted = [p for p in published if p.error_m is None]  # scan poses carry their error
    # 50 Hz from a 100 Hz IMU: about five per 10 Hz scan from the second scan on; one lands
    # on the next scan's stamp, which that scan's own pose then does not repeat.
    assert node.stats.predicted == len(predicted) >= 4 * 18
    assert node.stats.superseded == 20 - (len(published) - len(predicted))
    gaps = np.diff(stamps[stamps > 0.35])
    assert gaps.max() <= 0.02 + 1e-6
    err = [float(np.linalg.norm(np.asarray(p.position) - MOTION.position(np.array([p.stamp]))[0]))
           for p in predicted]
    assert max(err) < 0.06, max(err)
    assert all(p.health in ("tracking", "degraded") and p.tracking_valid for p in predicted)


def test_prediction_stops_at_its_horizon() -> None:
    from scipy.spatial.transform import Rotation

    from services.slam.core.imu import ImuState, PosePredictor

    pred = PosePredictor(gravity_mps2=9.81, max_horizon_s=0.5)
    assert not pred.ready and pred.add(1.0, (0, 0, 0), (0, 0, 9.81)) is None
    pred.reset(ImuState(1.0, Rotation.identity(), np.zeros(3), np.array([1.0, 0, 0]),
                        np.zeros(3), np.zeros(3)))
    # Level, 1 m/s forward, pushed 2 m/s^2 forward: x = t + t^2.
    for k in range(1, 41):
        s = pred.add(1.0 + 0.01 * k, (0, 0, 0), (2.0, 0, 9.81))
    assert s is not None and s.position == pytest.approx([0.4 + 0.16, 0, 0], abs=1e-3)
    assert pred.add(1.0 + 0.6, (0, 0, 0), (2.0, 0, 9.81)) is None and not pred.ready
