"""The ``world`` service: the simulated half of the HIL architecture.

Two modes, chosen from the profile (``params.mode: auto``):

* **sim** (profiles whose clock is ``sim``): the world owns the clock.  It steps the simulated
  vehicle (:class:`services.vehicle.api.SimVehicle`, with its MAVLink autopilot), resolves
  its contacts with the scene, and publishes ``clock``, ``pose/truth``, ``imu`` and ``scan`` at
  their rates in sim time, ``speed`` times faster than real time (0: as fast as possible).
* **twin** (HIL profiles): a kinematic twin follows ``pose/mocap``; the LIDAR scans the virtual
  scene along the twin's recent poses at the sensor rate, and a contact between the twin's body
  and a virtual obstacle publishes ``event/collision`` at once, from the pose callback.

Scans are sweeps of a spinning sensor in both modes: each ray is cast from the sensor pose at
its firing instant (the poses of the last sweep, kept in a
:class:`~services.world.core.trajectory.PoseHistory`), each point is in the sensor frame of that
instant with its time offset, and the message carries the pose at the stamp (the sweep's end)
and the sweep's mean motion; see :class:`common.messages.Scan`.

With ``lidar.output: packets`` the LIDAR stands in for a real VLP-16 instead of publishing
``scan``: it fires as the manual describes and its sweeps leave as UDP data packets for the
``lidar`` driver (:mod:`services.world.packets`).

pybullet (``p.DIRECT``, headless; :mod:`services.world.bullet`) holds the scene's collision
primitives (cylinders, spheres, boxes, meshes; the ground is left to the vehicle model) and the
vehicle's body cylinder; Embree casts the rays (:mod:`services.world.core.lidar`).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import FlexhilError, SensorError
from common.geometry import compose, quat_from_euler
from common.messages import Clock, Event, Imu, Message, Pose, Scan, Transform
from services.scene import Scene, load_scene
from services.world.bullet import BulletScene
from services.world.core.contact import CollisionTracker, Contact
from services.world.core.imu import ImuModel, ImuSpec
from services.world.core.lidar import Lidar, RayCaster, make_sensor, vlp16_manual_model
from services.world.core.trajectory import PoseHistory, PoseTrack
from services.world.packets import PacketSink
from services.world.params import Params

log = logging.getLogger(__name__)

Publish = Callable[[str, Message], None]


# --------------------------------------------------------------------------- sensors


def mount_of(params: Params) -> tuple[np.ndarray, np.ndarray]:
    """LIDAR mount (position (3,), orientation (4,) xyzw) in the body frame."""
    r, pt, y = np.radians(params.lidar.mount_rpy_deg)
    return np.asarray(params.lidar.mount_position_m, dtype=np.float64), quat_from_euler(r, pt, y)


class ScanWorker:
    """Casts scans on a worker thread so physics goes on while Embree traces.

    One scan at a time, in submission order: the noise stream (and so the scans) depend only on
    the seed and the poses, never on timing.  ``submit`` blocks while the previous scan is still
    being cast, which keeps the simulation at most one scan ahead of its sensor.  Each sweep is
    cast from the sensor's poses over its period (:meth:`Lidar.sweep`: motion distortion, per-
    point times); the message carries the pose at the stamp and the mean sweep motion.
    """

    def __init__(self, lidar: Lidar, publish: Publish, max_range_m: float, name: str,
                 sink: PacketSink | None = None) -> None:
        self.lidar = lidar
        self.publish = publish
        #: With a sink (``lidar.output: packets``) sweeps go out as VLP-16 packets, not `scan`.
        self.sink = sink
        self.max_range_m = max_range_m
        self.name = name
        self.seq = 0
        self.cast_s = 0.0
        self.errors = 0
        self._q: queue.Queue[tuple[float, PoseTrack] | None] = queue.Queue(1)
        self._thread = threading.Thread(target=self._loop, name="scan", daemon=True)
        self._thread.start()

    def submit(self, stamp: float, track: PoseTrack, stop: threading.Event) -> None:
        """Queue the sweep ending at ``stamp`` over the sensor poses ``track``."""
        while not stop.is_set():
            try:
                self._q.put((stamp, track), timeout=0.2)
                return
            except queue.Full:
                continue

    def _loop(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                stamp, track = item
                t0 = time.perf_counter()
                try:
                    sw = self.lidar.sweep(track, stamp)
                except SensorError as exc:
                    self.errors += 1
                    log.warning("scan at t=%.3f skipped: %s", stamp, exc)
                    continue
                self.cast_s += time.perf_counter() - t0
                if self.sink is not None:
                    self.sink.submit(sw, stamp)
                    self.seq += 1
                    continue
                msg = Scan(stamp=stamp, points=sw.points, times_s=sw.times_s, rings=sw.rings,
                           sensor_model=self.name, max_range_m=self.max_range_m, seq=self.seq,
                           sensor_pose=Transform(position=tuple(sw.position),
                                                 orientation=tuple(sw.orientation)),
                           sensor_velocity_mps=tuple(sw.velocity_mps),
                           sensor_angular_velocity_radps=tuple(sw.angular_velocity_radps),
                           sensor_track=track.rows())
                self.seq += 1
                try:
                    self.publish("scan", msg)
                except Exception:
                    self.errors += 1
                    log.exception("publishing scan %d failed", msg.seq)
            finally:
                self._q.task_done()

    def drain(self, timeout_s: float = 5.0) -> None:
        """Wait (bounded) until the queued scan is published."""
        deadline = time.monotonic() + timeout_s
        while self._q.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.002)

    def close(self, timeout_s: float = 5.0) -> None:
        try:
            self._q.put(None, timeout=timeout_s)
        except queue.Full:
            log.warning("scan worker busy at shutdown")
        self._thread.join(timeout_s)
        if self.sink is not None:
            log.info("VLP-16 packets: %d sent (%d sweeps) to %s:%d, %d errors",
                     self.sink.sent, self.sink.sweeps, *self.sink.dest, self.sink.errors)
            self.sink.close()


def make_scan_worker(params: Params, lidar: Lidar, publish: Publish,
                     speed: float | None = None) -> ScanWorker:
    """The scan worker of ``lidar``: publishing `scan`, or sending VLP-16 packets when
    ``params.lidar.output`` is ``packets`` (paced at ``speed``, default ``params.speed``)."""
    sink = None
    if params.lidar.output == "packets":
        sink = PacketSink(lidar.model, params.lidar.packets_host, params.lidar.packets_port,
                          params.speed if speed is None else speed)
        log.info("LIDAR output: VLP-16 packets to udp %s:%d instead of `scan`",
                 params.lidar.packets_host, params.lidar.packets_port)
    return ScanWorker(lidar, publish, lidar.model.max_range_m, lidar.model.name, sink)


def make_lidar(params: Params, scene: Scene) -> tuple[Lidar, RayCaster]:
    """The LIDAR of ``params`` over ``scene`` (noise seeded with ``params.seed``)."""
    model = make_sensor(params.lidar)
    if params.lidar.output == "packets":
        model = vlp16_manual_model(model)
    caster = RayCaster(scene, threads=params.lidar.threads)
    return Lidar(model, caster, np.random.default_rng([params.seed, 1])), caster


def collision_event(c: Contact, stamp: float, source: str) -> Event:
    """The ``event/collision`` message of a contact."""
    return Event(
        stamp=stamp, kind="collision",
        detail=f"{source} vehicle hit {c.obstacle} ({c.kind}), {c.depth_m * 100:.1f} cm deep",
        data={
            "obstacle": c.obstacle, "obstacle_kind": c.kind, "depth_m": float(c.depth_m),
            "x": float(c.point[0]), "y": float(c.point[1]), "z": float(c.point[2]),
            "normal_x": float(c.normal[0]), "normal_y": float(c.normal[1]),
            "normal_z": float(c.normal[2]), "source": source,
        },
    )


def start_pose(params: Params, scene: Scene) -> tuple[np.ndarray, float]:
    """Vehicle start position (m) and yaw (rad): the params' override or the scene's."""
    pos = np.asarray(params.start_position_m if params.start_position_m is not None
                     else scene.start, dtype=np.float64)
    yaw = math.radians(params.start_yaw_deg) if params.start_yaw_deg is not None \
        else scene.start_yaw_rad
    return pos, yaw


# --------------------------------------------------------------------------- sim mode


@dataclass
class SimStats:
    """What a sim run did (for logs, tests and the benchmark)."""

    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    steps: int = 0
    scans: int = 0
    collisions: int = 0

    @property
    def rtf(self) -> float:
        """Real-time factor achieved (sim seconds per wall second)."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else 0.0


class SimLoop:
    """The sim-mode world: vehicle, contacts, clock, truth, IMU and LIDAR, in sim time.

    Bus-free: everything leaves through ``publish(topic, message)``, so the benchmark runs the
    same loop without Zenoh.

    Parameters
    ----------
    params : world parameters.
    scene : the scene.
    publish : called for every outgoing message.
    vehicle : the simulated vehicle (``SimVehicle``-like: ``step``, ``state``, ``on_collision``,
        ``close``); default: a new :class:`~services.vehicle.api.SimVehicle`.
    signing_key : MAVLink 2 signing key of that new vehicle (None: unsigned).
    speed : the real-time factor :meth:`run` will pace at (default ``params.speed``): what the
        LIDAR's packet output (``lidar.output: packets``) paces its sends by.
    """

    def __init__(self, params: Params, scene: Scene, publish: Publish,
                 vehicle: Any | None = None, signing_key: bytes | None = None,
                 speed: float | None = None) -> None:
        self.params = params
        self.scene = scene
        self.publish = publish
        self.stats = SimStats()
        self.dt_s = 1.0 / params.vehicle.dynamics.physics_rate_hz
        pos, yaw = start_pose(params, scene)
        self._closers: list[Callable[[], None]] = []
        try:
            self.bullet = BulletScene(scene, body_radius_m=params.twin.body_radius_m,
                                      body_height_m=params.twin.body_height_m,
                                      body_offset_z_m=params.twin.body_offset_z_m)
            self._closers.append(self.bullet.close)
            if vehicle is None:
                from services.vehicle.api import SimVehicle

                vehicle = SimVehicle(
                    params.vehicle, start_position=pos, start_yaw_rad=yaw,
                    ground_height_fn=scene.ground.height_at, signing_key=signing_key,
                )
            self.vehicle = vehicle
            self._closers.append(vehicle.close)
            self.worker: ScanWorker | None = None
            if params.lidar.enabled:
                lidar, caster = make_lidar(params, scene)
                self._closers.append(caster.close)
                self.worker = make_scan_worker(params, lidar, publish, speed)
                self._closers.insert(0, self.worker.close)
                self.scan_rate_hz = lidar.model.rate_hz
                # Two sweeps of sensor poses: the sweep being cast and some margin.
                self.history = PoseHistory(2.0 * lidar.model.period_s + 0.1)
            self.imu = ImuModel(ImuSpec(
                gyro_noise_density=params.imu.gyro_noise_density,
                gyro_bias_random_walk=params.imu.gyro_bias_random_walk,
                accel_noise_density=params.imu.accel_noise_density,
                accel_bias_random_walk=params.imu.accel_bias_random_walk,
                gyro_bias_initial_radps=params.imu.gyro_bias_initial_radps,
                accel_bias_initial_mps2=params.imu.accel_bias_initial_mps2,
            ), np.random.default_rng([params.seed, 2]))
        except BaseException:
            self.close()
            raise
        self.mount = mount_of(params)
        self.tracker = CollisionTracker(params.twin.collision_repeat_s)
        self.step_index = 0
        s0 = self.vehicle.state
        self._start_state = (np.array(s0.position, dtype=np.float64),
                             np.array(s0.orientation_xyzw, dtype=np.float64))

    def _due(self, rate_hz: float) -> bool:
        """True on the steps where a ``rate_hz`` stream is due (a fixed grid in sim time)."""
        k = self.step_index
        per = rate_hz * self.dt_s
        return math.floor(k * per + 1e-9) != math.floor((k - 1) * per + 1e-9) or k == 0

    def step(self, stop: threading.Event) -> None:
        """Advance one physics step and publish whatever is due at the new time."""
        self.step_index += 1
        t = self.step_index * self.dt_s
        v = self.vehicle
        v.step(self.dt_s, t)
        s = v.state
        if self.params.collisions:
            contacts = self.bullet.contacts_near(s.position, s.orientation_xyzw)
            for c in contacts:
                v.on_collision(c.normal, c.depth_m)
            for c in self.tracker.update(contacts, t):
                self.stats.collisions += 1
                log.warning("collision: %s at t=%.2f", c.obstacle, t)
                self.publish("event/collision", collision_event(c, t, "sim"))
            if contacts:
                s = v.state
        p_cfg = self.params
        if self._due(p_cfg.clock_rate_hz):
            self.publish("clock", Clock(stamp=t, wall_time=time.time(), speed=p_cfg.speed))
        if self._due(p_cfg.pose_rate_hz):
            self.publish("pose/truth", Pose(
                stamp=t, position=tuple(s.position), orientation=tuple(s.orientation_xyzw),
                velocity_mps=tuple(s.velocity_mps),
                angular_velocity_radps=tuple(s.angular_velocity_radps), source="truth",
            ))
        if p_cfg.imu.enabled and self._due(p_cfg.imu.rate_hz):
            gyro, accel = self.imu.sample(s.angular_velocity_radps, s.specific_force_mps2,
                                          1.0 / p_cfg.imu.rate_hz)
            self.publish("imu", Imu(stamp=t, angular_velocity_radps=tuple(gyro),
                                    linear_acceleration_mps2=tuple(accel)))
        if self.worker is not None:
            pos, q = compose(s.position, s.orientation_xyzw, *self.mount)
            if self.step_index == 1:
                # The sensor sat at the start pose before the first step.
                p0, q0 = compose(*self._start_state, *self.mount)
                self.history.append(0.0, p0, q0)
            self.history.append(t, pos, q)
            if self._due(self.scan_rate_hz):
                period = self.worker.lidar.model.period_s
                self.worker.submit(t, self.history.track(t - period, t), stop)
                self.stats.scans += 1
        self.stats.steps += 1
        self.stats.sim_time_s = t

    def run(self, stop: threading.Event, speed: float | None = None,
            max_sim_time_s: float | None = None) -> SimStats:
        """Step until ``stop`` (or ``max_sim_time_s``), paced at ``speed`` x real time."""
        speed = self.params.speed if speed is None else speed
        wall0 = time.monotonic()
        t0 = self.stats.sim_time_s
        last_log = wall0
        while not stop.is_set():
            if max_sim_time_s is not None and self.stats.sim_time_s >= max_sim_time_s - 1e-9:
                break
            self.step(stop)
            now = time.monotonic()
            if speed > 0:
                ahead = (self.stats.sim_time_s - t0) / speed - (now - wall0)
                if ahead > 0.002:
                    stop.wait(min(ahead, 0.5))
            if now - last_log > 10.0:
                last_log = now
                log.info("sim t=%.1f s, rtf %.2f, scans %d, collisions %d",
                         self.stats.sim_time_s, (self.stats.sim_time_s - t0) / (now - wall0),
                         self.stats.scans, self.stats.collisions)
        if self.worker is not None:
            self.worker.drain()
        self.stats.wall_time_s += time.monotonic() - wall0
        return self.stats

    def close(self) -> None:
        """Release the vehicle (its MAVLink sockets), the scan worker, the physics client."""
        for fn in self._closers:
            try:
                fn()
            except Exception:
                log.exception("closing %s failed", fn)
        self._closers.clear()


# --------------------------------------------------------------------------- twin mode


class Twin:
    """The twin-mode world: follow poses, report contacts at once, scan at the sensor rate.

    Parameters
    ----------
    params, scene : as for :class:`SimLoop`.
    publish : called for every outgoing message (from the pose thread for collisions, from the
        scan worker for scans).
    """

    def __init__(self, params: Params, scene: Scene, publish: Publish) -> None:
        self.params = params
        self.scene = scene
        self.publish = publish
        self._lock = threading.Lock()
        self._pose: Pose | None = None
        self._pose_wall = 0.0
        self._closed = False
        self.poses = 0
        self.rejected = 0
        self.collisions = 0
        self.bullet = BulletScene(scene, body_radius_m=params.twin.body_radius_m,
                                  body_height_m=params.twin.body_height_m,
                                  body_offset_z_m=params.twin.body_offset_z_m)
        self.tracker = CollisionTracker(params.twin.collision_repeat_s)
        self.mount = mount_of(params)
        self.worker: ScanWorker | None = None
        self.caster: RayCaster | None = None
        self.scan_rate_hz = 10.0
        if params.lidar.enabled:
            try:
                lidar, self.caster = make_lidar(params, scene)
            except BaseException:
                self.bullet.close()
                raise
            self.worker = make_scan_worker(params, lidar, publish, speed=1.0)
            self.scan_rate_hz = lidar.model.rate_hz
        # Sensor poses of the last sweeps, from the poses received (the twin's trajectory).
        self.history = PoseHistory(2.0 / self.scan_rate_hz + 0.1)

    def on_pose(self, msg: Pose) -> None:
        """A pose of the real vehicle: move the twin, report a contact at once."""
        if not msg.tracking_valid and not self.params.twin.scan_on_invalid_tracking:
            self.rejected += 1
            return
        with self._lock:
            if self._closed:
                return
            if self._pose is not None and msg.stamp < self._pose.stamp:
                self.rejected += 1
                return
            self._pose = msg
            self._pose_wall = time.monotonic()
            self.poses += 1
            self.history.append(msg.stamp, *compose(msg.position, msg.orientation, *self.mount))
            if not self.params.collisions:
                return
            contacts = self.bullet.contacts_near(msg.position, msg.orientation)
            due = self.tracker.update(contacts, msg.stamp)
        for c in due:
            self.collisions += 1
            log.warning("twin collision: %s, depth %.3f m", c.obstacle, c.depth_m)
            self.publish("event/collision", collision_event(c, msg.stamp, "twin"))

    def scan_once(self, stop: threading.Event) -> bool:
        """Scan at the latest fresh pose; ``False`` when there is none."""
        with self._lock:
            age = time.monotonic() - self._pose_wall
        if age > self.params.twin.pose_timeout_s:
            return False
        return self.scan_latest(stop)

    def scan_latest(self, stop: threading.Event) -> bool:
        """Queue the sweep ending at the latest pose's stamp, however old it is.

        What a scan is cast from depends only on the poses received so far, never on the wall
        clock: the sweep ends at the latest pose's stamp and covers the poses of the history
        over one period before it.  :mod:`services.world.resim` calls this offline with the
        recorded poses to reproduce the live scans.  ``False`` when there is no pose yet.
        """
        latest = self.latest_track()
        if latest is None or self.worker is None:
            return False
        # Where the pose stream is sparser than the sweep, the twin holds its last pose.
        self.worker.submit(*latest, stop)
        return True

    def latest_track(self) -> tuple[float, PoseTrack] | None:
        """The next sweep's input: its end (the latest pose's stamp, s) and the sensor poses
        over one period before it; ``None`` before the first pose."""
        period = 1.0 / self.scan_rate_hz
        # Pose and track under one lock: a pose arriving in between would otherwise put a
        # sample after the stamp into the track.
        with self._lock:
            pose = self._pose
            if pose is None:
                return None
            return pose.stamp, self.history.track(pose.stamp - period, pose.stamp)

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
        if self.caster is not None:
            self.caster.close()
        with self._lock:
            self._closed = True
            self.bullet.close()


# --------------------------------------------------------------------------- service body


def world_mode(params: Any, profile: Any) -> str:
    """``sim`` or ``twin``: the profile's sim clock (or truth pose source) means sim."""
    mode = getattr(params, "mode", "auto")
    if mode in ("sim", "twin"):
        return mode
    if getattr(profile, "clock", "wall") == "sim" or getattr(profile, "pose_source", "") == "truth":
        return "sim"
    return "twin"


def run(ctx: Any) -> None:
    """Service body (see the module doc); returns when ``ctx.stop`` is set."""
    params: Params = ctx.params
    speed = ctx.overrides.get("speed", params.speed) if getattr(ctx, "overrides", None) \
        else params.speed
    scene = load_scene(params.scene, params.scene_seed)
    mode = world_mode(params, ctx.profile)
    log.info("world: mode %s, scene %s", mode, scene.summary())

    def publish(topic: str, msg: Message) -> None:
        ctx.bus.publish(topic, msg)

    if mode == "sim" and getattr(ctx.profile, "clock", "sim") == "wall":
        # Standing in for real hardware (the autonomous profile): the simulation paces at real
        # time and its stamps move onto the wall clock every other service uses, so its truth
        # can judge their estimate; its sensors and autopilot speak UDP and MAVLink, whose
        # drivers stamp on arrival as they would a real VLP-16 and flight controller.
        if float(speed) != 1.0:
            log.warning("world: sim on a wall-clock profile paces at real time, not x%s", speed)
        speed = 1.0
        epoch_s = time.time()
        log.info("world: simulation on the wall clock, t=0 at %.3f", epoch_s)

        def publish(topic: str, msg: Message) -> None:
            ctx.bus.publish(topic, msg.model_copy(update={"stamp": msg.stamp + epoch_s}))

    if mode == "sim":
        from services.protocols.mavlink_signing import profile_key

        loop = SimLoop(params, scene, publish, signing_key=profile_key(ctx.profile),
                       speed=float(speed))
        try:
            stats = loop.run(ctx.stop, speed=float(speed), max_sim_time_s=params.max_sim_time_s)
            log.info("sim done: %.1f s sim in %.1f s wall (rtf %.2f), %d scans, %d collisions",
                     stats.sim_time_s, stats.wall_time_s, stats.rtf, stats.scans,
                     stats.collisions)
        finally:
            loop.close()
        return

    twin = Twin(params, scene, publish)
    try:
        ctx.bus.subscribe(params.twin.pose_topic, twin.on_pose, Pose)
        period = 1.0 / twin.scan_rate_hz
        next_t = time.monotonic()
        waiting_logged = False
        while not ctx.stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:
                next_t = time.monotonic()
            elif delay > 0 and ctx.stop.wait(delay):
                break
            try:
                scanned = twin.scan_once(ctx.stop)
            except FlexhilError as exc:
                log.warning("twin scan failed: %s", exc)
                continue
            if not scanned and not waiting_logged:
                log.info("twin: waiting for poses on %s", params.twin.pose_topic)
            waiting_logged = waiting_logged or not scanned
        log.info("twin done: %d poses (%d rejected), %d collision events",
                 twin.poses, twin.rejected, twin.collisions)
    finally:
        twin.close()
