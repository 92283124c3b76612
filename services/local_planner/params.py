"""Tuning parameters of the `local_planner` service (validated from the profile YAML)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class Params(BaseModel):
    """Reactive local planner (paper §II-B-3, eqs. 1-2)."""

    model_config = ConfigDict(extra="forbid")

    lookahead_m: float = Field(
        2.0, gt=0.0,
        description="lookahead distance d (m): radius of the lookahead cylinder around the "
        "robot, how far ahead along the path waypoints are deformed, and the cut-off of eq. 1",
    )
    lookahead_height_m: float = Field(
        1.0, gt=0.0,
        description="height of the lookahead cylinder (m), centred on each waypoint; keeps "
        "the ground and the crowns out of the force",
    )
    reactive_gain_m: float = Field(
        0.15, ge=0.0, description="r of eq. 2 (m): X_d = X_c + r f"
    )
    max_shift_m: float = Field(
        0.6, ge=0.0, description="largest displacement of a waypoint (m)"
    )
    horizontal_only: bool = Field(
        True, description="deform in the horizontal plane only (trunks are vertical)"
    )
    waypoint_spacing_m: float = Field(
        0.5, gt=0.0, description="the path inside the lookahead is resampled at this spacing (m)"
    )
    robot_radius_m: float = Field(
        0.45, gt=0.0, description="robot cylinder radius (m): a deformed waypoint must be free"
    )
    robot_height_m: float = Field(0.6, gt=0.0, description="robot cylinder height (m)")
    rate_hz: float = Field(
        5.0, ge=2.0, le=50.0,
        description="`path/local` publication rate (Hz); also the ground-station heartbeat "
        "the onboard failsafe watches, so at least 2",
    )
    max_update_rate_hz: float = Field(
        5.0, gt=0.0, description="reactive recomputation at most this often on map updates (Hz)"
    )
