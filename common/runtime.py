"""Running a service: profile, logging, bus, clock, signals, and a clean shutdown."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from common.bus import Bus
from common.clock import Clock, make_clock
from common.config import Profile, ZenohConfig, load_profile
from common.errors import ConfigError

log = logging.getLogger(__name__)

LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
#: Marks the log line with a service's publication counts (see :func:`published_counts`).
PUBLISHED_TAG = "published="
#: Marks the log line with a service's subscriptions and what arrived on each
#: (see :func:`subscribed_counts`).
SUBSCRIBED_TAG = "subscribed="
#: Environment variable naming a bus user (e.g. ``supervisor``) whose liveliness token ends this
#: process when it goes away: a service of ``docker-compose.yml`` stops with the mission driver,
#: so that ``docker compose up`` returns when the mission is over (see :func:`stop_when_gone`).
EXIT_WITH_ENV = "FLEXHIL_EXIT_WITH"


def published_counts(bus: Bus) -> dict[str, int]:
    """Messages ``bus`` published per topic (query replies excluded: nobody subscribes them)."""
    with bus.stats._lock:
        counts = {t: s.sent for t, s in bus.stats.topics.items() if s.sent}
    for topic in bus.answered:
        counts.pop(topic, None)
    return counts


def subscribed_counts(bus: Bus) -> dict[str, int]:
    """Messages received per topic ``bus`` subscribed (0 for a topic nothing arrived on)."""
    with bus.stats._lock:
        return {t: (bus.stats.topics[t].received if t in bus.stats.topics else 0)
                for t in bus.subscribed}


def setup_logging(level: str | int = "INFO") -> None:
    """Configure root logging once (stderr), level from argument or ``FLEXHIL_LOG_LEVEL``."""
    level = os.environ.get("FLEXHIL_LOG_LEVEL", level)
    if isinstance(level, str):
        level = level.upper()
    logging.basicConfig(level=level, format=LOG_FORMAT)
    logging.getLogger().setLevel(level)


@dataclass
class ServiceContext:
    """Everything a service body needs; handed to ``services/<svc>/service.py: run(ctx)``."""

    name: str
    profile: Profile
    params: BaseModel
    bus: Bus
    clock: Clock
    stop: threading.Event
    vehicle: str
    overrides: dict[str, Any] = field(default_factory=dict)


def zenoh_with_overrides(
    base: ZenohConfig, mode: str | None = None, connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None, config_file: str | None = None,
) -> ZenohConfig:
    """The profile's Zenoh settings with CLI flags on top (validated).

    With ``config_file`` (``--zenoh-config``) the file replaces the profile's ``zenoh``
    section: its mode and endpoints hold unless ``mode``/``connect``/``listen`` are given.
    """
    if config_file:
        from common.bus import load_config_file

        if not Path(config_file).is_file():
            raise ConfigError(f"--zenoh-config {config_file}: no such file")
        file_mode = json.loads(load_config_file(config_file).get_json("mode") or "null")
        data: dict[str, Any] = {"mode": mode or file_mode or "peer",
                                "connect": list(connect or []), "listen": list(listen or []),
                                "timeout_s": base.timeout_s, "config_file": config_file}
        return ZenohConfig.model_validate(data)
    data = base.model_dump()
    if mode:
        data["mode"] = mode
    if connect:
        data["connect"] = list(connect)
    if listen:
        data["listen"] = list(listen)
    return ZenohConfig.model_validate(data)


def secured_zenoh(prof: Profile, zcfg: ZenohConfig, identity: str,
                  vehicle: str | None = None) -> ZenohConfig:
    """``zcfg`` under the profile's security mode, as ``identity`` (a service name).

    ``off`` (or an explicit config file): unchanged.  ``mtls``: the identity's generated
    config file (certificate, key, CA; created on first use) and ``tls/`` endpoints.
    """
    if prof.security.mode != "mtls" or zcfg.config_file:
        return zcfg
    from common import security

    veh = vehicle or prof.vehicle
    if prof.catalog is not None:
        security.ensure_material(prof, vehicle=veh)
    path = security.client_config_path(prof, identity, veh)
    return zcfg.model_copy(update={
        "config_file": str(path),
        "connect": [security.secure_endpoint(e) for e in zcfg.connect],
        "listen": [security.secure_endpoint(e) for e in zcfg.listen],
    })


def install_stop_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        return

    def _handler(signum: int, _frame: Any) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def stop_when_gone(bus: Bus, service: str, stop: threading.Event,
                   grace_s: float = 5.0) -> Any:
    """Set ``stop`` when ``service``'s liveliness token, once seen, has been gone ``grace_s``.

    Tokens of every vehicle count (``flexhil/*/alive/<service>``), so a router, which serves
    all vehicles, can use it too.  A token that was never seen never stops anything: a process
    started before the one it follows waits for it.  The grace lets the followed process exit
    first (``docker compose up --exit-code-from mission`` reports the first container to stop)
    and forgives a token that comes back.

    Parameters
    ----------
    bus
        An open bus.
    service
        Name of the bus user to follow (``supervisor``: ``flexhil mission``/``up``).
    stop
        The event the process's main loop waits on.
    grace_s
        How long the token must stay gone, s.

    Returns
    -------
    Any
        The liveliness subscriber (closed with the bus).
    """
    import zenoh

    from common import keys

    seen: set[str] = set()
    present: set[str] = set()

    def _gone(key: str) -> None:
        if key not in present:
            log.info("%s went away (%s): stopping", service, key)
            stop.set()

    def _on(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            if not seen:
                log.info("following %s (%s): stopping when it goes", service, key)
            seen.add(key)
            present.add(key)
        elif key in seen:
            present.discard(key)
            timer = threading.Timer(grace_s, _gone, args=(key,))
            timer.daemon = True
            timer.start()

    sub = bus.session.liveliness().declare_subscriber(
        f"{keys.PREFIX}/*/alive/{service}", _on, history=True)
    bus._entities.append(sub)
    return sub


def follow_from_env(bus: Bus, stop: threading.Event,
                    env: Mapping[str, str] | None = None) -> None:
    """:func:`stop_when_gone` for the service named by ``$FLEXHIL_EXIT_WITH``, when set."""
    name = (os.environ if env is None else env).get(EXIT_WITH_ENV, "").strip()
    if name:
        stop_when_gone(bus, name, stop)


def run_service(
    name: str,
    body: Callable[[ServiceContext], None],
    profile: str = "sim",
    vehicle: str | None = None,
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    sets: Sequence[str] = (),
    overrides: dict[str, Any] | None = None,
    stop: threading.Event | None = None,
    zenoh_config: str | None = None,
) -> None:
    """Load the profile, open the bus, run ``body(ctx)`` until stopped, close everything.

    ``overrides`` are service-specific CLI values (e.g. ``{"speed": 4.0}``), merged into the
    service's params where the names match and otherwise left for the body in ``ctx.overrides``.
    """
    prof = load_profile(profile, sets=sets)
    raw_params = dict(prof.service(name).params)
    extra = dict(overrides or {})
    model = type(prof.params_for(name))
    for k in list(extra):
        if k in getattr(model, "model_fields", {}) and extra[k] is not None:
            raw_params[k] = extra.pop(k)
    if raw_params != prof.service(name).params:
        entry = prof.service(name).model_copy(update={"params": raw_params})
        prof = prof.model_copy(update={"services": {**prof.services, name: entry}})
    params = prof.params_for(name)
    veh = vehicle or prof.vehicle
    zcfg = secured_zenoh(prof, zenoh_with_overrides(prof.zenoh, mode, connect, listen,
                                                    zenoh_config), name, veh)
    stop = stop or threading.Event()
    install_stop_signals(stop)
    with Bus(zcfg, vehicle=veh, service=name) as bus:
        follow_from_env(bus, stop)
        clock = make_clock(prof, bus)
        ctx = ServiceContext(name=name, profile=prof, params=params, bus=bus, clock=clock,
                             stop=stop, vehicle=veh, overrides=extra)
        log.info("%s up: profile=%s vehicle=%s zenoh=%s %s", name, prof.name, veh, zcfg.mode,
                 zcfg.connect or zcfg.listen)
        try:
            body(ctx)
        finally:
            stop.set()
            # One machine-readable line: what this process published, per topic (the
            # supervisor checks a recording's counts against it).
            log.info("%s down; %s%s", name, PUBLISHED_TAG, json.dumps(published_counts(bus)))
            # And what it listened to: which topics really reached it (a profile's claim that
            # no simulator topic feeds navigation is checked against this line).
            log.info("%s inputs; %s%s", name, SUBSCRIBED_TAG,
                     json.dumps(subscribed_counts(bus)))
