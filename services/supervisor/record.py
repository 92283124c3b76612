"""``flexhil record``: every topic of the vehicle into one MCAP file (:mod:`.flight`).

Samples go into a Zenoh FIFO channel (Rust side) and one writer thread pulls them, decodes
(validating, as every consumer does), transcodes to JSON and writes.  A Python callback would
make Zenoh's receive thread wait for the GIL while the writer holds it (base64 and compression
of scans): the router then drops ``drop``-congestion samples (scans) on the recorder's link,
which a first version did (7 of 558 scans in a sim mission).  The channel holds
:data:`FIFO_SAMPLES` samples; beyond that Zenoh's own congestion control applies, and the
recording's ``received`` counts are checked against the supervisor's own subscription
(``summary.json``, ``recorder.missed``).

The liveliness token ``alive/recorder`` is declared only after the subscription, so a
supervisor that waits for it before starting the services loses no first message.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from common import keys, topics
from common.bus import Bus, undeclare_quietly
from common.codec import decode
from common.errors import DecodeError
from services.supervisor.flight import FORMAT_VERSION, FlightWriter

log = logging.getLogger(__name__)

#: Liveliness name of the recorder (``alive/recorder``).
RECORDER = "recorder"
#: Samples the Zenoh channel holds for the writer (a few seconds of every topic at full rate).
FIFO_SAMPLES = 16384
#: Sleep of the writer when the channel is empty, s (bounds its idle wake-ups).
IDLE_S = 0.005


def stats_path(mcap_path: Path) -> Path:
    """Where the recorder writes its load and counts: ``<file>.stats.json``."""
    return mcap_path.with_name(mcap_path.name + ".stats.json")


class FlightRecorder:
    """Subscribes to ``flexhil/<vehicle>/**`` on ``bus`` and writes ``path``.

    Parameters
    ----------
    bus
        An open bus (its vehicle selects the keys).
    path
        The MCAP file to write.
    metadata
        Extra MCAP metadata records (the profile), ``{name: {key: text}}``.
    flush_s
        Longest time a message waits in an open chunk (what a SIGKILL can lose).
    compression
        ``lz4`` (default: a third of zstd's CPU here) or ``zstd`` (files about half as big).
    """

    def __init__(self, bus: Bus, path: str | Path,
                 metadata: dict[str, dict[str, str]] | None = None,
                 flush_s: float = 1.0, compression: str = "lz4") -> None:
        self.bus = bus
        self.path = Path(path)
        meta = {"flexhil": {"format": FORMAT_VERSION, "vehicle": bus.vehicle,
                            "started_wall": f"{time.time():.6f}"}, **(metadata or {})}
        self.writer = FlightWriter(self.path, bus.vehicle, meta, flush_s=flush_s,
                                   compression=compression)
        self._prefix = f"{keys.PREFIX}/{bus.vehicle}/"
        self._sub: Any = None
        self._stopping = threading.Event()
        self.received: Counter[str] = Counter()
        self.written: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.decode_errors: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.write_errors = 0
        self._thread = threading.Thread(target=self._write_loop, name="flight-writer",
                                        daemon=True)
        self._token: Any = None
        self._t0_wall = 0.0
        self._t0_cpu = 0.0
        self.closed = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> FlightRecorder:
        """Subscribe, start the writer, then declare ``alive/recorder``."""
        import zenoh

        self._t0_wall = time.monotonic()
        self._t0_cpu = time.process_time()
        self._sub = self.bus.session.declare_subscriber(
            self._prefix + "**", zenoh.handlers.FifoChannel(FIFO_SAMPLES))
        self._thread.start()
        self._token = self.bus.session.liveliness().declare_token(
            keys.alive(self.bus.vehicle, RECORDER))
        log.info("recording %s** to %s", self._prefix, self.path)
        return self

    def _write_loop(self) -> None:
        while True:
            sample = self._sub.try_recv()
            if sample is None:
                if self._stopping.is_set():
                    return  # drained
                self.writer.maybe_flush()
                time.sleep(IDLE_S)
                continue
            t = time.time()
            k = str(sample.key_expr)
            topic = k[len(self._prefix):] if k.startswith(self._prefix) else k
            self.received[topic] += 1
            self._record(topic, sample.payload.to_bytes(), t)

    def _record(self, topic: str, payload: bytes, t: float) -> None:
        row = topics.find(topic)
        if row is None or (row.family and not topics.is_event(topic)):
            self.ignored[topic] += 1  # not a table topic (a tool's ad-hoc key)
            return
        try:
            msg = decode(payload, row.message)
        except DecodeError as exc:
            self.decode_errors[topic] += 1
            log.warning("not recorded: undecodable payload on %s: %s", topic, exc)
            return
        try:
            self.writer.write(topic, msg, t)
        except (OSError, ValueError) as exc:
            self.write_errors += 1
            log.error("cannot write %s to %s: %s", topic, self.path, exc)
            return
        self.written[topic] += 1

    def stop(self) -> dict[str, Any]:
        """Drain the queue, write the stats, finish the file; returns the stats."""
        if self.closed:
            return self.stats()
        self.closed = True
        undeclare_quietly(self._token)
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join(timeout=60.0)
        undeclare_quietly(self._sub)
        stats = self.stats()
        self.writer.add_metadata("recorder", {k: json.dumps(v) for k, v in stats.items()})
        self.writer.close()
        stats["file_bytes"] = self.writer.file_bytes
        stats["mb_per_min"] = round(stats["file_bytes"] / 1e6 / max(stats["wall_s"], 1e-6)
                                    * 60.0, 3)
        try:
            stats_path(self.path).write_text(json.dumps(stats, indent=2))
        except OSError as exc:
            log.warning("cannot write %s: %s", stats_path(self.path), exc)
        log.info("recording finished: %s", json.dumps(stats))
        return stats

    def stats(self) -> dict[str, Any]:
        """Load and counts so far (CPU is this process's: the recorder runs alone in it)."""
        wall = time.monotonic() - self._t0_wall
        cpu = time.process_time() - self._t0_cpu
        return {
            "path": str(self.path),
            "wall_s": round(wall, 3),
            "cpu_s": round(cpu, 3),
            "cpu_percent_of_core": round(100.0 * cpu / wall, 2) if wall > 0 else 0.0,
            "json_bytes": self.writer.bytes_in,
            "file_bytes": self.writer.file_bytes,
            "received": dict(self.received),
            "written": dict(self.written),
            "dropped": dict(self.dropped),
            "decode_errors": dict(self.decode_errors),
            "ignored": dict(self.ignored),
            "write_errors": self.write_errors,
        }


def run_recorder(bus: Bus, path: Path, metadata: dict[str, dict[str, str]],
                 stop: threading.Event, duration_s: float | None = None,
                 flush_s: float = 1.0, compression: str = "lz4") -> dict[str, Any]:
    """Record until ``stop`` is set (or ``duration_s`` passes); returns the stats."""
    rec = FlightRecorder(bus, path, metadata, flush_s=flush_s,
                         compression=compression).start()
    deadline = time.monotonic() + duration_s if duration_s else float("inf")
    try:
        while not stop.wait(0.2):
            if time.monotonic() >= deadline:
                break
    finally:
        stats = rec.stop()
    return stats
