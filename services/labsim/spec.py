"""Spec of the ``labsim`` service (see :class:`common.spec.ServiceSpec`)."""

from __future__ import annotations

from common.spec import ServiceSpec
from services.labsim.params import Params

# MAVLink and NatNet at the hardware edge; on the bus only the optional ground truth
# (params.publish_truth).
SPEC = ServiceSpec(
    name="labsim",
    help="Lab stand-in: emulated drone + Motive-like NatNet server (HIL without hardware).",
    params=Params,
    cli="services.labsim.cli:app",
    publishes=("pose/truth",),
    subscribes=(),
    hosts=("lab", "ground"),
    heartbeat=("pose/truth",),
)
