"""Spec of the ``onboard`` service (see :class:`common.spec.ServiceSpec`)."""

from __future__ import annotations

from common.spec import ServiceSpec
from common.topics import POSES
from services.onboard.params import Params

# MAVLink to the autopilot at the hardware edge; the pose topic is the profile's
# pose_source.  ``imu`` only with ``publish_imu`` (the autopilot's IMU, hil-slam/autonomous).
SPEC = ServiceSpec(
    name="onboard",
    help="Onboard waypoint state machine: PID velocity control over MAVLink.",
    params=Params,
    cli="services.onboard.cli:app",
    publishes=("onboard/state", "imu"),
    subscribes=(*POSES, "path/local", "mission/cmd", "explore/status", "event/collision"),
    hosts=("onboard", "ground"),
    heartbeat=("onboard/state",),
)
