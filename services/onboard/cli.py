"""``flexhil onboard``: the onboard waypoint controller (state machine, PID, MAVLink)."""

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

app = typer.Typer(help="Onboard waypoint state machine: PID velocity control over MAVLink.",
                  add_completion=False)


@app.callback(invoke_without_command=True)
def main(
    profile: ProfileOpt = "sim",
    vehicle: VehicleOpt = None,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    log_level: LogLevelOpt = "INFO",
    sets: SetOpt = None,
    mavlink: Annotated[
        str | None,
        typer.Option("--mavlink", help="MAVLink connection, e.g. udpin:0.0.0.0:14540 or "
                     "/dev/ttyUSB0,921600 (default: the profile's)"),
    ] = None,
    autopilot: Annotated[
        str | None, typer.Option("--autopilot", help="px4 or ardupilot (default: profile's)")
    ] = None,
    stats_path: Annotated[
        str | None, typer.Option("--stats", help="write loop statistics (JSON) here on exit")
    ] = None,
) -> None:
    """Run the onboard service until Ctrl-C (which, in flight, commands a land)."""
    from services.onboard.service import run

    overrides = {"connection": mavlink, "autopilot": autopilot, "stats_path": stats_path}
    run_cli("onboard", run, profile, vehicle, mode, connect, listen, log_level, sets,
            {k: v for k, v in overrides.items() if v is not None})


if __name__ == "__main__":
    app()
