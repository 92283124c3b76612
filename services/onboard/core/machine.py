"""The platform state machine (paper §II-B-3): take-off and landing inside, waypoints in flight.

Pure: :func:`step` maps ``(state, inputs, now_s)`` to ``(state, commands)``; no I/O, no clock,
no MAVLink.  The shell (``services/onboard/service.py``) gathers :class:`Inputs` from Zenoh and
the MAVLink adapter, calls :func:`step` at the loop rate and applies :class:`Commands`.

Phases::

    DISARMED --takeoff|start--> ARMING --armed+offboard--> TAKEOFF --at altitude--> HOVER
    HOVER --start + waypoints--> FLIGHT --last waypoint--> HOVER (or LANDING when the
    explorer is done and the home waypoint is reached, ``land_when_done``)
    any airborne --land--> LANDING --on ground / disarmed--> LANDED --takeoff--> ARMING
    failsafes --> FAILSAFE_HOLD (zero velocity) --escalation--> FAILSAFE_LAND --> LANDED

Failsafes (airborne phases; each one names itself in ``reason``):

- pose older than ``pose_hold_timeout_s`` -> FAILSAFE_HOLD, older than ``pose_land_timeout_s``
  -> FAILSAFE_LAND; a fresh pose again leaves the hold for HOVER.
- no ground traffic (``path/local`` or ``mission/cmd``) for ``ground_hold_timeout_s`` ->
  FAILSAFE_HOLD, for ``ground_land_timeout_s`` -> FAILSAFE_LAND; traffic again -> HOVER.
- in FLIGHT, no ``path/local`` for ``path_timeout_s``: the waypoints are dropped and the
  vehicle hovers (not a failsafe) until a fresh path arrives.  The local path is only valid
  for the map it was deformed on; flying on along it blind is how a vehicle meets a trunk the
  planners have already seen.
- a path with a waypoint outside the geofence is rejected (FLIGHT -> HOVER); the vehicle outside
  the fence -> FAILSAFE_HOLD until a ``start`` (operator) with the vehicle back inside.
- a collision event -> FAILSAFE_HOLD (or FAILSAFE_LAND, ``collision_action``) until ``start``.
- autopilot heartbeat lost -> setpoint streaming stops; airborne phases go to FAILSAFE_HOLD;
  when the heartbeat comes back the machine commands a land (the link is suspect).

Start-up: the machine takes its phase from the autopilot before it acts on any command (a
restarted onboard may find the vehicle flying).  Disarmed: DISARMED.  Armed on the ground:
LANDED (which disarms it).  Armed in the air (EXTENDED_SYS_STATE, or no landed state within
``startup_state_wait_s``): in OFFBOARD, hold where it is (HOVER, mission not started: the
operator's ``start`` resumes); in any other mode, the autopilot's own failsafe or the pilot is
flying it: AUTOPILOT_CONTROL, which streams nothing, never arms nor switches to OFFBOARD and
only follows the autopilot down to LANDED (``land``/``abort`` still command its landing).  A
take-off is also refused whenever the autopilot reports the vehicle in the air.

Times (``now_s``, ``source_s``, ``last_ground_s``) are on one monotonic clock of the shell.
Positions are metres in the ENU world frame, yaw radians CCW from east.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from services.onboard.core.machine_types import (
    AIRBORNE,
    LANDING_PHASES,
    ON_GROUND,
    AutopilotIn,
    CommandIn,
    Commands,
    Inputs,
    MachineConfig,
    MachineState,
    PathIn,
    Phase,
    PoseIn,
    Setpoint,
    Transition,
)
from services.onboard.core.pid import pid_step

# The value types live in machine_types; they are re-exported here, the machine's one import.
__all__ = [
    "AIRBORNE",
    "LANDING_PHASES",
    "ON_GROUND",
    "AutopilotIn",
    "CommandIn",
    "Commands",
    "Inputs",
    "MachineConfig",
    "MachineState",
    "PathIn",
    "Phase",
    "PoseIn",
    "Setpoint",
    "Transition",
    "outside_fence",
    "outside_fence_mask",
    "resume_index",
    "step",
]

#: How long the autopilot may disagree with our phase (mode switch or disarm in flight) before
#: we follow it: long enough to ride out one lost telemetry message.
AUTOPILOT_GRACE_S = 0.5

#: Hold causes that clear by themselves when the condition is gone.
_SELF_CLEARING = frozenset({"pose", "ground"})
#: Seconds between repeated land requests while the autopilot refuses.
LAND_RETRY_S = 2.0


# ----------------------------------------------------------------------------- helpers


def _zero() -> Setpoint:
    return Setpoint(np.zeros(3), 0.0)


def outside_fence(p_m: npt.NDArray[np.float64], cfg: MachineConfig) -> bool:
    """Is the (3,) point (m, ENU) outside the geofence box?"""
    if not cfg.geofence_enabled:
        return False
    lo, hi = cfg.geofence_min_m, cfg.geofence_max_m
    x, y, z = (float(c) for c in p_m)
    return not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2])


def outside_fence_mask(points_m: npt.NDArray[np.float64],
                       cfg: MachineConfig) -> npt.NDArray[np.bool_]:
    """(N,) mask of the (N, 3) points (m, ENU) outside the geofence box."""
    if not cfg.geofence_enabled or len(points_m) == 0:
        return np.zeros(len(points_m), dtype=bool)
    lo = np.asarray(cfg.geofence_min_m)
    hi = np.asarray(cfg.geofence_max_m)
    return np.any((points_m < lo) | (points_m > hi), axis=1)


def resume_index(waypoints_m: npt.NDArray[np.float64], position_m: npt.NDArray[np.float64],
                 acceptance_radius_m: float) -> int:
    """Index of the waypoint to fly to when a new (N, 3) path arrives in flight.

    The vehicle is projected on the polyline; the target is the end of the nearest segment
    (the earliest one on ties, so a closed loop is flown from its start).  Leading waypoints
    already within the acceptance radius are skipped.  Returns ``N`` if all are reached.
    """
    n = len(waypoints_m)
    if n == 0:
        return 0
    idx = 0
    if n >= 2:
        a, b = waypoints_m[:-1], waypoints_m[1:]
        ab = b - a
        denom = np.einsum("ij,ij->i", ab, ab)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(denom > 0, np.einsum("ij,ij->i", position_m - a, ab) / denom, 0.0)
        t = np.clip(t, 0.0, 1.0)
        closest = a + ab * t[:, None]
        d = np.linalg.norm(closest - position_m, axis=1)
        k = int(np.argmin(d))
        # At the very start of the nearest segment the start itself may still be ahead.
        idx = k + 1 if t[k] > 0.0 else k
    while idx < n and np.linalg.norm(waypoints_m[idx] - position_m) < acceptance_radius_m:
        idx += 1
    return idx


def _pose_age(inputs: Inputs, now_s: float) -> float:
    return math.inf if inputs.pose is None else now_s - inputs.pose.source_s


def _goto(state: MachineState, phase: Phase, reason: str, now_s: float,
          **changes: Any) -> tuple[MachineState, Transition]:
    tr = Transition(state.phase, phase, reason)
    new = replace(state, phase=phase, previous=state.phase, reason=reason, since_s=now_s,
                  **changes)
    return new, tr


# ----------------------------------------------------------------------------- step


def step(state: MachineState, inputs: Inputs, now_s: float,
         cfg: MachineConfig | None = None) -> tuple[MachineState, Commands]:
    """Advance the machine by one tick.

    Parameters
    ----------
    state
        Previous state (not modified).
    inputs
        Pose, new path, new mission commands, ground traffic time, collision, explorer status
        and autopilot status.
    now_s
        Current time (s) on the shell's monotonic clock.
    cfg
        Configuration; defaults to :class:`MachineConfig` defaults.

    Returns
    -------
    (state, commands)
        The commands apply to the new state; a tick may chain transitions (all reported).
    """
    cfg = cfg or MachineConfig()
    m = _Tick(state, inputs, now_s, cfg)
    m.run()
    return m.state, m.commands()


class _Tick:
    """One evaluation of :func:`step` (kept in a class so each rule stays a small method)."""

    def __init__(self, state: MachineState, inputs: Inputs, now_s: float,
                 cfg: MachineConfig) -> None:
        self.state = state
        self.inp = inputs
        self.now = now_s
        self.cfg = cfg
        self.transitions: list[Transition] = []
        self.notices: list[str] = []
        self.engage = False
        self.land = False
        self.disarm = False
        self.setpoint: Setpoint | None = None

    # -------------------------------------------------------------- plumbing

    def go(self, phase: Phase, reason: str, **changes: Any) -> None:
        self.state, tr = _goto(self.state, phase, reason, self.now, **changes)
        self.transitions.append(tr)
        if phase in LANDING_PHASES:
            self.land = True
            self.state = replace(self.state, land_sent_s=self.now)
        if phase in (Phase.TAKEOFF, Phase.HOVER, Phase.FLIGHT):
            self.state = replace(self.state, pid=self.state.pid.reset())

    def commands(self) -> Commands:
        return Commands(setpoint=self.setpoint, engage=self.engage, land=self.land,
                        disarm=self.disarm, transitions=tuple(self.transitions),
                        notices=tuple(self.notices))

    @property
    def pose(self) -> PoseIn | None:
        return self.inp.pose

    def hover_here(self, reason: str, phase: Phase = Phase.HOVER) -> None:
        target = None
        if self.pose is not None:
            target = np.array(self.pose.position_m, dtype=float)
            v = self.pose.velocity_mps
            if v is not None:
                # Hold where a max-deceleration stop ends, not where we are: no bounce back.
                speed = float(np.linalg.norm(v))
                target = target + np.asarray(v) * (speed / (2.0 * self.cfg.gains.max_accel_mps2))
        yaw = self.state.yaw_target_rad if self.pose is None else float(self.pose.yaw_rad)
        self.go(phase, reason, hold_target_m=target, yaw_target_rad=yaw, hold_cause=None)

    def hold(self, cause: str, reason: str) -> None:
        self.go(Phase.FAILSAFE_HOLD, reason, hold_cause=cause)

    # -------------------------------------------------------------- rules

    def run(self) -> None:
        if not self.state.synced:
            self.sync()
            if not self.state.synced:
                why = ("no autopilot heartbeat" if not self.inp.autopilot.connected
                       else "the autopilot's landed state is not known yet")
                for cmd in self.inp.commands:
                    self.notices.append(f"{cmd.command} refused: {why}")
                self.state = replace(self.state, last_setpoint=None)
                return
        self.handle_path()
        self.handle_commands()
        if self.state.airborne or self.state.phase is Phase.ARMING:
            self.failsafes()
        self.dispatch()
        if not self.inp.autopilot.connected:
            self.setpoint = None  # nobody to stream to; the autopilot runs its own failsafe
        self.state = replace(self.state, last_setpoint=self.setpoint)

    def sync(self) -> None:
        """Take the phase from the autopilot at start-up (see the module docstring)."""
        ap = self.inp.autopilot
        st = self.state
        if not ap.connected:
            return
        if not ap.armed:
            self.state = replace(st, synced=True, sync_wait_s=None)
            return
        if ap.landed is None:
            if st.sync_wait_s is None:
                self.state = st = replace(st, sync_wait_s=self.now)
            if self.now - st.sync_wait_s < self.cfg.startup_state_wait_s:
                return
        self.state = replace(st, synced=True, sync_wait_s=None, mission_started=False)
        mode = ap.mode or "?"
        if ap.landed is True:
            self.go(Phase.LANDED, f"start-up: autopilot armed on the ground (mode {mode})",
                    landed_since_s=self.now, disarm_sent=False)
            return
        where = "in the air" if ap.landed is False else "with no landed state (assumed flying)"
        if ap.offboard:
            reason = f"start-up: autopilot armed {where} in {mode}: hold here until start"
            if _pose_age(self.inp, self.now) <= self.cfg.pose_hold_timeout_s:
                self.hover_here(reason)
            else:
                self.hold("pose", reason + " (no fresh pose yet: zero velocity)")
            return
        self.go(Phase.AUTOPILOT_CONTROL, f"start-up: autopilot armed {where} in {mode} (its "
                "failsafe or the pilot): no arming, no OFFBOARD until it has landed")

    def handle_path(self) -> None:
        path = self.inp.path
        if path is None:
            return
        wps = np.asarray(path.waypoints_m, dtype=float).reshape(-1, 3)
        st = self.state
        if len(wps) and self.cfg.geofence_enabled:
            bad = np.flatnonzero(outside_fence_mask(wps, self.cfg))
            if bad.size:
                i = int(bad[0])
                msg = (f"path rejected: waypoint {i} at ({wps[i][0]:.2f}, {wps[i][1]:.2f}, "
                       f"{wps[i][2]:.2f}) m is outside the geofence")
                self.notices.append(msg)
                self.state = replace(st, waypoints_m=None, waypoint_yaw_rad=None,
                                     waypoint_index=0, path_complete=False)
                if st.phase is Phase.FLIGHT:
                    self.hover_here(msg)
                return
        if (st.waypoints_m is not None and path.goal_id == st.goal_id
                and st.waypoints_m.shape == wps.shape and np.array_equal(st.waypoints_m, wps)):
            return  # the planner republishing the same path: keep our progress on it
        if len(wps) == 0:
            self.state = replace(st, waypoints_m=None, waypoint_yaw_rad=None, waypoint_index=0,
                                 goal_id=path.goal_id, path_complete=False)
            if st.phase is Phase.FLIGHT:
                self.hover_here("empty path: hold")
            return
        idx = 0
        if st.airborne and self.pose is not None:
            idx = resume_index(wps, np.asarray(self.pose.position_m), self.cfg.acceptance_radius_m)
        yaw = None if path.yaw_rad is None else np.asarray(path.yaw_rad, dtype=float)
        self.state = replace(st, waypoints_m=wps, waypoint_yaw_rad=yaw, waypoint_index=idx,
                             goal_id=path.goal_id, path_complete=idx >= len(wps))

    def handle_commands(self) -> None:
        for cmd in self.inp.commands:
            c = cmd.command
            ph = self.state.phase
            if ph is Phase.AUTOPILOT_CONTROL:
                self.autopilot_control_command(c)
                continue
            if c in ("takeoff", "start"):
                if c == "start":
                    self.state = replace(self.state, mission_started=True)
                if ph in ON_GROUND:
                    self.try_arm(cmd)
                elif ph is Phase.FAILSAFE_HOLD and c == "start":
                    self.resume_from_hold()
                elif c == "takeoff":
                    self.notices.append(f"takeoff ignored in {ph.value}")
            elif c == "land":
                if ph is Phase.ARMING:
                    self.go(Phase.DISARMED, "land command while arming: disarm")
                    self.disarm = True
                elif ph in LANDING_PHASES:
                    pass
                elif self.state.airborne:
                    self.go(Phase.LANDING, "land command")
                else:
                    self.notices.append(f"land ignored in {ph.value}")
            elif c == "abort":
                if ph is Phase.ARMING:
                    self.go(Phase.DISARMED, "abort while arming: disarm")
                    self.disarm = True
                elif self.state.airborne and ph is not Phase.FAILSAFE_LAND:
                    self.go(Phase.FAILSAFE_LAND, "abort command")
                elif not self.state.airborne:
                    self.notices.append(f"abort ignored in {ph.value}")
            else:
                self.notices.append(f"unknown mission command {c!r}")

    def autopilot_control_command(self, c: str) -> None:
        mode = self.inp.autopilot.mode or "?"
        if c == "land":
            self.go(Phase.LANDING, f"land command (autopilot was flying in {mode})")
        elif c == "abort":
            self.go(Phase.FAILSAFE_LAND, f"abort command (autopilot was flying in {mode})")
        else:
            self.notices.append(f"{c} refused: the vehicle is airborne under the autopilot's "
                                f"own control (mode {mode}): no re-arming, no OFFBOARD")

    def try_arm(self, cmd: CommandIn) -> None:
        ap = self.inp.autopilot
        if not ap.connected:
            self.notices.append(f"{cmd.command} refused: no autopilot heartbeat")
            return
        if ap.landed is False:
            self.notices.append(f"{cmd.command} refused: the autopilot reports the vehicle in "
                                f"the air (mode {ap.mode or '?'}): no re-arming")
            return
        age = _pose_age(self.inp, self.now)
        if age > self.cfg.pose_hold_timeout_s:
            self.notices.append(f"{cmd.command} refused: no fresh pose (age {age:.2f} s)")
            return
        assert self.pose is not None
        if outside_fence(np.asarray(self.pose.position_m), self.cfg):
            self.notices.append(f"{cmd.command} refused: vehicle outside the geofence")
            return
        alt = self.cfg.takeoff_altitude_m if cmd.altitude_m is None else float(cmd.altitude_m)
        if alt <= 0.0 or alt > self.cfg.geofence_max_m[2]:
            self.notices.append(f"{cmd.command} refused: altitude {alt:.2f} m out of bounds")
            return
        self.go(Phase.ARMING, f"{cmd.command} command", takeoff_altitude_m=alt,
                engage_sent=False, disarm_sent=False, landed_since_s=None, hold_cause=None,
                path_complete=False)

    def resume_from_hold(self) -> None:
        st = self.state
        if st.hold_cause == "autopilot":
            self.notices.append("start refused: autopilot link was lost, land instead")
            return
        if self.pose is None or _pose_age(self.inp, self.now) > self.cfg.pose_hold_timeout_s:
            self.notices.append("start refused: no fresh pose")
            return
        if outside_fence(np.asarray(self.pose.position_m), self.cfg):
            self.notices.append("start refused: vehicle still outside the geofence")
            return
        self.hover_here(f"start command: resume after {st.hold_cause} hold")

    def failsafes(self) -> None:
        st = self.state
        ap = self.inp.autopilot
        cfg = self.cfg
        if st.phase is Phase.ARMING:
            if not ap.connected:
                self.go(Phase.DISARMED, "autopilot heartbeat lost while arming")
            return
        if not ap.connected:
            if st.phase not in LANDING_PHASES and st.hold_cause != "autopilot":
                self.hold("autopilot", "autopilot heartbeat lost: setpoint stream stopped")
            return
        if st.hold_cause == "autopilot" and st.phase is Phase.FAILSAFE_HOLD:
            self.go(Phase.FAILSAFE_LAND, "autopilot heartbeat back after loss: land")
            return
        if st.phase in LANDING_PHASES:
            return
        mismatch = not ap.armed or (not ap.offboard and st.phase is not Phase.TAKEOFF)
        if not mismatch:
            if st.autopilot_mismatch_s is not None:
                self.state = st = replace(st, autopilot_mismatch_s=None)
        elif st.autopilot_mismatch_s is None:
            self.state = st = replace(st, autopilot_mismatch_s=self.now)
        elif self.now - st.autopilot_mismatch_s > AUTOPILOT_GRACE_S:
            # The autopilot's own failsafe (or the pilot) has taken over: streaming on would
            # fight it, and the mission must see the outcome.
            if not ap.armed:
                self.go(Phase.LANDED, f"autopilot disarmed in {st.phase.value} "
                        f"(mode {ap.mode or '?'}): its failsafe or the pilot took over",
                        autopilot_mismatch_s=None)
            else:
                self.go(Phase.FAILSAFE_LAND, f"autopilot left offboard (mode {ap.mode or '?'}) "
                        f"in {st.phase.value}: land", autopilot_mismatch_s=None)
            return
        pose_age = _pose_age(self.inp, self.now)
        ground_age = (self.now - st.since_s if self.inp.last_ground_s is None
                      else self.now - self.inp.last_ground_s)
        if pose_age > cfg.pose_land_timeout_s:
            self.go(Phase.FAILSAFE_LAND, f"pose lost: {_age_text(pose_age)} old "
                    f"(> {cfg.pose_land_timeout_s} s): land")
            return
        if cfg.ground_land_timeout_s and ground_age > cfg.ground_land_timeout_s:
            self.go(Phase.FAILSAFE_LAND, f"no ground traffic for {ground_age:.1f} s "
                    f"(> {cfg.ground_land_timeout_s} s): land")
            return
        if self.inp.collision is not None and st.hold_cause != "collision":
            if cfg.collision_action == "land":
                self.go(Phase.FAILSAFE_LAND, f"collision: {self.inp.collision}: land")
            else:
                self.hold("collision", f"collision: {self.inp.collision}: hold")
            return
        if st.phase is Phase.FAILSAFE_HOLD and st.hold_cause not in _SELF_CLEARING:
            return
        if pose_age > cfg.pose_hold_timeout_s:
            if st.hold_cause != "pose":
                self.hold("pose", f"pose stale: {_age_text(pose_age)} old "
                          f"(> {cfg.pose_hold_timeout_s} s): hold")
            return
        if cfg.ground_hold_timeout_s and ground_age > cfg.ground_hold_timeout_s:
            if st.hold_cause != "ground":
                self.hold("ground", f"no ground traffic for {ground_age:.1f} s "
                          f"(> {cfg.ground_hold_timeout_s} s): hold")
            return
        assert self.pose is not None
        if outside_fence(np.asarray(self.pose.position_m), cfg):
            p = self.pose.position_m
            self.hold("fence", f"left the geofence at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m: "
                      "hold")
            return
        if st.phase is Phase.FAILSAFE_HOLD and st.hold_cause in _SELF_CLEARING:
            self.hover_here(f"{st.hold_cause} recovered: hover")

    # -------------------------------------------------------------- phases

    def on_ground(self) -> None:
        self.setpoint = None

    def on_landed(self) -> None:
        self.setpoint = None
        ap = self.inp.autopilot
        if ap.armed and not self.state.disarm_sent:
            since = self.state.landed_since_s if self.state.landed_since_s is not None else self.now
            if self.state.landed_since_s is None:
                self.state = replace(self.state, landed_since_s=since)
            if self.now - since >= self.cfg.landed_disarm_s:
                self.disarm = True
                self.state = replace(self.state, disarm_sent=True)

    def on_arming(self) -> None:
        st = self.state
        ap = self.inp.autopilot
        self.setpoint = _zero()  # PX4 wants a setpoint stream before and during OFFBOARD
        if st.phase is not Phase.ARMING:
            return
        if ap.armed and ap.offboard:
            p = (np.array(self.pose.position_m, dtype=float) if self.pose is not None
                 else np.zeros(3))
            alt = st.takeoff_altitude_m or self.cfg.takeoff_altitude_m
            yaw = float(self.pose.yaw_rad) if self.pose is not None else 0.0
            self.go(Phase.TAKEOFF, f"armed in {ap.mode or 'offboard'}: take off to {alt:.2f} m",
                    hold_target_m=np.array([p[0], p[1], alt]), yaw_target_rad=yaw)
            self.fly_to(self.state.hold_target_m, self.state.yaw_target_rad)
            return
        if st.engage_sent and ap.engage_error:
            self.go(Phase.DISARMED, f"arming failed: {ap.engage_error}")
            self.disarm = True
            self.setpoint = None
            return
        if self.now - st.since_s > self.cfg.arming_timeout_s:
            self.go(Phase.DISARMED, f"arming timed out after {self.cfg.arming_timeout_s} s")
            self.disarm = True
            self.setpoint = None
            return
        if not st.engage_sent and self.now - st.since_s >= self.cfg.offboard_prestream_s:
            self.engage = True
            self.state = replace(st, engage_sent=True)

    def fly_to(self, target_m: npt.NDArray[np.float64] | None, yaw_rad: float) -> None:
        if self.pose is None or target_m is None:
            self.setpoint = _zero()
            return
        pid, v, r = pid_step(self.state.pid, self.cfg.gains, target_m,
                             np.asarray(self.pose.position_m), self.pose.velocity_mps,
                             yaw_rad, float(self.pose.yaw_rad), self.now)
        self.state = replace(self.state, pid=pid)
        self.setpoint = Setpoint(v, r)

    def on_takeoff(self) -> None:
        st = self.state
        if st.phase is not Phase.TAKEOFF:
            return self.dispatch()
        assert st.hold_target_m is not None and self.pose is not None
        dz = abs(float(self.pose.position_m[2]) - float(st.hold_target_m[2]))
        if dz <= self.cfg.takeoff_tolerance_m:
            self.go(Phase.HOVER, f"take-off done at {self.pose.position_m[2]:.2f} m")
            return self.on_hover()
        if self.now - st.since_s > self.cfg.takeoff_timeout_s:
            self.go(Phase.FAILSAFE_LAND, f"take-off timed out after {self.cfg.takeoff_timeout_s}"
                    f" s at {self.pose.position_m[2]:.2f} m: land")
            return self.on_landing()
        self.fly_to(st.hold_target_m, st.yaw_target_rad)

    def mission_done(self) -> bool:
        st = self.state
        return (self.cfg.land_when_done and self.inp.explore_done and st.path_complete
                and (self.inp.explore_goal_id is None or self.inp.explore_goal_id == st.goal_id))

    def on_hover(self) -> None:
        st = self.state
        if st.phase is not Phase.HOVER:
            return self.dispatch()
        if self.mission_done():
            self.go(Phase.LANDING, f"mission done: home goal {st.goal_id} reached: land")
            return self.on_landing()
        if st.mission_started and st.waypoints_left > 0:
            self.go(Phase.FLIGHT, f"flying to waypoint {st.waypoint_index} of "
                    f"{len(st.waypoints_m) if st.waypoints_m is not None else 0}")
            return self.on_flight()
        self.fly_to(st.hold_target_m, st.yaw_target_rad)

    def on_flight(self) -> None:
        st = self.state
        if st.phase is not Phase.FLIGHT:
            return self.dispatch()
        if st.waypoints_m is None or st.waypoints_left == 0:
            self.hover_here("no waypoints: hold")
            return self.on_hover()
        assert self.pose is not None
        path_age = (None if self.inp.last_path_s is None
                    else self.now - self.inp.last_path_s)
        if self.cfg.path_timeout_s and path_age is not None and \
                path_age > self.cfg.path_timeout_s:
            self.state = replace(st, waypoints_m=None, waypoint_yaw_rad=None, waypoint_index=0,
                                 path_complete=False)
            self.hover_here(f"local path stale: {path_age:.2f} s old "
                            f"(> {self.cfg.path_timeout_s} s): hover")
            return self.on_hover()
        pos = np.asarray(self.pose.position_m, dtype=float)
        idx = st.waypoint_index
        n = len(st.waypoints_m)
        while idx < n and np.linalg.norm(st.waypoints_m[idx] - pos) < self.cfg.acceptance_radius_m:
            idx += 1
        if idx != st.waypoint_index:
            self.state = st = replace(st, waypoint_index=idx)
        if idx >= n:
            last = np.array(st.waypoints_m[-1], dtype=float)
            yaw = self._waypoint_yaw(n - 1)
            self.state = replace(st, path_complete=True)
            self.go(Phase.HOVER, f"path of goal {st.goal_id} complete ({n} waypoints): hover",
                    hold_target_m=last, yaw_target_rad=yaw)
            return self.on_hover()
        self.fly_to(st.waypoints_m[idx], self._waypoint_yaw(idx))

    def _waypoint_yaw(self, i: int) -> float:
        st = self.state
        if st.waypoint_yaw_rad is not None:
            return float(st.waypoint_yaw_rad[i])
        return st.yaw_target_rad

    def on_hold(self) -> None:
        st = self.state
        if st.phase is not Phase.FAILSAFE_HOLD:
            return self.dispatch()
        self.setpoint = _zero()
        self.state = replace(st, pid=st.pid.stopped(self.now))

    def on_landing(self) -> None:
        st = self.state
        ap = self.inp.autopilot
        if st.phase not in LANDING_PHASES:
            return self.dispatch()
        # Not in the tick that entered the phase: the land request must go out first.
        if self.now > st.since_s and (ap.landed is True or (not ap.armed and ap.connected)):
            self.go(Phase.LANDED, "on the ground" if ap.landed else "disarmed: on the ground",
                    landed_since_s=self.now, disarm_sent=False, mission_started=False,
                    hold_cause=None)
            return self.on_landed()
        # Fallback descent in case the autopilot refuses its own LAND; ignored once it is in
        # LAND mode (offboard setpoints only act in OFFBOARD/GUIDED).
        self.setpoint = Setpoint(np.array([0.0, 0.0, -self.cfg.land_speed_mps]), 0.0)
        if ap.land_error and st.land_sent_s is not None and \
                self.now - st.land_sent_s >= LAND_RETRY_S:
            self.notices.append(f"land refused ({ap.land_error}): retrying")
            self.land = True
            self.state = replace(self.state, land_sent_s=self.now)

    def on_autopilot_control(self) -> None:
        ap = self.inp.autopilot
        self.setpoint = None
        if ap.connected and (ap.landed is True or not ap.armed):
            self.go(Phase.LANDED, f"the autopilot has landed (mode {ap.mode or '?'})",
                    landed_since_s=self.now, disarm_sent=False, hold_cause=None)
            self.on_landed()

    def dispatch(self) -> None:
        """Run the current phase's rule (again, when a rule changed the phase mid-tick)."""
        {
            Phase.AUTOPILOT_CONTROL: self.on_autopilot_control,
            Phase.DISARMED: self.on_ground,
            Phase.LANDED: self.on_landed,
            Phase.ARMING: self.on_arming,
            Phase.TAKEOFF: self.on_takeoff,
            Phase.HOVER: self.on_hover,
            Phase.FLIGHT: self.on_flight,
            Phase.FAILSAFE_HOLD: self.on_hold,
            Phase.LANDING: self.on_landing,
            Phase.FAILSAFE_LAND: self.on_landing,
        }[self.state.phase]()


def _age_text(age_s: float) -> str:
    return "never received" if math.isinf(age_s) else f"{age_s:.2f} s"
