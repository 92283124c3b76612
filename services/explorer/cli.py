"""``flexhil explorer``: frontier exploration goals (paper §II-B-1)."""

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
    name="explorer",
    help="Explorer: map/update + pose in, explore/goal and explore/status out.",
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
    strategy: Annotated[
        str | None, typer.Option("--strategy", help="paper (closest frontier) or gain")
    ] = None,
) -> None:
    """Run the explorer (profile values overridden by the flags given)."""
    from services.explorer.service import run

    overrides = {"strategy": strategy}
    run_cli("explorer", run, profile, vehicle, mode, connect, listen, log_level, sets,
            overrides={k: v for k, v in overrides.items() if v is not None})
