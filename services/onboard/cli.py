"""``flexhil onboard``: the onboard waypoint controller (state machine, PID, MAVLink)."""

from __future__ import annotations

from typing import Annotated

import typer

from common.cli import service_app
from services.onboard.spec import SPEC


def _options(
    mavlink: Annotated[
        str | None,
        typer.Option("--mavlink", help="MAVLink connection, e.g. udpin:127.0.0.1:14540 or "
                     "/dev/ttyUSB0,921600 (default: the profile's)"),
    ] = None,
    autopilot: Annotated[
        str | None, typer.Option("--autopilot", help="px4 or ardupilot (default: profile's)")
    ] = None,
    stats_path: Annotated[
        str | None, typer.Option("--stats", help="write loop statistics (JSON) here on exit")
    ] = None,
) -> dict[str, object]:
    """Run the onboard service until Ctrl-C (which, in flight, commands a land)."""
    return {"connection": mavlink, "autopilot": autopilot, "stats_path": stats_path}


app = service_app(SPEC.name, SPEC.help, "services.onboard.service:run", _options)


if __name__ == "__main__":
    app()
