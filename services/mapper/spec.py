"""Spec of the ``mapper`` service (see :class:`common.spec.ServiceSpec`)."""

from __future__ import annotations

from common.spec import ServiceSpec
from services.mapper.params import Params

SPEC = ServiceSpec(
    name="mapper",
    help="Mapper: OctoMap-compatible 3D occupancy map from scans.",
    params=Params,
    cli="services.mapper.cli:app",
    publishes=("map/update", "event/storage"),
    # scan/deskewed (posed by SLAM) instead of scan when the profile's pose_source is estimate.
    subscribes=("scan", "scan/deskewed"),
    answers=("map",),
    hosts=("ground", "onboard"),
    replay="services.mapper.replay:rebuild",
)
