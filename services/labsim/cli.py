"""``flexhil labsim``: the lab stand-in (emulated drone + Motive-like NatNet server)."""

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
    name="labsim",
    help="Lab stand-in: emulated drone + Motive-like NatNet server (HIL without hardware).",
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback(invoke_without_command=True)
def main(
    profile: ProfileOpt = "hil",
    vehicle: VehicleOpt = None,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    log_level: LogLevelOpt = "INFO",
    sets: SetOpt = None,
    command_port: Annotated[
        int | None, typer.Option("--command-port", help="NatNet command port to listen on")
    ] = None,
    data_port: Annotated[
        int | None, typer.Option("--data-port", help="NatNet data port (multicast target)")
    ] = None,
    multicast: Annotated[
        bool | None,
        typer.Option("--multicast/--unicast", help="stream to the group or to each client"),
    ] = None,
    rate_hz: Annotated[
        float | None, typer.Option("--rate", help="capture rate, Hz")
    ] = None,
    no_vehicle: Annotated[
        bool, typer.Option("--no-vehicle", help="no dynamics/MAVLink: the drone sits still")
    ] = False,
) -> None:
    """Run the lab stand-in (profile values overridden by the flags given)."""
    from services.labsim.service import run

    overrides = {
        "command_port": command_port,
        "data_port": data_port,
        "multicast": multicast,
        "rate_hz": rate_hz,
        "vehicle_enabled": False if no_vehicle else None,
    }
    run_cli("labsim", run, profile, vehicle, mode, connect, listen, log_level, sets,
            overrides={k: v for k, v in overrides.items() if v is not None})
