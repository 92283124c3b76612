"""``flexhil world``: scene, LIDAR, IMU, simulated vehicle (sim) or HIL twin."""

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
    name="world",
    help="World simulation: scene, LIDAR, IMU, simulated vehicle or HIL twin (pybullet).",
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
    speed: Annotated[
        float | None,
        typer.Option("--speed", help="sim: run K times faster than real time (0: flat out)"),
    ] = None,
    scene: Annotated[
        str | None, typer.Option("--scene", help="scene preset name or YAML/OBJ/STL/PLY path")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="sensor noise seed")] = None,
    lidar: Annotated[
        str | None, typer.Option("--lidar", help="vlp16, hokuyo-slipring or generic")
    ] = None,
    world_mode: Annotated[
        str | None, typer.Option("--world-mode", help="auto, sim or twin (default: profile)")
    ] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="sim: stop after this much sim time, s")
    ] = None,
) -> None:
    """Run the world service (profile values overridden by the flags given)."""
    from services.world.service import run

    extra = list(sets or [])
    if lidar is not None:
        extra.append(f"services.world.params.lidar.model={lidar}")
    overrides = {"speed": speed, "scene": scene, "seed": seed, "mode": world_mode,
                 "max_sim_time_s": duration}
    run_cli("world", run, profile, vehicle, mode, connect, listen, log_level, extra,
            overrides={k: v for k, v in overrides.items() if v is not None})


if __name__ == "__main__":
    app()
