"""``flexhil local_planner``: reactive path deformation (paper §II-B-3), path/local out."""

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
    name="local_planner",
    help="Local planner: path/global + map/update + pose in, path/local out (>= 2 Hz).",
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
    lookahead: Annotated[
        float | None, typer.Option("--lookahead", help="lookahead distance d (m)")
    ] = None,
    gain: Annotated[float | None, typer.Option("--gain", help="reactive gain r (m)")] = None,
) -> None:
    """Run the local planner (profile values overridden by the flags given)."""
    from services.local_planner.service import run

    overrides = {"lookahead_m": lookahead, "reactive_gain_m": gain}
    run_cli("local_planner", run, profile, vehicle, mode, connect, listen, log_level, sets,
            overrides={k: v for k, v in overrides.items() if v is not None})
