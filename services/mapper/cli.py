"""``flexhil mapper``: the OctoMap-compatible occupancy mapper."""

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
    name="mapper",
    help="Mapper: OctoMap-compatible 3D occupancy map from scans.",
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
    data_dir: Annotated[
        str | None, typer.Option("--data-dir", help="snapshots + journal go to DIR/<vehicle>/")
    ] = None,
    resolution: Annotated[
        float | None, typer.Option("--resolution", help="cell size, m")
    ] = None,
    fresh: Annotated[
        bool, typer.Option("--fresh", help="do not resume: set old snapshot/journal aside")
    ] = False,
) -> None:
    """Run the mapper service (profile values overridden by the flags given)."""
    from services.mapper.service import run

    overrides: dict[str, object] = {"data_dir": data_dir, "resolution_m": resolution}
    if fresh:
        overrides["resume"] = False
    run_cli("mapper", run, profile, vehicle, mode, connect, listen, log_level, sets,
            overrides={k: v for k, v in overrides.items() if v is not None})


if __name__ == "__main__":
    app()
