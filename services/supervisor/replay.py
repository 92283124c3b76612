"""``flexhil replay``: a recording back on the bus, or one service re-run offline.

On the bus, messages go out in the order they were received, paced by their reception times
divided by ``speed`` (``0``: as fast as possible) or one clock tick per ``step()`` call.  The
``clock`` topic comes from the file: the recorded ticks of a simulated run, or, for a
wall-clock run (no ticks recorded), ticks made from the messages' stamps, so services under
``clock: sim`` follow the recorded session time either way.

Offline (``--only NAME``), the service's own replay function, named by its spec
(:attr:`common.spec.ServiceSpec.replay`), gets the records and the parameters the recorded
run resolved; no bus is opened.

``--resimulate`` chains two of them on a HIL recording: the world's
(:func:`services.world.resim.resimulate`) casts the scans again from the recorded poses into
``DIR/flight.mcap``, then the mapper's rebuilds ``DIR/map.bt`` from those scans; the result
(``DIR/resimulation.json``) compares both with the recorded ones.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import Bus
from common.errors import ConfigError, DecodeError, MapError
from common.messages import Clock, Message, Scan
from services.registry import REGISTRY
from services.supervisor.flight import FORMAT_VERSION, FlightReader, FlightWriter, Record

log = logging.getLogger(__name__)

#: Made-up clock ticks (recordings without ``clock``) at most this often, session seconds.
CLOCK_PERIOD_S = 0.01


def replay_on_bus(reader: FlightReader, bus: Bus, speed: float = 1.0,
                  step: Callable[[], bool] | None = None, stop: threading.Event | None = None,
                  skip: frozenset[str] = frozenset()) -> dict[str, Any]:
    """Publish every recorded message on ``bus``; returns counts per topic.

    Parameters
    ----------
    reader
        The recording.
    bus
        An open bus (its vehicle names the keys, which may differ from the recorded one).
    speed
        Replay rate: 1 is real time, 0 as fast as possible.  Ignored with ``step``.
    step
        Called before each clock tick; replay waits for it (a key press) and stops when it
        returns False.
    stop
        Set to end the replay early.
    skip
        Topics not to publish (e.g. those a live service under test produces itself).
    """
    stop = stop or threading.Event()
    sent: Counter[str] = Counter()
    bad: Counter[str] = Counter()
    make_clock = "clock" not in reader.info.counts
    last_tick: float | None = None
    t_file0: float | None = None
    t_wall0 = time.monotonic()
    for rec in reader.records():
        if stop.is_set():
            break
        if rec.topic in skip:
            continue
        if t_file0 is None:
            t_file0 = rec.log_time_s
        try:
            msg = rec.message()
        except DecodeError as exc:
            bad[rec.topic] += 1
            log.warning("not replayed: %s", exc)
            continue
        is_tick = rec.topic == "clock" or (
            make_clock and (last_tick is None or msg.stamp - last_tick >= CLOCK_PERIOD_S))
        if step is not None and is_tick:
            if not step():
                break
        elif step is None and speed > 0:
            delay = t_wall0 + (rec.log_time_s - t_file0) / speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
        if make_clock and is_tick:
            last_tick = msg.stamp
            bus.publish("clock", Clock(stamp=msg.stamp, wall_time=time.time(),
                                       speed=speed if step is None else 0.0))
            sent["clock"] += 1
        bus.publish(rec.topic, msg)
        sent[rec.topic] += 1
    return {"sent": dict(sent), "undecodable": dict(bad),
            "wall_s": round(time.monotonic() - t_wall0, 3), "clock_from":
            "stamps" if make_clock else "recorded clock"}


class _Records:
    """The reader's records, iterable as often as the replay function needs."""

    def __init__(self, reader: FlightReader) -> None:
        self.reader = reader

    def __iter__(self) -> Iterator[Record]:
        return self.reader.records()


def replay_offline(reader: FlightReader, service: str, out_dir: Path) -> dict[str, Any]:
    """Re-run ``service`` offline on the recording (its spec's replay function).

    Raises
    ------
    ConfigError
        Unknown service, no offline replay, or no recorded parameters for it.
    """
    spec = REGISTRY.get(service)
    fn = spec.load_replay()
    recorded = reader.info.profile.get("services", {}).get(service)
    if recorded is None:
        raise ConfigError(f"{reader.path}: the recorded profile has no {service} service")
    if spec.params is None:
        raise ConfigError(f"service {service} takes no parameters to replay with")
    params = spec.params.model_validate(recorded.get("params", {}))
    result = fn(_Records(reader), params, Path(out_dir))
    return {"service": service, **result}


# ---------------------------------------------------------------------------- resimulation


class _Substituted:
    """The recording with each scan replaced by the next scan of ``scans_file`` (its data, the
    recorded scan's reception time)."""

    def __init__(self, reader: FlightReader, scans_file: FlightReader) -> None:
        self.reader = reader
        self.scans_file = scans_file

    def __iter__(self) -> Iterator[Record]:
        mine = (r for r in self.scans_file.records() if r.topic == "scan")
        for rec in self.reader.records():
            if rec.topic != "scan":
                yield rec
                continue
            sub = next(mine, None)
            if sub is None:
                return
            # At the recorded scan's reception time: the live window is found by those.
            yield Record(rec.topic, rec.log_time_s, sub.publish_time_s, sub.data,
                         sub.type_name, rec.sequence)


def _scans_of(reader: FlightReader) -> Iterator[Scan]:
    for rec in reader.records():
        if rec.topic == "scan":
            msg = rec.message()
            if isinstance(msg, Scan):
                yield msg


def compare_maps(a: Path, b: Path) -> dict[str, Any]:
    """Two ``.bt`` files cell for cell: equal, known and occupied cells of each, and the
    Jaccard index of their occupied cells."""
    from services.occupancy import bt

    res_a, keys_a, occ_a = bt.decode(Path(a).read_bytes())
    res_b, keys_b, occ_b = bt.decode(Path(b).read_bytes())
    oa, ob = np.lexsort(keys_a.T), np.lexsort(keys_b.T)
    equal = bool(res_a == res_b and np.array_equal(keys_a[oa], keys_b[ob])
                 and np.array_equal(occ_a[oa], occ_b[ob]))
    set_a = {tuple(k) for k in keys_a[occ_a].tolist()}
    set_b = {tuple(k) for k in keys_b[occ_b].tolist()}
    union = len(set_a | set_b)
    return {"equal": equal, "known_cells": [len(keys_a), len(keys_b)],
            "occupied_cells": [len(set_a), len(set_b)],
            "occupied_jaccard": round(len(set_a & set_b) / union, 4) if union else 1.0}


def resimulate_offline(reader: FlightReader, out_dir: Path, scene: str | None = None,
                       sensor: str | None = None,
                       progress: Callable[[float, float], None] | None = None,
                       status: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Re-simulate a HIL recording's scans and rebuild its map into ``out_dir``.

    Writes ``out_dir/flight.mcap`` (the poses fed to the twin, the re-cast scans, the twin's
    collision events; the profile as re-simulated in its metadata), ``out_dir/map.bt`` (when
    the recorded run had a mapper) and ``out_dir/resimulation.json`` (the returned dict).

    Parameters
    ----------
    reader
        A recording of a HIL run (world in twin mode).
    out_dir
        Output directory.
    scene, sensor
        Another scene or LIDAR model (see :func:`services.world.resim.resim_params`).
    progress
        ``progress(done_s, total_s)`` after each sweep, flight seconds.
    status
        ``status(text)`` when a later stage starts (the map's rebuild).

    Raises
    ------
    ConfigError
        Not a HIL recording, no recorded world parameters, bad scene or sensor.
    """
    t0 = time.monotonic()
    profile = reader.info.profile
    services = profile.get("services", {})
    if "world" not in services:
        raise ConfigError(f"{reader.path}: the recorded profile has no world service")
    world = REGISTRY.get("world")
    assert world.params is not None
    wparams = world.params.model_validate(services["world"].get("params", {}))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vehicle = reader.info.metadata.get("flexhil", {}).get("vehicle", "uav1")
    meta = {"flexhil": {"format": FORMAT_VERSION, "vehicle": vehicle,
                        "resimulated_from": str(reader.path)}}
    mcap = out_dir / "flight.mcap"
    writer = FlightWriter(mcap, vehicle, meta)
    from_world = world.load_replay()

    def emit(topic: str, msg: Message, log_time_s: float) -> None:
        writer.write(topic, msg, log_time_s)

    try:
        result = from_world(_Records(reader), wparams, out_dir, scene=scene, sensor=sensor,
                            emit=emit, progress=progress, profile=profile)
        # The profile as re-simulated: the world's parameters with --scene / --sensor applied.
        prof_out = json.loads(json.dumps(profile))
        prof_out["services"]["world"]["params"] = result.pop("world_params")
        writer.add_metadata("profile", {"name": str(profile.get("name", "")),
                                        "json": json.dumps(prof_out)})
    finally:
        writer.close()
    result = {"source": str(reader.path), **result, "flight_mcap": str(mcap)}
    if "mapper" in services:
        if status is not None:
            status("rebuilding the map from the re-cast scans")
        mapper = REGISTRY.get("mapper")
        assert mapper.params is not None
        mparams = mapper.params.model_validate(services["mapper"].get("params", {}))
        rebuild = mapper.load_replay()
        resimulated = FlightReader(mcap)
        if result["mode"] == "reproduce":
            # Each recorded scan's place taken by its re-cast twin: the same window as live.
            m = rebuild(_Substituted(reader, resimulated), mparams, out_dir)
        else:
            m = rebuild(_Records(reader), mparams, out_dir, resensed=_scans_of(resimulated))
        original = reader.path.parent / "map.bt"
        if original.is_file():
            try:
                m["vs_recorded_map"] = {"path": str(original),
                                        **compare_maps(original, Path(m["map_bt"]))}
            except MapError as exc:
                m["vs_recorded_map"] = {"path": str(original), "error": str(exc)}
        result["map"] = m
        if result["mode"] == "reproduce":
            result["identical"] = bool(result["identical"] and m.get("consistent", True)
                                       and m.get("vs_recorded_map", {}).get("equal", True))
    # The world's wall_s and speed are the re-simulation's; these include the map's rebuild.
    result["total_wall_s"] = round(time.monotonic() - t0, 3)
    flight = float(result.get("flight_s") or 0.0)
    result["total_speed_x_real_time"] = round(flight / result["total_wall_s"], 2) \
        if result["total_wall_s"] > 0 else None
    (out_dir / "resimulation.json").write_text(json.dumps(result, indent=2))
    return result
