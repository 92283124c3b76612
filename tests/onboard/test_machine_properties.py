"""Property test of the state machine: whatever happens, its outputs stay safe."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.onboard.core.machine import (
    AIRBORNE,
    LANDING_PHASES,
    ON_GROUND,
    AutopilotIn,
    CommandIn,
    Inputs,
    MachineConfig,
    MachineState,
    PathIn,
    Phase,
    PoseIn,
    step,
)

DT = 0.02
CFG = MachineConfig(geofence_min_m=(-5.0, -5.0, -0.5), geofence_max_m=(5.0, 5.0, 4.0),
                    offboard_prestream_s=0.1, ground_hold_timeout_s=1.0,
                    ground_land_timeout_s=2.0)

event = st.one_of(
    st.tuples(st.just("cmd"), st.sampled_from(["takeoff", "start", "land", "abort", "dance"])),
    st.tuples(st.just("pose"), st.booleans()),
    st.tuples(st.just("link"), st.booleans()),
    st.tuples(st.just("ground"), st.booleans()),
    st.tuples(st.just("collision"), st.just(True)),
    st.tuples(st.just("path"), st.lists(st.tuples(*[st.floats(-8, 8)] * 3), max_size=4)),
    st.tuples(st.just("wait"), st.integers(1, 200)),
    st.tuples(st.just("teleport"), st.tuples(*[st.floats(-8, 8)] * 3)),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(event, min_size=1, max_size=25))
def test_outputs_stay_safe(events) -> None:
    # Start most runs in the air so the random part exercises the airborne rules.
    events = [("path", [(1.0, 1.0, 1.5), (2.0, 1.0, 1.5)]), ("cmd", "start"), ("wait", 200),
              *events]
    state = MachineState()
    ground_on = True
    t = 10.0
    seen = set()
    pos = np.zeros(3)
    pose_on, link_on = True, True
    pose_t = t
    armed = offboard = False
    ground_t = t
    g = CFG.gains
    for kind, arg in events:
        ticks = arg if kind == "wait" else 1
        for i in range(ticks):
            cmds, path, coll = (), None, None
            if i == 0:
                if kind == "cmd":
                    cmds = (CommandIn(arg),)
                    ground_t = t
                elif kind == "pose":
                    pose_on = arg
                elif kind == "link":
                    link_on = arg
                elif kind == "ground":
                    ground_on = arg
                elif kind == "collision":
                    coll = "x"
                elif kind == "path":
                    path = PathIn(np.array(arg, dtype=float).reshape(-1, 3), goal_id=1)
                    ground_t = t
                elif kind == "teleport":
                    pos = np.array(arg, dtype=float)
            if pose_on:
                pose_t = t
            if ground_on:
                ground_t = t
            ap = AutopilotIn(connected=link_on, armed=armed, offboard=offboard,
                             landed=pos[2] <= 0.01)
            before = state.phase
            state, c = step(state, Inputs(
                pose=PoseIn(pos.copy(), 0.0, pose_t, np.zeros(3)), path=path, commands=cmds,
                last_ground_s=ground_t, collision=coll, autopilot=ap), t, CFG)
            # --- invariants
            if not link_on:
                assert c.setpoint is None
            if state.phase in ON_GROUND:
                assert c.setpoint is None
            if state.phase is Phase.FAILSAFE_HOLD and c.setpoint is not None:
                assert c.setpoint.is_zero
            if c.setpoint is not None:
                v = c.setpoint.velocity_mps
                assert np.all(np.isfinite(v))
                assert np.hypot(v[0], v[1]) <= g.max_speed_xy_mps + 1e-9
                assert abs(v[2]) <= max(g.max_speed_z_mps, CFG.land_speed_mps) + 1e-9
                assert abs(c.setpoint.yaw_rate_radps) <= g.max_yaw_rate_radps + 1e-9
            seen.add(state.phase)
            for tr in c.transitions:
                assert tr.reason
            if state.phase in LANDING_PHASES and before not in LANDING_PHASES:
                assert c.land
            if before in AIRBORNE and state.phase is Phase.DISARMED:
                raise AssertionError("airborne straight to DISARMED")
            # a cooperative autopilot and a kinematic vehicle
            if c.engage and link_on:
                armed = offboard = True
            if c.land:
                offboard = False
            if c.disarm:
                armed = offboard = False
            if armed and offboard and c.setpoint is not None:
                pos = pos + c.setpoint.velocity_mps * DT
            elif armed and not offboard:
                pos[2] = max(0.0, pos[2] - 0.7 * DT)
            if pos[2] <= 0.0 and armed and not offboard and state.phase in LANDING_PHASES:
                armed = False
            t += DT
    assert Phase.FLIGHT in seen or Phase.HOVER in seen  # the prefix did get it airborne
