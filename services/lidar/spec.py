"""Spec of the ``lidar`` service (see :class:`common.spec.ServiceSpec`)."""

from __future__ import annotations

from common.spec import ServiceSpec
from services.lidar.params import Params

# The autonomous configuration's real sensor: VLP-16 packets on UDP 2368 in, scan out (points
# in the sensor frame, no sensor pose: SLAM poses them).  Nothing subscribed on the bus.
SPEC = ServiceSpec(
    name="lidar",
    help="LIDAR driver: Velodyne VLP-16 UDP packets in, scan out.",
    params=Params,
    cli="services.lidar.cli:app",
    publishes=("scan",),
    subscribes=(),
    hosts=("onboard", "ground"),
)
