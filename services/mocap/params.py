"""Parameters of the ``mocap`` service (``services.mocap.params`` in a profile)."""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from common.config import ipv4_address


class Params(BaseModel):
    """NatNet client and pose conversion settings of the mocap bridge."""

    model_config = ConfigDict(extra="forbid")

    server_address: str = Field(
        "127.0.0.1", description="IPv4 address of the Motive (NatNet) server"
    )
    local_address: str = Field(
        "127.0.0.1",
        description="local interface address: unicast sockets bind to it, multicast joins on it",
    )
    connection: Literal["auto", "unicast", "multicast"] = Field(
        "auto",
        description="how frames arrive: 'auto' follows what the server advertises in "
        "NAT_SERVERINFO (as the NatNet SDK clients do); 'unicast' or 'multicast' pins it",
    )
    multicast_address: str = Field(
        "239.255.42.99", description="multicast group of the frame stream"
    )
    command_port: int = Field(1510, ge=1, le=65535, description="server's NatNet command port")
    data_port: int = Field(1511, ge=1, le=65535, description="server's NatNet data port")
    body_name: str | None = Field(
        "uav1", description="name of the tracked rigid body in Motive (needs model definitions)"
    )
    body_id: int | None = Field(
        None, ge=0, description="streaming id of the tracked rigid body (used if no name)"
    )
    up_axis: Literal["y", "z"] = Field("y", description="Motive's up axis (streaming setting)")
    offset_xyz_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="world (scene) position of the lab origin, m ENU"
    )
    offset_yaw_rad: float = Field(
        0.0, ge=-6.3, le=6.3, description="yaw of the lab frame in the world frame, rad"
    )
    natnet_version: str | None = Field(
        None,
        description="bitstream version to assume until NAT_SERVERINFO arrives, e.g. '4.1' "
        "(multicast without a reachable command port); None waits for the server",
    )
    quat_tolerance: float = Field(
        1e-3, gt=0, le=0.1, description="largest accepted | |q| - 1 | of a streamed quaternion"
    )
    max_range_m: float = Field(
        100.0, gt=0, description="positions farther than this from the lab origin are refused"
    )
    silence_timeout_s: float = Field(
        1.0, gt=0, description="no frame for this long: warn, reconnect and re-request models"
    )
    keepalive_period_s: float = Field(
        1.0, gt=0, description="unicast keep-alive period towards the server"
    )
    retry_period_s: float = Field(
        1.0, gt=0, description="period of connect / model-definition requests until answered"
    )
    recv_buffer_bytes: int = Field(
        1 << 20, ge=65536, description="socket receive buffer (SO_RCVBUF) requested"
    )
    stats_period_s: float = Field(10.0, gt=0, description="period of the counters log line")
    realtime_priority: int | None = Field(
        None, ge=1, le=99,
        description="SCHED_FIFO priority of the receive thread (Linux, needs CAP_SYS_NICE); "
        "None: normal scheduling",
    )

    @field_validator("server_address", "local_address", "multicast_address")
    @classmethod
    def _ipv4(cls, v: str) -> str:
        return ipv4_address(v)

    @field_validator("body_name")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        # "" clears a profile's name so that --body-id alone selects the body.
        return v or None

    @field_validator("natnet_version")
    @classmethod
    def _version(cls, v: str | None) -> str | None:
        if v is None:
            return v
        parts = v.split(".")
        if not 2 <= len(parts) <= 4 or not all(p.isdigit() for p in parts):
            raise ValueError(f"NatNet version {v!r} must look like 4.1")
        if int(parts[0]) not in (3, 4):
            raise ValueError(f"NatNet version {v!r} is not supported (3.0 .. 4.1)")
        return v

    @model_validator(mode="after")
    def _checks(self) -> Params:
        if self.body_name is None and self.body_id is None:
            raise ValueError("set body_name or body_id to select the tracked rigid body")
        if self.connection != "unicast" and not ipaddress.IPv4Address(
            self.multicast_address
        ).is_multicast:
            raise ValueError(f"multicast_address {self.multicast_address} is not multicast")
        return self
