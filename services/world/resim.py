"""Offline re-simulation of a HIL flight's scans from its recorded poses (the world's replay).

In a HIL run the scans are simulated: the twin follows the pose topic its params name
(``twin.pose_topic``, ``pose/mocap`` by default) and casts each sweep from the poses it received
over one sensor period, the sweep ending at the latest pose's stamp.  The noise stream depends
only on the seed and on how many sweeps were cast.  The recording therefore holds the whole
input, and :func:`resimulate` runs the world's own :class:`~services.world.service.Twin` on it
(its pose callback, pose history, scan worker and LIDAR; no bus, no wall clock):

- the recorded poses go through :meth:`Twin.on_pose` in recorded order, up to the stamp of each
  recorded scan: the live twin scanned at wall-clock ticks, but always *at its latest pose*, so
  a scan's stamp names the pose it was cast from and the wall clock drops out;
- each sweep's input (:meth:`Twin.latest_track`) is checked against the scan's own
  ``sensor_track``, the poses the live twin really used.  ``pose/mocap`` is a latest-value topic,
  dropped under congestion, so the twin and the recorder may each miss a different pose (the
  recorder missed 1 % in a loaded hil run): the scan's own track is then used, and counted in
  ``tracks_from_scan``;
- a scan the recorder lost (a gap in ``seq``) is cast anyway and thrown away, so the noise
  stream stays in step.

With ``scene`` or ``sensor`` the same trajectory is sensed in another scene or by another LIDAR:
at the recorded scan instants and from the same tracks when the new sensor's rate is the
recorded one, else at the new rate along the pose stream (a tick every period, from the latest
pose, none from a pose older than ``twin.pose_timeout_s``), as the live twin would have.

This is the world's offline replay (its spec's ``replay``): ``flexhil replay FILE --resimulate``
calls it with an ``emit`` that writes the re-cast scans into a new recording and rebuilds the
map from them with the mapper's own replay.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from pydantic import BaseModel, ValidationError

from common.errors import ConfigError, DecodeError
from common.messages import Message, Pose, Scan
from services.scene import load_scene
from services.world.core.lidar import make_sensor
from services.world.core.trajectory import PoseTrack
from services.world.params import Params
from services.world.service import Twin, world_mode

log = logging.getLogger(__name__)

#: ``emit(topic, message, log_time_s)``: what the re-simulation produces, in order.
Emit = Callable[[str, Message, float], None]
#: ``progress(done_s, total_s)``: flight seconds re-simulated so far, of the whole flight.
Progress = Callable[[float, float], None]

#: Scan fields compared bit for bit (arrays by dtype, shape and bytes, the rest by ``==``).
SCAN_FIELDS = ("stamp", "seq", "points", "times_s", "rings", "sensor_pose", "sensor_model",
               "max_range_m", "sensor_velocity_mps", "sensor_angular_velocity_radps",
               "sensor_track")


def scan_differences(a: Scan, b: Scan) -> list[str]:
    """The fields of :data:`SCAN_FIELDS` in which ``a`` and ``b`` differ, bit for bit
    (``sensor_track`` only when ``b`` has one: older recordings' scans do not)."""
    diff = []
    for name in SCAN_FIELDS:
        if name == "sensor_track" and b.sensor_track is None:
            continue
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            same = (isinstance(x, np.ndarray) and isinstance(y, np.ndarray)
                    and x.dtype == y.dtype and x.shape == y.shape
                    and x.tobytes() == y.tobytes())
        else:
            same = x == y
        if not same:
            diff.append(name)
    return diff


def resim_params(recorded: Params, scene: str | None = None, sensor: str | None = None
                 ) -> Params:
    """The world parameters to re-simulate with: the recorded ones, in another scene (its
    own seed) or with another LIDAR model (its defaults) on the same mount.

    Raises
    ------
    ConfigError
        The scene or sensor does not validate.
    """
    data = recorded.model_dump(mode="json")
    if scene is not None:
        data["scene"], data["scene_seed"] = scene, None
    if sensor is not None:
        lid = recorded.lidar
        data["lidar"] = {"model": sensor, "mount_position_m": list(lid.mount_position_m),
                         "mount_rpy_deg": list(lid.mount_rpy_deg), "threads": lid.threads}
    try:
        return Params.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"--scene/--sensor: {exc.errors(include_url=False)[0]['msg']}") \
            from exc


@dataclass
class _Job:
    """One sweep to cast: its end (s, a pose stamp), the recorded scan it stands for."""

    stamp: float
    recorded: Scan | None = None
    #: Cast only to keep the noise stream in step with the live run (a scan the recorder lost).
    filler: bool = False
    #: The live world restarted before this scan (its seq went back): a fresh twin, fresh noise.
    restart: bool = False


class _Collector:
    """The twin's ``publish``: scans and collision events, handed to the calling thread."""

    def __init__(self) -> None:
        self.q: queue.Queue[tuple[str, Message]] = queue.Queue()

    def __call__(self, topic: str, msg: Message) -> None:
        self.q.put((topic, msg))

    def take(self) -> Iterator[tuple[str, Message]]:
        while True:
            try:
                yield self.q.get_nowait()
            except queue.Empty:
                return


def _check_twin(params: Params, profile: Any, records: Iterable[Any]) -> None:
    if profile is not None:
        prof = SimpleNamespace(**{"clock": "wall", "pose_source": "", **profile})
        twin = world_mode(params, prof) == "twin"
    else:
        twin = params.mode == "twin" or (params.mode == "auto" and not any(
            r.topic == "clock" for r in records))
    if not twin:
        raise ConfigError("not a HIL recording: its world ran in sim mode, whose sweeps use "
                          "every physics step (not recorded); re-run the sim profile instead")
    if not params.lidar.enabled or params.lidar.output != "scan":
        raise ConfigError(f"the recorded world published no scans (lidar enabled "
                          f"{params.lidar.enabled}, output {params.lidar.output})")


def _jobs(records: Iterable[Any], reproduce: bool, same_rate: bool, rate_hz: float,
          poses: list[tuple[Pose, float]], stats: dict[str, int]) -> Iterator[_Job]:
    """The sweeps to cast, in order; recorded scans are decoded one at a time."""
    if same_rate:
        expected = 0
        for rec in records:
            if rec.topic != "scan":
                continue
            try:
                scan = rec.message()
            except DecodeError as exc:
                stats["undecodable"] += 1
                log.warning("skipped a recorded scan: %s", exc)
                continue
            if not isinstance(scan, Scan):
                continue
            restart = scan.seq < expected
            if reproduce and not restart:
                for _ in range(scan.seq - expected):
                    yield _Job(scan.stamp, filler=True)
            elif reproduce:
                # The supervisor restarted the world: seq and the noise stream began again
                # (the scans it cast before the restart's first recorded one, if any, lost).
                for k in range(scan.seq):
                    yield _Job(scan.stamp, filler=True, restart=k == 0)
                restart = restart and scan.seq == 0
            expected = scan.seq + 1
            yield _Job(scan.stamp, scan, restart=restart)
        return
    first = next((r.publish_time_s for r in records if r.topic == "scan"), poses[0][0].stamp)
    for t in np.arange(first, poses[-1][0].stamp + 1e-9, 1.0 / rate_hz):
        yield _Job(float(t))


def resimulate(records: Iterable[Any], params: BaseModel, out_dir: Path,
               scene: str | None = None, sensor: str | None = None,
               emit: Emit | None = None, progress: Progress | None = None,
               profile: dict[str, Any] | None = None) -> dict[str, Any]:
    """Re-cast the scans of a HIL recording (see the module doc).

    Parameters
    ----------
    records
        The recording in reception order, iterable twice (poses first, then the scans one by
        one); items have ``topic``, ``log_time_s``, ``publish_time_s`` and ``message()``.
    params
        The world parameters of the recorded run.
    out_dir
        Unused here (the caller writes what ``emit`` gets); kept for the replay signature.
    scene, sensor
        Another scene (preset or path) or LIDAR model instead of the recorded one.
    emit
        Gets the poses fed to the twin, the re-cast scans and the twin's collision events,
        with the reception time of the latest pose fed (s, host clock).
    progress
        Called after each sweep with the flight seconds done and the flight's length.
    profile
        The recorded profile (its clock and pose source tell sim from twin mode).

    Returns
    -------
    dict
        Mode (``reproduce`` or ``re-sensed``), scene, sensor, seed, counts of poses and scans,
        in ``reproduce`` mode the scans identical and different bit for bit (and which fields
        differed), tracks taken from the scans, the speed against real time, and the world
        parameters used (``world_params``).

    Raises
    ------
    ConfigError
        Not a HIL recording, no poses, or bad ``scene``/``sensor``.
    """
    del out_dir
    t_wall0 = time.monotonic()
    recorded = params if isinstance(params, Params) else Params.model_validate(
        params.model_dump())
    _check_twin(recorded, profile, records)
    p = resim_params(recorded, scene, sensor)
    reproduce = p == recorded
    topic = p.twin.pose_topic
    poses: list[tuple[Pose, float]] = []
    stats = {"undecodable": 0, "collisions": 0, "restarts": 0}
    for rec in records:
        stats["collisions"] += rec.topic == "event/collision"
        if rec.topic != topic:
            continue
        try:
            msg = rec.message()
        except DecodeError as exc:
            stats["undecodable"] += 1
            log.warning("skipped a recorded pose: %s", exc)
            continue
        if isinstance(msg, Pose):
            poses.append((msg, rec.log_time_s))
    if not poses:
        raise ConfigError(f"no {topic} recorded: nothing to re-simulate")
    rate_hz = make_sensor(p.lidar).rate_hz
    same_rate = rate_hz == make_sensor(recorded.lidar).rate_hz
    t_first, t_last = poses[0][0].stamp, poses[-1][0].stamp
    collect = _Collector()
    scene_obj = load_scene(p.scene, p.scene_seed)
    twin = Twin(p, scene_obj, collect)
    stop = threading.Event()
    n = {"cast": 0, "fillers": 0, "identical": 0, "different": 0, "tracks_from_scan": 0,
         "tracks_unchecked": 0, "collisions": 0, "recorded": 0, "scans": 0}
    fields: dict[str, int] = {}
    first_diff: dict[str, Any] | None = None
    # Sweeps in flight, in submission order (the worker casts one at a time, in order).
    pending: deque[tuple[float, _Job]] = deque()
    last_log = poses[0][1]

    def handle(topic_: str, msg: Message) -> None:
        nonlocal first_diff
        if topic_ == "event/collision":
            n["collisions"] += 1
            if emit is not None:
                emit(topic_, msg, last_log)
            return
        if not isinstance(msg, Scan):
            return
        # A sweep that failed (SensorError, logged by the worker) has no scan: skip its job.
        while pending and pending[0][0] != msg.stamp:
            pending.popleft()
        if not pending:
            return
        job = pending.popleft()[1]
        if job.filler:
            return
        n["scans"] += 1
        if emit is not None:
            emit("scan", msg, last_log)
        if reproduce and job.recorded is not None:
            diff = scan_differences(msg, job.recorded)
            if diff:
                n["different"] += 1
                for f in diff:
                    fields[f] = fields.get(f, 0) + 1
                if first_diff is None:
                    first_diff = {"seq": msg.seq, "stamp": msg.stamp, "fields": diff}
            else:
                n["identical"] += 1

    try:
        i = 0
        for job in _jobs(records, reproduce, same_rate, rate_hz, poses, stats):
            n["recorded"] += job.recorded is not None
            if job.restart and reproduce:
                if twin.worker is not None:
                    twin.worker.drain(timeout_s=60.0)
                for item in collect.take():
                    handle(*item)
                twin.close()
                twin = Twin(p, scene_obj, collect)
                stats["restarts"] += 1
            while i < len(poses) and poses[i][0].stamp <= job.stamp:
                pose, last_log = poses[i]
                if emit is not None:
                    emit(topic, pose, last_log)
                twin.on_pose(pose)
                i += 1
            latest = twin.latest_track()
            if latest is None or twin.worker is None:
                continue
            stamp, track = latest
            if job.recorded is None and job.stamp - stamp > p.twin.pose_timeout_s:
                continue  # the live twin does not scan from a stale pose either
            rows = job.recorded.sensor_track if job.recorded is not None else None
            if rows is not None:
                mine = track.rows()
                if mine.shape != rows.shape or mine.tobytes() != rows.tobytes():
                    # The live twin's poses were not the recorded ones (one side lost a
                    # pose): the scan's own track is what it was cast from.
                    stamp, track = job.recorded.stamp, PoseTrack.from_rows(rows)
                    n["tracks_from_scan"] += 1
            elif job.recorded is not None:
                n["tracks_unchecked"] += 1  # a recording from before scans had their track
            pending.append((stamp, job))
            n["cast"] += 1
            n["fillers"] += job.filler
            twin.worker.submit(stamp, track, stop)
            for item in collect.take():
                handle(*item)
            if progress is not None:
                progress(stamp - t_first, t_last - t_first)
        if twin.worker is not None:
            twin.worker.drain(timeout_s=60.0)
        for item in collect.take():
            handle(*item)
        errors = twin.worker.errors if twin.worker is not None else 0
    finally:
        twin.close()
    wall = time.monotonic() - t_wall0
    flight = t_last - t_first
    result: dict[str, Any] = {
        "mode": "reproduce" if reproduce else "re-sensed",
        "scene": p.scene, "scene_seed": p.scene_seed, "sensor": p.lidar.model,
        "rate_hz": rate_hz, "seed": p.seed, "pose_topic": topic,
        "recorded": {"scene": recorded.scene, "scene_seed": recorded.scene_seed,
                     "sensor": recorded.lidar.model},
        "poses": len(poses), "flight_s": round(flight, 3),
        "scans_recorded": n["recorded"], "scans_resimulated": n["scans"],
        "lost_scans_recast": n["fillers"], "tracks_from_scan": n["tracks_from_scan"],
        "tracks_unchecked": n["tracks_unchecked"], "sweep_errors": errors,
        "undecodable": stats["undecodable"], "world_restarts": stats["restarts"],
        "collisions": {"recorded": stats["collisions"], "resimulated": n["collisions"]},
        "wall_s": round(wall, 3), "world_params": p.model_dump(mode="json"),
        "speed_x_real_time": round(flight / wall, 2) if wall > 0 else None,
    }
    if reproduce:
        result.update(scans_identical=n["identical"], scans_different=n["different"],
                      fields_different=fields, first_difference=first_diff,
                      identical=n["different"] == 0 and n["identical"] == n["recorded"])
    return result


__all__ = ["SCAN_FIELDS", "resim_params", "resimulate", "scan_differences"]
