"""Spec of the ``world`` service (see :class:`common.spec.ServiceSpec`)."""

from __future__ import annotations

from common.spec import ServiceSpec
from common.topics import POSES
from services.world.params import Params

# Sim mode publishes clock, pose/truth, imu, scan and collision events; twin mode
# subscribes the pose its params name (twin.pose_topic) and publishes scan and collision events.
SPEC = ServiceSpec(
    name="world",
    help="World simulation: scene, LIDAR, IMU, simulated vehicle or HIL twin (pybullet).",
    params=Params,
    cli="services.world.cli:app",
    publishes=("clock", "pose/truth", "imu", "scan", "event/collision"),
    subscribes=POSES,
    hosts=("ground",),
    # HIL recordings only: the scans re-cast from the recorded poses (flexhil replay
    # --resimulate, which also rebuilds the map from them).
    replay="services.world.resim:resimulate",
    heartbeat=("clock", "pose/truth"),
)
