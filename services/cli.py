"""The ``flexhil`` command: one subcommand per service, plus config, bench, router, up, demo."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Annotated

import typer
import yaml
from rich.console import Console

from common.cli import ConnectOpt, ListenOpt, LogLevelOpt, ProfileOpt, SetOpt, fail
from common.config import load_profile, profile_as_dict
from common.errors import ConfigError, FlexhilError
from common.keys import SERVICES

REPO_ROOT = Path(__file__).resolve().parents[1]
console = Console(soft_wrap=True)

app = typer.Typer(
    name="flexhil",
    help="flexhil: a flexible hardware-in-the-loop architecture for autonomous UAVs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

SERVICE_HELP = {
    "world": "World simulation: scene, LIDAR, IMU, simulated vehicle or HIL twin (pybullet).",
    "mocap": "Mocap bridge: OptiTrack NatNet in, pose/mocap out.",
    "labsim": "Lab stand-in: emulated drone + Motive-like NatNet server (HIL without hardware).",
    "mapper": "Mapper: OctoMap-compatible 3D occupancy map from scans.",
    "explorer": "Explorer: frontier-based exploration goals (paper II-B-1).",
    "global_planner": "Global planner: free path to the goal (paper II-B-2).",
    "local_planner": "Local planner: reactive path deformation (paper II-B-3).",
    "onboard": "Onboard waypoint state machine: PID velocity control over MAVLink.",
    "slam": "SLAM pose estimation from scans and IMU.",
}


def _not_built(name: str, reason: str) -> typer.Typer:
    sub = typer.Typer(help=f"{SERVICE_HELP.get(name, name)} [not built yet]")

    @sub.callback(invoke_without_command=True)
    def _placeholder(
        profile: ProfileOpt = "sim",
        vehicle: Annotated[str | None, typer.Option("--vehicle")] = None,
        mode: Annotated[str | None, typer.Option("--mode")] = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
    ) -> None:
        fail(f"the {name} service is not built yet ({reason})", 3)

    return sub


def _mount_services() -> None:
    for name in SERVICES:
        try:
            mod = importlib.import_module(f"services.{name}.cli")
            sub = mod.app
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith(f"services.{name}"):
                sub = _not_built(name, f"no services/{name}/cli.py")
            else:
                sub = _not_built(name, f"missing dependency {exc.name}")
        except (ImportError, AttributeError) as exc:
            sub = _not_built(name, f"cannot load: {exc}")
        app.add_typer(sub, name=name, help=SERVICE_HELP.get(name))


# ---------------------------------------------------------------------------- config

config_app = typer.Typer(help="Inspect profiles.", no_args_is_help=True)
app.add_typer(config_app, name="config")


@config_app.command("show")
def config_show(profile: ProfileOpt = "sim", sets: SetOpt = None) -> None:
    """Print the resolved profile (file + FLEXHIL_* env + --set) as YAML."""
    try:
        prof = load_profile(profile, sets=sets or ())
        data = profile_as_dict(prof)
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    typer.echo(yaml.safe_dump(data, sort_keys=False), nl=False)


@config_app.command("list")
def config_list() -> None:
    """List the profiles under deploy/profiles/."""
    from common.config import PROFILE_DIR

    for p in sorted(PROFILE_DIR.glob("*.yaml")):
        try:
            prof = load_profile(p)
            console.print(f"{p.stem:12s} pose={prof.pose_source:9s} {prof.description}")
        except ConfigError as exc:
            console.print(f"{p.stem:12s} [red]invalid: {exc}[/]")


# ---------------------------------------------------------------------------- bench

@app.command(
    "bench",
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
)
def bench(ctx: typer.Context, name: Annotated[str, typer.Argument(help="bus, lidar, mapper, "
          "explore, onboard, mocap")]) -> None:
    """Run ``bench/<name>.py`` (pass its flags after the name, e.g. ``--json``)."""
    script = REPO_ROOT / "bench" / f"{name}.py"
    if not script.is_file():
        known = sorted(p.stem for p in (REPO_ROOT / "bench").glob("*.py") if p.stem[0] != "_")
        fail(f"no benchmark {name!r} (known: {', '.join(known)})", 2)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    rc = subprocess.call([sys.executable, str(script), *ctx.args], env=env)
    raise typer.Exit(rc)


# ---------------------------------------------------------------------------- router

@app.command("router")
def router(
    listen: ListenOpt = None,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """Run a Zenoh router (the Python session in router mode) until Ctrl-C/SIGTERM."""
    from common.bus import Router
    from common.runtime import install_stop_signals, setup_logging

    setup_logging(log_level)
    stop = threading.Event()
    install_stop_signals(stop)
    endpoints = list(listen or ["tcp/127.0.0.1:7447"])
    try:
        with Router(endpoints):
            console.print(f"zenoh router listening on {', '.join(endpoints)}")
            while not stop.wait(0.5):
                pass
    except FlexhilError as exc:
        fail(str(exc), 1)


def _mount_optional(module: str, name: str, help_text: str) -> None:
    """Mount ``module``'s typer ``app`` (or its function ``name``) as ``flexhil <name>``."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith(module.rsplit(".", 1)[0]):
            return
        raise
    fn = getattr(mod, name, None)
    if callable(fn) and not isinstance(fn, typer.Typer):
        app.command(name, help=help_text)(fn)
        return
    sub = getattr(mod, "app", None)
    if isinstance(sub, typer.Typer):
        app.add_typer(sub, name=name, help=help_text)


_mount_services()
_mount_optional("services.deploy.cli", "deploy", "Deploy the onboard service to a vehicle.")
_mount_optional("services.supervisor.cli", "up", "Start a profile's services and supervise them.")
_mount_optional("services.supervisor.cli", "demo", "Run the main job: explore a forest in sim.")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
