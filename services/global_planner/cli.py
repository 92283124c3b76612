"""``flexhil global_planner``: free paths to exploration goals (paper §II-B-2)."""

from __future__ import annotations

from typing import Annotated

import typer

from common.cli import (
    ConnectOpt,
    ListenOpt,
    LogLevelOpt,
    ModeOpt,
    ProfileOpt,
    SetOpt,
    VehicleOpt,
    run_cli,
)

app = typer.Typer(
    name="global_planner",
    help="Global planner: explore/goal + map + pose in, path/global or explore/unreachable out.",
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback(invoke_without_command=True)
def main(
    profile: ProfileOpt = "sim",
    vehicle: VehicleOpt = None,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    log_level: LogLevelOpt = "INFO",
    sets: SetOpt = None,
    offside: Annotated[
        float | None, typer.Option("--offside", help="free-space search distance (m)")
    ] = None,
) -> None:
    """Run the global planner (profile values overridden by the flags given)."""
    from services.global_planner.service import run

    overrides = {"offside_m": offside}
    run_cli("global_planner", run, profile, vehicle, mode, connect, listen, log_level, sets,
            overrides={k: v for k, v in overrides.items() if v is not None})
