"""``flexhil world``: scene, LIDAR, IMU, simulated vehicle (sim) or HIL twin."""

from __future__ import annotations

from typing import Annotated

import typer

from common.cli import Launch, service_app
from services.world.spec import SPEC


def _options(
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
    lidar_output: Annotated[
        str | None, typer.Option("--lidar-output", help="scan (publish `scan`) or packets "
                                 "(send VLP-16 UDP packets, for the lidar driver)")
    ] = None,
    lidar_dest: Annotated[
        str | None, typer.Option("--lidar-dest", help="packets: destination HOST:PORT "
                                 "(default 127.0.0.1:2368)")
    ] = None,
) -> Launch:
    """Run the world service (profile values overridden by the flags given)."""
    sets = [f"services.world.params.lidar.model={lidar}"] if lidar is not None else []
    if lidar_output is not None:
        sets.append(f"services.world.params.lidar.output={lidar_output}")
    if lidar_dest is not None:
        host, _, port = lidar_dest.rpartition(":")
        if host:
            sets.append(f"services.world.params.lidar.packets_host={host}")
        sets.append(f"services.world.params.lidar.packets_port={port}")
    return Launch(overrides={"speed": speed, "scene": scene, "seed": seed, "mode": world_mode,
                             "max_sim_time_s": duration}, sets=sets)


app = service_app(SPEC.name, SPEC.help, "services.world.service:run", _options)


if __name__ == "__main__":
    app()
