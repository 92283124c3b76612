"""Parameters of the ``labsim`` service (``services.labsim.params`` in a profile).

The lab stand-in: an emulated drone (the world's vehicle dynamics and PX4-like MAVLink autopilot)
in an empty mocap room, and a Motive-like NatNet server streaming its pose.  Defaults match the
``mocap`` service's defaults (Motive's: multicast 239.255.42.99, ports 1510/1511, body ``uav1``).
"""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from common.config import ipv4_address
from services.vehicle.params import VehicleParams


class StaticBody(BaseModel):
    """Another rigid body of the room, standing still (a box, a calibration wand on the floor)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="Motive asset name")
    id: int = Field(ge=0, description="streaming id")
    position_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="position in the lab ENU frame, m"
    )
    yaw_rad: float = Field(0.0, description="heading in the lab ENU frame, rad")


class Params(BaseModel):
    """Lab stand-in settings: room, drone, and the emulated Motive stream."""

    model_config = ConfigDict(extra="forbid")

    # -- the drone
    vehicle_enabled: bool = Field(
        True, description="simulate the drone (dynamics + MAVLink); off: it sits at the start"
    )
    vehicle: VehicleParams = Field(
        default_factory=VehicleParams, description="dynamics, controllers, autopilot, MAVLink"
    )
    start_position_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="drone start in the lab ENU frame, m"
    )
    start_yaw_rad: float = Field(0.0, description="drone start heading (ENU, from +x), rad")
    step_rate_hz: float = Field(
        200.0, ge=20.0, le=2000.0, description="physics/autopilot steps per second (wall clock)"
    )
    room_size_m: tuple[float, float, float] = Field(
        (10.0, 10.0, 4.0),
        description="size of the empty room (x, y, height), centred on the lab origin, m; "
        "leaving it is reported to the vehicle as a collision",
    )
    publish_truth: bool = Field(
        True, description="publish the emulated drone's true pose on pose/truth (evaluation)"
    )
    truth_rate_hz: float = Field(50.0, gt=0.0, le=500.0, description="rate of pose/truth, Hz")

    # -- the Motive stand-in
    bind_address: str = Field("127.0.0.1", description="address the NatNet sockets bind to")
    command_port: int = Field(1510, ge=0, le=65535, description="NatNet command port (0: any)")
    data_port: int = Field(1511, ge=0, le=65535, description="NatNet data port (0: any)")
    multicast: bool = Field(
        True, description="stream to the multicast group (Motive default) or unicast per client"
    )
    multicast_address: str = Field("239.255.42.99", description="multicast group")
    multicast_interface: str = Field(
        "127.0.0.1", description="interface address multicast frames leave through"
    )
    natnet_version: str = Field("4.1", description="bitstream version streamed: 3.0 .. 4.1")
    rate_hz: float = Field(240.0, ge=30.0, le=1000.0, description="capture rate, Hz")
    latency_s: float = Field(
        0.004, ge=0.0, le=1.0, description="mid-exposure to transmit latency, s"
    )
    jitter_s: float = Field(0.0003, ge=0.0, le=0.5, description="latency jitter (sigma), s")
    position_noise_m: float = Field(
        0.0002, ge=0.0, le=0.1, description="position noise per axis (sigma), m"
    )
    angle_noise_rad: float = Field(
        0.0005, ge=0.0, le=0.2, description="orientation noise per axis (sigma), rad"
    )
    dropout_prob: float = Field(
        0.0, ge=0.0, le=1.0, description="chance per frame that the drone is streamed untracked"
    )
    packet_loss_prob: float = Field(
        0.0, ge=0.0, le=1.0, description="chance per frame that the frame is not sent"
    )
    outages_s: list[tuple[float, float]] = Field(
        default_factory=list,
        description="(start, end) windows, s since streaming began, without any frame "
        "(the stream stopping mid-flight)",
    )
    up_axis: Literal["y", "z"] = Field("y", description="Motive up axis streamed")
    stream_markers: bool = Field(
        True, description="stream each body's marker set and labeled markers, as Motive does"
    )
    body_name: str = Field("uav1", description="Motive asset name of the drone")
    body_id: int = Field(1, ge=0, description="streaming id of the drone")
    static_bodies: list[StaticBody] = Field(
        default_factory=list, description="other rigid bodies streamed (standing still)"
    )
    clock_frequency_hz: int = Field(
        10_000_000, gt=0, description="high-resolution clock of the frame timestamps, ticks/s"
    )
    client_timeout_s: float = Field(
        10.0, gt=0.0, description="unicast clients silent this long are dropped, s"
    )
    seed: int | None = Field(None, description="noise seed (None: the profile's seed)")

    @field_validator("bind_address", "multicast_address", "multicast_interface")
    @classmethod
    def _ipv4(cls, v: str) -> str:
        return ipv4_address(v)

    @field_validator("natnet_version")
    @classmethod
    def _version(cls, v: str) -> str:
        if v not in ("3.0", "3.1", "4.0", "4.1"):
            raise ValueError(f"natnet_version {v!r} must be one of 3.0, 3.1, 4.0, 4.1")
        return v

    @field_validator("outages_s")
    @classmethod
    def _outages(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for a, b in v:
            if not 0.0 <= a < b:
                raise ValueError(f"outage ({a}, {b}) must satisfy 0 <= start < end")
        return v

    @model_validator(mode="after")
    def _checks(self) -> Params:
        ids = [self.body_id, *(b.id for b in self.static_bodies)]
        names = [self.body_name, *(b.name for b in self.static_bodies)]
        if len(set(ids)) != len(ids) or len(set(names)) != len(names):
            raise ValueError(f"rigid body ids {ids} and names {names} must be unique")
        if self.multicast and not ipaddress.IPv4Address(self.multicast_address).is_multicast:
            raise ValueError(f"multicast_address {self.multicast_address} is not multicast")
        if any(s <= 0 for s in self.room_size_m):
            raise ValueError(f"room_size_m {self.room_size_m} must be positive")
        return self
