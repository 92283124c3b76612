"""``flexhil view``: the live 3D view of a flight in a browser, drawn by rerun's web viewer.

The entities come from :class:`services.supervisor.core.view.ViewModel` (pure); this module
is the shell around it: a :class:`RerunSink` that logs them to a rerun recording stream served
by an in-process Rerun Relay (gRPC) and rerun's own web viewer (HTTP, the page and its wasm
shipped inside the ``rerun-sdk`` wheel, so nothing is fetched from the internet), and the two
feeds: :class:`BusFeed` (a live bus, ``flexhil/<vehicle>/**``) and :func:`feed_recording` (a
``flight.mcap``).

Why rerun and not Foxglove's SDK: the Foxglove WebSocket server only streams; the app that
draws it is Foxglove's web or desktop app, online or a separate install, while rerun's wheel
carries the viewer and serves it on ``--port``, so ``pip install flexhil[ground]`` is all a
ground station needs, offline.  The recording itself stays MCAP, which Foxglove and Lichtblick
open (README).

Like the recorder, the bus feed pulls samples from a Zenoh FIFO channel on its own thread, so
Zenoh's receive thread never waits for the GIL while a map tile is being logged.  A view that
joins mid-flight (or whose channel overflowed) sees a gap in the map's ``seq`` and asks the
mapper for a ``map`` snapshot (without free cells) to fill it; deltas then continue.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from common import keys, topics
from common.bus import undeclare_quietly
from common.codec import decode
from common.errors import BusTimeout, DecodeError, RecordingError, SupervisorError
from common.messages import MapSnapshot
from services.supervisor.core.view import (
    EPOCH_S,
    VEHICLE_RGBA,
    Boxes,
    Entity,
    Frame,
    Lines,
    LogLine,
    Points,
    Scalar,
    Text,
    ViewModel,
    same_clock,
)

log = logging.getLogger(__name__)

#: Liveliness name of the view (``alive/view``), declared once it has subscribed.
VIEW = "view"
#: Samples the Zenoh channel holds for the drawing thread.
FIFO_SAMPLES = 16384
#: Sleep of the drawing thread when the channel is empty, s.
IDLE_S = 0.01
#: Least time between two snapshot requests, s (a mapper that is not up yet is not hammered).
SNAPSHOT_RETRY_S = 5.0
#: Default ports: rerun's own (a user who knows rerun finds them where expected).
WEB_PORT = 9090
GRPC_PORT = 9876


def free_port(bind_ip: str = "127.0.0.1") -> int:
    """A TCP port free on ``bind_ip`` right now."""
    with socket.socket() as s:
        s.bind((bind_ip, 0))
        return int(s.getsockname()[1])


def _blueprint(added_window_s: float) -> Any:
    import rerun as rr
    import rerun.blueprint as rrb

    # The map's added layer is drawn over a window of the time line, not latest-at: each
    # delta logs only its own new cells (see services/supervisor/core/view.py).
    added = rrb.VisibleTimeRanges([rr.VisibleTimeRange(
        "stamp", start=rr.TimeRangeBoundary.cursor_relative(seconds=-added_window_s),
        end=rr.TimeRangeBoundary.cursor_relative())])
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="flight", origin="world",
                              overrides={"world/map/added": [added]}),
            rrb.Vertical(
                rrb.TextDocumentView(name="status", origin="status"),
                rrb.TimeSeriesView(name="coverage, candidates, speed", origin="plots"),
                rrb.TextLogView(name="log", origin="log"),
                row_shares=[2, 3, 3],
            ),
            column_shares=[3, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="stamp"),
    )


class RerunSink:
    """A rerun recording stream that serves the view, saves an ``.rrd``, or both.

    Parameters
    ----------
    serve
        Host a Rerun Relay on ``grpc_port`` and rerun's web viewer on ``web_port``.
    bind_ip
        Address both listen on (``0.0.0.0`` for other machines).
    web_port, grpc_port
        TCP ports; ``0`` picks free ones.
    memory_limit
        How much the relay buffers for viewers that connect late (rerun's size syntax,
        ``1GiB``, ``25%``); past it the oldest data goes, static data never.
    save
        Also write everything to this ``.rrd`` file (rerun's format; ``rerun FILE`` opens it).
    added_window_s
        How much of the time line the map's added layer shows (:class:`ViewParams`).
    """

    def __init__(self, serve: bool = True, bind_ip: str = "127.0.0.1",
                 web_port: int = WEB_PORT, grpc_port: int = GRPC_PORT,
                 memory_limit: str = "1GiB", save: Path | None = None,
                 application_id: str = "flexhil", added_window_s: float = 10.0) -> None:
        try:
            import rerun as rr
        except ImportError as exc:
            raise SupervisorError(f"flexhil view needs rerun-sdk ({exc}): "
                                  "pip install 'flexhil[ground]'") from exc
        self._rr = rr
        self.serve = serve
        self.bind_ip = bind_ip
        self.web_port = web_port or free_port(bind_ip)
        self.grpc_port = grpc_port or free_port(bind_ip)
        self.save = Path(save) if save is not None else None
        self.rec = rr.RecordingStream(application_id)
        sinks: list[Any] = []
        if self.save is not None:
            self.save.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save)))
        self.grpc_uri = ""
        if serve:
            relay = rr.RelayServerSink(bind_ip, self.grpc_port, server_memory_limit=memory_limit)
            self.grpc_uri = f"rerun+http://{self._host}:{self.grpc_port}/relay"
            sinks.append(relay)
        if not sinks:
            raise SupervisorError("flexhil view: nothing to do (neither serving nor saving)")
        try:
            self.rec.set_sinks(*sinks, default_blueprint=_blueprint(added_window_s))
        except RuntimeError as exc:  # rerun's bind error: the relay's port is taken
            raise SupervisorError(f"cannot serve the view's data on {bind_ip}:"
                                  f"{self.grpc_port} ({exc}); --grpc-port 0 picks a free "
                                  "port") from exc
        if serve:
            try:
                rr.serve_web_viewer(bind_ip=bind_ip, web_port=self.web_port,
                                    open_browser=False, connect_to=self.grpc_uri)
            except RuntimeError as exc:
                raise SupervisorError(f"cannot serve the view's page on {bind_ip}:"
                                      f"{self.web_port} ({exc}); --port 0 picks a free "
                                      "port") from exc
        #: Payload bytes logged per entity kind (array bytes and text, before rerun's framing).
        self.bytes_by_kind: Counter[str] = Counter()
        self.logged: Counter[str] = Counter()
        self._first_stamp: float | None = None
        self._last_stamp = 0.0
        self._log_static()

    @property
    def _host(self) -> str:
        return "127.0.0.1" if self.bind_ip in ("0.0.0.0", "") else self.bind_ip

    @property
    def url(self) -> str:
        """What to open in a browser (the web viewer, told where the relay is)."""
        if not self.serve:
            return ""
        return f"http://{self._host}:{self.web_port}/?url={quote(self.grpc_uri, safe='')}"

    def _log_static(self) -> None:
        rr = self._rr
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # The body under the vehicle's frame: a flat box and a nose pointing along body x.
        self.rec.log("world/vehicle/body", rr.Boxes3D(
            half_sizes=[[0.25, 0.25, 0.06]], colors=[VEHICLE_RGBA], fill_mode="solid"),
            static=True)
        self.rec.log("world/vehicle/nose", rr.Arrows3D(
            vectors=[[0.5, 0.0, 0.0]], colors=[VEHICLE_RGBA], radii=[0.03]), static=True)

    def _set_time(self, stamp: float) -> None:
        # One kind of time line per stream (rerun refuses a timeline changing type): the
        # first stamp decides; a stamp on the other clock is drawn at the last good one.
        if self._first_stamp is None:
            self._first_stamp = stamp
        if same_clock(self._first_stamp, stamp):
            self._last_stamp = stamp
        if self._first_stamp >= EPOCH_S:
            self.rec.set_time("stamp", timestamp=self._last_stamp)
        else:
            self.rec.set_time("stamp", duration=self._last_stamp)

    def log(self, stamp: float, entities: Iterable[Entity]) -> int:
        """Log ``entities`` at session time ``stamp`` (s); returns the payload bytes."""
        rr = self._rr
        total = 0
        first = True
        for e in entities:
            if first:
                self._set_time(stamp)
                first = False
            kind = type(e).__name__
            n = 0
            if isinstance(e, Boxes):
                if len(e.centers):
                    h = e.half_size_m
                    self.rec.log(e.path, rr.Boxes3D(centers=e.centers, half_sizes=[[h, h, h]],
                                                    colors=e.colors, fill_mode="solid"))
                else:
                    self.rec.log(e.path, rr.Clear(recursive=False))
                n = e.centers.nbytes + e.colors.nbytes
            elif isinstance(e, Points):
                self.rec.log(e.path, rr.Points3D(e.positions, colors=e.colors,
                                                 radii=[e.radius_m],
                                                 labels=list(e.labels) or None))
                n = e.positions.nbytes + e.colors.nbytes
            elif isinstance(e, Lines):
                self.rec.log(e.path, rr.LineStrips3D(list(e.strips), colors=[e.color],
                                                     radii=[e.width_m / 2.0]))
                n = sum(s.nbytes for s in e.strips)
            elif isinstance(e, Frame):
                self.rec.log(e.path, rr.Transform3D(translation=e.translation,
                                                    quaternion=rr.Quaternion(xyzw=e.quaternion)))
                n = 7 * 4
            elif isinstance(e, Scalar):
                self.rec.log(e.path, rr.Scalars(e.value))
                n = 8
            elif isinstance(e, Text):
                self.rec.log(e.path, rr.TextDocument(e.markdown,
                                                     media_type=rr.MediaType.MARKDOWN))
                n = len(e.markdown)
            elif isinstance(e, LogLine):
                self.rec.log(e.path, rr.TextLog(e.text, level=e.level))
                n = len(e.text)
            self.logged[kind] += 1
            self.bytes_by_kind[kind] += n
            total += n
        return total

    def close(self) -> None:
        """Flush and close the sinks (the relay and web viewer stop with the process)."""
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as exc:  # closing must not hide the run's own outcome
            log.warning("closing the rerun stream: %s", exc)


class ViewStats:
    """Load and counts of a view: messages in, entities and bytes out, map update sizes."""

    def __init__(self) -> None:
        self.t0_wall = time.monotonic()
        self.t0_cpu = time.process_time()
        self.received: Counter[str] = Counter()
        self.decode_errors: Counter[str] = Counter()
        self.map_update_bytes: list[int] = []

    def as_dict(self, model: ViewModel, sink: RerunSink) -> dict[str, Any]:
        wall = time.monotonic() - self.t0_wall
        cpu = time.process_time() - self.t0_cpu
        upd = np.asarray(self.map_update_bytes or [0])
        c = model.counters
        return {
            "wall_s": round(wall, 3),
            "cpu_s": round(cpu, 3),
            "cpu_percent_of_core": round(100.0 * cpu / wall, 2) if wall > 0 else 0.0,
            "received": dict(self.received),
            "decode_errors": dict(self.decode_errors),
            "map_updates": c.map_updates,
            "map_resyncs": c.resyncs,
            "map_occupied_cells": model.map.occupied,
            "map_tiles": len(model.map.tiles),
            "tiles_sent": c.tiles_sent,
            "cells_sent": c.cells_sent,
            "cells_added": c.cells_added,
            # Per map/update: what was logged with it (its added cells, tiles come due).
            "map_update_bytes_p50": int(np.percentile(upd, 50)),
            "map_update_bytes_max": int(upd.max()),
            # Every map byte (tile redraws between deltas too) over the deltas received.
            "map_bytes_per_update": round(c.map_bytes / max(c.map_updates, 1)),
            "map_full_bytes_now": model.map.occupied * 16,
            "logged": dict(sink.logged),
            "bytes_by_kind": dict(sink.bytes_by_kind),
        }


def _draw(topic: str, msg: Any, model: ViewModel, sink: RerunSink, stats: ViewStats) -> None:
    ents = model.ingest(topic, msg)
    if ents:
        n = sink.log(msg.stamp, ents)
        if topic == "map/update":
            stats.map_update_bytes.append(n)


class BusFeed:
    """Draws everything on ``flexhil/<vehicle>/**`` of ``bus`` until :meth:`stop`.

    Parameters
    ----------
    bus
        An open bus.
    model, sink
        The conversion and where its entities go.
    snapshot
        Ask the mapper for a ``map`` snapshot when the map's ``seq`` has a gap (joined
        mid-flight); off for tests that feed deltas only.
    """

    def __init__(self, bus: Any, model: ViewModel, sink: RerunSink,
                 snapshot: bool = True) -> None:
        self.bus = bus
        self.model = model
        self.sink = sink
        self.snapshot = snapshot
        self.stats = ViewStats()
        self._prefix = f"{keys.PREFIX}/{bus.vehicle}/"
        self._stop = threading.Event()
        self._sub: Any = None
        self._token: Any = None
        self._next_snapshot = 0.0
        self._last_stamp = 0.0
        self._thread = threading.Thread(target=self._loop, name="view-draw", daemon=True)

    def start(self) -> BusFeed:
        """Subscribe, start drawing, then declare ``alive/view``."""
        import zenoh

        self._sub = self.bus.session.declare_subscriber(
            self._prefix + "**", zenoh.handlers.FifoChannel(FIFO_SAMPLES))
        self._thread.start()
        self._token = self.bus.session.liveliness().declare_token(
            keys.alive(self.bus.vehicle, VIEW))
        log.info("viewing %s**", self._prefix)
        return self

    def _loop(self) -> None:
        while not self._stop.is_set():
            sample = self._sub.try_recv()
            if sample is None:
                self._maybe_snapshot()
                time.sleep(IDLE_S)
                continue
            k = str(sample.key_expr)
            topic = k[len(self._prefix):] if k.startswith(self._prefix) else k
            self.on_payload(topic, sample.payload.to_bytes())

    def on_payload(self, topic: str, payload: bytes) -> None:
        """Decode one sample and draw it (the loop's body; tests call it directly)."""
        row = topics.find(topic)
        if row is None or (row.family and not topics.is_event(topic)):
            return
        self.stats.received[topic] += 1
        try:
            msg = decode(payload, row.message, row.limits, topic)
        except DecodeError as exc:
            self.stats.decode_errors[topic] += 1
            log.debug("not drawn: %s: %s", topic, exc)
            return
        self._last_stamp = max(self._last_stamp, msg.stamp)
        _draw(topic, msg, self.model, self.sink, self.stats)

    def _maybe_snapshot(self) -> None:
        if not (self.snapshot and self.model.needs_snapshot):
            return
        now = time.monotonic()
        if now < self._next_snapshot:
            return
        self._next_snapshot = now + SNAPSHOT_RETRY_S
        try:
            snap = self.bus.get("map", MapSnapshot, timeout_s=10.0, parameters="free=0")
        except BusTimeout as exc:
            log.info("no map snapshot yet (%s): drawing deltas only", exc)
            return
        log.info("map snapshot seq %d: %d occupied cells", snap.seq, len(snap.occupied))
        self.sink.log(snap.stamp, self.model.ingest("map", snap))

    def stop(self) -> dict[str, Any]:
        """Stop drawing (what is queued is dropped: a view has no backlog to keep), then draw
        the tiles still waiting, so a saved ``.rrd`` ends with the whole map."""
        undeclare_quietly(self._token)
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10.0)
        undeclare_quietly(self._sub)
        self.sink.log(self._last_stamp, self.model.flush())
        return self.stats.as_dict(self.model, self.sink)


def feed_recording(reader: Any, model: ViewModel, sink: RerunSink, speed: float = 0.0,
                   stop: threading.Event | None = None) -> dict[str, Any]:
    """Draw a ``flight.mcap`` (a :class:`~services.supervisor.flight.FlightReader`).

    Parameters
    ----------
    speed
        0: as fast as it decodes (the viewer's time line then scrubs through the flight);
        K > 0: paced at K times the recorded rate, as a live flight would arrive.
    stop
        Set to end early.
    """
    stats = ViewStats()
    stop = stop or threading.Event()
    last_stamp = 0.0
    t0_log: float | None = None
    t0_wall = time.monotonic()
    for rec in reader.records():
        if stop.is_set():
            break
        if speed > 0:
            t0_log = rec.log_time_s if t0_log is None else t0_log
            wait = t0_wall + (rec.log_time_s - t0_log) / speed - time.monotonic()
            if wait > 0 and stop.wait(wait):
                break
        stats.received[rec.topic] += 1
        try:
            msg = rec.message()
        except DecodeError as exc:
            stats.decode_errors[rec.topic] += 1
            log.debug("not drawn: %s: %s", rec.topic, exc)
            continue
        last_stamp = max(last_stamp, msg.stamp)
        _draw(rec.topic, msg, model, sink, stats)
    sink.log(last_stamp, model.flush())
    if model.needs_snapshot:
        log.warning("the recording's map deltas have gaps (it began mid-flight): the map "
                    "shows only the cells changed while it recorded")
    return stats.as_dict(model, sink)


def pose_topic_of(profile: dict[str, Any] | None, default: str = "pose/truth") -> str:
    """The pose topic navigation flew on, from a (recorded) profile's ``pose_source``."""
    src = (profile or {}).get("pose_source")
    if isinstance(src, str) and f"pose/{src}" in topics.POSES:
        return f"pose/{src}"
    return default


def open_recording(path: Path) -> Any:
    """A :class:`~services.supervisor.flight.FlightReader` (:class:`RecordingError` if not)."""
    from services.supervisor.flight import FlightReader

    reader = FlightReader(path)
    if not reader.info.counts:
        raise RecordingError(f"{path} holds no messages")
    return reader
