"""Typed publish/subscribe/query over Zenoh.

A :class:`Bus` is one Zenoh session for one service of one vehicle.  It builds every key through
:mod:`common.keys`, encodes and decodes through :mod:`common.codec`, picks QoS from the topic
table (:mod:`common.topics`; pose, setpoints and commands: real-time priority, express, never
dropped; scans and snapshot replies: data priority, dropped under congestion; map deltas: data
priority, never dropped), declares the service's liveliness token, and keeps per-topic
counters.  A payload that fails to decode is logged with its key and counted; it never reaches
service code and never kills the service.
"""

from __future__ import annotations

import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from common import keys, topics
from common.codec import check_size, decode, encode
from common.config import ZenohConfig
from common.errors import BusError, BusInterrupted, BusTimeout, DecodeError
from common.messages import Message, type_for_topic

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

@dataclass(frozen=True)
class QoS:
    """Zenoh publication settings for a topic."""

    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    express: bool


_PRIORITY = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "data": zenoh.Priority.DATA,
}
_CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}


def qos_for(topic: str) -> QoS:
    """QoS of a topic, from the topic table (:mod:`common.topics`), as Zenoh settings."""
    q = topics.qos_of(topic)
    return QoS(_PRIORITY[q.priority], _CONGESTION[q.congestion], q.express)


@dataclass
class TopicStats:
    """Counters of one topic on this bus."""

    sent: int = 0
    received: int = 0
    decode_errors: int = 0
    #: Samples dropped by the topic's rate limit (:class:`common.topics.TopicLimits`).
    rate_limited: int = 0
    callback_errors: int = 0
    last_error: str = ""
    last_rx_wall: float = 0.0


def undeclare_quietly(entity: Any) -> None:
    """Undeclare a Zenoh subscriber, publisher or token (None: nothing), ignoring failures:
    at shutdown the session may be closing already."""
    if entity is None:
        return
    try:
        entity.undeclare()
    except Exception:  # the session may be closing already
        pass


@dataclass
class BusStats:
    """Counters of every topic on this bus, thread-safe."""

    topics: dict[str, TopicStats] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def of(self, topic: str) -> TopicStats:
        with self._lock:
            return self.topics.setdefault(topic, TopicStats())

    @property
    def decode_errors(self) -> int:
        with self._lock:
            return sum(t.decode_errors for t in self.topics.values())

    @property
    def last_error(self) -> str:
        with self._lock:
            errs = [t.last_error for t in self.topics.values() if t.last_error]
        return errs[-1] if errs else ""


def load_config_file(path: str) -> zenoh.Config:
    """A json5 Zenoh config file as a ``zenoh.Config`` (:class:`BusError` when invalid)."""
    try:
        return zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh raises ZError on a bad file
        raise BusError(f"cannot load the Zenoh config {path}: {exc}") from None


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """Translate a :class:`ZenohConfig` into a ``zenoh.Config``.

    With ``cfg.config_file`` the file is the base (TLS material, access rules, limits) and the
    mode and any endpoints of ``cfg`` are written over it.
    """
    conf = load_config_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    if cfg.config_file:
        return conf
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    if cfg.mode != "router":
        # Peers should not gossip-connect to each other behind the router's back: keep the
        # topology the profile describes.
        conf.insert_json5("scouting/gossip/enabled", json.dumps(cfg.mode == "peer"))
    return conf


#: Backoff of a client waiting for its router (:meth:`Bus.open` with ``wait``): first and
#: longest pause between attempts, s.  5 s bounds how late a service notices its router.
BACKOFF_FIRST_S = 0.2
BACKOFF_MAX_S = 5.0
#: A client still waiting logs one line this often, s (not one per attempt).
WAIT_LOG_EVERY_S = 30.0


class _OpenAttempt:
    """One ``zenoh.open`` in a thread, so the caller can give up on it and still not leak it."""

    def __init__(self, conf: zenoh.Config) -> None:
        self.session: zenoh.Session | None = None
        self.error: Exception | None = None
        self._abandoned = False
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, args=(conf,), name="zenoh-open",
                                        daemon=True)
        self._thread.start()

    def _run(self, conf: zenoh.Config) -> None:
        try:
            session = zenoh.open(conf)
        except Exception as exc:  # zenoh raises ZError on bad endpoints or no router
            self.error = exc
            return
        with self._lock:
            abandoned = self._abandoned
            if not abandoned:
                self.session = session
        if abandoned:
            try:
                session.close()
            except Exception:
                pass

    def join(self, timeout_s: float) -> bool:
        """Whether the attempt has ended (opened or failed) within ``timeout_s``."""
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def abandon(self) -> None:
        """The caller gave up: a session that opens after this is closed at once."""
        with self._lock:
            self._abandoned = True
            session, self.session = self.session, None
        if session is not None:
            try:
                session.close()
            except Exception:
                pass


def _connect_endpoints(conf: zenoh.Config) -> list[str]:
    try:
        eps = json.loads(conf.get_json("connect/endpoints") or "[]")
    except Exception:  # an odd config shape: the caller's own list is used instead
        return []
    if isinstance(eps, dict):  # per-mode endpoints
        eps = eps.get("client", [])
    return [str(e) for e in eps] if isinstance(eps, list) else []


def _short_error(exc: Exception) -> str:
    # Zenoh's messages end with the Rust source location of the error: noise in a log line.
    return re.sub(r"\s+at \S+\.rs:\d+\.?$", "", str(exc)).strip()


class _Bucket:
    """Token bucket: ``rate_hz`` on average, ``burst`` in a row (thread-safe)."""

    def __init__(self, rate_hz: float, burst: int) -> None:
        self.rate = float(rate_hz)
        self.capacity = float(max(1, burst))
        self.tokens = self.capacity
        self.last: float | None = None
        self._lock = threading.Lock()

    def take(self, now: float) -> bool:
        with self._lock:
            if self.last is not None:
                self.tokens = min(self.capacity, self.tokens + (now - self.last) * self.rate)
            self.last = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return True
            return False


class Publisher:
    """A declared publisher of one topic; ``put`` encodes and sends."""

    def __init__(self, bus: Bus, topic: str) -> None:
        self._bus = bus
        self.topic = topic
        self.key = keys.key(bus.vehicle, topic)
        q = qos_for(topic)
        self._pub = bus.session.declare_publisher(
            self.key, priority=q.priority, congestion_control=q.congestion, express=q.express
        )
        self._stats = bus.stats.of(topic)

    def put(self, msg: Message) -> None:
        """Encode and publish ``msg``."""
        self._pub.put(encode(msg))
        self._stats.sent += 1

    def undeclare(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # session may already be closed
            pass


class Bus:
    """One Zenoh session of one service; use as a context manager.

    Parameters
    ----------
    zenoh_cfg
        Mode and endpoints.
    vehicle
        ``<vehicle>`` chunk of every key.
    service
        When given, the liveliness token ``alive/<service>`` is declared while the bus is open.
    """

    def __init__(
        self, zenoh_cfg: ZenohConfig | None = None, vehicle: str = keys.DEFAULT_VEHICLE,
        service: str | None = None,
    ) -> None:
        self.cfg = zenoh_cfg or ZenohConfig()
        self.vehicle = keys.check_vehicle(vehicle)
        self.service = service
        self.stats = BusStats()
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, Publisher] = {}
        self._entities: list[Any] = []
        self._token: Any = None
        self._lock = threading.Lock()
        #: Topics this bus answers queries on (their ``sent`` counts replies, not puts).
        self.answered: set[str] = set()
        #: Topics this bus subscribed, in order (a service's inputs, as it really ran).
        self.subscribed: list[str] = []

    # ------------------------------------------------------------------ lifecycle

    def open(self, wait: bool = False, stop: threading.Event | None = None) -> Bus:
        """Open the session and declare the liveliness token.

        Parameters
        ----------
        wait
            Wait for the router like a daemon (see :meth:`_open_waiting`): a client retries
            with a capped exponential backoff until it connects, ``stop`` is set or
            ``cfg.connect_timeout_s`` passes (services, :func:`common.runtime.run_service`).
            Without it, one attempt with the deadline ``cfg.timeout_s`` (tools, tests).  Peers
            and routers need no router and always make one attempt.
        stop
            Set by a signal handler or the caller: stop waiting.

        Raises
        ------
        BusError
            One attempt failed (``wait`` off), or the Zenoh config is invalid.
        BusTimeout
            The attempt, or with ``wait`` the whole wait (``cfg.connect_timeout_s``), passed
            its deadline; the message names the endpoints.
        BusInterrupted
            ``stop`` was set while waiting.
        """
        if self._session is not None:
            return self
        conf = zenoh_config(self.cfg)
        if wait and self.cfg.mode == "client":
            self._session = self._open_waiting(conf, stop)
        else:
            self._session = self._attempt(conf, self.cfg.timeout_s)
        if self.service:
            self._token = self._session.liveliness().declare_token(
                keys.alive(self.vehicle, self.service)
            )
        log.debug("bus open: mode=%s connect=%s listen=%s", self.cfg.mode, self.cfg.connect,
                  self.cfg.listen)
        return self

    def _attempt(self, conf: zenoh.Config, timeout_s: float) -> zenoh.Session:
        attempt = _OpenAttempt(conf)
        if not attempt.join(timeout_s):
            attempt.abandon()
            raise BusTimeout(f"opening the Zenoh session took longer than {timeout_s} s")
        if attempt.error is not None:
            raise BusError(f"cannot open Zenoh session ({self.cfg.mode}, connect="
                           f"{self.cfg.connect}, listen={self.cfg.listen}): {attempt.error}")
        assert attempt.session is not None
        return attempt.session

    def _open_waiting(self, conf: zenoh.Config, stop: threading.Event | None) -> zenoh.Session:
        """Connect a client to its router, however long the router takes to come up.

        Each attempt fails fast (Zenoh's own ``connect/timeout_ms`` forced to 0: a config
        file's ``-1`` would block inside ``zenoh.open``, deaf to ``stop`` and silent), then
        waits ``BACKOFF_FIRST_S`` doubling to ``BACKOFF_MAX_S``.  The first failure is logged,
        then one line every ``WAIT_LOG_EVERY_S``.
        """
        conf.insert_json5("connect/timeout_ms", "0")
        endpoints = _connect_endpoints(conf) or list(self.cfg.connect)
        where = ", ".join(endpoints) or "(no connect endpoint)"
        limit = self.cfg.connect_timeout_s
        started = time.monotonic()
        deadline = math.inf if limit is None else started + limit
        stop = stop or threading.Event()
        delay = BACKOFF_FIRST_S
        attempts = 0
        next_log = started
        last_error = ""
        while True:
            attempts += 1
            attempt = _OpenAttempt(conf)
            attempt_end = min(deadline, time.monotonic() + self.cfg.timeout_s)
            while not attempt.join(0.1):
                if stop.is_set() or time.monotonic() >= attempt_end:
                    break
            if attempt.session is not None:
                if attempts > 1:
                    log.info("connected to the Zenoh router at %s after %.1f s (%d attempts)",
                             where, time.monotonic() - started, attempts)
                return attempt.session
            if attempt.error is None:
                # Still in zenoh.open (a handshake stuck on a stalled link): give it up; should
                # it succeed later, its session is closed.
                attempt.abandon()
                last_error = "the session handshake did not finish"
            else:
                last_error = _short_error(attempt.error)
            now = time.monotonic()
            if stop.is_set():
                raise BusInterrupted(f"stopped while waiting for the Zenoh router at {where}")
            if now >= deadline:
                raise BusTimeout(
                    f"no Zenoh router reachable at {where} within {limit:g} s "
                    f"({attempts} attempt{'s' if attempts > 1 else ''}; last error: "
                    f"{last_error})")
            if now >= next_log:
                if attempts == 1:
                    log.warning("no Zenoh router at %s yet (%s): retrying, %g s apart "
                                "doubling to %g s, %s", where, last_error, BACKOFF_FIRST_S,
                                BACKOFF_MAX_S,
                                "until it answers" if limit is None else f"for {limit:g} s")
                else:
                    log.warning("still no Zenoh router at %s after %.0f s (%d attempts; %s)",
                                where, now - started, attempts, last_error)
                next_log = now + WAIT_LOG_EVERY_S
            if stop.wait(min(delay, max(0.0, deadline - now))):
                raise BusInterrupted(f"stopped while waiting for the Zenoh router at {where}")
            delay = min(BACKOFF_MAX_S, delay * 2.0)

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        session, self._session = self._session, None
        if session is None:
            return
        for ent in [*self._publishers.values(), *self._entities, self._token]:
            undeclare_quietly(ent)
        self._publishers.clear()
        self._entities.clear()
        try:
            session.close()
        except Exception as exc:
            log.debug("closing zenoh session: %s", exc)

    def __enter__(self) -> Bus:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise BusError("the bus is not open")
        return self._session

    # ------------------------------------------------------------------ pub/sub

    def publisher(self, topic: str) -> Publisher:
        """The (cached) publisher of ``topic``."""
        with self._lock:
            pub = self._publishers.get(topic)
            if pub is None:
                pub = self._publishers[topic] = Publisher(self, topic)
            return pub

    def publish(self, topic: str, msg: Message) -> None:
        """Publish ``msg`` on ``topic`` (through the cached publisher)."""
        self.publisher(topic).put(msg)

    def put_raw(self, topic: str, payload: bytes) -> None:
        """Publish raw bytes (tests and tools; services use :meth:`publish`)."""
        self.session.put(keys.key(self.vehicle, topic), payload)

    def subscribe(
        self, topic: str, callback: Callable[[Any], None], msg_type: type[M] | None = None
    ) -> Any:
        """Call ``callback(msg)`` for every valid message on ``topic``.

        ``topic`` may be ``event/*`` for every event.  Undecodable payloads are logged with the
        key and counted in :attr:`stats`; exceptions raised by ``callback`` are logged and
        counted, never propagated into Zenoh's thread.
        """
        if topic == "event/*":
            key_expr = keys.all_events(self.vehicle)
            expected: type[Message] = msg_type or type_for_topic("event/x")
        else:
            key_expr = keys.key(self.vehicle, topic)
            expected = msg_type or type_for_topic(topic)
        stats = self.stats.of(topic)
        if topic not in self.subscribed:
            self.subscribed.append(topic)
        limits = topics.limits_of(topic)
        bucket = _Bucket(limits.rate_hz, limits.burst) if limits.rate_hz else None

        def _on_sample(sample: zenoh.Sample) -> None:
            if bucket is not None and not bucket.take(time.monotonic()):
                stats.rate_limited += 1
                if stats.rate_limited in (1, 10, 100) or stats.rate_limited % 1000 == 0:
                    log.warning("rate limit of %s (%g/s, burst %d): dropped %d so far",
                                sample.key_expr, limits.rate_hz, limits.burst,
                                stats.rate_limited)
                return
            try:
                # The cap first, on Zenoh's length: an oversized payload is never copied.
                check_size(len(sample.payload), limits, str(sample.key_expr))
                msg = decode(sample.payload.to_bytes(), expected, limits,
                             str(sample.key_expr))
            except DecodeError as exc:
                stats.decode_errors += 1
                stats.last_error = f"{sample.key_expr}: {exc}"
                log.warning("dropped payload on %s: %s", sample.key_expr, exc)
                return
            stats.received += 1
            stats.last_rx_wall = time.time()
            try:
                callback(msg)
            except Exception as exc:
                stats.callback_errors += 1
                stats.last_error = f"{sample.key_expr}: handler failed: {exc!r}"
                log.exception("handler for %s failed", sample.key_expr)

        sub = self.session.declare_subscriber(key_expr, _on_sample)
        self._entities.append(sub)
        return sub

    def subscribe_raw(self, callback: Callable[[str, bytes], None], pattern: str = "**") -> Any:
        """Call ``callback(topic, payload)`` for every sample under ``flexhil/<vehicle>/``.

        For tools (supervisor rates, recorders) that look at traffic without decoding it all.
        """
        prefix = f"{keys.PREFIX}/{self.vehicle}/"

        def _on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            try:
                callback(k[len(prefix):] if k.startswith(prefix) else k,
                         sample.payload.to_bytes())
            except Exception:
                log.exception("raw handler for %s failed", k)

        sub = self.session.declare_subscriber(prefix + pattern, _on_sample)
        self._entities.append(sub)
        return sub

    # ------------------------------------------------------------------ query

    def queryable(self, topic: str, handler: Callable[[str], Message]) -> Any:
        """Answer ``get`` on ``topic`` with ``handler(parameters)``'s message."""
        key_expr = keys.key(self.vehicle, topic)
        stats = self.stats.of(topic)
        self.answered.add(topic)

        def _on_query(query: zenoh.Query) -> None:
            try:
                msg = handler(str(query.parameters))
                query.reply(key_expr, encode(msg))
                stats.sent += 1
            except Exception as exc:
                stats.callback_errors += 1
                stats.last_error = f"query {key_expr}: {exc!r}"
                log.exception("query handler for %s failed", key_expr)
                try:
                    query.reply_err(str(exc).encode())
                except Exception:
                    pass

        q = self.session.declare_queryable(key_expr, _on_query)
        self._entities.append(q)
        return q

    def get(
        self, topic: str, msg_type: type[M] | None = None, timeout_s: float = 2.0,
        parameters: str = "",
    ) -> M:
        """Query ``topic`` and return the first valid reply.

        Raises
        ------
        BusTimeout
            No valid reply within ``timeout_s``.
        """
        expected = msg_type or type_for_topic(topic)
        key_expr = keys.key(self.vehicle, topic)
        selector = f"{key_expr}?{parameters}" if parameters else key_expr
        errors: list[str] = []
        deadline = time.monotonic() + timeout_s
        replies = self.session.get(selector, timeout=timeout_s)
        for reply in replies:
            if time.monotonic() > deadline + 1.0:
                break
            if reply.ok is None:
                errors.append(bytes(reply.err.payload.to_bytes()).decode(errors="replace"))
                continue
            try:
                limits = topics.limits_of(topic)
                check_size(len(reply.ok.payload), limits, key_expr)
                return decode(reply.ok.payload.to_bytes(), expected,  # type: ignore[return-value]
                              limits, key_expr)
            except DecodeError as exc:
                self.stats.of(topic).decode_errors += 1
                errors.append(str(exc))
        detail = f": {'; '.join(errors)}" if errors else ""
        raise BusTimeout(f"no valid reply on {key_expr} within {timeout_s} s{detail}")

    # ------------------------------------------------------------------ liveliness

    def alive_services(self, timeout_s: float = 1.0) -> set[str]:
        """Services whose liveliness token is currently declared for this vehicle."""
        out: set[str] = set()
        for reply in self.session.liveliness().get(keys.all_alive(self.vehicle),
                                                   timeout=timeout_s):
            if reply.ok is not None:
                out.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return out

    def wait_alive(self, service: str, timeout_s: float = 10.0, stop: threading.Event | None
                   = None) -> bool:
        """Wait until ``service`` declares its token; ``False`` at the deadline."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if service in self.alive_services(timeout_s=min(1.0, timeout_s)):
                return True
            if stop is not None and stop.wait(0.1):
                return False
            time.sleep(0.05)
        return False

    def on_liveliness(self, callback: Callable[[str, bool], None]) -> Any:
        """Call ``callback(service, alive)`` when a token appears or goes (history included)."""

        def _on(sample: zenoh.Sample) -> None:
            svc = str(sample.key_expr).rsplit("/", 1)[-1]
            try:
                callback(svc, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback failed")

        sub = self.session.liveliness().declare_subscriber(
            keys.all_alive(self.vehicle), _on, history=True
        )
        self._entities.append(sub)
        return sub


class Router:
    """A Zenoh router run in-process (the Python session in router mode).

    Parameters
    ----------
    listen
        Endpoints to listen on (over those of ``config_file``).
    timeout_s
        Deadline to open.
    config_file
        A json5 Zenoh config (TLS listener, access rules) to start from.
    alive_for
        Declare the liveliness token ``flexhil/<alive_for>/alive/router`` while open: a
        supervisor watching that vehicle's tokens then sees a hung router as one whose token
        went (its clients' sessions drop it when the router's lease expires).
    """

    def __init__(self, listen: list[str], timeout_s: float = 10.0,
                 config_file: str | None = None, alive_for: str | None = None) -> None:
        cfg = ZenohConfig(mode="router", listen=listen, timeout_s=timeout_s,
                          config_file=config_file)
        self.bus = (Bus(cfg, vehicle=alive_for, service="router") if alive_for
                    else Bus(cfg, service=None))

    def __enter__(self) -> Router:
        self.bus.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bus.close()
