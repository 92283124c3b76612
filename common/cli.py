"""Shared CLI pieces: the service command factory, the common options, exit codes.

Every service's ``cli.py`` is one call to :func:`service_app`: the options every service takes
(``--profile``, ``--vehicle``, ``--mode``, ``--connect``, ``--listen``, ``--zenoh-config``,
``--connect-timeout``, ``--log-level``, ``--set``) are declared here once, the service declares
only its own extra options as the parameters of a small function that turns them into
overrides::

    def _options(
        strategy: Annotated[str | None, typer.Option("--strategy", help="...")] = None,
    ) -> dict[str, object]:
        return {"strategy": strategy}

    app = service_app("explorer", SPEC.help, "services.explorer.service:run", _options)

Only CLI entry points print or exit; :func:`run_cli` is the one place that turns a
:class:`~common.errors.FlexhilError` into a message and an exit status (2 for configuration
errors, 1 for the rest, 3 for a service that is not built yet, 130 for Ctrl-C).
"""

from __future__ import annotations

import importlib
import inspect
import logging
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

import typer
from rich.console import Console

from common.errors import ConfigError, FlexhilError
from common.runtime import ServiceContext, run_service, setup_logging

err_console = Console(stderr=True, soft_wrap=True)
log = logging.getLogger(__name__)

ProfileOpt = Annotated[
    str, typer.Option("--profile", "-p", help="profile name (common/data/profiles/) or YAML path")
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
ZenohConfigOpt = Annotated[
    str | None, typer.Option(
        "--zenoh-config", help="json5 Zenoh config file to start from (TLS, access rules, "
        "limits; e.g. deploy/zenoh/*.json5); --mode/--connect/--listen still override it")
]
ConnectTimeoutOpt = Annotated[
    float | None, typer.Option(
        "--connect-timeout", min=0.001, metavar="S",
        help="give up after S seconds without a Zenoh router (exit 1 naming the endpoint); "
        "default: the profile's zenoh.connect_timeout_s, else wait forever, retrying with "
        "backoff")
]
LogLevelOpt = Annotated[str, typer.Option("--log-level", help="DEBUG, INFO, WARNING, ERROR")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="override a profile value: dotted.path=value (repeatable)"),
]

_MODES = ("peer", "client", "router")
#: Exit status of a command whose service is declared but not built.
NOT_BUILT = 3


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
    zenoh_config: str | None = None,
    connect_timeout_s: float | None = None,
) -> None:
    """Run a service body from a CLI command, mapping errors to exit codes."""
    setup_logging(log_level)
    if mode is not None and mode not in _MODES:
        fail(f"--mode must be one of {', '.join(_MODES)}, got {mode!r}", 2)
    try:
        run_service(service, body, profile=profile, vehicle=vehicle, mode=mode,
                    connect=connect, listen=listen, sets=sets or (), overrides=overrides,
                    zenoh_config=zenoh_config, connect_timeout_s=connect_timeout_s)
    except ConfigError as exc:
        fail(str(exc), 2)
    except FlexhilError as exc:
        log.error("%s failed: %s", service, exc)
        fail(f"{service}: {exc}", 1)
    except KeyboardInterrupt:
        raise typer.Exit(130) from None


# ---------------------------------------------------------------------------- factory


@dataclass
class Launch:
    """What a service's extra options turn into.

    Attributes
    ----------
    overrides
        Service-specific values (``None`` values are dropped: "flag not given"); merged into
        the service's params where the names match, else left in ``ctx.overrides``.
    sets
        Extra ``dotted.path=value`` profile overrides, applied after the user's ``--set``.
    """

    overrides: dict[str, Any] = field(default_factory=dict)
    sets: list[str] = field(default_factory=list)


Body = Callable[[ServiceContext], None]
OptionsFn = Callable[..., "Launch | dict[str, Any] | None"]


def _common_parameters(default_profile: str) -> list[inspect.Parameter]:
    kw = inspect.Parameter.KEYWORD_ONLY

    def p(name: str, annotation: Any, default: Any) -> inspect.Parameter:
        return inspect.Parameter(name, kw, default=default, annotation=annotation)

    return [
        p("profile", ProfileOpt, default_profile),
        p("vehicle", VehicleOpt, None),
        p("mode", ModeOpt, None),
        p("connect", ConnectOpt, None),
        p("listen", ListenOpt, None),
        p("zenoh_config", ZenohConfigOpt, None),
        p("connect_timeout", ConnectTimeoutOpt, None),
        p("log_level", LogLevelOpt, "INFO"),
        p("sets", SetOpt, None),
    ]


_COMMON_NAMES = ("profile", "vehicle", "mode", "connect", "listen", "zenoh_config",
                 "connect_timeout", "log_level", "sets")


def _resolve_body(body: str | Body) -> Body:
    if callable(body):
        return body
    module, _, attr = body.partition(":")
    return getattr(importlib.import_module(module), attr or "run")


def service_app(
    name: str,
    help: str,
    body: str | Body | None,
    options: OptionsFn | None = None,
    default_profile: str = "sim",
    not_built: str | None = None,
) -> typer.Typer:
    """The typer app of a service: the common options plus ``options``'s own.

    Parameters
    ----------
    name
        Service name (its section of the profile, its liveliness token).
    help
        One line for ``--help``.
    body
        The service body ``run(ctx)``, or ``"module:function"`` naming it; imported only when
        the command runs, so ``--help`` does not load the service's dependencies.
    options
        A function whose parameters are the service's extra typer options (``Annotated``
        style, with defaults) and which returns a :class:`Launch` or just the overrides dict.
        Its parameter names must not be those of the common options.
    default_profile
        ``--profile`` default.
    not_built
        When given, the command takes the common options and exits 3 saying the service is not
        built yet, with this reason.

    Returns
    -------
    typer.Typer
        App with one callback (``invoke_without_command``) taking every option.
    """
    app = typer.Typer(name=name, help=help, add_completion=False, pretty_exceptions_enable=False)
    extra: list[inspect.Parameter] = []
    if options is not None:
        # Real objects, not the strings "from __future__ import annotations" leaves, so typer
        # can read them off the combined signature below.
        hints = typing.get_type_hints(options, include_extras=True)
        for prm in inspect.signature(options).parameters.values():
            if prm.name in _COMMON_NAMES:
                raise TypeError(f"{name}: option {prm.name!r} clashes with a common option")
            extra.append(prm.replace(kind=inspect.Parameter.KEYWORD_ONLY,
                                     annotation=hints.get(prm.name, prm.annotation)))
    params = [*_common_parameters(default_profile), *extra]

    def command(**kwargs: Any) -> None:
        common = {k: kwargs.pop(k) for k in _COMMON_NAMES}
        if not_built is not None or body is None:
            fail(f"the {name} service is not built yet ({not_built or 'no body'})", NOT_BUILT)
            return
        launch = options(**kwargs) if options is not None else None
        if isinstance(launch, dict):
            launch = Launch(overrides=launch)
        launch = launch or Launch()
        run_cli(
            name, _resolve_body(body), common["profile"], common["vehicle"], common["mode"],
            common["connect"], common["listen"], common["log_level"],
            [*(common["sets"] or []), *launch.sets],
            overrides={k: v for k, v in launch.overrides.items() if v is not None},
            zenoh_config=common["zenoh_config"], connect_timeout_s=common["connect_timeout"],
        )

    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    command.__doc__ = (options.__doc__ if options is not None and options.__doc__ else
                       f"Run the {name} service (profile values overridden by the flags given).")
    if not_built is not None:
        command.__doc__ = f"{help} [not built yet]"
    command.__name__ = name
    app.callback(invoke_without_command=True)(command)
    return app
