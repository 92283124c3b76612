"""Values the platform state machine reads and returns: phases, inputs, commands, config, state.

Pure, immutable dataclasses (no I/O): the shell (``services/onboard/service.py``) builds
:class:`Inputs` from Zenoh and the MAVLink adapter, :func:`services.onboard.core.machine.step`
maps ``(MachineState, Inputs, now_s)`` to ``(MachineState, Commands)``.  Positions are metres in
the ENU world frame, velocities m/s ENU, yaw radians CCW from east, times seconds on the shell's
monotonic clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt

from services.onboard.core.pid import PidGains, PidState


class Phase(StrEnum):
    """States of the platform state machine."""

    DISARMED = "DISARMED"
    ARMING = "ARMING"
    TAKEOFF = "TAKEOFF"
    HOVER = "HOVER"
    FLIGHT = "FLIGHT"
    LANDING = "LANDING"
    LANDED = "LANDED"
    FAILSAFE_HOLD = "FAILSAFE_HOLD"
    FAILSAFE_LAND = "FAILSAFE_LAND"
    #: Found airborne at start-up with the autopilot flying in another mode than ours (its own
    #: failsafe, or the pilot): no setpoints, no arming, no OFFBOARD, until it has landed.
    AUTOPILOT_CONTROL = "AUTOPILOT_CONTROL"


#: Phases in which the vehicle may be in the air (a crash or Ctrl-C here must command a land).
AIRBORNE = frozenset({Phase.TAKEOFF, Phase.HOVER, Phase.FLIGHT, Phase.LANDING,
                      Phase.FAILSAFE_HOLD, Phase.FAILSAFE_LAND})
ON_GROUND = frozenset({Phase.DISARMED, Phase.LANDED})
LANDING_PHASES = frozenset({Phase.LANDING, Phase.FAILSAFE_LAND})


# ----------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class PoseIn:
    """Latest navigation pose: (3,) position m ENU, yaw rad, optional (3,) velocity m/s ENU,
    and when it was taken, on the shell's monotonic clock (s): its arrival minus its age by its
    source stamp (never later than its arrival), so a pose that arrives late is old."""

    position_m: npt.NDArray[np.float64]
    yaw_rad: float
    source_s: float
    velocity_mps: npt.NDArray[np.float64] | None = None


@dataclass(frozen=True)
class PathIn:
    """A ``path/local`` message: (N, 3) waypoints m ENU (N may be 0: hold), optional (N,) yaw."""

    waypoints_m: npt.NDArray[np.float64]
    goal_id: int = 0
    yaw_rad: npt.NDArray[np.float64] | None = None
    seq: int = 0


@dataclass(frozen=True)
class CommandIn:
    """A ``mission/cmd``: ``takeoff``, ``start``, ``land`` or ``abort``."""

    command: str
    altitude_m: float | None = None


@dataclass(frozen=True)
class AutopilotIn:
    """What the MAVLink adapter knows about the autopilot.

    ``connected``: a HEARTBEAT within the timeout (``armed``, ``offboard`` and ``mode`` are
    that HEARTBEAT's).  ``offboard``: in the mode that follows our
    setpoints (PX4 OFFBOARD, ArduPilot GUIDED).  ``landed``: EXTENDED_SYS_STATE on ground, or
    ``None`` if unknown.  ``engage_error`` / ``land_error``: why the last arm+mode switch or
    land request failed (``None`` while pending or after success).
    """

    connected: bool = False
    armed: bool = False
    offboard: bool = False
    landed: bool | None = None
    mode: str = ""
    engage_error: str | None = None
    land_error: str | None = None


@dataclass(frozen=True)
class Inputs:
    """Everything that happened since the previous step."""

    pose: PoseIn | None = None
    path: PathIn | None = None
    commands: tuple[CommandIn, ...] = ()
    last_ground_s: float | None = None
    last_path_s: float | None = None
    collision: str | None = None
    explore_done: bool = False
    explore_goal_id: int | None = None
    autopilot: AutopilotIn = field(default_factory=AutopilotIn)


# ----------------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class Setpoint:
    """Velocity (3,) m/s ENU and yaw rate rad/s (CCW positive) to stream to the autopilot."""

    velocity_mps: npt.NDArray[np.float64]
    yaw_rate_radps: float = 0.0

    @property
    def is_zero(self) -> bool:
        return bool(np.all(self.velocity_mps == 0.0)) and self.yaw_rate_radps == 0.0


@dataclass(frozen=True)
class Transition:
    """A phase change and why."""

    previous: Phase
    phase: Phase
    reason: str


@dataclass(frozen=True)
class Commands:
    """What the shell must do after a step.

    ``setpoint``: stream it (``None``: stream nothing).  ``engage``: start arming + mode switch.
    ``land``: command the autopilot's land.  ``disarm``: disarm.  ``transitions``: every phase
    change of this tick in order (e.g. TAKEOFF -> HOVER -> FLIGHT), each to be published.
    ``notices``: reasons to publish without a phase change (rejections, refused commands).
    """

    setpoint: Setpoint | None = None
    engage: bool = False
    land: bool = False
    disarm: bool = False
    transitions: tuple[Transition, ...] = ()
    notices: tuple[str, ...] = ()

    @property
    def transition(self) -> Transition | None:
        """The first transition of the tick, if any."""
        return self.transitions[0] if self.transitions else None


# ----------------------------------------------------------------------------- config + state


@dataclass(frozen=True)
class MachineConfig:
    """The subset of the service params the machine uses (units in the names)."""

    takeoff_altitude_m: float = 1.5
    takeoff_tolerance_m: float = 0.1
    takeoff_timeout_s: float = 20.0
    arming_timeout_s: float = 8.0
    offboard_prestream_s: float = 1.2
    acceptance_radius_m: float = 0.12
    land_speed_mps: float = 0.5
    land_when_done: bool = True
    landed_disarm_s: float = 3.0
    pose_hold_timeout_s: float = 0.4
    pose_land_timeout_s: float = 2.0
    ground_hold_timeout_s: float = 5.0
    ground_land_timeout_s: float = 15.0
    path_timeout_s: float = 0.0  # 0 = off here; the service's params default to 1 s
    geofence_enabled: bool = True
    geofence_min_m: tuple[float, float, float] = (-50.0, -50.0, -0.5)
    geofence_max_m: tuple[float, float, float] = (50.0, 50.0, 10.0)
    collision_action: str = "hold"
    startup_state_wait_s: float = 1.0
    gains: PidGains = field(default_factory=PidGains)

    @classmethod
    def from_params(cls, p: Any) -> MachineConfig:
        """Build from :class:`services.onboard.params.Params`."""
        names = [f for f in cls.__dataclass_fields__ if f != "gains"]
        kw = {n: getattr(p, n) for n in names}
        kw["geofence_min_m"] = tuple(kw["geofence_min_m"])
        kw["geofence_max_m"] = tuple(kw["geofence_max_m"])
        return cls(**kw, gains=PidGains.from_params(p))


@dataclass(frozen=True)
class MachineState:
    """Immutable machine state; :func:`step` returns a new one."""

    phase: Phase = Phase.DISARMED
    previous: Phase | None = None
    reason: str = "start"
    #: The phase has been taken from the autopilot (armed, mode, landed state) at start-up.
    synced: bool = False
    #: Since when (s) an armed autopilot has been waiting for its landed state at start-up.
    sync_wait_s: float | None = None
    since_s: float = 0.0
    hold_cause: str | None = None
    #: Since when (s) the autopilot has reported disarmed or a non-offboard mode in flight.
    autopilot_mismatch_s: float | None = None
    mission_started: bool = False
    takeoff_altitude_m: float | None = None
    hold_target_m: npt.NDArray[np.float64] | None = None
    yaw_target_rad: float = 0.0
    waypoints_m: npt.NDArray[np.float64] | None = None
    waypoint_yaw_rad: npt.NDArray[np.float64] | None = None
    goal_id: int | None = None
    waypoint_index: int = 0
    path_complete: bool = False
    engage_sent: bool = False
    land_sent_s: float | None = None
    landed_since_s: float | None = None
    disarm_sent: bool = False
    pid: PidState = field(default_factory=PidState)
    last_setpoint: Setpoint | None = None

    @property
    def waypoints_left(self) -> int:
        if self.waypoints_m is None:
            return 0
        return max(0, len(self.waypoints_m) - self.waypoint_index)

    @property
    def airborne(self) -> bool:
        return self.phase in AIRBORNE
