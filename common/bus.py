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
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from common import keys, topics
from common.codec import check_size, decode, encode
from common.config import ZenohConfig
from common.errors import BusError, BusTimeout, DecodeError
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

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> Bus:
        """Open the session (deadline ``cfg.timeout_s``) and declare the liveliness token."""
        if self._session is not None:
            return self
        result: dict[str, Any] = {}

        def _open() -> None:
            try:
                result["session"] = zenoh.open(zenoh_config(self.cfg))
            except Exception as exc:  # zenoh raises ZError on bad endpoints
                result["error"] = exc

        t = threading.Thread(target=_open, name="zenoh-open", daemon=True)
        t.start()
        t.join(self.cfg.timeout_s)
        if t.is_alive():
            raise BusTimeout(f"opening the Zenoh session took longer than {self.cfg.timeout_s} s")
        if "error" in result:
            raise BusError(f"cannot open Zenoh session ({self.cfg.mode}, connect="
                           f"{self.cfg.connect}, listen={self.cfg.listen}): {result['error']}")
        self._session = result["session"]
        if self.service:
            self._token = self._session.liveliness().declare_token(
                keys.alive(self.vehicle, self.service)
            )
        log.debug("bus open: mode=%s connect=%s listen=%s", self.cfg.mode, self.cfg.connect,
                  self.cfg.listen)
        return self

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        session, self._session = self._session, None
        if session is None:
            return
        for ent in [*self._publishers.values(), *self._entities]:
            try:
                ent.undeclare()
            except Exception:
                pass
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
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
