"""``flexhil slam``: LIDAR-inertial odometry, ``scan`` + ``imu`` in, ``pose/estimate`` out."""

from __future__ import annotations

from common.cli import service_app
from services.slam.spec import SPEC

app = service_app(SPEC.name, SPEC.help, "services.slam.service:run")
