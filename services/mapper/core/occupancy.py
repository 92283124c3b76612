"""A probabilistic 3D occupancy map with OctoMap's model, stored as hashed 8^3 bricks.

The model is OctoMap's (Hornung et al. 2013): per cell a float32 log-odds ``L``; a hit adds
``logit(prob_hit)``, a miss adds ``logit(prob_miss)``, the result is clamped to
``[logit(clamp_min), logit(clamp_max)]``, and a cell already at the bound in the update's direction
is left alone.  A cell is occupied when ``L >= logit(occupancy_threshold)``, free otherwise, and
unknown while it has never been updated.

Scan insertion follows ``OcTree::insertPointCloud`` (``computeUpdate`` + ``computeRayKeys``):
per scan every cell crossed by a ray (origin cell included, end cell excluded) gets at most one
miss, every endpoint cell exactly one hit, and an endpoint cell is never also cleared in the same
scan.  With ``max_range > 0`` a point whose range from the origin is ``>= max_range`` is a ray
with no return: it clears up to ``max_range`` along its direction and marks nothing (OctoMap
itself treats a range exactly equal to ``max_range`` as a hit; a measure-zero difference).

Keys are OctoMap's: ``key = floor(coord / resolution) + 32768`` per axis (16 bits), so the map
covers +-3276.8 m at 0.1 m and grows, brick by brick, without any fixed bound inside that cube.

Storage: hashed bricks of 8^3 cells (float32 log-odds + int32 change version per cell), see
:mod:`services.mapper.core._kernels`.  Insertion traces all rays into per-scan brick bit masks
(threads split the rays), merges them, then applies one update per marked cell, brick by brick.
The result is bit-identical to OctoMap's ``insertPointCloud`` (same float32 log-odds per cell)
and does not depend on the thread count.  An optional bounding box (:meth:`OccupancyMap.set_bbx`)
limits the update as OctoMap's ``useBBXLimit`` and stops each ray where it leaves the box.

Replicas: a consumer of ``MapUpdate`` keeps its own ``OccupancyMap`` and calls
:meth:`OccupancyMap.set_states`; the shape queries (``any_occupied_*``, ``occupied_within``)
then run in tens of microseconds for robot-sized shapes.

Frames and units: every coordinate is world ENU, metres.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import mmap
import os
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import numpy.typing as npt

from common.errors import MapError
from services.mapper.core import _kernels as kern
from services.mapper.core import bt as _bt

log = logging.getLogger(__name__)

# Initial brick pool (2 KiB of log-odds + 2 KiB of versions each): anonymous memory that is only
# resident once touched, so a generous reservation (enough for a 1-ha forest at 0.1 m) costs
# address space only and spares the map grow-and-copy rounds.
_INIT_BRICKS = 1 << 19
_INIT_HBITS = 16


_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _pool(n: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``n`` threads (shared by every map)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(n)
        if pool is None:
            pool = _POOLS[n] = ThreadPoolExecutor(n, thread_name_prefix="occmap")
        return pool


def _pool_array(shape: tuple[int, ...], dtype: npt.DTypeLike) -> np.ndarray:
    """A zero-filled array for a brick pool, backed by anonymous memory with transparent huge
    pages requested.

    New bricks fault their memory in on first touch; with 4 KiB pages that costs more than the
    ray tracing on a virtual machine, with 2 MiB pages it is 512 times fewer faults.  Pages never
    touched are never resident, so reserving generously is cheap.
    """
    dt = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dt.itemsize
    if nbytes < (4 << 20):
        return np.zeros(shape, dtype=dt)
    mm = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    advice = getattr(mmap, "MADV_HUGEPAGE", None)
    if advice is not None:
        try:
            mm.madvise(advice)
        except OSError:
            pass
    return np.frombuffer(mm, dtype=dt).reshape(shape)


def logodds(p: float) -> np.float32:
    """``log(p / (1 - p))`` rounded to float32, as OctoMap's ``logodds``."""
    return np.float32(math.log(p / (1.0 - p)))


def _as_points(a: npt.ArrayLike, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr.reshape(1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MapError(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr


def _as_vec3(a: npt.ArrayLike, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64).reshape(-1)
    if arr.shape != (3,):
        raise MapError(f"{name} must have shape (3,), got {np.shape(a)}")
    if not np.isfinite(arr).all():
        raise MapError(f"{name} is not finite: {arr.tolist()}")
    return arr


class OccupancyMap:
    """OctoMap-compatible probabilistic occupancy map (see the module docstring).

    Parameters
    ----------
    resolution : float
        Cell edge length (m).
    prob_hit, prob_miss : float
        Sensor model probabilities of an endpoint / a traversed cell.
    clamp_min, clamp_max : float
        Clamping probabilities (OctoMap's defaults 0.1192, 0.971).
    occupancy_threshold : float
        A cell is occupied when its probability is >= this.
    bbx_min, bbx_max : (3,) float arrays, optional
        Insertion bounding box (m, world), see :meth:`set_bbx`.
    threads : int, optional
        Worker threads for scan insertion (default: CPU count, at most 4; ray tracing uses
        two).  The kernels release the GIL; results do not depend on the thread count.
    reserve_bricks : int, optional
        Brick rows (4 KiB each) that a background thread keeps initialised ahead of the
        allocation frontier (default 0: none).  New bricks then cost no page faults and no
        initialisation inside :meth:`insert_scan`; on a virtual machine first-touch faults
        cost more than the ray tracing of a scan.  :meth:`wait_reserve` waits for it.

    Notes
    -----
    Methods are not re-entrant: one writer at a time.  A lock (:attr:`lock`) is provided for
    shells that read from other threads.
    """

    def __init__(
        self,
        resolution: float = 0.1,
        prob_hit: float = 0.7,
        prob_miss: float = 0.4,
        clamp_min: float = 0.1192,
        clamp_max: float = 0.971,
        occupancy_threshold: float = 0.5,
        *,
        bbx_min: npt.ArrayLike | None = None,
        bbx_max: npt.ArrayLike | None = None,
        threads: int | None = None,
        reserve_bricks: int = 0,
    ) -> None:
        if not (math.isfinite(resolution) and resolution > 0.0):
            raise MapError(f"resolution must be a positive number of metres, got {resolution}")
        for name, p in (("prob_hit", prob_hit), ("prob_miss", prob_miss),
                        ("clamp_min", clamp_min), ("clamp_max", clamp_max),
                        ("occupancy_threshold", occupancy_threshold)):
            if not (0.0 < p < 1.0):
                raise MapError(f"{name} must be a probability in (0, 1), got {p}")
        if prob_hit <= 0.5 or prob_miss >= 0.5:
            raise MapError(f"need prob_hit > 0.5 > prob_miss, got {prob_hit}, {prob_miss}")
        if not clamp_min < occupancy_threshold <= clamp_max:
            raise MapError("need clamp_min < occupancy_threshold <= clamp_max")
        self.resolution = float(resolution)
        self.prob_hit = float(prob_hit)
        self.prob_miss = float(prob_miss)
        self.clamp_min = float(clamp_min)
        self.clamp_max = float(clamp_max)
        self.occupancy_threshold = float(occupancy_threshold)
        self._resfac = 1.0 / self.resolution
        self._l_hit = logodds(prob_hit)
        self._l_miss = logodds(prob_miss)
        self._l_min = logodds(clamp_min)
        self._l_max = logodds(clamp_max)
        self._l_thr = logodds(occupancy_threshold)
        self.threads = max(1, int(threads if threads else min(os.cpu_count() or 1, 4)))
        if not 0 <= int(reserve_bricks) <= _INIT_BRICKS:
            raise MapError(f"reserve_bricks must be in [0, {_INIT_BRICKS}], got {reserve_bricks}")
        self.lock = threading.RLock()
        self._reserve = int(reserve_bricks)
        self._ready = 0  # rows [0, _ready) are initialised (NaN log-odds, faulted versions)
        self._filler: threading.Thread | None = None
        # the filler writes its chunk outside the map lock; allocating paths pause it
        self._fill_cv = threading.Condition()
        self._claim: tuple[int, int] | None = None  # rows the filler is writing now
        self._paused = 0
        self._scratch: list[list[np.ndarray | None]] = [[None, None], [None, None]]
        self._version = 0
        self.scans_inserted = 0
        self._alloc(_INIT_BRICKS, _INIT_HBITS)
        self._use_box = False
        self._box_keys = np.zeros(6, dtype=np.int64)
        self._box_pts = np.zeros(6, dtype=np.float32)
        self.bbx: tuple[np.ndarray, np.ndarray] | None = None
        if (bbx_min is None) != (bbx_max is None):
            raise MapError("give both bbx_min and bbx_max, or neither")
        if bbx_min is not None:
            self.set_bbx(bbx_min, bbx_max)
        self._top_up()

    # ------------------------------------------------------------------ bounding box

    def set_bbx(self, bbx_min: npt.ArrayLike | None, bbx_max: npt.ArrayLike | None) -> None:
        """Limit scan insertion to an axis box, as OctoMap's ``setBBXMin``/``setBBXMax`` +
        ``useBBXLimit(true)``; ``set_bbx(None, None)`` removes the limit.

        With a box (corners ``bbx_min``, ``bbx_max`` (3,) m, world): only cells whose key lies
        between the corners' keys (inclusive) are updated; an endpoint is marked occupied only
        when the point itself lies in the box (and is a hit); a ray clears cells from its
        origin on while they are inside the box and stops at the first cell outside it, so
        rays from an origin outside the box clear nothing.  That is OctoMap 1.10's
        ``computeUpdate``.  Cells already in the map outside the box are kept.

        Raises
        ------
        MapError
            On non-finite corners, ``bbx_min > bbx_max`` on an axis, or only one corner.
        """
        if bbx_min is None and bbx_max is None:
            with self.lock:
                self._use_box = False
                self.bbx = None
            return
        if bbx_min is None or bbx_max is None:
            raise MapError("give both bbx_min and bbx_max, or neither")
        lo = _as_vec3(bbx_min, "bbx_min").astype(np.float32)
        hi = _as_vec3(bbx_max, "bbx_max").astype(np.float32)
        if not (lo <= hi).all():
            raise MapError(f"bbx_min {lo.tolist()} must be <= bbx_max {hi.tolist()} per axis")
        # OctoMap keys the corners as floats, like the points
        klo = self._keys_of(lo.reshape(1, 3))[0]
        khi = self._keys_of(hi.reshape(1, 3))[0]
        with self.lock:
            self._box_keys = np.concatenate([klo, khi]).astype(np.int64)
            self._box_pts = np.concatenate([lo, hi]).astype(np.float32)
            self._use_box = True
            self.bbx = (lo.astype(np.float64), hi.astype(np.float64))

    # ------------------------------------------------------------------ storage

    def _alloc(self, nb: int, hbits: int) -> None:
        self._hbits = hbits
        self._hkeys = np.full(1 << hbits, -1, dtype=np.int64)
        self._hvals = np.full(1 << hbits, -1, dtype=np.int32)
        self._bkeys = np.zeros(nb, dtype=np.int64)
        self._lo = _pool_array((nb, kern.BCELLS), np.float32)
        self._ver = _pool_array((nb, kern.BCELLS), np.int32)
        self._bver = np.zeros(nb, dtype=np.int32)
        self._bocc = np.zeros(nb, dtype=np.int32)
        self._bknown = np.zeros(nb, dtype=np.int32)
        self._meta = np.zeros(4, dtype=np.int64)
        self._ready = 0

    def _grow(self, extra: int) -> None:
        """Make room for at least ``extra`` more bricks (pool and hash table)."""
        nb = int(self._meta[kern.M_NB])
        need = nb + max(extra, 1)
        cap = self._lo.shape[0]
        if need > cap:
            new = max(2 * cap, need)

            def grow(a: np.ndarray, fill: float | None) -> np.ndarray:
                out = (np.empty((new, *a.shape[1:]), dtype=a.dtype) if fill is not None
                       else _pool_array((new, *a.shape[1:]), a.dtype))
                out[:nb] = a[:nb]
                if fill is not None:
                    out[nb:] = fill
                return out

            # log-odds are initialised when a brick is allocated and versions start at zero
            # (fresh anonymous memory), so the new tail is never touched here
            self._bkeys = grow(self._bkeys, 0)
            self._lo = grow(self._lo, None)
            self._ver = grow(self._ver, None)
            self._bver = grow(self._bver, 0)
            self._bocc = grow(self._bocc, 0)
            self._bknown = grow(self._bknown, 0)
            # rows below the old frontier were initialised and are copied; rows allocated
            # since (this scan's, initialised later by apply_masks) and the fresh tail are not
            self._ready = min(self._ready, nb)
        hbits = self._hbits
        while need > (1 << hbits) // 2:
            hbits += 1
        if hbits != self._hbits:
            self._hkeys, self._hvals = kern.rehash(self._bkeys, nb, hbits)
            self._hbits = hbits

    def _top_up(self) -> None:
        """Start the background filler when the initialised reserve runs below half."""
        if self._reserve <= 0:
            return
        with self.lock:
            nb = int(self._meta[kern.M_NB])
            low = self._ready - nb < self._reserve // 2 and self._ready < self._lo.shape[0]
            if not low or (self._filler is not None and self._filler.is_alive()):
                return
            self._filler = threading.Thread(target=self._fill, name="occmap-reserve",
                                            daemon=True)
            self._filler.start()

    @contextlib.contextmanager
    def _quiesced(self) -> Iterator[None]:
        """Hold the filler off (and wait out its chunk in flight) while bricks are allocated
        or the pool arrays replaced; the caller holds :attr:`lock`."""
        with self._fill_cv:
            self._paused += 1
            while self._claim is not None:
                self._fill_cv.wait()
        try:
            yield
        finally:
            with self._fill_cv:
                self._paused -= 1

    def _fill(self) -> None:
        # Lowest CPU priority: the filler works in the gaps between scans and must not take a
        # core from the tracing threads (Linux nice applies per thread).
        with contextlib.suppress(OSError, AttributeError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        with self.lock:
            self._prefault_scratch()
        chunk = 256
        while True:
            # Claim a chunk above every allocated brick, write it without the map lock (so
            # inserts and queries never wait for it), publish it.  Allocating paths pause the
            # filler and wait for a claimed chunk, so a row is never written by both.
            with self._fill_cv:
                if self._paused:
                    return  # restarted by _top_up after the allocation
                nb = int(self._meta[kern.M_NB])
                lo, ver = self._lo, self._ver
                target = min(lo.shape[0], nb + self._reserve)
                a = max(self._ready, nb)
                if a >= target:
                    return
                b = min(target, a + chunk)
                self._claim = (a, b)
            lo[a:b] = np.nan
            ver[a:b] = 0
            with self._fill_cv:
                self._ready = b
                self._claim = None
                self._fill_cv.notify_all()

    def _prefault_scratch(self, bricks: int = 1 << 16) -> None:
        # The dense tracing grids (one per tracing thread), written once so their pages are
        # resident before the first scan (what a VLP-16 half-scan at 30 m needs).
        for sc in self._scratch:
            if sc[0] is None:
                sc[0] = np.zeros((bricks, 2 * kern.WORDS), dtype=np.uint64)
                sc[1] = np.zeros(bricks, dtype=np.uint8)
                sc[0].fill(0)
                sc[1].fill(0)

    def wait_reserve(self, timeout_s: float = 10.0) -> bool:
        """Wait until the background filler has initialised the reserve (see
        ``reserve_bricks``); returns False when ``timeout_s`` passed first."""
        t = self._filler
        if t is not None:
            t.join(timeout_s)
            return not t.is_alive()
        return True

    def _keys_of(self, points: np.ndarray) -> np.ndarray:
        # float32 first: OctoMap keys points stored as float
        p32 = points.astype(np.float32).astype(np.float64)
        return np.floor(p32 * self._resfac).astype(np.int64) + kern.KEY_OFFSET

    def _centers_of(self, keys: np.ndarray) -> np.ndarray:
        return (keys.astype(np.float64) - kern.KEY_OFFSET + 0.5) * self.resolution

    def _set_cells(self, keys: np.ndarray, values: np.ndarray) -> None:
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        values = np.ascontiguousarray(values, dtype=np.float32)
        self._version += 1
        start = 0
        with self._quiesced():
            while True:
                start = kern.set_cells(self._hkeys, self._hvals, self._hbits, self._bkeys,
                                       self._lo, self._ver, self._bver, self._bocc,
                                       self._bknown, self._meta, keys, values, self._l_thr,
                                       self._version, start)
                if start >= len(keys):
                    return
                self._grow(min(len(keys) - start, 1 << 16))

    # ------------------------------------------------------------------ insertion

    def insert_scan(
        self,
        points_world: npt.ArrayLike,
        origin: npt.ArrayLike,
        max_range: float = -1.0,
    ) -> None:
        """Integrate one scan like OctoMap's ``insertPointCloud``.

        Parameters
        ----------
        points_world : (N, 3) float array
            Ray end points (m, world ENU).
        origin : (3,) float array
            Sensor origin (m, world ENU).
        max_range : float
            Range limit (m); ``<= 0`` means unlimited.  Points at range ``>= max_range`` clear
            up to ``max_range`` and mark nothing.

        Raises
        ------
        MapError
            On non-finite points or origin, or a wrong shape; the map is then unchanged.
        """
        pts = _as_points(points_world, "points_world")
        o = _as_vec3(origin, "origin")
        if not np.isfinite(pts).all():
            bad = int(np.count_nonzero(~np.isfinite(pts).all(axis=1)))
            raise MapError(f"scan has {bad} point(s) with NaN or inf coordinates")
        if not math.isfinite(max_range):
            raise MapError(f"max_range must be finite, got {max_range}")
        pts32 = np.ascontiguousarray(pts, dtype=np.float32)
        o32 = np.ascontiguousarray(o, dtype=np.float32)
        mr = float(max_range) if max_range > 0 else -1.0
        with self.lock:
            ends, hit = kern.prepare_rays(pts32, o32, mr)
            parts = self._trace(o32, ends, hit)
            self._version += 1
            tasks = []
            with self._quiesced():
                for lkeys, lmarks in parts:
                    bidx = np.empty(len(lkeys), dtype=np.int64)
                    isnew = np.empty(len(lkeys), dtype=np.bool_)
                    start = 0
                    while True:
                        start = kern.alloc_bricks(self._hkeys, self._hvals, self._hbits,
                                                  self._bkeys, self._meta, self._lo.shape[0],
                                                  lkeys, bidx, isnew, start)
                        if start >= len(lkeys):
                            break
                        self._grow(len(lkeys) - start)
                    tasks.append((bidx, isnew, lmarks))
                for bidx, isnew, _ in tasks:
                    # after all allocations (a grow may have moved the frontier); rows below
                    # it were initialised by the filler
                    isnew &= bidx >= self._ready
            tail = (self._l_hit, self._l_miss, self._l_min, self._l_max, self._l_thr,
                    self._version)
            jobs = []
            for bidx, isnew, lmarks in tasks:
                cuts = (self._cuts(len(bidx), 2048) if len(tasks) == 1 else [0, len(bidx)])
                jobs += [(bidx, isnew, lmarks, a, b) for a, b in itertools.pairwise(cuts)]

            def apply(job: tuple) -> tuple[int, int]:
                bidx, isnew, lmarks, a, b = job
                return kern.apply_masks(self._lo, self._ver, self._bver, self._bocc,
                                        self._bknown, bidx, isnew, lmarks, a, b, *tail)

            # the halves' bricks are disjoint (merge_slab), so they apply in parallel: the
            # first job on this thread, the others on workers (all finished before leaving)
            futs = [_pool(self.threads).submit(apply, j) for j in jobs[1:]]
            try:
                res = [apply(j) for j in jobs[:1]]
            finally:
                rest = [f.result() for f in futs]
            res += rest
            self._meta[kern.M_KNOWN] += sum(r[0] for r in res)
            self._meta[kern.M_OCC] += sum(r[1] for r in res)
            self.scans_inserted += 1
        self._top_up()

    def _cuts(self, n: int, min_chunk: int) -> list[int]:
        k = max(1, min(self.threads, n // min_chunk))
        return [round(i * n / k) for i in range(k + 1)]

    def _trace(self, o32: np.ndarray, ends: np.ndarray,
               hit: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Traced per-brick masks of a scan, on two threads when there are enough rays: a
        list of disjoint ``(bkeys, masks)`` parts.

        The rays are split by the sign of their x or y direction (the axis that balances the
        halves' DDA steps): each half stays in its half-space of the origin, so the two traces
        share only the bricks of the origin's slab and joining them is cheap (splitting by
        index would make both traces cover the same bricks near the sensor, and the join a
        full hash merge).
        """
        n = len(ends)
        if self.threads < 2 or n < 2 * 8192:
            return [self._trace_part(0, o32, ends, hit, True)]
        axis, ea, ha, eb, hb = kern.split_halves(o32, ends, hit, self._resfac)
        # half b on a worker, half a on this thread: one wake-up per scan instead of two, and
        # this thread does not sleep while there is tracing to do
        fut = _pool(self.threads).submit(self._trace_part, 1, o32, eb, hb, False)
        try:
            ka, ma = self._trace_part(0, o32, ea, ha, False)
        finally:
            kb, mb = fut.result()
        slab = (math.floor(self._resfac * float(o32[axis])) + kern.KEY_OFFSET) >> kern.BSHIFT
        kern.merge_slab(ka, ma, kb, mb, axis, slab)
        return [(ka, ma), (kb, mb)]

    def _trace_part(self, k: int, o32: np.ndarray, ends: np.ndarray, hit: np.ndarray,
                    finalize: bool) -> tuple[np.ndarray, np.ndarray]:
        # the dense scratch grid of worker k (kept between scans: allocating and faulting in
        # megabytes per scan would cost more than the tracing), else the hashed path
        res = kern.trace_scan_dense(o32, ends, hit, self.resolution, self._resfac, finalize,
                                    self._box_keys, self._box_pts, self._use_box,
                                    self._scratch[k])
        if res is not None:
            return res
        return kern.trace_scan(o32, ends, hit, self.resolution, self._resfac, finalize,
                               self._box_keys, self._box_pts, self._use_box)

    # ------------------------------------------------------------------ point queries

    def log_odds(self, points: npt.ArrayLike) -> np.ndarray:
        """(M,) float32 log-odds at ``points`` (M, 3) m; NaN where unknown."""
        pts = _as_points(points, "points")
        keys = self._keys_of(np.nan_to_num(pts, nan=1e12))
        with self.lock:
            return kern.lookup(self._hkeys, self._hvals, self._hbits, self._lo, keys)

    def state(self, points: npt.ArrayLike) -> np.ndarray:
        """(M,) int8 class at ``points`` (M, 3) m: -1 free, 0 unknown, 1 occupied."""
        lo = self.log_odds(points)
        out = np.where(lo >= self._l_thr, 1, -1).astype(np.int8)
        out[np.isnan(lo)] = 0
        return out

    def probability(self, points: npt.ArrayLike) -> np.ndarray:
        """(M,) float64 occupancy probability at ``points`` (M, 3) m; 0.5 where unknown."""
        lo = self.log_odds(points).astype(np.float64)
        p = 1.0 - 1.0 / (1.0 + np.exp(lo))
        p[np.isnan(lo)] = 0.5
        return p

    # ------------------------------------------------------------------ whole-map queries

    def _export(self, which: int, token: int = 0) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            return kern.export_cells(self._bkeys, self._lo, self._ver, self._meta, which,
                                  self._l_thr, token)

    def occupied_centers(self) -> np.ndarray:
        """(K, 3) float64 centres (m) of occupied cells."""
        return self._centers_of(self._export(1)[0])

    def free_centers(self) -> np.ndarray:
        """(K, 3) float64 centres (m) of free cells."""
        return self._centers_of(self._export(-1)[0])

    def known_count(self) -> int:
        """Number of known (free or occupied) cells."""
        return int(self._meta[kern.M_KNOWN])

    def occupied_count(self) -> int:
        """Number of occupied cells."""
        return int(self._meta[kern.M_OCC])

    def bounds(self) -> np.ndarray | None:
        """(2, 3) float64 [min corner, max corner] (m) of the known cells' cubes, None if empty."""
        keys, _ = self._export(0)
        if len(keys) == 0:
            return None
        lo = (keys.min(axis=0) - kern.KEY_OFFSET).astype(np.float64) * self.resolution
        hi = (keys.max(axis=0) - kern.KEY_OFFSET + 1).astype(np.float64) * self.resolution
        return np.stack([lo, hi])

    def memory_bytes(self) -> int:
        """Bytes the map occupies: the bricks in use plus the hash table and counters.

        Reserved but never touched pool capacity is not counted (it is not resident);
        :meth:`capacity_bytes` gives the reservation.
        """
        nb = int(self._meta[kern.M_NB])
        per_brick = (self._lo.itemsize * kern.BCELLS + self._ver.itemsize * kern.BCELLS
                     + 8 + 3 * 4)
        return nb * per_brick + self._hkeys.nbytes + self._hvals.nbytes + self._meta.nbytes

    used_bytes = memory_bytes

    def capacity_bytes(self) -> int:
        """Bytes reserved by the map's arrays (allocated capacity)."""
        arrs = (self._hkeys, self._hvals, self._bkeys, self._lo, self._ver, self._bver,
                self._bocc, self._bknown, self._meta)
        return int(sum(a.nbytes for a in arrs))

    def to_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """All known cells: keys (K, 3) uint16 (OctoMap keys) and log-odds (K,) float32."""
        keys, vals = self._export(0)
        return keys.astype(np.uint16), vals

    def load_arrays(self, keys: npt.ArrayLike, log_odds: npt.ArrayLike) -> None:
        """Set cells from :meth:`to_arrays` output (exact log-odds, e.g. from a snapshot)."""
        k = np.asarray(keys)
        v = np.asarray(log_odds, dtype=np.float32)
        if k.ndim != 2 or k.shape[1] != 3 or len(v) != len(k):
            raise MapError(f"keys must be (K, 3) with K log-odds, got {k.shape}, {v.shape}")
        with self.lock:
            self._set_cells(k.astype(np.int64), v)

    # ------------------------------------------------------------------ shape queries

    def _key_box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kmin = np.floor(lo * self._resfac).astype(np.int64) + kern.KEY_OFFSET
        kmax = np.floor(hi * self._resfac).astype(np.int64) + kern.KEY_OFFSET
        return kmin, kmax

    def _query(self, lo: np.ndarray, hi: np.ndarray, kind: int, params: list[float],
               first_only: bool) -> np.ndarray:
        kmin, kmax = self._key_box(lo, hi)
        with self.lock:
            return kern.query_shape(self._hkeys, self._hvals, self._hbits, self._lo, self._bocc,
                                 kmin, kmax, kind, np.asarray(params, dtype=np.float64),
                                 self.resolution, self._l_thr, first_only)

    def any_occupied_in_box(self, lo: npt.ArrayLike, hi: npt.ArrayLike) -> bool:
        """Whether an occupied cell's cube intersects the axis box ``[lo, hi]`` (m, world)."""
        a = _as_vec3(lo, "lo")
        b = _as_vec3(hi, "hi")
        return len(self._query(np.minimum(a, b), np.maximum(a, b), 0, [0.0], True)) > 0

    def any_occupied_in_cylinder(self, center: npt.ArrayLike, radius_m: float,
                                 height_m: float) -> bool:
        """Whether an occupied cell's cube intersects a vertical cylinder.

        The cylinder is centred at ``center`` (3,) m with radius ``radius_m`` and total height
        ``height_m`` (from ``center[2] - height_m/2`` to ``center[2] + height_m/2``).
        """
        c = _as_vec3(center, "center")
        r = abs(float(radius_m))
        h = abs(float(height_m)) / 2.0
        lo = c - np.array([r, r, h])
        hi = c + np.array([r, r, h])
        return len(self._query(lo, hi, 1, [c[0], c[1], r], True)) > 0

    def any_occupied_along(self, p0: npt.ArrayLike, p1: npt.ArrayLike, radius_m: float) -> bool:
        """Whether an occupied cell's cube comes within ``radius_m`` of the segment p0-p1.

        That is, intersects the capsule swept by a sphere of radius ``radius_m`` from ``p0`` to
        ``p1`` (m, world).
        """
        a = _as_vec3(p0, "p0")
        b = _as_vec3(p1, "p1")
        r = abs(float(radius_m))
        lo = np.minimum(a, b) - r
        hi = np.maximum(a, b) + r
        return len(self._query(lo, hi, 2, [*a, *b, r], True)) > 0

    def occupied_within(self, point: npt.ArrayLike, distance_m: float) -> np.ndarray:
        """(K, 3) float64 centres of occupied cells whose centre is within ``distance_m``."""
        p = _as_vec3(point, "point")
        d = abs(float(distance_m))
        keys = self._query(p - d, p + d, 3, [*p, d], False)
        return self._centers_of(keys)

    # ------------------------------------------------------------------ change tracking

    @property
    def version(self) -> int:
        """Token naming the current state for :meth:`changes_since`."""
        return self._version

    def changes_since(self, token: int) -> tuple[int, np.ndarray, np.ndarray]:
        """Cells whose class changed after ``token``.

        Returns
        -------
        token : int
            Pass it to the next call.
        centers : (K, 3) float32
            Cell centres (m, world).
        states : (K,) int8
            Current class: -1 free, 0 unknown (deleted), 1 occupied.  With ``token == 0``
            every known cell (no unknown ones).
        """
        with self.lock:
            nb = int(self._meta[kern.M_NB])
            bidx = kern.changed_bricks(self._bver, nb, int(token))
            keys, vals = kern.export_changed(self._bkeys, self._lo, self._ver, bidx, self._l_thr,
                                          int(token))
            now = self._version
        states = np.where(vals >= self._l_thr, 1, -1).astype(np.int8)
        states[np.isnan(vals)] = 0
        return now, self._centers_of(keys).astype(np.float32), states

    def set_states(self, centers: npt.ArrayLike, states: npt.ArrayLike) -> None:
        """Apply received classes (a replica of another map, e.g. a ``MapUpdate``).

        Occupied cells get the ``clamp_max`` log-odds, free ones ``clamp_min``, unknown ones
        are deleted.  ``centers`` (K, 3) m, ``states`` (K,) int8 in {-1, 0, 1}.
        """
        c = _as_points(centers, "centers")
        s = np.asarray(states).reshape(-1)
        if len(s) != len(c):
            raise MapError(f"{len(c)} centers but {len(s)} states")
        if not np.isfinite(c).all():
            raise MapError("centers contain NaN or inf")
        if s.size and (s.min() < -1 or s.max() > 1):
            raise MapError("states must be -1, 0 or 1")
        vals = np.full(len(s), np.nan, dtype=np.float32)
        vals[s == 1] = self._l_max
        vals[s == -1] = self._l_min
        keys = np.floor(c * self._resfac).astype(np.int64) + kern.KEY_OFFSET
        with self.lock:
            self._set_cells(keys, vals)

    def clear(self) -> None:
        """Forget every cell (the change token keeps increasing)."""
        with self.lock:
            self._version += 1
            v = self._version
            with self._quiesced():
                self._alloc(_INIT_BRICKS, _INIT_HBITS)
            self._version = v
        self._top_up()

    # ------------------------------------------------------------------ .bt files

    def to_bt_bytes(self) -> bytes:
        """The map in OctoMap's binary ``.bt`` format (max-likelihood classes, pruned)."""
        keys, vals = self._export(0)
        occ = vals >= self._l_thr
        return _bt.encode(keys, occ, self.resolution)

    def write_bt(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_bt_bytes` to ``path`` (atomically: temp file then rename)."""
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_bytes(self.to_bt_bytes())
        os.replace(tmp, p)

    @classmethod
    def from_bt_bytes(cls, data: bytes, max_cells: int = 100_000_000,
                      **params: float) -> OccupancyMap:
        """A map from OctoMap ``.bt`` bytes (free cells at ``clamp_min``, occupied at max).

        ``max_cells`` bounds the number of finest-level cells the pruned tree may expand to.

        Raises
        ------
        MapError
            On a malformed file, naming the problem.
        """
        res, keys, occ = _bt.decode(data, max_cells=max_cells)
        m = cls(resolution=res, **params)
        vals = np.where(occ, m._l_max, m._l_min).astype(np.float32)
        with m.lock:
            m._set_cells(keys, vals)
        return m

    @classmethod
    def read_bt(cls, path: str | os.PathLike[str], **kwargs: float) -> OccupancyMap:
        """Read an OctoMap ``.bt`` file (see :meth:`from_bt_bytes`)."""
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise MapError(f"cannot read {path}: {exc}") from exc
        return cls.from_bt_bytes(data, **kwargs)


def warmup() -> None:
    """Compile (or load from numba's cache) every kernel, the threaded paths included."""
    m = OccupancyMap(0.1)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = d * rng.uniform(0.5, 4.0, (len(d), 1))
    pts[:10] *= 20.0  # a few no-returns
    m.insert_scan(pts, np.zeros(3), max_range=30.0)
    # the hashed tracing path (scans whose brick box is too large for the dense grid)
    p32 = pts[:100].astype(np.float32)
    o32 = np.zeros(3, dtype=np.float32)
    ends, hit = kern.prepare_rays(p32, o32, 30.0)
    kern.trace_scan(o32, ends, hit, m.resolution, m._resfac, True, m._box_keys, m._box_pts,
                    m._use_box)
    few = pts[:3]
    m.state(few)
    m.changes_since(0)
    m.changes_since(m.version - 1)
    m.set_states(few, np.array([1, -1, 0], dtype=np.int8))
    m.any_occupied_in_box([-1, -1, -1], [1, 1, 1])
    m.any_occupied_in_cylinder([0, 0, 0], 1.0, 1.0)
    m.any_occupied_along([0, 0, 0], [1, 1, 1], 0.5)
    m.occupied_within([0, 0, 0], 2.0)
    m.free_centers()
    m.to_arrays()
    OccupancyMap.from_bt_bytes(m.to_bt_bytes())
