"""The ``labsim`` service: a drone in an empty mocap room, and the Motive that watches it.

The drone is the shared :class:`~services.vehicle.api.SimVehicle` (quadrotor dynamics and
a PX4-like autopilot behind a MAVLink UDP endpoint laid out like PX4 SITL), stepped on the wall
clock, so the onboard service talks to it exactly as to the real flight controller and forwards
the mocap pose to it as VISION_POSITION_ESTIMATE.  A :class:`NatNetServer` driven by a
:class:`MotiveStreamer` streams the drone's pose (and any static bodies) like Motive does, with
its latency, jitter, noise and dropouts.  Optionally the true pose goes out on ``pose/truth``.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from common.clock import RateLoop, WallClock
from common.errors import FlexhilError
from common.geometry import quat_from_yaw
from common.messages import Pose
from common.runtime import ServiceContext
from services.labsim.core.motive import BodySpec, CaptureConfig, MotiveEmulator
from services.labsim.core.room import wall_contact
from services.labsim.natnet_server import MotiveStreamer, NatNetServer
from services.labsim.params import Params
from services.protocols import natnet
from services.protocols.natnet import Quat, Vec3

log = logging.getLogger(__name__)

#: Largest physics step taken after a stall (s): a longer stall slows the lab, it never jumps.
MAX_STEP_S = 0.05


def build_emulator(params: Params, seed: int = 0) -> MotiveEmulator:
    """The capture model of the profile's Motive stand-in."""
    cfg = CaptureConfig(
        rate_hz=params.rate_hz,
        latency_s=params.latency_s,
        jitter_s=params.jitter_s,
        position_noise_m=params.position_noise_m,
        angle_noise_rad=params.angle_noise_rad,
        dropout_prob=params.dropout_prob,
        packet_loss_prob=params.packet_loss_prob,
        outages_s=tuple(tuple(o) for o in params.outages_s),  # type: ignore[misc]
        up_axis=params.up_axis,
        stream_markers=params.stream_markers,
        clock_frequency_hz=params.clock_frequency_hz,
        seed=params.seed if params.seed is not None else seed,
        version=natnet.Version.parse(params.natnet_version),
    )
    bodies = [BodySpec(params.body_name, params.body_id)]
    bodies += [BodySpec(b.name, b.id) for b in params.static_bodies]
    return MotiveEmulator(cfg, bodies)


def build_server(params: Params, emulator: MotiveEmulator) -> NatNetServer:
    """The Motive-like NatNet server of the profile (not started)."""
    return NatNetServer(
        bind_address=params.bind_address,
        command_port=params.command_port,
        data_port=params.data_port,
        multicast=params.multicast,
        multicast_address=params.multicast_address,
        multicast_interface=params.multicast_interface,
        version=natnet.Version.parse(params.natnet_version),
        model_definitions=emulator.model_definitions(),
        clock_frequency_hz=params.clock_frequency_hz,
        client_timeout_s=params.client_timeout_s,
    )


class Lab:
    """The drone and the static bodies; :meth:`poses` is the streamer's thread-safe source.

    ``signing_key``: the drone's autopilot signs MAVLink and ignores unsigned commands.
    """

    def __init__(self, params: Params, signing_key: bytes | None = None) -> None:
        self.params = params
        self._lock = threading.Lock()
        self.vehicle = None
        p0 = tuple(float(x) for x in params.start_position_m)
        q0 = quat_from_yaw(params.start_yaw_rad)
        self._drone: tuple[Vec3, Quat] = (p0, q0)  # type: ignore[assignment]
        self._static = {
            b.id: ((float(b.position_m[0]), float(b.position_m[1]), float(b.position_m[2])),
                   quat_from_yaw(b.yaw_rad))
            for b in params.static_bodies
        }
        self.wall_contacts = 0
        if params.vehicle_enabled:
            from services.vehicle.api import SimVehicle

            self.vehicle = SimVehicle(params.vehicle, np.array(p0), params.start_yaw_rad,
                                      mavlink=True, signing_key=signing_key)
            self._update_from_vehicle()

    def _update_from_vehicle(self) -> None:
        st = self.vehicle.state  # type: ignore[union-attr]
        p = tuple(float(x) for x in st.position)
        q = tuple(float(x) for x in st.orientation_xyzw)
        with self._lock:
            self._drone = (p, q)  # type: ignore[assignment]

    def step(self, dt_s: float, t_s: float) -> None:
        """Advance the drone by ``dt_s`` (s) to session time ``t_s``."""
        if self.vehicle is None:
            return
        self.vehicle.step(dt_s, t_s)
        self._update_from_vehicle()
        contact = wall_contact(self._drone[0], self.params.room_size_m)
        if contact is not None:
            self.wall_contacts += 1
            self.vehicle.on_collision(contact[0], contact[1])

    def poses(self, _t: float) -> dict[int, tuple[Vec3, Quat]]:
        with self._lock:
            out = {self.params.body_id: self._drone}
        out.update(self._static)
        return out

    def truth(self, stamp: float) -> Pose:
        with self._lock:
            p, q = self._drone
        vel = None
        if self.vehicle is not None:
            vel = tuple(float(x) for x in self.vehicle.state.velocity_mps)
        return Pose(stamp=stamp, position=p, orientation=q, velocity_mps=vel, frame="world",
                    source="truth")

    def close(self) -> None:
        if self.vehicle is not None:
            try:
                self.vehicle.close()
            except Exception:
                log.exception("closing the vehicle failed")
            self.vehicle = None


def run(ctx: ServiceContext) -> None:
    """Service body: step the drone in real time and stream it until ``ctx.stop``."""
    params: Params = ctx.params  # type: ignore[assignment]
    clock = ctx.clock if ctx.profile.clock == "wall" else WallClock()
    if ctx.profile.clock != "wall":
        log.warning("labsim stands in for real hardware: it runs on the wall clock")
    key = None
    if params.vehicle_enabled:
        from services.protocols.mavlink_signing import profile_key

        key = profile_key(ctx.profile)
    lab = Lab(params, signing_key=key)
    emulator = build_emulator(params, seed=ctx.profile.seed)
    server = build_server(params, emulator)
    streamer = MotiveStreamer(server, emulator, lab.poses)
    truth_pub = ctx.bus.publisher("pose/truth") if params.publish_truth else None
    try:
        server.start()
        streamer.start()
        log.info("labsim: drone %r (id %d) at %s, room %s m, %s Hz NatNet %s on %s:%d",
                 params.body_name, params.body_id, params.start_position_m, params.room_size_m,
                 params.rate_hz, params.natnet_version, params.bind_address, server.command_port)
        loop = RateLoop(clock, params.step_rate_hz)
        truth_period = 1.0 / params.truth_rate_hz
        next_truth = 0.0
        next_report = time.monotonic() + 10.0
        last = time.monotonic()
        while loop.wait(ctx.stop):
            now = time.monotonic()
            dt = min(now - last, MAX_STEP_S)
            last = now
            t = clock.now()
            try:
                lab.step(dt, t)
            except FlexhilError as exc:
                log.error("vehicle step failed: %s", exc)
            if truth_pub is not None and t >= next_truth:
                next_truth = t + truth_period
                truth_pub.put(lab.truth(t))
            if now >= next_report:
                next_report = now + 10.0
                log.info("labsim: %d captures, %d frames sent, %d lost, %d clients, "
                         "%d bad requests, %d wall contacts", streamer.captures,
                         server.stats.frames_sent, server.stats.frames_lost,
                         len(server.clients), server.stats.bad_requests, lab.wall_contacts)
    finally:
        # Stream first, vehicle second: nobody ever sees a frozen pose of a vanished drone.
        streamer.stop()
        server.stop()
        lab.close()
