"""``flexhil lidar``: the Velodyne VLP-16 driver publishing ``scan``."""

from __future__ import annotations

from typing import Annotated

import typer

from common.cli import service_app
from services.lidar.spec import SPEC


def _options(
    host: Annotated[
        str | None, typer.Option("--host", help="local IPv4 address to bind (0.0.0.0: all)")
    ] = None,
    port: Annotated[
        int | None, typer.Option("--port", help="UDP port of the VLP-16's data packets")
    ] = None,
    stamp_source: Annotated[
        str | None, typer.Option("--stamp-source", help="host (receive time) or sensor "
                                 "(the packets' time past the hour)")
    ] = None,
) -> dict[str, object]:
    """Run the VLP-16 driver (profile values overridden by the flags given)."""
    return {"host": host, "port": port, "stamp_source": stamp_source}


app = service_app(SPEC.name, SPEC.help, "services.lidar.service:run", _options,
                  default_profile="autonomous")
