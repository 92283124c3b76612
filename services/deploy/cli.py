"""``flexhil deploy onboard user@host``: install and start the onboard service on a vehicle."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from common.errors import ConfigError, FlexhilError

console = Console(soft_wrap=True)
err_console = Console(stderr=True, soft_wrap=True)

app = typer.Typer(
    name="deploy",
    help="Deploy flexhil services to a vehicle's onboard computer over ssh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _group() -> None:
    """Deploy flexhil services to a vehicle's onboard computer over ssh."""


def _fail(message: str, code: int) -> None:
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


@app.command("onboard")
def onboard(
    target: Annotated[str, typer.Argument(help="user@host of the onboard computer")],
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="print the steps and change nothing")
    ] = False,
    profile: Annotated[
        str, typer.Option("--profile", "-p", help="profile name or YAML path to install")
    ] = "hil",
    ground_router: Annotated[
        str | None,
        typer.Option(
            "--ground-router",
            help="Zenoh router of the ground station, e.g. tcp/192.168.8.10:7447 "
            "(default: the profile's hosts.ground.address, port 7447)",
        ),
    ] = None,
    prefix: Annotated[
        str | None,
        typer.Option(
            "--prefix",
            help="install under DIR on the target and start with a pid-file launcher "
            "instead of systemd (default /opt/flexhil with systemd when it runs)",
        ),
    ] = None,
    init: Annotated[
        str | None, typer.Option("--init", help="auto, systemd or launcher")
    ] = None,
    port: Annotated[int, typer.Option("--port", help="ssh port")] = 22,
    identity: Annotated[
        str | None, typer.Option("--identity", "-i", help="ssh private key file")
    ] = None,
    ssh_option: Annotated[
        list[str] | None,
        typer.Option("--ssh-option", "-o", help="extra ssh -o Key=Value (repeatable)"),
    ] = None,
    remote_python: Annotated[
        str, typer.Option("--remote-python", help="python interpreter on the target")
    ] = "python3",
    target_python: Annotated[
        str | None,
        typer.Option("--target-python", help="target python version (e.g. 3.11) if not ours"),
    ] = None,
    target_arch: Annotated[
        str | None,
        typer.Option("--target-arch", help="target machine (e.g. aarch64) if not ours"),
    ] = None,
    vehicle: Annotated[
        str | None, typer.Option("--vehicle", help="vehicle name (default: the profile's)")
    ] = None,
    service: Annotated[
        str,
        typer.Option("--service", help="service the unit runs (onboard; others for tests)"),
    ] = "onboard",
    cache: Annotated[
        Path | None, typer.Option("--cache", help="wheelhouse cache directory")
    ] = None,
    connect_timeout_s: Annotated[
        int, typer.Option("--connect-timeout", help="ssh connect timeout, seconds")
    ] = 10,
) -> None:
    """Build the wheel and a wheelhouse, copy them over ssh and start flexhil-onboard."""
    from services.deploy import runner

    stage = Path(tempfile.mkdtemp(prefix="flexhil-deploy-"))
    try:
        opts, templates, profile_text = runner.build_options(
            target,
            profile=profile,
            ground_router=ground_router,
            stage=stage,
            prefix=prefix,
            init=init,
            port=port,
            identity=identity,
            ssh_options=tuple(ssh_option or ()),
            remote_python=remote_python,
            service=service,
            vehicle=vehicle,
            cache=cache or runner.DEFAULT_CACHE,
            target_python=target_python,
            target_arch=target_arch,
            connect_timeout_s=connect_timeout_s,
            dry_run=dry_run,
        )
        steps = runner.plan(opts, templates, profile_text)
        if dry_run:
            console.print(
                f"deployment of {opts.service} to {opts.target.destination} "
                f"(prefix {opts.prefix}, init {opts.init}, router {opts.ground_router}):"
            )
            for i, step in enumerate(steps, 1):
                console.print(f"{i:2d}. [bold]{step.name}[/]: {step.description}", markup=True)
                console.print(f"    {step.render()}", markup=False, highlight=False)
            console.print("dry run: nothing was changed")
            return
        runner.run_steps(steps, echo=lambda s: console.print(s, markup=False, highlight=False))
        console.print(
            f"{opts.service} deployed to {opts.target.destination}:{opts.prefix}, "
            f"connecting to {opts.ground_router}"
        )
    except ConfigError as exc:
        _fail(str(exc), 2)
    except FlexhilError as exc:
        _fail(str(exc), 1)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


if __name__ == "__main__":
    app()
