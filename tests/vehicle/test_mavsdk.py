"""Interop: MAVSDK (the native ``mavsdk`` >= 4 binding, which this project did not write) flies
the simulated vehicle: discover, arm, take off, land, auto-disarm, as against PX4 SITL."""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.integration

try:
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, OffboardError, VelocityNedYaw
    from mavsdk.plugins.telemetry import LandedState, Telemetry

    _IMPORT_ERROR: str | None = None
except (ImportError, OSError) as exc:  # the binding ships a native library that may not load
    _IMPORT_ERROR = f"mavsdk native binding unavailable: {exc}"


@pytest.mark.skipif(_IMPORT_ERROR is not None, reason=_IMPORT_ERROR or "")
def test_mavsdk_arm_takeoff_land(udp_vehicle, wait_for) -> None:
    vehicle, _, port = udp_vehicle
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert int(sdk.add_any_connection(f"udpin://127.0.0.1:{port}")) == 0  # SUCCESS
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK discovered no autopilot"
        action, telemetry = Action(system), Telemetry(system)
        assert wait_for(lambda: system.is_connected(), 5.0)

        action.arm()  # raises ActionError if refused
        assert wait_for(telemetry.armed, 3.0)
        action.takeoff()
        assert wait_for(telemetry.in_air, 8.0), f"not in air: {vehicle.state}"
        # Default takeoff altitude (MIS_TAKEOFF_ALT 2.5 m), then hold.
        assert wait_for(lambda: vehicle.state.mode == "HOLD", 10.0), vehicle.state
        assert vehicle.state.position[2] > 2.0
        assert wait_for(lambda: telemetry.landed_state() == LandedState.IN_AIR, 2.0)

        action.land()
        assert wait_for(lambda: not telemetry.in_air(), 15.0), f"not landed: {vehicle.state}"
        assert wait_for(lambda: not telemetry.armed(), 6.0), "no auto-disarm after landing"
        assert wait_for(lambda: telemetry.landed_state() == LandedState.ON_GROUND, 2.0)
        assert vehicle.state.landed and not vehicle.state.armed
    finally:
        sdk.destroy()
        time.sleep(0.1)


@pytest.mark.skipif(_IMPORT_ERROR is not None, reason=_IMPORT_ERROR or "")
def test_mavsdk_offboard_velocity(udp_vehicle, wait_for) -> None:
    vehicle, _, port = udp_vehicle
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert int(sdk.add_any_connection(f"udpin://127.0.0.1:{port}")) == 0
        system = sdk.first_autopilot(10.0)
        assert system is not None
        action, offboard, telemetry = Action(system), Offboard(system), Telemetry(system)
        assert wait_for(lambda: system.is_connected(), 5.0)
        action.arm()
        # MAVSDK streams the last setpoint by itself; a start right away is refused (the
        # PX4 rule mirrored here: a stream first), a start after a second of it is accepted.
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 90.0))
        with pytest.raises(OffboardError):
            offboard.start()
        time.sleep(1.3)
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 90.0))
        offboard.start()
        assert wait_for(lambda: vehicle.state.mode == "OFFBOARD", 2.0)
        assert wait_for(lambda: vehicle.state.position[2] > 1.5, 8.0), vehicle.state
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 90.0))  # east
        x0 = vehicle.state.position[0]
        time.sleep(3.0)
        st = vehicle.state
        assert st.position[0] - x0 > 1.5, st.position
        assert st.velocity_mps[0] == pytest.approx(1.0, abs=0.25)
        action.land()
        assert wait_for(lambda: not telemetry.armed(), 20.0), f"no landing: {vehicle.state}"
    finally:
        sdk.destroy()
        time.sleep(0.1)
