"""What a service is, declared once: :class:`ServiceSpec`, and a :class:`Catalog` of them.

Every service package has ``services/<name>/spec.py`` defining ``SPEC: ServiceSpec``;
``services/registry.py`` lists them.  The top-level CLI mounts their commands from it, the
supervisor starts them in its order, profile validation takes the service names and parameter
models from it (:mod:`common.config` is handed the catalog; ``common`` never imports
``services``), and the topic table's publisher/subscriber columns and the future Zenoh access
rules come from ``publishes``/``subscribes``/``queries``/``answers``.

The dataclass lives in ``common`` so a spec module imports nothing from another service.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel

from common import topics
from common.errors import ConfigError

Host = Literal["ground", "onboard", "lab"]

#: Stands for "every topic of the vehicle" in ``subscribes`` (tools that watch all traffic).
ALL_TOPICS = "**"


@dataclass(frozen=True)
class ServiceSpec:
    """Declaration of one service (or tool) of flexhil.

    Attributes
    ----------
    name
        Service name: ``flexhil <name>``, ``services.<name>`` in profiles, ``alive/<name>``.
    help
        One line for ``flexhil --help``.
    params
        Its pydantic parameter model (``services.<name>.params`` of a profile), or None when it
        takes none yet.
    cli
        ``"module:attribute"`` of its typer app, imported only when the command is mounted (so
        ``flexhil --help`` does not load every service's dependencies); None when not built.
    publishes, subscribes
        Topics it puts / subscribes to (names of :mod:`common.topics`; ``event/collision`` for a
        member of the event family, :data:`ALL_TOPICS` for everything).  A pose topic chosen by
        the profile is listed under each of its possible names.
    queries, answers
        Topics it sends ``get`` on / declares a queryable for (``map``).
    liveliness
        Declares the token ``alive/<name>`` while it runs.
    watches_liveliness
        Subscribes to every ``alive/*`` token of the vehicle (the supervisor).
    sim_clock
        Runs under :func:`common.runtime.run_service`, which subscribes ``clock`` when the
        profile's clock is ``sim``; :meth:`touches` counts that subscription.
    hosts
        Where it may run: ``ground``, ``onboard``, ``lab``.
    built
        False for services that are declared but not implemented yet (their command exits 3).
    note
        Why it is not built, or anything a reader of ``flexhil topics`` should know.
    also_runs
        Helper processes that run under this service's identity (certificate) and declare
        their own ``alive/<name>`` token (the supervisor's recorder).
    replay
        ``"module:function"`` of the service's offline replay, or None: what ``flexhil replay
        FILE --only <name> --out DIR`` runs, without a bus.  It is called as
        ``fn(records, params, out_dir) -> dict`` where ``records`` iterates the recording in
        reception order (each with ``topic``, ``log_time_s`` and ``message()``), ``params`` is
        the service's parameter model as the recorded run resolved it, and the dict says what
        was written.  Loaded like :attr:`cli`, so the replay tool never imports the service.
    heartbeat
        Topics among ``publishes`` it puts at a steady rate whatever its inputs do (the
        world's clock, the onboard's state).  When every one of them it has published since
        its start stays silent for ``watchdog_s`` while the process runs, the supervisor
        takes it for hung and restarts it.  Empty: only the liveliness token is watched (a
        service whose output follows its input would look hung whenever its input stops).
    watchdog_s
        How long the service may go without its liveliness token (once it had one) or its
        heartbeat topics before the supervisor restarts it, s.  The router drops the token of
        a frozen process only when its session lease (10 s) expires, so a hang seen through
        the token alone takes about ``10 + watchdog_s``.
    """

    name: str
    help: str
    params: type[BaseModel] | None = None
    cli: str | None = None
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    answers: tuple[str, ...] = ()
    liveliness: bool = True
    watches_liveliness: bool = False
    sim_clock: bool = True
    hosts: tuple[Host, ...] = ("ground",)
    built: bool = True
    note: str = ""
    replay: str | None = None
    also_runs: tuple[str, ...] = ()
    heartbeat: tuple[str, ...] = ()
    watchdog_s: float = 5.0

    def __post_init__(self) -> None:
        for role in ("publishes", "subscribes", "queries", "answers"):
            for name in getattr(self, role):
                if name == ALL_TOPICS and role == "subscribes":
                    continue
                if topics.find(name) is None:
                    raise ConfigError(f"spec {self.name}: {role} names unknown topic {name!r}")
        if not set(self.heartbeat) <= set(self.publishes):
            raise ConfigError(f"spec {self.name}: heartbeat {list(self.heartbeat)} must be "
                              f"among what it publishes")
        if self.watchdog_s <= 0:
            raise ConfigError(f"spec {self.name}: watchdog_s must be positive")

    def load_cli(self) -> Any:
        """Import and return the typer app named by :attr:`cli`.

        Raises
        ------
        ModuleNotFoundError, ImportError, AttributeError
            As the import does; the top-level CLI turns these into a "not built" command.
        """
        if self.cli is None:
            raise ImportError(f"service {self.name} has no CLI")
        module, _, attr = self.cli.partition(":")
        return getattr(importlib.import_module(module), attr or "app")

    def load_replay(self) -> Any:
        """Import and return the function named by :attr:`replay`.

        Raises
        ------
        ConfigError
            The service has no offline replay.
        ModuleNotFoundError, ImportError, AttributeError
            As the import does.
        """
        if self.replay is None:
            raise ConfigError(f"service {self.name} has no offline replay")
        module, _, attr = self.replay.partition(":")
        return getattr(importlib.import_module(module), attr)

    def touches(self, topic: str) -> dict[str, bool]:
        """Which roles this spec has on the table row of ``topic``."""
        row = topics.lookup(topic)

        def _has(names: Iterable[str], all_ok: bool = False) -> bool:
            return any((all_ok and n == ALL_TOPICS) or topics.find(n) is row for n in names)

        return {
            "publishes": _has(self.publishes),
            "subscribes": _has(self.subscribes, all_ok=True)
            or (self.sim_clock and row.name == "clock"),
            "queries": _has(self.queries),
            "answers": _has(self.answers),
        }


class Catalog:
    """An ordered collection of specs; what :mod:`common.config` validates profiles against.

    Parameters
    ----------
    services
        Services a profile may list, in start order (producers first, vehicle side last).
    tools
        Bus users that are not profile services (the supervisor): they appear in the topic
        table but not in profiles.
    """

    def __init__(self, services: Sequence[ServiceSpec], tools: Sequence[ServiceSpec] = ()) -> None:
        self.services: tuple[ServiceSpec, ...] = tuple(services)
        self.tools: tuple[ServiceSpec, ...] = tuple(tools)
        seen: set[str] = set()
        for s in (*self.services, *self.tools):
            if s.name in seen:
                raise ConfigError(f"service {s.name!r} is declared twice")
            seen.add(s.name)
        self._by_name = {s.name: s for s in (*self.services, *self.tools)}

    def names(self) -> tuple[str, ...]:
        """Service names in start order (tools excluded)."""
        return tuple(s.name for s in self.services)

    def __iter__(self) -> Iterator[ServiceSpec]:
        return iter(self.services)

    def __contains__(self, name: object) -> bool:
        return any(s.name == name for s in self.services)

    def get(self, name: str) -> ServiceSpec:
        """The spec of a service or tool; unknown names raise :class:`ConfigError`."""
        try:
            return self._by_name[name]
        except KeyError:
            raise ConfigError(f"unknown service {name!r}; known: {list(self.names())}") from None

    def params_model(self, name: str) -> type[BaseModel] | None:
        """The parameter model of service ``name`` (None: it takes no parameters)."""
        return self.get(name).params

    def everyone(self) -> tuple[ServiceSpec, ...]:
        """Services then tools."""
        return (*self.services, *self.tools)

    def roles(self, topic: str) -> dict[str, list[str]]:
        """``{"publishes": [names], "subscribes": [...], ...}`` of the row of ``topic``."""
        out: dict[str, list[str]] = {"publishes": [], "subscribes": [], "queries": [],
                                     "answers": []}
        for spec in self.everyone():
            for role, yes in spec.touches(topic).items():
                if yes:
                    out[role].append(spec.name)
        return out
