"""Onboard params: defaults, profile validation, clear errors."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from common.config import load_profile
from services.onboard.core.machine import MachineConfig
from services.onboard.params import Params


def test_defaults_are_valid_and_documented() -> None:
    p = Params()
    assert p.connection == "udpin:127.0.0.1:14540" and p.autopilot == "px4"
    assert p.pose_hold_timeout_s <= 0.5 and p.pose_land_timeout_s == 2.0
    assert p.land_when_done
    for name, f in Params.model_fields.items():
        assert f.description, f"{name} has no description"


def test_every_profile_validates_onboard_params() -> None:
    for name in ("sim", "sim-slam", "hil", "hil-slam", "autonomous"):
        prof = load_profile(name)
        assert isinstance(prof.params_for("onboard"), Params)


@pytest.mark.parametrize("bad, field", [
    ({"connection": "bogus"}, "connection"),
    ({"connection": "udpin:0.0.0.0:99999"}, "connection"),
    ({"autopilot": "betaflight"}, "autopilot"),
    ({"loop_rate_hz": 10}, "loop_rate_hz"),
    ({"vision_rate_hz": 100}, "vision_rate_hz"),
    ({"kp_xy": -1}, "kp_xy"),
    ({"not_a_param": 1}, "not_a_param"),
    # Hard upper bounds on speed, acceleration and landing (issue 15): no profile, environment
    # variable or --set can make the onboard command more.
    ({"max_speed_xy_mps": 5.1}, "max_speed_xy_mps"),
    ({"max_speed_z_mps": 2.5}, "max_speed_z_mps"),
    ({"max_accel_mps2": 8.0}, "max_accel_mps2"),
    ({"max_yaw_rate_radps": 6.3}, "max_yaw_rate_radps"),
    ({"land_speed_mps": 1.5}, "land_speed_mps"),
    ({"integrator_limit_mps": 2.0}, "integrator_limit_mps"),
])
def test_bad_values_name_the_field(bad: dict, field: str) -> None:
    with pytest.raises(ValidationError) as exc:
        Params(**bad)
    assert field in str(exc.value)


def test_cross_field_checks() -> None:
    with pytest.raises(ValidationError, match="pose_land_timeout_s"):
        Params(pose_hold_timeout_s=2.0, pose_land_timeout_s=1.0)
    with pytest.raises(ValidationError, match="ground_land_timeout_s"):
        Params(ground_hold_timeout_s=10.0, ground_land_timeout_s=5.0)
    with pytest.raises(ValidationError, match="geofence_min_m"):
        Params(geofence_min_m=(0, 0, 0), geofence_max_m=(1, -1, 1))
    with pytest.raises(ValidationError, match="ceiling"):
        Params(takeoff_altitude_m=12.0)
    with pytest.raises(ValidationError, match="integrator_limit_mps"):
        Params(integrator_limit_mps=0.8, max_speed_z_mps=0.5)
    Params(ground_hold_timeout_s=0.0, ground_land_timeout_s=0.0)  # both off is fine
    Params(max_speed_xy_mps=5.0, max_speed_z_mps=2.0, max_accel_mps2=5.0, land_speed_mps=1.0)


def test_bounds_hold_through_profile_overrides() -> None:
    from common.errors import ConfigError

    with pytest.raises(ConfigError, match="max_speed_xy_mps"):
        load_profile("hil", sets=["services.onboard.params.max_speed_xy_mps=20"]
                     ).params_for("onboard")


def test_machine_config_follows_params() -> None:
    p = Params(acceptance_radius_m=0.3, kp_z=2.0, geofence_max_m=(5.0, 5.0, 3.0))
    cfg = MachineConfig.from_params(p)
    assert cfg.acceptance_radius_m == 0.3 and cfg.gains.kp[2] == 2.0
    assert cfg.geofence_max_m == (5.0, 5.0, 3.0)
