"""Liveliness check of running services, light enough for a container healthcheck.

``flexhil status`` and the healthchecks of ``docker-compose.yml`` ask the Zenoh router which
liveliness tokens ``flexhil/<vehicle>/alive/<service>`` are declared.  A healthcheck runs every
few seconds in every container, so this module imports only ``zenoh`` (not the profile, message
or CLI machinery): a check costs about a tenth of a second of CPU instead of half a second.
Run it as ``python -m common.health --service mapper --connect tcp/zenoh-router:7447``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence

from common.errors import BusError, BusTimeout

log = logging.getLogger(__name__)

#: Key of every liveliness token of every vehicle (``common.keys.alive`` writes one of them;
#: spelled out here so this module does not import the topic table).
ALL_TOKENS = "flexhil/*/alive/*"


def alive_tokens(connect: Sequence[str], timeout_s: float = 3.0,
                 mode: str = "client") -> dict[str, set[str]]:
    """The services whose liveliness token is declared, per vehicle.

    Parameters
    ----------
    connect
        Zenoh endpoints to connect to (the router's).
    timeout_s
        Deadline for opening the session and for the liveliness query, each.
    mode
        Zenoh mode of the checking session (``client`` or ``peer``).

    Returns
    -------
    dict[str, set[str]]
        ``{vehicle: {service, ...}}``.

    Raises
    ------
    BusError
        The session could not be opened (no router at ``connect``).
    BusTimeout
        The session did not open within ``timeout_s``.
    """
    import threading

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    box: dict[str, object] = {}

    def _open() -> None:
        try:
            box["session"] = zenoh.open(conf)
        except Exception as exc:  # zenoh raises its own ZError
            box["error"] = exc

    t = threading.Thread(target=_open, daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise BusTimeout(f"no Zenoh session to {list(connect)} within {timeout_s:.1f} s")
    if "error" in box:
        raise BusError(f"cannot open a Zenoh session to {list(connect)}: {box['error']}")
    session = box["session"]
    found: dict[str, set[str]] = {}
    try:
        replies = session.liveliness().get(ALL_TOKENS, timeout=timeout_s)  # type: ignore[attr-defined]
        for reply in replies:
            ok = getattr(reply, "ok", None)
            if ok is None:
                continue
            parts = str(ok.key_expr).split("/")
            if len(parts) == 4:
                found.setdefault(parts[1], set()).add(parts[3])
    finally:
        session.close()  # type: ignore[attr-defined]
    return found


def check(services: Sequence[str], connect: Sequence[str], vehicle: str | None = None,
          timeout_s: float = 3.0, retry_until_s: float = 0.0) -> tuple[bool, set[str]]:
    """Whether every one of ``services`` has its liveliness token declared.

    Parameters
    ----------
    services
        Service names; empty: only check that the router answers.
    connect
        The router's endpoints.
    vehicle
        Vehicle whose tokens count (default: any vehicle).
    timeout_s
        Deadline of one query.
    retry_until_s
        Keep asking for up to this many seconds while something is missing (0: ask once).

    Returns
    -------
    tuple[bool, set[str]]
        All present, and the services found alive.

    Raises
    ------
    BusError
        The router cannot be reached.
    """
    deadline = time.monotonic() + retry_until_s
    while True:
        tokens = alive_tokens(connect, timeout_s=timeout_s)
        alive = (tokens.get(vehicle, set()) if vehicle else
                 set().union(*tokens.values()) if tokens else set())
        ok = set(services) <= alive
        if ok or time.monotonic() >= deadline:
            return ok, alive
        time.sleep(0.5)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m common.health``: exit 0 when every ``--service`` is alive, 1 if not.

    Exit status 1 also when the router cannot be reached (the container is not healthy
    either way); 2 for bad arguments.
    """
    ap = argparse.ArgumentParser(prog="python -m common.health", description=__doc__)
    ap.add_argument("--service", action="append", default=[], help="service name (repeatable)")
    ap.add_argument("--connect", "-e", action="append", default=[],
                    help="router endpoint (default tcp/127.0.0.1:7447)")
    ap.add_argument("--vehicle", default=None, help="vehicle (default: any)")
    ap.add_argument("--timeout", type=float, default=3.0, help="deadline per query, s")
    ap.add_argument("--wait", type=float, default=0.0,
                    help="retry for up to this many seconds while a service is missing")
    args = ap.parse_args(argv)
    try:
        ok, alive = check(args.service, args.connect or ["tcp/127.0.0.1:7447"], args.vehicle,
                          args.timeout, args.wait)
    except BusError as exc:
        print(f"unhealthy: {exc}", file=sys.stderr)
        return 1
    missing = sorted(set(args.service) - alive)
    if ok:
        print("alive: " + (", ".join(sorted(alive)) or "(router only)"))
        return 0
    print(f"unhealthy: no liveliness token for {', '.join(missing)} "
          f"(alive: {', '.join(sorted(alive)) or 'none'})", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
