"""Tuning parameters of the `explorer` service (validated from the profile YAML)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class Params(BaseModel):
    """Frontier explorer (paper §II-B-1, Fig. 2) and the information-gain alternative."""

    model_config = ConfigDict(extra="forbid")

    strategy: Literal["paper", "gain"] = Field(
        "paper",
        description="'paper': closest valid frontier candidate (the baseline); 'gain': "
        "unknown volume seen from the candidate over the distance to it, with goal switching "
        "once the goal's neighbourhood is known",
    )
    angle_step_deg: float = Field(
        10.0, gt=0.0, le=90.0, description="angle between two exploration rays (deg)"
    )
    distance_step_m: float = Field(
        0.3, gt=0.0, description="spacing of the candidate poses along a ray (m)"
    )
    robot_radius_m: float = Field(
        0.45, gt=0.0, description="radius of the cylinder that must be free around a goal (m)"
    )
    robot_height_m: float = Field(
        0.6, gt=0.0, description="height of that cylinder (m), centred on the goal"
    )
    z_min_m: float = Field(
        1.0, description="bottom of the altitude band (m, ENU z): flight and coverage"
    )
    z_max_m: float = Field(2.0, description="top of the altitude band (m, ENU z)")
    ray_layers: int = Field(
        3, ge=1, le=9,
        description="altitudes at which rays are cast, spread evenly inside the band",
    )
    world_size_m: tuple[float, float] = Field(
        (20.0, 20.0),
        description="x, y size of the exploration box centred on the start (m); candidates "
        "outside are dropped and unknown space outside does not make a frontier",
    )
    world_center_m: tuple[float, float] | None = Field(
        None, description="x, y centre of the exploration box (m); None = the start position"
    )
    frontier_unknown_run: int = Field(
        1, ge=1,
        description="frontier definition: a free ray sample followed by this many unknown "
        "samples inside the box",
    )
    goal_tolerance_m: float = Field(
        0.4, gt=0.0, description="distance at which a goal counts as reached (m)"
    )
    goal_timeout_s: float = Field(
        60.0, gt=0.0, description="a goal not reached in this time is dropped as unreachable (s)"
    )
    blacklist_radius_m: float = Field(
        0.6, ge=0.0,
        description="candidates this close to a reached or unreachable goal are not offered "
        "again (m)",
    )
    gain_sensor_range_m: float = Field(
        10.0, gt=0.0,
        description="'gain': range of the LIDAR model (m); the mapper's insertion range",
    )
    gain_rings_deg: tuple[float, float, float] = Field(
        (-15.0, 15.0, 2.0),
        description="'gain': ring elevations of the LIDAR model, (lowest, highest, step) deg "
        "(VLP-16: -15, 15, 2)",
    )
    gain_sample_grid_m: float = Field(
        0.4, gt=0.0, description="'gain': lattice spacing of the unknown-cell sample (m)"
    )
    gain_path_samples: int = Field(
        3, ge=1,
        description="'gain': poses along the flight to a view whose LIDAR coverage counts "
        "towards its gain (1 = the view only)",
    )
    gain_max_samples: int = Field(
        600, ge=10, description="'gain': at most this many unknown cells are scored"
    )
    gain_cost_offset_m: float = Field(
        1.0, gt=0.0,
        description="'gain': utility = gain * exp(-gain_distance_weight * d) / (d + this)",
    )
    gain_distance_weight: float = Field(
        0.0, ge=0.0, description="'gain': exponential distance penalty (1/m)"
    )
    gain_min_cells: int = Field(
        8, ge=1, description="'gain': a pose showing fewer sampled unknown cells has no gain"
    )
    gain_switch_ratio: float = Field(
        1.5, ge=1.0,
        description="'gain': switch goals when another pose's utility is this many times "
        "the current goal's",
    )
    gain_altitude_sweep: bool = Field(
        True,
        description="'gain': also score each candidate's x, y (and the robot's) at the other "
        "ray layers, so that climbing or descending can be chosen",
    )
    reselect_period_s: float = Field(
        1.0, gt=0.0, description="'gain': how often the current goal is re-evaluated (s)"
    )
    status_period_s: float = Field(
        1.0, gt=0.0, description="period of `explore/status` messages (s)"
    )
    decide_period_s: float = Field(
        0.2, gt=0.0, description="period of the explorer's decision loop (s)"
    )
    done_confirm_decisions: int = Field(
        5, ge=1,
        description="'no candidate left' ends the exploration only after this many consecutive "
        "decisions found no candidate (decisions; 1 with done_confirm_s=0 = the paper's "
        "immediate rule)",
    )
    done_confirm_s: float = Field(
        2.0, ge=0.0,
        description="... and only after it has held this long (s, session clock), on a map "
        "replica that holds a full map, at least one scan and no missed update",
    )
    done_untrusted_give_up_s: float = Field(
        30.0, ge=0.0,
        description="a replica still not trusted after 'no candidate' held this long (s, "
        "session clock; the mapper never answers a snapshot request, say) is taken as it is, "
        "so that the mission ends",
    )
    map_resync_timeout_s: float = Field(
        5.0, gt=0.0,
        description="deadline of a map snapshot request (s, wall clock): at start-up, and "
        "to repair a replica that missed updates (a whole map with free cells is tens of MB)",
    )
    map_resync_period_s: float = Field(
        5.0, gt=0.0,
        description="at most one snapshot request this often while the replica missed "
        "updates, or has no full map and no candidate is left (s, session clock)",
    )

    @model_validator(mode="after")
    def _check(self) -> Params:
        if self.z_max_m <= self.z_min_m:
            raise ValueError(f"z_max_m ({self.z_max_m}) must be > z_min_m ({self.z_min_m})")
        lo, hi, step = self.gain_rings_deg
        if not (-90.0 <= lo <= hi <= 90.0 and step > 0):
            raise ValueError(f"gain_rings_deg {self.gain_rings_deg}: need -90 <= lo <= hi <= 90 "
                             "and step > 0")
        if any(s <= 0 for s in self.world_size_m):
            raise ValueError(f"world_size_m must be positive, got {self.world_size_m}")
        return self
