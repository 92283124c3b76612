"""The ``flexhil`` command: one subcommand per service, plus config, topics, bench, router,
status, up, demo, mission, record, replay, view.

The services come from the registry (``services/registry.py``): each spec names its typer app,
imported here; a spec that is not built, or whose app cannot be imported, becomes a command that
exits 3 saying so.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Annotated, Any

import typer
import yaml
from rich.console import Console
from rich.table import Table

from common import topics
from common.cli import (
    ListenOpt,
    LogLevelOpt,
    ProfileOpt,
    SetOpt,
    ZenohConfigOpt,
    fail,
    service_app,
)
from common.config import load_profile, profile_as_dict
from common.errors import ConfigError, FlexhilError
from common.spec import Catalog, ServiceSpec
from services.registry import REGISTRY

#: The checkout this module runs from, when it is one (bench/ lives there, not in the wheel).
REPO_ROOT = Path(__file__).resolve().parents[1]
BENCH_DIR = REPO_ROOT / "bench"
console = Console(soft_wrap=True)

app = typer.Typer(
    name="flexhil",
    help="flexhil: a flexible hardware-in-the-loop architecture for autonomous UAVs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)



def _not_built(spec: ServiceSpec, reason: str) -> typer.Typer:
    return service_app(spec.name, spec.help, None, not_built=reason)


def _mount_services(catalog: Catalog = REGISTRY) -> None:
    for spec in catalog:
        if not spec.built or spec.cli is None:
            sub = _not_built(spec, spec.note or f"no services/{spec.name}/cli.py")
        else:
            try:
                sub = spec.load_cli()
            except ModuleNotFoundError as exc:
                if exc.name and exc.name.startswith(f"services.{spec.name}"):
                    sub = _not_built(spec, f"no services/{spec.name}/cli.py")
                else:
                    sub = _not_built(spec, f"missing dependency {exc.name}")
            except (ImportError, AttributeError) as exc:
                sub = _not_built(spec, f"cannot load: {exc}")
        app.add_typer(sub, name=spec.name, help=spec.help)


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
    """List the profiles (shipped ones, or those of $FLEXHIL_PROFILE_DIR)."""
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
    """Run ``bench/<name>.py`` of a checkout (pass its flags after the name, e.g. ``--json``)."""
    if not BENCH_DIR.is_dir():
        # The benchmarks are not packaged: an installed wheel has no bench/ next to services/.
        fail(f"no benchmarks here: {BENCH_DIR} does not exist (flexhil bench runs from a source "
             "checkout; clone the repository and run it there)", 2)
    script = BENCH_DIR / f"{name}.py"
    if not script.is_file():
        known = sorted(p.stem for p in BENCH_DIR.glob("*.py") if p.stem[0] != "_")
        fail(f"no benchmark {name!r} (known: {', '.join(known)})", 2)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    rc = subprocess.call([sys.executable, str(script), *ctx.args], env=env)
    raise typer.Exit(rc)


# ---------------------------------------------------------------------------- topics

def topic_rows(catalog: Catalog = REGISTRY) -> list[dict[str, Any]]:
    """The topic table with who publishes, subscribes, queries and answers each topic."""
    rows = []
    for t in topics.TABLE:
        roles = catalog.roles(t.name)
        rows.append({
            "topic": t.name,
            "type": t.message.__name__,
            "qos": {"priority": t.qos.priority, "congestion": t.qos.congestion,
                    "express": t.qos.express},
            "publishers": roles["publishes"],
            "subscribers": roles["subscribes"],
            "queriers": roles["queries"],
            "queryables": roles["answers"],
            "limits": {"max_bytes": t.limits.max_bytes, "max_items": t.limits.max_items,
                       "max_str": t.limits.max_str, "rate_hz": t.limits.rate_hz,
                       "burst": t.limits.burst},
            "doc": t.doc,
        })
    return rows


def topic_markdown(catalog: Catalog = REGISTRY) -> str:
    """The topic table as Markdown, as ``docs/architecture.md`` carries it (a test compares)."""
    unbuilt = {s.name for s in catalog.everyone() if not s.built}

    def names(ns: list[str]) -> str:
        return ", ".join(f"{n}*" if n in unbuilt else n for n in ns) or "-"

    lines = ["| topic | type | QoS | cap | publishers | subscribers | get / answers | what |",
             "|---|---|---|---|---|---|---|---|"]
    for r in topic_rows(catalog):
        q = topics.TopicQoS(**r["qos"]).label()
        cap = topics.TopicLimits(**r["limits"]).label()
        query = ", ".join([*(f"{n} (get)" for n in r["queriers"]),
                           *(f"{n} (answers)" for n in r["queryables"])]) or "-"
        lines.append(f"| `{r['topic']}` | `{r['type']}` | {q} | {cap} | "
                     f"{names(r['publishers'])} | {names(r['subscribers'])} | {query} | "
                     f"{r['doc']} |")
    if unbuilt:
        lines += ["", f"\\* not built yet: {', '.join(sorted(unbuilt))}"]
    return "\n".join(lines) + "\n"


@app.command("topics")
def topics_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")]
    = False,
    markdown: Annotated[bool, typer.Option("--markdown", help="print the Markdown table of "
                                           "docs/architecture.md")] = False,
) -> None:
    """Print the topic table: topic, message type, QoS, publishers and subscribers."""
    rows = topic_rows()
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    if markdown:
        typer.echo(topic_markdown(), nl=False)
        return
    unbuilt = {s.name for s in REGISTRY.everyone() if not s.built}

    def names(ns: list[str]) -> str:
        return ", ".join(f"{n}*" if n in unbuilt else n for n in ns) or "-"

    table = Table(title="flexhil topics (keys flexhil/<vehicle>/<topic>)",
                  caption=f"* not built yet: {', '.join(sorted(unbuilt))}" if unbuilt else None)
    for col in ("topic", "type", "QoS", "cap", "publishers", "subscribers",
                "query / queryable"):
        table.add_column(col, overflow="fold")
    for r in rows:
        q = topics.TopicQoS(**r["qos"]).label()
        query = ", ".join([*(f"{n} (get)" for n in r["queriers"]),
                           *(f"{n} (answers)" for n in r["queryables"])])
        table.add_row(r["topic"], r["type"], q, topics.TopicLimits(**r["limits"]).label(),
                      names(r["publishers"]), names(r["subscribers"]), query or "-")
    console.print(table)


# ---------------------------------------------------------------------------- router

@app.command("router")
def router(
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    profile: Annotated[str | None, typer.Option(
        "--profile", "-p", help="take the listener and, under security mode mtls, the TLS "
        "material and access rules from this profile (created on first use)")] = None,
    sets: SetOpt = None,
    alive_for: Annotated[str | None, typer.Option(
        "--alive-for", help="declare the liveliness token flexhil/VEHICLE/alive/router while "
        "running (flexhil up's watchdog follows it)")] = None,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """Run a Zenoh router (the Python session in router mode) until Ctrl-C/SIGTERM.

    Without options: plain TCP on 127.0.0.1:7447.  ``--zenoh-config FILE`` starts from a json5
    Zenoh config (e.g. ``deploy/zenoh/ground-router.json5`` or a generated ``router.json5``);
    ``--profile P`` with ``security.mode: mtls`` uses the profile's generated router config:
    TLS with client certificates on ``tls/<security.interface>:<port>`` and the access rules.
    Access denials are logged (``flexhil.acl``) when the config enables access control.
    """
    from common import security, zenoh_log
    from common.bus import Router, load_config_file
    from common.runtime import follow_from_env, install_stop_signals, setup_logging

    setup_logging(log_level)
    endpoints = list(listen or [])
    cfg_file = zenoh_config
    try:
        if profile is not None:
            prof = load_profile(profile, sets=sets or ())
            if prof.security.mode == "mtls" and cfg_file is None:
                security.ensure_material(prof)
                cfg_file = str(security.router_config_path(prof))
            if not endpoints and cfg_file is None:
                endpoints = [prof.security.router_endpoint]
        acl = False
        shown = endpoints
        if cfg_file is not None:
            base = load_config_file(cfg_file)
            acl = bool((json.loads(base.get_json("access_control")) or {}).get("enabled"))
            shown = endpoints or json.loads(base.get_json("listen/endpoints")) or []
        elif not endpoints:
            endpoints = shown = ["tcp/127.0.0.1:7447"]
        audit = zenoh_log.capture(acl_audit=acl)
        stop = threading.Event()
        install_stop_signals(stop)
        with Router(endpoints, config_file=cfg_file, alive_for=alive_for) as r:
            # $FLEXHIL_EXIT_WITH: docker-compose.yml's router stops with the mission driver.
            follow_from_env(r.bus, stop)
            err = Console(stderr=True, soft_wrap=True)
            err.print(f"zenoh router listening on {shown}"
                      + (f" (config {cfg_file}, access control on)" if acl else
                         f" (config {cfg_file})" if cfg_file else ""))
            sys.stderr.flush()
            while not stop.wait(0.5):
                pass
            if audit is not None and audit.denied:
                err.print(f"access denials: {audit.denied}")
    except ConfigError as exc:
        fail(str(exc), 2)
    except FlexhilError as exc:
        fail(str(exc), 1)


# ---------------------------------------------------------------------------- security

security_app = typer.Typer(help="Zenoh security: CA, per-service certificates, access rules.",
                           no_args_is_help=True)
app.add_typer(security_app, name="security")


@security_app.command("init")
def security_init(
    profile: ProfileOpt = "hil",
    sets: SetOpt = None,
    vehicle: Annotated[str | None, typer.Option(
        "--vehicle", help="vehicle whose identities to issue (default: the profile's)")] = None,
    force: Annotated[bool, typer.Option(
        "--force", help="rotate: a new CA and new keys for everything (redeploy the onboard "
        "afterwards)")] = False,
    host: Annotated[list[str] | None, typer.Option(
        "--host", help="another name or address the router certificate is valid for")] = None,
) -> None:
    """Write the CA, one certificate per service and the router's access rules of a profile."""
    from common import security

    try:
        prof = load_profile(profile, sets=sets or ())
        res = security.init_material(prof, REGISTRY, vehicle=vehicle, force=force,
                                     extra_hosts=tuple(host or ()))
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    except FlexhilError as exc:
        fail(str(exc), 1)
        return
    console.print(f"security material of profile {prof.name} in {res.root}")
    console.print(("new CA; " if res.created_ca else "CA kept; ")
                  + (f"issued {', '.join(res.issued)}" if res.issued else "no new certificate"))
    console.print(f"router config (access rules): {res.root / 'zenoh' / 'router.json5'}")
    if prof.security.mode != "mtls":
        console.print(f"note: profile {prof.name} has security.mode={prof.security.mode}; "
                      "use --security mtls (up/demo) or --set security.mode=mtls")


@security_app.command("rules")
def security_rules(
    profile: ProfileOpt = "hil",
    sets: SetOpt = None,
    vehicle: Annotated[str | None, typer.Option("--vehicle", help="vehicle")] = None,
) -> None:
    """Print the router's access_control section derived from the specs (JSON)."""
    from common import security

    try:
        prof = load_profile(profile, sets=sets or ())
    except ConfigError as exc:
        fail(str(exc), 2)
        return
    veh = vehicle or prof.vehicle
    typer.echo(json.dumps(security.access_control(security.identities(REGISTRY, veh), veh),
                          indent=2))


@app.command("status")
def status(
    service: Annotated[list[str] | None, typer.Option(
        "--service", "-s", help="service that must be alive (repeatable); none: only check "
        "that the router answers")] = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", "-e", help="router endpoint")] = None,
    vehicle: Annotated[str | None, typer.Option(
        "--vehicle", help="vehicle whose tokens count (default: any)")] = None,
    timeout_s: Annotated[float, typer.Option(
        "--timeout", help="deadline of one liveliness query, s")] = 3.0,
    wait_s: Annotated[float, typer.Option(
        "--wait", help="retry for up to this many seconds while a service is missing")] = 0.0,
) -> None:
    """Which services are alive (liveliness tokens); exit 1 if a --service is not.

    The compose healthchecks run the same check as ``python -m common.health``, which skips
    loading this CLI.
    """
    from common.errors import BusError
    from common.health import check

    endpoints = list(connect or ["tcp/127.0.0.1:7447"])
    try:
        ok, alive = check(service or [], endpoints, vehicle, timeout_s, wait_s)
    except BusError as exc:
        fail(str(exc), 1)
        return
    console.print("alive: " + (", ".join(sorted(alive)) or "none"))
    if not ok:
        fail("not alive: " + ", ".join(sorted(set(service or []) - alive)), 1)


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
_mount_optional("services.supervisor.cli", "mission",
                "Drive and record a mission of services started elsewhere (docker compose).")
_mount_optional("services.supervisor.cli", "record", "Record every topic into an MCAP file.")
_mount_optional("services.supervisor.cli", "evaluate",
                "Judge a run's estimated trajectory and map against truth (evo).")
_mount_optional("services.supervisor.cli", "replay",
                "Replay an MCAP recording on the bus, or one service offline.")
_mount_optional("services.supervisor.cli", "view",
                "Live 3D view of the flight in a browser (rerun, offline).")


def main() -> None:
    """Console-script entry point."""
    from common.lifeline import bind_to_parent

    # First: a service started by `flexhil up` must not outlive it (common/lifeline.py).
    bind_to_parent()
    app()


if __name__ == "__main__":
    main()
