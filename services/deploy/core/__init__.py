"""Pure planning of an onboard deployment: targets, rendered files and the list of steps."""

from __future__ import annotations

from services.deploy.core.plan import (
    DeployOptions,
    SshTarget,
    Step,
    base_dependencies,
    parse_endpoint,
    parse_target,
    plan_deploy,
    render_launcher,
    render_unit,
    render_zenoh_client,
    service_command,
    strip_json5_comments,
)

__all__ = [
    "DeployOptions",
    "SshTarget",
    "Step",
    "base_dependencies",
    "parse_endpoint",
    "parse_target",
    "plan_deploy",
    "render_launcher",
    "render_unit",
    "render_zenoh_client",
    "service_command",
    "strip_json5_comments",
]
