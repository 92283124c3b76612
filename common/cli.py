"""Shared CLI pieces: the options every service takes, and error-to-exit-code mapping.

Only CLI entry points print or exit; :func:`run_cli` is the one place that turns a
:class:`~common.errors.FlexhilError` into a message and an exit status (2 for configuration
errors, 1 for the rest).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Annotated, Any

import typer
from rich.console import Console

from common.errors import ConfigError, FlexhilError
from common.runtime import ServiceContext, run_service, setup_logging

err_console = Console(stderr=True, soft_wrap=True)
log = logging.getLogger(__name__)

ProfileOpt = Annotated[
    str, typer.Option("--profile", "-p", help="profile name (deploy/profiles/) or YAML path")
]
VehicleOpt = Annotated[
    str | None, typer.Option("--vehicle", help="vehicle name in keys (default: profile's)")
]
ModeOpt = Annotated[
    str | None, typer.Option("--mode", help="Zenoh mode: peer, client or router")
]
ConnectOpt = Annotated[
    list[str] | None, typer.Option("--connect", "-e", help="Zenoh endpoint to connect to")
]
ListenOpt = Annotated[
    list[str] | None, typer.Option("--listen", "-l", help="Zenoh endpoint to listen on")
]
LogLevelOpt = Annotated[str, typer.Option("--log-level", help="DEBUG, INFO, WARNING, ERROR")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="override a profile value: dotted.path=value (repeatable)"),
]

_MODES = ("peer", "client", "router")


def fail(message: str, code: int = 1) -> None:
    """Print an error and exit (CLI only)."""
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


def run_cli(
    service: str,
    body: Callable[[ServiceContext], None],
    profile: str,
    vehicle: str | None = None,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    log_level: str = "INFO",
    sets: list[str] | None = None,
    overrides: dict[str, Any] | None = None,
) -> None:
    """Run a service body from a CLI command, mapping errors to exit codes."""
    setup_logging(log_level)
    if mode is not None and mode not in _MODES:
        fail(f"--mode must be one of {', '.join(_MODES)}, got {mode!r}", 2)
    try:
        run_service(service, body, profile=profile, vehicle=vehicle, mode=mode,
                    connect=connect, listen=listen, sets=sets or (), overrides=overrides)
    except ConfigError as exc:
        fail(str(exc), 2)
    except FlexhilError as exc:
        log.error("%s failed: %s", service, exc)
        fail(f"{service}: {exc}", 1)
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
