"""What ``flexhil view`` draws: bus messages turned into viewer-neutral 3D entities.

Pure (numpy in, plain dataclasses out): no zenoh and no viewer library, so the conversion is
tested without either and a second viewer could take the same entities.  The shell
(:mod:`services.supervisor.view`) logs them to rerun.

Entity paths (the viewer's tree)::

    world/map/tiles/<i>_<j>   occupied cells of one map tile, boxes coloured by height
    world/vehicle             the vehicle's pose (a frame); its body is drawn under it
    world/trail               where the vehicle has been
    world/scan                the newest LIDAR sweep, in the world frame
    world/path/global         the global planner's path; world/path/local the local one
    world/goal                the explorer's current goal; world/goals/past and
                              world/goals/unreachable the earlier ones
    world/pose/<source>       the other pose sources (truth beside an estimate, say)
    status                    a text panel: onboard state, explorer, coverage
    log                       state changes, events, unreachable goals
    plots/<name>              coverage (%), candidates, speed (m/s) over time

The map is sent incrementally, in two layers:

``world/map/added``
    each ``map/update`` delta's newly occupied cells, and only those, logged at the delta's
    stamp; the view shows this entity over the last :attr:`ViewParams.added_window_s` of the
    time line (a per-entity visible time range), so a new trunk appears at once at the cost
    of its own cells.
``world/map/tiles/<i>_<j>``
    the occupied cells of one tile (:attr:`ViewParams.tile_m` square in x, y, every height),
    latest value wins.  A tile a delta touched is redrawn once it has been dirty for
    :attr:`ViewParams.refresh_s`, which folds its additions in before they leave the added
    layer's window and takes out cells that turned free.

Measured on a demo flight, a delta changes ~300 occupied cells scattered over the whole map
(cells flip at trunk edges): redrawing every touched tile at once would send 60 % of the map
per delta, the added layer sends those cells only, and the deferred tile redraws bound the
rest to each dirty tile once per ``refresh_s``.  A full dump (or a snapshot) redraws every tile
at once.  Free cells are not drawn.  All coordinates are world ENU, metres; quaternions
``(x, y, z, w)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from common.geometry import quat_to_matrix
from common.messages import (
    Event,
    ExploreStatus,
    Goal,
    MapSnapshot,
    MapUpdate,
    Message,
    MissionCmd,
    OnboardState,
    Path,
    Pose,
    Scan,
    Unreachable,
)

# --------------------------------------------------------------------------- entities


@dataclass(frozen=True)
class Boxes:
    """Axis-aligned cubes: ``centers`` (N, 3) float32 m, edge ``2 * half_size_m``,
    ``colors`` (N, 4) uint8 RGBA."""

    path: str
    centers: np.ndarray
    half_size_m: float
    colors: np.ndarray


@dataclass(frozen=True)
class Points:
    """Points ``positions`` (N, 3) float32 m; ``colors`` (N, 4) or (1, 4) uint8 RGBA (one
    colour for all); ``radius_m``; optional ``labels`` (one per point, or one for all)."""

    path: str
    positions: np.ndarray
    colors: np.ndarray
    radius_m: float
    labels: tuple[str, ...] = ()


@dataclass(frozen=True)
class Lines:
    """Polylines: each of ``strips`` is (M, 3) float32 m; one RGBA ``color``, ``width_m``."""

    path: str
    strips: tuple[np.ndarray, ...]
    color: tuple[int, int, int, int]
    width_m: float


@dataclass(frozen=True)
class Frame:
    """A rigid transform of the entity at ``path`` from its parent (the world): translation
    (m, ENU) and quaternion ``(x, y, z, w)``."""

    path: str
    translation: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


@dataclass(frozen=True)
class Scalar:
    """One sample of a time series."""

    path: str
    value: float


@dataclass(frozen=True)
class Text:
    """A text panel (markdown), replaced by each new one."""

    path: str
    markdown: str


@dataclass(frozen=True)
class LogLine:
    """One line of a text log; ``level`` ``INFO``, ``WARN`` or ``ERROR``."""

    path: str
    text: str
    level: str = "INFO"


Entity = Boxes | Points | Lines | Frame | Scalar | Text | LogLine

#: A stamp this much (s) before a dirty tile's means the clock restarted (another run).
CLOCK_BACK_S = 1.0
#: Stamps at or above this are epoch seconds (wall-clock profiles); below, sim time from 0.
EPOCH_S = 1e9


def same_clock(first_s: float, stamp_s: float) -> bool:
    """True if both stamps are on the same kind of clock (both sim time or both epoch).

    A sim run's supervisor stamps its ``mission/cmd`` with wall time: such a stamp must not
    move a sim time line (nor a wall one be moved by a sim stamp).
    """
    return (first_s >= EPOCH_S) == (stamp_s >= EPOCH_S)

#: Colours (RGBA) of the things drawn, chosen apart from the height colormap's blues/yellows.
VEHICLE_RGBA = (255, 0, 200, 255)
TRAIL_RGBA = (255, 120, 230, 255)
SCAN_RGBA = (0, 230, 255, 160)
GLOBAL_PATH_RGBA = (255, 255, 255, 255)
LOCAL_PATH_RGBA = (255, 140, 0, 255)
GOAL_RGBA = (0, 255, 0, 255)
PAST_GOAL_RGBA = (120, 160, 120, 255)
UNREACHABLE_RGBA = (255, 40, 40, 255)
OTHER_POSE_RGBA = (200, 200, 200, 255)

# Stops of the height colormap (a short, perceptually ordered viridis-like ramp: dark blue low,
# yellow high), so a trunk reads as a column and the canopy stands out from the ground.
_RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]],
                 dtype=np.float64)


def height_colors(z_m: np.ndarray, z_lo_m: float, z_hi_m: float) -> np.ndarray:
    """RGBA colours of heights on a fixed ramp (dark blue at ``z_lo_m``, yellow at ``z_hi_m``).

    Parameters
    ----------
    z_m
        (N,) heights, m (world z, up).
    z_lo_m, z_hi_m
        The ramp's ends, m; heights outside are clamped.  Fixed (not the data's range) so a
        cell keeps its colour as the map grows and an unchanged tile is never sent again.

    Returns
    -------
    (N, 4) uint8 RGBA, alpha 255.
    """
    z = np.asarray(z_m, dtype=np.float64)
    span = max(z_hi_m - z_lo_m, 1e-9)
    u = np.clip((z - z_lo_m) / span, 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(u.astype(np.int64), len(_RAMP) - 2)
    f = (u - i)[:, None]
    rgb = _RAMP[i] * (1.0 - f) + _RAMP[i + 1] * f
    out = np.empty((len(z), 4), dtype=np.uint8)
    out[:, :3] = np.rint(rgb).astype(np.uint8)
    out[:, 3] = 255
    return out


# --------------------------------------------------------------------------- the map

# Voxel indices are packed into one int64 key: 21 bits per axis, offset to be non-negative.
_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def _pack(ijk: np.ndarray) -> np.ndarray:
    u = ijk.astype(np.int64) + _OFF
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def _unpack(keys: np.ndarray) -> np.ndarray:
    k = keys.astype(np.int64)
    return np.stack([(k >> (2 * _BITS)) & _MASK, (k >> _BITS) & _MASK, k & _MASK],
                    axis=1) - _OFF


class MapTiles:
    """The occupied cells of the map, grouped in square tiles, updated from deltas.

    Parameters
    ----------
    tile_m
        Tile edge in x and y, metres (a tile spans every height).
    z_range_m
        Heights at the ends of the colour ramp, m (:func:`height_colors`).
    """

    def __init__(self, tile_m: float = 2.0, z_range_m: tuple[float, float] = (0.0, 6.0)) -> None:
        self.tile_m = float(tile_m)
        self.z_range_m = z_range_m
        self.resolution_m = 0.0
        self.seq: int | None = None
        #: ``{(ti, tj): set of packed voxel keys}``, occupied cells only.
        self._tiles: dict[tuple[int, int], set[int]] = {}

    @property
    def occupied(self) -> int:
        """Occupied cells held."""
        return sum(len(s) for s in self._tiles.values())

    @property
    def tiles(self) -> list[tuple[int, int]]:
        """Tiles holding at least one occupied cell."""
        return [t for t, s in self._tiles.items() if s]

    def _tile_of(self, ijk: np.ndarray) -> np.ndarray:
        per = max(1, round(self.tile_m / self.resolution_m))
        return np.floor_divide(ijk[:, :2], per)

    def _indices(self, centers: np.ndarray) -> np.ndarray:
        # Centres sit at (k + 0.5) * res: floor recovers k exactly despite float32 rounding.
        return np.floor(np.asarray(centers, np.float64) / self.resolution_m).astype(np.int64)

    def reset(self, resolution_m: float) -> list[tuple[int, int]]:
        """Forget every cell (a full dump follows); returns the tiles that were drawn."""
        gone = self.tiles
        self._tiles.clear()
        self.resolution_m = float(resolution_m)
        return gone

    def apply(self, centers: np.ndarray, states: np.ndarray,
              resolution_m: float) -> tuple[list[tuple[int, int]], np.ndarray]:
        """Apply cells whose class changed.

        Returns the tiles whose content changed and the (M, 3) float32 centres of the cells
        that became occupied (were not before).

        Parameters
        ----------
        centers
            (K, 3) voxel centres, m, ENU.
        states
            (K,) int8: -1 free, 0 unknown, 1 occupied.
        resolution_m
            Voxel edge, m; a change of resolution starts the map afresh.
        """
        changed: set[tuple[int, int]] = set()
        added: list[np.ndarray] = []
        if resolution_m != self.resolution_m:
            changed.update(self.reset(resolution_m))
        if len(centers) == 0:
            return sorted(changed), np.empty((0, 3), np.float32)
        ijk = self._indices(centers)
        keys = _pack(ijk)
        tiles = self._tile_of(ijk)
        occ = np.asarray(states) == 1
        # Grouped by tile with one sort: a delta of a VLP-16 sweep is thousands of cells.
        tid = tiles[:, 0].astype(np.int64) * 1_000_003 + tiles[:, 1]
        order = np.argsort(tid, kind="stable")
        tid_s, keys_s, occ_s, tiles_s = tid[order], keys[order], occ[order], tiles[order]
        cuts = np.flatnonzero(np.diff(tid_s)) + 1
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(tid_s)]):
            t = (int(tiles_s[lo, 0]), int(tiles_s[lo, 1]))
            cell = self._tiles.get(t)
            add = keys_s[lo:hi][occ_s[lo:hi]]
            rem = keys_s[lo:hi][~occ_s[lo:hi]]
            if cell is None:
                if not len(add):
                    continue  # free space where nothing was ever occupied: nothing drawn
                cell = self._tiles[t] = set()
            rem_l = rem.tolist()
            removed = bool(rem_l) and not cell.isdisjoint(rem_l)
            cell.difference_update(rem_l)
            new = [k for k in add.tolist() if k not in cell]
            cell.update(new)
            if new:
                added.append(np.asarray(new, np.int64))
            if removed or new:
                changed.add(t)
        keys_new = np.concatenate(added) if added else np.empty(0, np.int64)
        return sorted(changed), self.centers_of(keys_new)

    def centers_of(self, keys: np.ndarray) -> np.ndarray:
        """(N, 3) float32 voxel centres (m) of packed keys."""
        return ((_unpack(keys) + 0.5) * self.resolution_m).astype(np.float32).reshape(-1, 3)

    def boxes(self, tile: tuple[int, int]) -> Boxes:
        """The occupied cells of ``tile`` (indices ``floor(x / tile_m), floor(y / tile_m)``)
        as boxes at the voxel centres, m, ENU (empty when the tile has none)."""
        keys = np.fromiter(self._tiles.get(tile, ()), dtype=np.int64)
        keys.sort()  # a stable order: the same content gives the same bytes
        return self.as_boxes(tile_path(tile), self.centers_of(keys))

    def as_boxes(self, path: str, centers: np.ndarray) -> Boxes:
        """Cells at ``centers`` (N, 3) m as boxes of this map's voxel size, coloured by height."""
        return Boxes(path, centers, self.resolution_m / 2.0,
                     height_colors(centers[:, 2], *self.z_range_m))


def tile_path(tile: tuple[int, int]) -> str:
    """Entity path of a map tile (``world/map/tiles/<i>_<j>``, indices may be negative)."""
    return f"world/map/tiles/{tile[0]}_{tile[1]}"


# --------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class ViewParams:
    """What the view keeps and how often it redraws the busy entities.

    Attributes
    ----------
    pose_topic
        The pose navigation flies on (``pose/truth``, ``pose/mocap``, ``pose/estimate``): it
        moves the vehicle and its trail; the other pose topics are drawn as small markers.
    tile_m
        Map tile edge, m (see :class:`MapTiles`).
    refresh_s
        A tile a delta changed is redrawn once it has been dirty this long (session s).
    added_window_s
        How far back the view shows ``world/map/added`` (session s); longer than
        ``refresh_s`` plus the gap between messages, so an addition is drawn until its tile is.
    z_range_m
        Heights at the ends of the colour ramp, m.
    pose_hz, scan_hz, trail_hz
        Most redraws a second of the vehicle, the scan and the trail (mocap comes at 240 Hz,
        scans at 10 Hz with 28,800 points: a browser needs neither).
    scan_max_points
        A drawn scan is thinned to at most this many points (evenly).
    trail_step_m
        The trail gains a point when the vehicle has moved this far.
    trail_max_points
        The trail keeps at most this many points (the oldest are thinned, never the newest).
    """

    pose_topic: str = "pose/truth"
    tile_m: float = 2.0
    refresh_s: float = 3.0
    added_window_s: float = 10.0
    z_range_m: tuple[float, float] = (0.0, 6.0)
    pose_hz: float = 20.0
    scan_hz: float = 2.0
    trail_hz: float = 2.0
    scan_max_points: int = 8000
    trail_step_m: float = 0.05
    trail_max_points: int = 4000


@dataclass
class ViewCounters:
    """What the model has turned into entities (for the shell's stats)."""

    messages: int = 0
    map_updates: int = 0
    tiles_sent: int = 0
    cells_sent: int = 0
    cells_added: int = 0
    #: Payload bytes of every map entity sent (added layer and tiles; 16 B a cell).
    map_bytes: int = 0
    scans_drawn: int = 0
    resyncs: int = 0
    by_topic: dict[str, int] = field(default_factory=dict)


class ViewModel:
    """Turns bus messages into entities; one instance per viewer session.

    :meth:`ingest` takes a decoded message and returns what to (re)draw, each entity to be
    logged at the message's ``stamp``.  :attr:`needs_snapshot` turns true when a gap in the
    map's ``seq`` means deltas were missed: the shell then fetches a ``map`` snapshot and gives
    it to :meth:`ingest` (it replaces the map).
    """

    def __init__(self, params: ViewParams | None = None) -> None:
        self.p = params or ViewParams()
        self.map = MapTiles(self.p.tile_m, self.p.z_range_m)
        self.counters = ViewCounters()
        self.needs_snapshot = False
        #: ``{tile: session stamp since which it waits to be redrawn}``.
        self._dirty: dict[tuple[int, int], float] = {}
        self._first_stamp: float | None = None
        self._trail: list[tuple[float, float, float]] = []
        self._last: dict[str, float] = {}
        self._state: OnboardState | None = None
        self._explore: ExploreStatus | None = None
        self._goal: Goal | None = None
        self._past_goals: list[tuple[float, float, float]] = []
        self._unreachable: list[tuple[float, float, float]] = []
        self._speed_mps: float | None = None

    # ------------------------------------------------------------------ helpers

    def _due(self, what: str, stamp: float, hz: float) -> bool:
        """Rate limit on the session clock (a replay at any speed draws the same frames)."""
        last = self._last.get(what)
        if last is not None and 0.0 <= stamp - last < 1.0 / hz:
            return False
        self._last[what] = stamp
        return True

    # ------------------------------------------------------------------ ingest

    def ingest(self, topic: str, msg: Message) -> list[Entity]:
        """Entities to draw for ``msg`` received on ``topic``.

        Parameters
        ----------
        topic
            Topic under ``flexhil/<vehicle>/`` (``map`` for a snapshot the shell fetched).
        msg
            The decoded message; its ``stamp`` (session clock, s) is when to log what this
            returns.

        Returns
        -------
        The entities to (re)draw, often none (rate limits, unchanged map): world ENU, metres.
        """
        c = self.counters
        c.messages += 1
        c.by_topic[topic] = c.by_topic.get(topic, 0) + 1
        if isinstance(msg, MapUpdate):
            return self._map_update(msg)
        if isinstance(msg, MapSnapshot):
            return self._map_snapshot(msg)
        if self._first_stamp is None:
            self._first_stamp = msg.stamp
        # Any message moves the session clock on: dirty tiles come due between map deltas.
        due = self.refresh(msg.stamp) if same_clock(self._first_stamp, msg.stamp) else []
        return due + self._other(topic, msg)

    def refresh(self, stamp: float) -> list[Entity]:
        """Redraw the tiles dirty for :attr:`ViewParams.refresh_s` at session time ``stamp``
        (and those dirty since a stamp seconds later: the clock went back, a new run)."""
        if not self._dirty:
            return []
        # Topics' stamps interleave a little out of order (an IMU sample stamped just before
        # the delta that came first): only a clock gone back by seconds is a new run.
        due = [t for t, since in self._dirty.items()
               if stamp - since >= self.p.refresh_s or stamp < since - CLOCK_BACK_S]
        for t in due:
            del self._dirty[t]
        return self._tiles(sorted(due))

    def flush(self) -> list[Entity]:
        """Redraw every dirty tile now (the end of a recording, a view stopping)."""
        due = sorted(self._dirty)
        self._dirty.clear()
        return self._tiles(due)

    def _other(self, topic: str, msg: Message) -> list[Entity]:
        if isinstance(msg, Pose):
            return self._pose(topic, msg)
        if isinstance(msg, Scan):
            return self._scan(topic, msg)
        if isinstance(msg, Path):
            return self._path(msg)
        if isinstance(msg, Goal):
            return self._goal_msg(msg)
        if isinstance(msg, Unreachable):
            return self._unreachable_msg(msg)
        if isinstance(msg, ExploreStatus):
            return self._explore_msg(msg)
        if isinstance(msg, OnboardState):
            return self._onboard(msg)
        if isinstance(msg, MissionCmd):
            return [LogLine("log", f"mission {msg.command}"
                            + (f" ({msg.origin})" if msg.origin else ""))]
        if isinstance(msg, Event):
            return [LogLine("log", f"event {msg.kind}: {msg.detail}",
                            "WARN" if msg.kind == "collision" else "INFO")]
        return []

    def _tiles(self, tiles: Iterable[tuple[int, int]]) -> list[Entity]:
        out: list[Entity] = []
        for t in tiles:
            b = self.map.boxes(t)
            self.counters.tiles_sent += 1
            self.counters.cells_sent += len(b.centers)
            self.counters.map_bytes += b.centers.nbytes + b.colors.nbytes
            out.append(b)
        return out

    def _map_update(self, m: MapUpdate) -> list[Entity]:
        self.counters.map_updates += 1
        if m.full:
            # Every tile at once: a full dump replaces what a viewer has.
            changed = set(self.map.reset(m.resolution_m)) | set(self._dirty)
            self._dirty.clear()
            self.map.seq = m.seq
            changed.update(self.map.apply(m.centers, m.states, m.resolution_m)[0])
            return self._tiles(sorted(changed))
        if self.map.seq is not None and m.seq <= self.map.seq:
            return []  # already in the snapshot the map was rebuilt from
        elif self.map.seq is not None and m.seq != self.map.seq + 1:
            # Deltas were missed (a view started mid-flight, or its inbox overflowed): apply
            # this one anyway (its cells are current) and ask for a snapshot to fill the gap.
            self.needs_snapshot = True
        elif self.map.seq is None:
            self.needs_snapshot = True  # joined mid-flight: the cells before are unknown
        self.map.seq = m.seq
        changed, added = self.map.apply(m.centers, m.states, m.resolution_m)
        for t in changed:
            self._dirty.setdefault(t, m.stamp)
        out: list[Entity] = []
        if len(added):
            b = self.map.as_boxes("world/map/added", added)
            self.counters.cells_added += len(added)
            self.counters.map_bytes += b.centers.nbytes + b.colors.nbytes
            out.append(b)
        return out + self.refresh(m.stamp)

    def _map_snapshot(self, s: MapSnapshot) -> list[Entity]:
        """Replace the map with a snapshot's occupied cells (free cells are not drawn)."""
        self.counters.resyncs += 1
        self.needs_snapshot = False
        changed = set(self.map.reset(s.resolution_m)) | set(self._dirty)
        self._dirty.clear()
        changed.update(self.map.apply(s.occupied, np.ones(len(s.occupied), np.int8),
                                      s.resolution_m)[0])
        self.map.seq = s.seq
        return self._tiles(sorted(changed))

    def _pose(self, topic: str, p: Pose) -> list[Entity]:
        if topic != self.p.pose_topic:
            if not p.tracking_valid or not self._due(topic, p.stamp, self.p.trail_hz):
                return []
            name = topic.split("/", 1)[-1]
            return [Points(f"world/pose/{name}", np.asarray([p.position], np.float32),
                           np.asarray([OTHER_POSE_RGBA], np.uint8), 0.08, (name,))]
        if not p.tracking_valid:
            return []
        xyz = tuple(float(v) for v in p.position)
        if not self._trail or math.dist(self._trail[-1], xyz) >= self.p.trail_step_m:
            self._trail.append(xyz)  # type: ignore[arg-type]
            if len(self._trail) > self.p.trail_max_points:
                # Thin the older half: the trail stays bounded, the recent path stays exact.
                half = len(self._trail) // 2
                self._trail = self._trail[:half:2] + self._trail[half:]
        if p.velocity_mps is not None:
            self._speed_mps = float(np.linalg.norm(p.velocity_mps))
        out: list[Entity] = []
        if self._due("pose", p.stamp, self.p.pose_hz):
            out.append(Frame("world/vehicle", xyz,  # type: ignore[arg-type]
                             tuple(float(v) for v in p.orientation)))  # type: ignore[arg-type]
            if self._speed_mps is not None:
                out.append(Scalar("plots/speed_mps", self._speed_mps))
        if len(self._trail) >= 2 and self._due("trail", p.stamp, self.p.trail_hz):
            out.append(Lines("world/trail", (np.asarray(self._trail, np.float32),),
                             TRAIL_RGBA, 0.03))
        return out

    def _scan(self, topic: str, s: Scan) -> list[Entity]:
        if s.sensor_pose is None or not len(s.points):
            return []  # a driver's scan has no pose; scan/deskewed (posed by SLAM) is drawn
        if not self._due("scan", s.stamp, self.p.scan_hz):
            return []
        pts = s.points
        # Rays without a return carry max_range: they would draw a sphere of noise.
        pts = pts[np.einsum("ij,ij->i", pts, pts) < (0.999 * s.max_range_m) ** 2]
        if len(pts) > self.p.scan_max_points:
            pts = pts[:: math.ceil(len(pts) / self.p.scan_max_points)]
        R = quat_to_matrix(s.sensor_pose.orientation)
        world = (pts.astype(np.float64) @ R.T + np.asarray(s.sensor_pose.position))
        self.counters.scans_drawn += 1
        return [Points("world/scan", world.astype(np.float32),
                       np.asarray([SCAN_RGBA], np.uint8), 0.02)]

    def _path(self, m: Path) -> list[Entity]:
        local = m.source == "local"
        path = "world/path/local" if local else "world/path/global"
        strips = (m.waypoints.astype(np.float32),) if len(m.waypoints) else ()
        return [Lines(path, strips, LOCAL_PATH_RGBA if local else GLOBAL_PATH_RGBA,
                      0.04 if local else 0.03)]

    def _goal_msg(self, g: Goal) -> list[Entity]:
        out: list[Entity] = []
        if self._goal is not None and self._goal.goal_id != g.goal_id:
            self._past_goals.append(tuple(float(v) for v in self._goal.position))  # type: ignore[arg-type]
            out.append(Points("world/goals/past", np.asarray(self._past_goals, np.float32),
                              np.asarray([PAST_GOAL_RGBA], np.uint8), 0.08))
        self._goal = g
        out.append(Points("world/goal", np.asarray([g.position], np.float32),
                          np.asarray([GOAL_RGBA], np.uint8), 0.2,
                          (f"goal {g.goal_id} ({g.kind})",)))
        out.append(self._status())
        return out

    def _unreachable_msg(self, u: Unreachable) -> list[Entity]:
        self._unreachable.append(tuple(float(v) for v in u.position))  # type: ignore[arg-type]
        return [Points("world/goals/unreachable", np.asarray(self._unreachable, np.float32),
                       np.asarray([UNREACHABLE_RGBA], np.uint8), 0.12),
                LogLine("log", f"goal {u.goal_id} unreachable: {u.reason}", "WARN")]

    def _explore_msg(self, s: ExploreStatus) -> list[Entity]:
        self._explore = s
        # Percent, so it shares the plot's axis with the candidate count.
        return [Scalar("plots/coverage_pct", 100.0 * float(s.coverage)),
                Scalar("plots/candidates", float(s.candidates)), self._status()]

    def _onboard(self, s: OnboardState) -> list[Entity]:
        prev = self._state
        self._state = s
        out: list[Entity] = []
        if prev is None or prev.state != s.state:
            out.append(LogLine("log", f"onboard {s.previous or '-'} -> {s.state}"
                               + (f": {s.reason}" if s.reason else ""),
                               "WARN" if s.state.startswith("FAILSAFE") else "INFO"))
        if prev is None or prev.state != s.state or self._due("status", s.stamp, 2.0):
            out.append(self._status())
        return out

    def _status(self) -> Text:
        lines = ["### flexhil"]
        s = self._state
        if s is not None:
            lines.append(f"- onboard **{s.state}** (mode {s.mode or '-'}, "
                         f"{'armed' if s.armed else 'disarmed'})")
            if s.waypoint_index is not None:
                lines.append(f"- waypoint {s.waypoint_index}, {s.waypoints_left} left")
            if s.last_setpoint is not None:
                v = s.last_setpoint.velocity_mps
                lines.append(f"- setpoint ({v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f}) m/s")
        e = self._explore
        if e is not None:
            lines.append(f"- coverage **{e.coverage * 100:.1f} %**, {e.candidates} "
                         f"candidates, explorer {e.state}" + (" (done)" if e.done else ""))
        if self._goal is not None:
            g = self._goal
            lines.append(f"- goal {g.goal_id} ({g.kind}) at ({g.position[0]:.1f}, "
                         f"{g.position[1]:.1f}, {g.position[2]:.1f}) m")
        lines.append(f"- map: {self.map.occupied} occupied cells in {len(self.map.tiles)} "
                     "tiles")
        return Text("status", "\n".join(lines))
