"""The onboard service: Zenoh in, state machine + PID, MAVLink out.

Thin shell around :mod:`services.onboard.core.machine`: subscriptions fill a thread-safe inbox
(pose, ``path/local``, ``mission/cmd``, ``explore/status``, ``event/collision``), a fixed-rate
loop (``loop_rate_hz``, wall clock: the autopilot's offboard timeout runs on real time) takes a
snapshot, calls :func:`~services.onboard.core.machine.step` and applies its commands through the
MAVLink adapter, and ``onboard/state`` is published on every transition and at
``state_rate_hz`` otherwise.  If the loop ends in flight, for whatever reason (stop signal,
exception), the ``finally`` path commands a land.

Imports only base dependencies (zenoh, numpy, msgpack, pydantic, pymavlink): the onboard
computer does not install the ground extra.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from common.clock import OffsetEstimator
from common.errors import FlexhilError, MavlinkError
from common.geometry import yaw_of
from common.messages import Event, ExploreStatus, Imu, MissionCmd, OnboardState, Path, Pose
from common.messages import Setpoint as SetpointMsg
from services.onboard.core.machine import (
    AIRBORNE,
    LANDING_PHASES,
    AutopilotIn,
    CommandIn,
    Commands,
    Inputs,
    MachineConfig,
    MachineState,
    PathIn,
    Phase,
    PoseIn,
    step,
)
from services.onboard.params import Params

log = logging.getLogger(__name__)

GIL_SWITCH_INTERVAL_S = 0.001


def percentile(values: Any, q: float) -> float:
    arr = np.asarray(list(values), dtype=float)
    return float(np.percentile(arr, q)) if arr.size else float("nan")


@dataclass
class LoopStats:
    """Loop timing (ms) and pose-to-setpoint latency (ms), last ``maxlen`` samples."""

    periods_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    pose_to_setpoint_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    lateness_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    ticks: int = 0
    overruns: int = 0
    overrun_ticks: list[int] = field(default_factory=list)
    loop_cpu_s: float = 0.0
    tick_cpu_s: float = 0.0
    loop_wall_s: float = 0.0
    transitions: int = 0

    def summary(self, period_s: float) -> dict[str, float | int]:
        jitter = [abs(p - period_s * 1e3) for p in self.periods_ms]
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "transitions": self.transitions,
            "period_mean_ms": float(np.mean(self.periods_ms)) if self.periods_ms else math.nan,
            "jitter_p99_ms": percentile(jitter, 99),
            "jitter_max_ms": max(jitter) if jitter else math.nan,
            "lateness_p99_ms": percentile(self.lateness_ms, 99),
            "overrun_ticks": list(self.overrun_ticks),
            "loop_thread_cpu_percent": 100.0 * self.loop_cpu_s / self.loop_wall_s
            if self.loop_wall_s > 0 else math.nan,
            "tick_cpu_mean_us": 1e6 * self.tick_cpu_s / self.ticks if self.ticks else math.nan,
            "late_ticks_5ms": [i for i, v in enumerate(self.lateness_ms) if v > 5.0][:50],
            "pose_to_setpoint_p50_ms": percentile(self.pose_to_setpoint_ms, 50),
            "pose_to_setpoint_p99_ms": percentile(self.pose_to_setpoint_ms, 99),
        }


class _Inbox:
    """What arrived from Zenoh since the last tick (written by Zenoh threads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pose: PoseIn | None = None
        self.pose_arrived_s = 0.0
        self.pose_used = True
        self.path: PathIn | None = None
        self.commands: list[CommandIn] = []
        self.last_ground_s: float | None = None
        self.last_path_s: float | None = None
        self.collision: str | None = None
        self.explore_done = False
        self.explore_goal_id: int | None = None


class NullLink:
    """Stand-in when no autopilot is configured (``connection: ""``): never connected."""

    def __init__(self) -> None:
        self._status = AutopilotIn()

    def open(self) -> NullLink:
        return self

    def close(self) -> None:
        pass

    def status(self) -> Any:
        return self._status

    def send_velocity(self, *_a: Any) -> bool:
        return False

    def send_vision(self, *_a: Any, **_k: Any) -> bool:
        return False

    def request(self, *_a: Any, **_k: Any) -> None:
        pass

    def land(self) -> None:
        raise MavlinkError("no autopilot link configured")

    def arm(self, arm: bool = True) -> None:
        raise MavlinkError("no autopilot link configured")


class Onboard:
    """The running service: inbox, state machine, link, publisher.

    ``link`` is a :class:`~services.onboard.mavlink_link.MavlinkLink` (or anything with the
    same methods); ``bus`` a :class:`common.bus.Bus`; ``clock`` stamps outgoing messages.
    """

    def __init__(self, params: Params, bus: Any, link: Any, clock: Any,
                 pose_topic: str = "pose/truth", stats_path: str | None = None) -> None:
        self.params = params
        self.bus = bus
        self.link = link
        self.clock = clock
        self.pose_topic = pose_topic
        self.stats_path = stats_path
        self.cfg = MachineConfig.from_params(params)
        self.state = MachineState()
        self.inbox = _Inbox()
        self.stats = LoopStats()
        self._vision_period_s = 1.0 / params.vision_rate_hz
        self._vision_next = 0.0
        self._last_state_pub = -math.inf
        self._bad_frames = 0
        self._invalid_poses = 0
        self._last_pose_stamp: float | None = None
        #: Poses dropped for a stamp going ``backwards`` or repeated (``duplicate``), stamped in
        #: the ``future``; ``late``: kept but older than the hold timeout when they arrived.
        self.pose_stats = {"backwards": 0, "duplicate": 0, "future": 0, "late": 0}
        self._imu_clock = OffsetEstimator()
        self._imu_last_stamp: float | None = None
        #: Autopilot IMU samples dropped because their stamp did not increase.
        self.imu_stats = {"reordered": 0}

    # -------------------------------------------------------------- the autopilot's IMU

    def on_imu(self, sample: Any) -> None:
        """Publish one autopilot IMU sample (:class:`~services.onboard.mavlink_link.ImuSample`)
        on ``imu``, its autopilot-clock time mapped onto the session clock (latency floor)."""
        stamp = self._imu_clock.resolve(sample.time_s, float(self.clock.now()))
        if self._imu_last_stamp is not None and stamp <= self._imu_last_stamp:
            # The floor dropped (samples queued before we read the port came first, or the
            # autopilot rebooted): consumers need increasing stamps, so these few go.
            self.imu_stats["reordered"] += 1
            n = self.imu_stats["reordered"]
            if n <= 3 or n % 500 == 0:
                log.info("autopilot IMU sample at %.4f s not after %.4f s: dropped (%d so "
                         "far)", stamp, self._imu_last_stamp, n)
            return
        self._imu_last_stamp = stamp
        try:
            self.bus.publish("imu", Imu(
                stamp=stamp, angular_velocity_radps=sample.angular_velocity_radps,
                linear_acceleration_mps2=sample.linear_acceleration_mps2,
                orientation=sample.orientation))
        except (FlexhilError, ValueError) as exc:  # a sample pydantic refuses: never the link
            log.warning("autopilot IMU sample not published: %s", exc)

    # -------------------------------------------------------------- subscriptions

    def subscribe(self) -> None:
        self.bus.subscribe(self.pose_topic, self.on_pose, Pose)
        self.bus.subscribe("path/local", self.on_path, Path)
        self.bus.subscribe("mission/cmd", self.on_cmd, MissionCmd)
        self.bus.subscribe("explore/status", self.on_explore, ExploreStatus)
        if self.params.collision_events:
            self.bus.subscribe("event/collision", self.on_collision, Event)

    def pose_time(self, stamp_s: float, arrived_s: float) -> float | None:
        """When a pose stamped ``stamp_s`` (session clock) was taken, on the monotonic clock.

        Its age is the session clock's now minus its stamp (in wall seconds: divided by the sim
        speed), so a pose that arrives late, e.g. a burst queued during a Wi-Fi stall, is as old
        as its stamp says, not fresh.  Without a running session clock (a sim clock that never
        ticked) the arrival time is all there is.  None: stamped further in the future than
        ``pose_future_tolerance_s`` (a clock skew between hosts, or a forged stamp), dropped.
        """
        if not getattr(self.clock, "started", True):
            return arrived_s
        speed = float(getattr(self.clock, "speed", 1.0) or 1.0)
        age_s = (float(self.clock.now()) - stamp_s) / max(speed, 1e-6)
        if age_s < -self.params.pose_future_tolerance_s:
            return None
        return arrived_s - max(0.0, age_s)

    def on_pose(self, msg: Pose) -> None:
        now = time.monotonic()
        if not msg.tracking_valid or msg.health == "lost":
            # An invalid mocap frame, or a SLAM estimate that lost track, is no pose: the
            # stale-pose failsafe decides (hold, then land), as when the pose stops.
            self._invalid_poses += 1
            if self._invalid_poses == 1 or self._invalid_poses % 500 == 0:
                log.warning("ignoring %d invalid pose(s) (latest: %s%s)", self._invalid_poses,
                            msg.health or "tracking_valid=false",
                            f": {msg.health_reason}" if msg.health_reason else "")
            return
        if msg.frame != "world":
            self._bad_frames += 1
            if self._bad_frames == 1 or self._bad_frames % 500 == 0:
                log.warning("ignoring %d pose(s) in frame %r (the onboard flies in 'world')",
                            self._bad_frames, msg.frame)
            return
        stamp = float(msg.stamp)
        last = self._last_pose_stamp
        if last is not None and stamp <= last:
            # Out of order (a late duplicate, a replay, a source restarting its clock): the
            # newer pose we have stays; a stamp going backwards is never "fresh".
            self.pose_stats["backwards" if stamp < last else "duplicate"] += 1
            n = self.pose_stats["backwards"] + self.pose_stats["duplicate"]
            if n <= 10 or n % 500 == 0:
                log.warning("pose stamped %.3f after %.3f dropped (%d backwards, %d duplicate "
                            "so far)", stamp, last, self.pose_stats["backwards"],
                            self.pose_stats["duplicate"])
            return
        taken = self.pose_time(stamp, now)
        if taken is None:
            self.pose_stats["future"] += 1
            n = self.pose_stats["future"]
            if n <= 10 or n % 500 == 0:
                log.warning("pose stamped %.3f s ahead of our clock dropped (%d so far): are "
                            "the hosts' clocks synchronised?", stamp - float(self.clock.now()),
                            n)
            return
        self._last_pose_stamp = stamp
        if now - taken > self.params.pose_hold_timeout_s:
            self.pose_stats["late"] += 1  # kept (the newest we have), but it is not fresh
        vel = None if msg.velocity_mps is None else np.array(msg.velocity_mps, dtype=float)
        pose = PoseIn(np.array(msg.position, dtype=float), yaw_of(msg.orientation), taken,
                      vel)
        with self.inbox.lock:
            self.inbox.pose = pose
            self.inbox.pose_arrived_s = now
            self.inbox.pose_used = False
        if self.params.forward_pose and now >= self._vision_next and \
                now - taken <= self.params.pose_hold_timeout_s:
            # A late pose is not forwarded: the autopilot's estimator sees the gap as a gap.
            self._vision_next = max(self._vision_next + self._vision_period_s, now - 0.5 *
                                    self._vision_period_s)
            self.link.send_vision(msg.position, msg.orientation, taken_mono_s=taken)

    def on_path(self, msg: Path) -> None:
        path = PathIn(np.array(msg.waypoints, dtype=float).reshape(-1, 3), msg.goal_id,
                      None if msg.yaw_rad is None else np.array(msg.yaw_rad, dtype=float),
                      msg.seq)
        with self.inbox.lock:
            self.inbox.path = path
            self.inbox.last_ground_s = self.inbox.last_path_s = time.monotonic()

    def on_cmd(self, msg: MissionCmd) -> None:
        log.info("mission command %s%s", msg.command,
                 f" ({msg.origin})" if msg.origin else "")
        with self.inbox.lock:
            self.inbox.commands.append(CommandIn(msg.command, msg.altitude_m))
            self.inbox.last_ground_s = time.monotonic()

    def on_explore(self, msg: ExploreStatus) -> None:
        with self.inbox.lock:
            self.inbox.explore_done = bool(msg.done)
            self.inbox.explore_goal_id = msg.goal_id

    def on_collision(self, msg: Event) -> None:
        with self.inbox.lock:
            self.inbox.collision = msg.detail or "collision"

    # -------------------------------------------------------------- loop

    def snapshot(self) -> tuple[Inputs, float | None]:
        ib = self.inbox
        autopilot = self.link.status()
        with ib.lock:
            fresh = None if ib.pose_used or ib.pose is None else ib.pose_arrived_s
            ib.pose_used = True
            inputs = Inputs(pose=ib.pose, path=ib.path, commands=tuple(ib.commands),
                            last_ground_s=ib.last_ground_s, last_path_s=ib.last_path_s,
                            collision=ib.collision,
                            explore_done=ib.explore_done, explore_goal_id=ib.explore_goal_id,
                            autopilot=autopilot)
            ib.path = None
            ib.commands.clear()
            ib.collision = None
        return inputs, fresh

    def tick(self, now_s: float) -> Commands:
        inputs, fresh_pose_s = self.snapshot()
        self.state, cmds = step(self.state, inputs, now_s, self.cfg)
        self.apply(cmds, inputs, fresh_pose_s)
        return cmds

    def apply(self, cmds: Commands, inputs: Inputs, fresh_pose_s: float | None) -> None:
        if cmds.setpoint is not None:
            sp = cmds.setpoint
            if self.link.send_velocity(sp.velocity_mps, sp.yaw_rate_radps) and \
                    fresh_pose_s is not None:
                self.stats.pose_to_setpoint_ms.append((time.monotonic() - fresh_pose_s) * 1e3)
        if cmds.engage:
            alt = self.state.takeoff_altitude_m or self.cfg.takeoff_altitude_m
            self.link.request("engage", takeoff_altitude_m=alt)
        if cmds.land:
            self.link.request("land")
        if cmds.disarm:
            self.link.request("disarm")
        now = time.monotonic()
        for tr in cmds.transitions:
            self.stats.transitions += 1
            log.info("%s -> %s: %s", tr.previous.value, tr.phase.value, tr.reason)
            self.publish_state(inputs, tr.reason, tr.previous.value, tr.phase.value)
        for n in cmds.notices:
            log.warning("%s", n)
            self.publish_state(inputs, n, self.state.previous and self.state.previous.value)
        if now - self._last_state_pub >= 1.0 / self.params.state_rate_hz:
            self.publish_state(inputs, self.state.reason,
                               self.state.previous and self.state.previous.value)

    def publish_state(self, inputs: Inputs, reason: str, previous: str | None,
                      phase: str | None = None) -> None:
        st = self.state
        sp = st.last_setpoint
        ap = inputs.autopilot
        msg = OnboardState(
            stamp=float(self.clock.now()), state=phase or st.phase.value, previous=previous,
            reason=reason,
            last_setpoint=None if sp is None else SetpointMsg(
                velocity_mps=tuple(float(v) for v in sp.velocity_mps),
                yaw_rate_radps=float(sp.yaw_rate_radps)),
            armed=ap.armed, mode=ap.mode if ap.connected else "no autopilot",
            waypoint_index=st.waypoint_index if st.waypoints_m is not None else None,
            waypoints_left=st.waypoints_left,
        )
        try:
            self.bus.publish("onboard/state", msg)
        except Exception as exc:  # a bus hiccup must never stop the control loop
            log.warning("publishing onboard/state failed: %s", exc)
        self._last_state_pub = time.monotonic()

    def _realtime(self) -> None:
        prio = self.params.realtime_priority
        if prio <= 0:
            return
        try:
            # pid 0 = the calling thread on Linux: only the control loop gets the priority.
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            log.info("control loop at SCHED_FIFO priority %d", prio)
        except (AttributeError, OSError) as exc:
            log.warning("cannot set SCHED_FIFO priority %d (%s): normal scheduling", prio, exc)

    def run(self, stop: threading.Event) -> None:
        """Run the loop until ``stop`` is set; land in ``finally`` when airborne."""
        self._realtime()
        period = 1.0 / self.params.loop_rate_hz
        warned = False
        started = time.monotonic()
        next_t = started
        last_tick: float | None = None
        cpu0 = time.thread_time()
        try:
            while not stop.is_set():
                now = time.monotonic()
                self.stats.lateness_ms.append((now - next_t) * 1e3)
                if last_tick is not None:
                    self.stats.periods_ms.append((now - last_tick) * 1e3)
                last_tick = now
                self.stats.ticks += 1
                c0 = time.thread_time()
                self.tick(now)
                self.stats.tick_cpu_s += time.thread_time() - c0
                if not warned and now - started > self.params.connect_timeout_s and \
                        not self.link.status().connected:
                    log.warning("no autopilot heartbeat on %s after %.0f s",
                                self.params.connection, self.params.connect_timeout_s)
                    warned = True
                next_t += period
                delay = next_t - time.monotonic()
                if delay < 0:
                    self.stats.overruns += 1
                    if len(self.stats.overrun_ticks) < 50:
                        self.stats.overrun_ticks.append(self.stats.ticks)
                    next_t = time.monotonic()
                    continue
                if stop.wait(delay):
                    break
        finally:
            self.stats.loop_cpu_s = time.thread_time() - cpu0
            self.stats.loop_wall_s = time.monotonic() - started
            self.shutdown()

    def shutdown(self) -> None:
        """Safety on the way out: an airborne vehicle is told to land, whatever happened."""
        st = self.state
        try:
            if st.phase in AIRBORNE:
                reason = f"onboard stopping in {st.phase.value}: land"
                log.warning("%s", reason)
                prev = st.phase
                self.state = replace(st, phase=Phase.FAILSAFE_LAND, previous=prev, reason=reason)
                self.publish_state(Inputs(autopilot=self.link.status()), reason, prev.value)
                try:
                    self.link.land()
                    log.info("land accepted by the autopilot")
                except MavlinkError as exc:
                    log.error("final land command failed: %s", exc)
            elif st.phase is Phase.AUTOPILOT_CONTROL:
                log.info("onboard stopping; the autopilot keeps flying in its own mode")
            elif st.phase is Phase.ARMING:
                try:
                    self.link.arm(False)
                except MavlinkError as exc:
                    log.warning("disarm on exit failed: %s", exc)
        finally:
            if self.stats_path:
                self.write_stats()

    def write_stats(self) -> None:
        data = self.stats.summary(1.0 / self.params.loop_rate_hz)
        data["final_state"] = self.state.phase.value
        data.update({f"poses_{k}": v for k, v in self.pose_stats.items()})
        data.update({f"imu_{k}": v for k, v in self.imu_stats.items()})
        link_stats = getattr(self.link, "stats", None)
        if link_stats is not None:
            data.update({f"link_{k}": v for k, v in vars(link_stats).items()})
        try:
            FsPath(self.stats_path or "").write_text(json.dumps(data))
        except OSError as exc:
            log.warning("cannot write loop stats to %s: %s", self.stats_path, exc)

    @property
    def landing(self) -> bool:
        return self.state.phase in LANDING_PHASES


def make_link(params: Params, signing_key: bytes | None = None) -> Any:
    """The MAVLink adapter from params (a :class:`NullLink` when ``connection`` is empty);
    ``signing_key``: sign MAVLink 2 and accept only messages signed with it."""
    if not params.connection:
        return NullLink()
    from services.onboard.mavlink_link import MavlinkLink

    return MavlinkLink(params.connection, autopilot=params.autopilot, signing_key=signing_key,
                       source_system=params.source_system,
                       source_component=params.source_component,
                       heartbeat_rate_hz=params.heartbeat_rate_hz,
                       heartbeat_timeout_s=params.heartbeat_timeout_s,
                       ack_timeout_s=params.ack_timeout_s, retries=params.command_retries,
                       mute_telemetry=params.mute_telemetry,
                       imu_rate_hz=params.imu_rate_hz if params.publish_imu else 0.0)


def run(ctx: Any) -> None:
    """Service body for :func:`common.runtime.run_service`: returns when ``ctx.stop`` is set."""
    params = ctx.params
    if not isinstance(params, Params):
        params = Params.model_validate(dict(params))
    stats_path = ctx.overrides.get("stats_path") if getattr(ctx, "overrides", None) else None
    # The default 5 ms GIL switch interval lets the MAVLink and Zenoh threads delay a 20 ms
    # control tick by up to 5 ms; 1 ms keeps the loop's jitter at the scheduler's.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    key = None
    if params.connection:
        from services.protocols.mavlink_signing import profile_key

        key = profile_key(ctx.profile)
    link = make_link(params, key)
    try:
        onboard = Onboard(params, ctx.bus, link, ctx.clock, pose_topic=ctx.profile.pose_topic,
                          stats_path=stats_path)
        if params.publish_imu and hasattr(link, "on_imu"):
            link.on_imu = onboard.on_imu
        link.open()
        onboard.subscribe()
        # Everything allocated so far (modules, pydantic schemas, Zenoh, pymavlink tables) lives
        # for the whole run: move it out of the collector's sight so a full collection does
        # not stall a 20 ms tick for milliseconds (the loop's p99 jitter went 7 -> 0.4 ms).
        gc.collect()
        gc.freeze()
        log.info("onboard: pose from %s, autopilot %s on %s, loop %.0f Hz", onboard.pose_topic,
                 params.autopilot, params.connection or "(none)", params.loop_rate_hz)
        onboard.run(ctx.stop)
    finally:
        link.close()
