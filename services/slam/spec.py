"""Spec of the ``slam`` service (see :class:`common.spec.ServiceSpec`)."""

from __future__ import annotations

from common.spec import ServiceSpec
from services.slam.params import Params

# scan + imu in, pose/estimate (and the de-skewed scan for the mapper) out; the truth or mocap
# pose (params.seed_from) seeds the first estimate and afterwards serves evaluation only.
SPEC = ServiceSpec(
    name="slam",
    help="SLAM: LIDAR-inertial odometry, pose/estimate with health from scan and imu.",
    params=Params,
    cli="services.slam.cli:app",
    publishes=("pose/estimate", "scan/deskewed"),
    subscribes=("scan", "imu", "pose/truth", "pose/mocap"),
    hosts=("ground", "onboard"),
)
