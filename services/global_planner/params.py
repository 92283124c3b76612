"""Tuning parameters of the `global_planner` service (validated from the profile YAML)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class Params(BaseModel):
    """Global planner (paper §II-B-2): straight line, collision box, free-space search."""

    model_config = ConfigDict(extra="forbid")

    robot_radius_m: float = Field(
        0.45, gt=0.0, description="radius of the robot's collision cylinder (m), with margin"
    )
    robot_height_m: float = Field(
        0.6, gt=0.0, description="height of the robot's collision cylinder (m), centred"
    )
    z_min_m: float = Field(0.8, description="lowest allowed waypoint altitude (m, ENU z)")
    z_max_m: float = Field(2.2, description="highest allowed waypoint altitude (m, ENU z)")
    bounds_min_m: tuple[float, float] | None = Field(
        None, description="world bounds lower x, y corner (m); None = from the explorer box"
    )
    bounds_max_m: tuple[float, float] | None = Field(
        None, description="world bounds upper x, y corner (m); None = from the explorer box"
    )
    world_size_m: tuple[float, float] = Field(
        (20.0, 20.0),
        description="x, y size of the allowed area centred on the first pose when no bounds "
        "are given (m)",
    )
    bounds_margin_m: float = Field(
        1.0, ge=0.0, description="waypoints may leave the world box by this much (m)"
    )
    offside_m: float = Field(
        1.5, gt=0.0, description="free-space search distance beyond the collision box edge (m)"
    )
    search_step_m: float = Field(
        0.2, gt=0.0, description="spacing of the candidate poses of the free-space search (m)"
    )
    max_iterations: int = Field(
        40, ge=1, description="collision boxes resolved per plan before giving up"
    )
    shortcut: bool = Field(
        True, description="drop waypoints whose neighbours see each other freely"
    )
    unknown_is_free: bool = Field(
        True,
        description="plan through unknown space (True: the reactive local planner and "
        "replanning on new obstacles are the safety net; False: unknown voxels count as "
        "occupied)",
    )
    replan_check_period_s: float = Field(
        0.2, gt=0.0, description="how often the current path is re-checked on map updates (s)"
    )
    escape_radius_m: float = Field(
        1.0, gt=0.0, description="search radius for a free pose when the start is blocked (m)"
    )

    @model_validator(mode="after")
    def _check(self) -> Params:
        if self.z_max_m <= self.z_min_m:
            raise ValueError(f"z_max_m ({self.z_max_m}) must be > z_min_m ({self.z_min_m})")
        if (self.bounds_min_m is None) != (self.bounds_max_m is None):
            raise ValueError("give both bounds_min_m and bounds_max_m, or neither")
        if self.bounds_min_m is not None and self.bounds_max_m is not None and any(
            lo >= hi for lo, hi in zip(self.bounds_min_m, self.bounds_max_m)
        ):
            raise ValueError("bounds_min_m must be below bounds_max_m on x and y")
        return self
