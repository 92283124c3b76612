"""numba kernels behind :class:`services.mapper.core.occupancy.OccupancyMap`.

Storage layout (all plain numpy arrays, owned by the map object):

* The map is a set of *bricks* of 8 x 8 x 8 cells.  A brick is addressed by the OctoMap keys of
  its cells shifted right by 3 (13 bits per axis), packed into one int64 ``bkey``.
* ``hkeys``/``hvals``: an open-addressing (linear probing, Fibonacci hashing) table from ``bkey``
  to a brick index; ``-1`` marks an empty slot.  Load is kept <= 1/2; the Python side doubles it.
* Per brick: ``lo[b, 512]`` float32 log-odds (NaN = unknown), ``ver[b, 512]`` int32 version at
  which the cell last changed class, ``bver[b]`` max of those, ``bocc[b]`` occupied cells,
  ``bknown[b]`` known cells.
* ``meta`` int64: [n_bricks, n_known, n_occupied].

Scan insertion is three passes, none of which touches the map while rays are traced:

1. :func:`trace_scan_dense` marks every endpoint ("occupied") and every cell a ray crosses
   ("free") as bits in a reusable dense brick-major grid over the scan's brick box, then
   collects the touched bricks as ``(bkeys, masks)``: per brick 8 uint64 words of occupied bits
   and 8 of free bits.  Scans whose box is too large (no range limit) use :func:`trace_scan`,
   the same marks through a scan-local brick hash.  Two threads trace the two half-spaces of
   the origin (:func:`split_halves`); only the origin's brick slab can appear in both
   (:func:`merge_slab`).
2. :func:`alloc_bricks` finds or registers each touched brick in the map's hash.
3. :func:`apply_masks` updates one cell per marked bit, brick by brick (threads take disjoint
   bricks).

Bricks rather than one hash entry per cell because a ray visits ~8 consecutive cells per brick,
and because a brick's 512 cells are one contiguous 2 KiB row that the update streams through.

Kernels that may allocate bricks take a ``start`` index and return the index they stopped at when
capacity runs short; the caller grows the arrays and calls again (nothing is half-applied).

Floating point follows OctoMap's ``computeRayKeys``/``computeUpdate`` operation by operation
(float32 where OctoMap uses ``float``, float64 where it uses ``double``) so that the traversed
cells, and therefore the log-odds, match the C++ reference bit for bit.
"""

from __future__ import annotations

import math

import llvmlite.ir as llir
import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.cpython.unsafe.numbers import trailing_zeros
from numba.extending import intrinsic

KEY_OFFSET = 32768
KEY_LIMIT = 65536
BSHIFT = 3
BSIZE = 1 << BSHIFT
BMASK = BSIZE - 1
BCELLS = BSIZE * BSIZE * BSIZE
WORDS = max(1, BCELLS // 64)  # uint64 words of one per-brick cell mask
_FIB = np.uint64(0x9E3779B97F4A7C15)
_U1 = np.uint64(1)
_U63 = np.uint64(63)
_MAXF = np.finfo(np.float64).max
# Index of an isolated bit 2**k: (2**k * _DEBRUIJN_MUL) >> 58 is unique per k (de Bruijn).
_DEBRUIJN_MUL = np.uint64(0x03F79D71B4CB0A89)
_DEBRUIJN = np.array([0, 1, 48, 2, 57, 49, 28, 3, 61, 58, 50, 42, 38, 29, 17, 4, 62, 55, 59, 36,
                      53, 51, 43, 22, 45, 39, 33, 30, 24, 18, 12, 5, 63, 47, 56, 27, 60, 41, 37,
                      16, 54, 35, 52, 21, 44, 32, 23, 11, 46, 26, 40, 15, 34, 20, 31, 10, 25, 14,
                      19, 9, 13, 8, 7, 6], dtype=np.int64)



@intrinsic
def _prefetch(typingctx, arr, idx):
    """``llvm.prefetch`` of ``arr[idx]`` (read, high locality) for a 1-D array."""
    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]],
                                       wraparound=False, boundscheck=False)
        i8p = llir.IntType(8).as_pointer()
        i32 = llir.IntType(32)
        fnty = llir.FunctionType(llir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
        builder.call(fn, [builder.bitcast(ptr, i8p), llir.Constant(i32, 0),
                          llir.Constant(i32, 3), llir.Constant(i32, 1)])
        return context.get_dummy_value()
    return types.void(arr, idx), codegen


M_NB = 0
M_KNOWN = 1
M_OCC = 2


@njit(cache=True, inline="always")
def _pack(bx, by, bz):
    return np.int64(bx) | (np.int64(by) << 16) | (np.int64(bz) << 32)


@njit(cache=True, inline="always")
def _cell(kx, ky, kz):
    return (kx & BMASK) | ((ky & BMASK) << BSHIFT) | ((kz & BMASK) << (2 * BSHIFT))


@njit(cache=True, inline="always")
def _slot(bkey, hbits):
    h = np.uint64(bkey) * _FIB
    return np.int64(h >> np.uint64(64 - hbits))


@njit(cache=True, inline="always")
def find_brick(hkeys, hvals, hbits, bkey):
    """Brick index of ``bkey`` or -1."""
    mask = hkeys.shape[0] - 1
    s = _slot(bkey, hbits)
    while True:
        k = hkeys[s]
        if k == bkey:
            return hvals[s]
        if k == -1:
            return -1
        s = (s + 1) & mask


@njit(cache=True, inline="always")
def get_or_create(hkeys, hvals, hbits, bkeys, lo, ver, meta, bkey):
    """Brick index of ``bkey``, allocating it (all cells unknown) if absent.

    The caller guarantees capacity (pool and hash load) and a zero-filled ``ver`` pool.
    """
    mask = hkeys.shape[0] - 1
    s = _slot(bkey, hbits)
    while True:
        k = hkeys[s]
        if k == bkey:
            return hvals[s]
        if k == -1:
            break
        s = (s + 1) & mask
    b = meta[M_NB]
    meta[M_NB] = b + 1
    hkeys[s] = bkey
    hvals[s] = b
    bkeys[b] = bkey
    # ``ver`` of a never-used brick is already zero (zero-filled pool, bricks are not reused)
    for c in range(BCELLS):
        lo[b, c] = np.float32(np.nan)
    return b


@njit(cache=True)
def rehash(bkeys, nb, hbits):
    """A fresh table of ``2**hbits`` slots holding bricks ``0..nb-1``."""
    cap = 1 << hbits
    hkeys = np.full(cap, -1, dtype=np.int64)
    hvals = np.full(cap, -1, dtype=np.int32)
    mask = cap - 1
    for b in range(nb):
        bkey = bkeys[b]
        s = _slot(bkey, hbits)
        while hkeys[s] != -1:
            s = (s + 1) & mask
        hkeys[s] = bkey
        hvals[s] = b
    return hkeys, hvals


@njit(cache=True, inline="always")
def _cls(v, thr):
    if v != v:
        return 0
    if v >= thr:
        return 1
    return -1


@njit(cache=True, inline="always")
def _key(x, resfac):
    return np.int64(math.floor(resfac * np.float64(x))) + KEY_OFFSET


@njit(cache=True)
def prepare_rays(pts, origin, maxrange):
    """Ray end points as OctoMap's computeUpdate builds them.

    Returns ``ends`` (N, 3) float32 and ``hit`` (N,) bool: a point is a hit when ``maxrange < 0``
    or its range is ``< maxrange``; otherwise the ray ends at ``maxrange`` along its direction.
    """
    n = pts.shape[0]
    ends = np.empty((n, 3), dtype=np.float32)
    hit = np.zeros(n, dtype=np.bool_)
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    mr32 = np.float32(maxrange)
    for i in range(n):
        dx = pts[i, 0] - ox
        dy = pts[i, 1] - oy
        dz = pts[i, 2] - oz
        nsq = dx * dx + dy * dy + dz * dz
        norm = math.sqrt(np.float64(nsq))
        if maxrange < 0.0 or norm < maxrange:
            hit[i] = True
            ends[i, 0] = pts[i, 0]
            ends[i, 1] = pts[i, 1]
            ends[i, 2] = pts[i, 2]
        else:
            ln = np.float32(norm)
            if norm > 0.0:
                dx = dx / ln
                dy = dy / ln
                dz = dz / ln
            ends[i, 0] = ox + dx * mr32
            ends[i, 1] = oy + dy * mr32
            ends[i, 2] = oz + dz * mr32
    return ends, hit


@njit(cache=True, inline="always")
def _local_slot(lh_keys, bkey):
    mask = lh_keys.shape[0] - 1
    s = np.int64((np.uint64(bkey) * _FIB) >> np.uint64(40)) & mask
    while True:
        k = lh_keys[s]
        if k == bkey or k == -1:
            return s
        s = (s + 1) & mask


@njit(cache=True)
def _local_grow(lh_keys, lh_vals, lkeys, lmarks, n):
    """Double the scan-local brick set (keys, masks and its hash table)."""
    cap = lkeys.shape[0] * 2
    nk = np.empty(cap, dtype=np.int64)
    nk[:n] = lkeys[:n]
    nm = np.zeros((cap, 2 * WORDS), dtype=np.uint64)
    nm[:n] = lmarks[:n]
    hk = np.full(2 * cap, -1, dtype=np.int64)
    hv = np.full(2 * cap, -1, dtype=np.int32)
    for j in range(n):
        s = _local_slot(hk, nk[j])
        hk[s] = nk[j]
        hv[s] = j
    return hk, hv, nk, nm


@njit(cache=True, inline="always")
def _ray_setup(ends, i, ox, oy, oz, kox, koy, koz, resolution, resfac, halfres):
    """Per-ray DDA state as OctoMap's ``computeRayKeys`` sets it up.

    Returns ``(ok, need, kex, key_, kez, s0, s1, s2, t0, t1, t2, e0, e1, e2, flen, guard)``;
    ``ok`` is False for a ray OctoMap skips (end outside the key space, or in the origin cell).
    ``need`` bounds the bricks the ray can visit.
    """
    kex = _key(ends[i, 0], resfac)
    key_ = _key(ends[i, 1], resfac)
    kez = _key(ends[i, 2], resfac)
    ok = not (kex < 0 or key_ < 0 or kez < 0 or kex >= KEY_LIMIT or key_ >= KEY_LIMIT
              or kez >= KEY_LIMIT or (kex == kox and key_ == koy and kez == koz))
    need = 4 + (abs((kex >> BSHIFT) - (kox >> BSHIFT)) + abs((key_ >> BSHIFT) - (koy >> BSHIFT))
                + abs((kez >> BSHIFT) - (koz >> BSHIFT)))
    dx = ends[i, 0] - ox
    dy = ends[i, 1] - oy
    dz = ends[i, 2] - oz
    length = np.float32(math.sqrt(np.float64(dx * dx + dy * dy + dz * dz)))
    if not ok:
        length = np.float32(1.0)
    d0 = dx / length
    d1 = dy / length
    d2 = dz / length
    # step, first border crossing (tMax) and crossing period (tDelta) per axis, in
    # OctoMap's precision: voxel border in double, half resolution rounded to float
    s0 = 0
    t0 = _MAXF
    e0 = _MAXF
    if d0 != 0.0:
        s0 = 1 if d0 > 0.0 else -1
        b = (np.float64(kox - KEY_OFFSET) + 0.5) * resolution + s0 * halfres
        t0 = (b - np.float64(ox)) / np.float64(d0)
        e0 = resolution / abs(np.float64(d0))
    s1 = 0
    t1 = _MAXF
    e1 = _MAXF
    if d1 != 0.0:
        s1 = 1 if d1 > 0.0 else -1
        b = (np.float64(koy - KEY_OFFSET) + 0.5) * resolution + s1 * halfres
        t1 = (b - np.float64(oy)) / np.float64(d1)
        e1 = resolution / abs(np.float64(d1))
    s2 = 0
    t2 = _MAXF
    e2 = _MAXF
    if d2 != 0.0:
        s2 = 1 if d2 > 0.0 else -1
        b = (np.float64(koz - KEY_OFFSET) + 0.5) * resolution + s2 * halfres
        t2 = (b - np.float64(oz)) / np.float64(d2)
        e2 = resolution / abs(np.float64(d2))
    guard = 2 * (abs(kex - kox) + abs(key_ - koy) + abs(kez - koz)) + 8
    return (ok, need, kex, key_, kez, s0, s1, s2, t0, t1, t2, e0, e1, e2, np.float64(length),
            guard)


@njit(cache=True, inline="always")
def _local_brick(bkey, kx, ky, kz, grid, g, lkeys, lh_keys, lh_vals, nl):
    """Scan-local index of the brick of key ``(kx, ky, kz)``, added when new: through the dense
    brick grid where it covers the brick, else through the local hash.  Returns ``(lid, nl)``."""
    gx = (kx >> BSHIFT) - g[0]
    gy = (ky >> BSHIFT) - g[1]
    gz = (kz >> BSHIFT) - g[2]
    if 0 <= gx < g[3] and 0 <= gy < g[4] and 0 <= gz < g[5]:
        gi = (gx * g[4] + gy) * g[5] + gz
        lid = grid[gi]
        if lid < 0:
            lid = nl
            grid[gi] = nl
            lkeys[nl] = bkey
            nl += 1
        return lid, nl
    s = _local_slot(lh_keys, bkey)
    if lh_keys[s] == -1:
        lh_keys[s] = bkey
        lh_vals[s] = nl
        lkeys[nl] = bkey
        nl += 1
    return lh_vals[s], nl


@njit(cache=True, nogil=True)
def _trace_inner(origin, ends, hit, resolution, resfac, lkeys, lmarks, lh_keys, lh_vals, st,
                 grid, g, box, pbox, use_box):
    """The loop of :func:`trace_scan`; returns when done or when the local set is too small.

    ``st`` = [phase (0 endpoints, 1 rays, 2 done), next index, bricks used].  Kept separate from
    the allocation so the hot loop's arrays are loop invariant (numba compiles a loop that may
    reassign its arrays several times slower).
    """
    n = ends.shape[0]
    cap = lkeys.shape[0]
    nl = st[2]
    # endpoints first
    if st[0] == 0:
        i0 = st[1]
    else:
        i0 = n
    for i in range(i0, n):
        if not hit[i]:
            continue
        kx = _key(ends[i, 0], resfac)
        ky = _key(ends[i, 1], resfac)
        kz = _key(ends[i, 2], resfac)
        if kx < 0 or ky < 0 or kz < 0 or kx >= KEY_LIMIT or ky >= KEY_LIMIT or kz >= KEY_LIMIT:
            continue
        if use_box and not (pbox[0] <= ends[i, 0] <= pbox[3] and pbox[1] <= ends[i, 1] <= pbox[4]
                            and pbox[2] <= ends[i, 2] <= pbox[5]):
            continue  # OctoMap marks an endpoint only when the point is inside the box
        bkey = _pack(kx >> BSHIFT, ky >> BSHIFT, kz >> BSHIFT)
        if 2 * (nl + 1) > cap:
            st[0] = 0
            st[1] = i
            st[2] = nl
            return
        lid, nl = _local_brick(bkey, kx, ky, kz, grid, g, lkeys, lh_keys, lh_vals, nl)
        c = _cell(kx, ky, kz)
        lmarks[lid, c >> 6] |= _U1 << (np.uint64(c) & _U63)

    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    kox = _key(ox, resfac)
    koy = _key(oy, resfac)
    koz = _key(oz, resfac)
    if (kox < 0 or koy < 0 or koz < 0 or kox >= KEY_LIMIT or koy >= KEY_LIMIT
            or koz >= KEY_LIMIT):
        st[0] = 2  # OctoMap inserts no ray from an origin outside the key space
        st[2] = nl
        return
    bx0 = box[0]
    by0 = box[1]
    bz0 = box[2]
    bx1 = box[3]
    by1 = box[4]
    bz1 = box[5]
    if use_box and not (bx0 <= kox <= bx1 and by0 <= koy <= by1 and bz0 <= koz <= bz1):
        st[0] = 2  # every ray starts outside the box, where OctoMap stops clearing at once
        st[2] = nl
        return
    halfres = np.float64(np.float32(resolution * 0.5))
    cbk = np.int64(-1)
    lid = 0
    i0 = st[1] if st[0] == 1 else 0
    for i in range(i0, n):
        (ok, need, kex, key_, kez, s0, s1, s2, t0, t1, t2, e0, e1, e2, flen,
         guard) = _ray_setup(ends, i, ox, oy, oz, kox, koy, koz, resolution, resfac, halfres)
        if not ok:
            continue
        if 2 * (nl + need) > cap:
            st[0] = 1
            st[1] = i
            st[2] = nl
            return
        x = kox
        y = koy
        z = koz
        while True:
            if use_box and not (bx0 <= x <= bx1 and by0 <= y <= by1 and bz0 <= z <= bz1):
                break  # left the (convex) box: OctoMap stops clearing this ray here
            bkey = _pack(x >> BSHIFT, y >> BSHIFT, z >> BSHIFT)
            if bkey != cbk:
                cbk = bkey
                lid, nl = _local_brick(bkey, x, y, z, grid, g, lkeys, lh_keys, lh_vals, nl)
            c = _cell(x, y, z)
            lmarks[lid, WORDS + (c >> 6)] |= _U1 << (np.uint64(c) & _U63)
            # advance along the axis whose border comes first (OctoMap's tie order)
            if t0 < t1:
                if t0 < t2:
                    x += s0
                    t0 += e0
                else:
                    z += s2
                    t2 += e2
            else:
                if t1 < t2:
                    y += s1
                    t1 += e1
                else:
                    z += s2
                    t2 += e2
            if x == kex and y == key_ and z == kez:
                break
            if min(t0, min(t1, t2)) > flen:
                break
            guard -= 1
            if guard < 0:
                break
    st[0] = 2
    st[2] = nl


DENSE_MAX_BRICKS = 1 << 20  # 128 MiB of scratch masks at most; longer scans use the hash path


@njit(cache=True, nogil=True)
def scan_grid(origin, ends, resfac):
    """Brick box of a scan: ``(g0, g1, g2, n0, n1, n2)``, the lowest brick coordinates (one
    brick of margin) and the extent per axis, covering the origin and every end point."""
    g = np.zeros(6, dtype=np.int64)
    lo_b = np.empty(3, dtype=np.int64)
    hi_b = np.empty(3, dtype=np.int64)
    for d in range(3):
        k = _key(origin[d], resfac)
        lo_b[d] = k
        hi_b[d] = k
    for i in range(ends.shape[0]):
        for d in range(3):
            k = _key(ends[i, d], resfac)
            lo_b[d] = min(lo_b[d], k)
            hi_b[d] = max(hi_b[d], k)
    for d in range(3):
        g[d] = (max(lo_b[d], 0) >> BSHIFT) - 1
        g[3 + d] = (min(hi_b[d], KEY_LIMIT - 1) >> BSHIFT) - g[d] + 2
    return g


@njit(cache=True, nogil=True)
def _dense_rays(origin, ends, hit, resolution, resfac, g, dense, touched, box, pbox, use_box):
    """Mark a scan into a dense brick-major bit grid (the fast path of :func:`trace_scan`).

    ``dense`` is (>= n0*n1*n2, 2*WORDS) uint64 laid out like the per-brick masks, ``touched``
    flags the bricks written.  Keys are taken relative to the grid's corner: its corner is a
    multiple of the brick size, so the low key bits (the cell inside the brick) are unchanged
    and each step needs no bounds check, no brick lookup and few live registers.
    """
    flat = dense.reshape(-1)
    n = ends.shape[0]
    rx = g[0] << BSHIFT
    ry = g[1] << BSHIFT
    rz = g[2] << BSHIFT
    sy = g[4] * g[5]
    sz = g[5]
    vol = np.uint64(g[3] * sy)
    for i in range(n):
        if not hit[i]:
            continue
        kx = _key(ends[i, 0], resfac)
        ky = _key(ends[i, 1], resfac)
        kz = _key(ends[i, 2], resfac)
        if kx < 0 or ky < 0 or kz < 0 or kx >= KEY_LIMIT or ky >= KEY_LIMIT or kz >= KEY_LIMIT:
            continue
        if use_box and not (pbox[0] <= ends[i, 0] <= pbox[3] and pbox[1] <= ends[i, 1] <= pbox[4]
                            and pbox[2] <= ends[i, 2] <= pbox[5]):
            continue  # OctoMap marks an endpoint only when the point is inside the box
        x = kx - rx
        y = ky - ry
        z = kz - rz
        gi = (x >> BSHIFT) * sy + (y >> BSHIFT) * sz + (z >> BSHIFT)
        touched[gi] = 1
        flat[np.uint64(gi * (2 * WORDS) + (z & BMASK))] |= _U1 << np.uint64(
            (x & BMASK) | ((y & BMASK) << BSHIFT))
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    kox = _key(ox, resfac)
    koy = _key(oy, resfac)
    koz = _key(oz, resfac)
    if (kox < 0 or koy < 0 or koz < 0 or kox >= KEY_LIMIT or koy >= KEY_LIMIT
            or koz >= KEY_LIMIT):
        return  # OctoMap inserts no ray from an origin outside the key space
    if use_box and not (box[0] <= kox <= box[3] and box[1] <= koy <= box[4]
                        and box[2] <= koz <= box[5]):
        return  # every ray starts outside the box, where OctoMap stops clearing at once
    # the box in grid-relative keys (only read when use_box)
    bx0 = box[0] - rx
    by0 = box[1] - ry
    bz0 = box[2] - rz
    bx1 = box[3] - rx
    by1 = box[4] - ry
    bz1 = box[5] - rz
    halfres = np.float64(np.float32(resolution * 0.5))
    for i in range(n):
        r = _ray_setup(ends, i, ox, oy, oz, kox, koy, koz, resolution, resfac, halfres)
        if not r[0]:
            continue
        ex = r[2] - rx
        ey = r[3] - ry
        ez = r[4] - rz
        s0 = r[5]
        s1 = r[6]
        s2 = r[7]
        t0 = r[8]
        t1 = r[9]
        t2 = r[10]
        e0 = r[11]
        e1 = r[12]
        e2 = r[13]
        flen = r[14]
        guard = r[15]
        x = kox - rx
        y = koy - ry
        z = koz - rz
        # Steps each axis may still take inside the box: every axis moves monotonically, so
        # "the cell is outside the box" is "some axis ran out of steps" (one counter per step
        # instead of six compares).
        big = np.int64(1) << 40
        cx = big
        cy = big
        cz = big
        if use_box:
            cx = (bx1 - x) if s0 > 0 else (x - bx0)
            cy = (by1 - y) if s1 > 0 else (y - by0)
            cz = (bz1 - z) if s2 > 0 else (z - bz0)
        # Each step moves one axis one cell towards the end cell, so the ray can only be at
        # the end cell after exactly ``left`` steps (and never once an axis overshoots): the
        # end test is a countdown, the coordinates are compared once.
        left = abs(ex - x) + abs(ey - y) + abs(ez - z)
        # The brick index follows the steps: it moves by one brick stride when the stepped
        # coordinate enters a new brick (its low bits wrap), instead of being recomputed.
        gi = (x >> BSHIFT) * sy + (y >> BSHIFT) * sz + (z >> BSHIFT)
        wx = 0 if s0 > 0 else BMASK
        wy = 0 if s1 > 0 else BMASK
        wz = 0 if s2 > 0 else BMASK
        dgx = s0 * sy
        dgy = s1 * sz
        dgz = s2
        # Far from the end cell neither exit test can fire: with >= 4 steps left some axis
        # still has a whole cell to cross, i.e. >= one resolution of ray length, which no
        # rounding of t or of the float32 length comes near.  So the bulk of the ray runs
        # without them (8 steps of margin), and the last steps run the exact loop below.  The
        # two loops repeat the step code on purpose: this is the hottest loop of the mapper.
        while left > 8:
            ugi = np.uint64(gi)
            if ugi >= vol:
                left = -1
                break
            touched[ugi] = 1
            flat[ugi * np.uint64(2 * WORDS) + np.uint64(WORDS + (z & BMASK))] |= _U1 << np.uint64(
                (x & BMASK) | ((y & BMASK) << BSHIFT))
            if t0 < t1:
                if t0 < t2:
                    x += s0
                    t0 += e0
                    cx -= 1
                    if cx < 0:
                        left = -1
                        break
                    if (x & BMASK) == wx:
                        gi += dgx
                else:
                    z += s2
                    t2 += e2
                    cz -= 1
                    if cz < 0:
                        left = -1
                        break
                    if (z & BMASK) == wz:
                        gi += dgz
            else:
                if t1 < t2:
                    y += s1
                    t1 += e1
                    cy -= 1
                    if cy < 0:
                        left = -1
                        break
                    if (y & BMASK) == wy:
                        gi += dgy
                else:
                    z += s2
                    t2 += e2
                    cz -= 1
                    if cz < 0:
                        left = -1
                        break
                    if (z & BMASK) == wz:
                        gi += dgz
            left -= 1
            guard -= 1
        if left < 0:
            continue
        while True:
            gi = (x >> BSHIFT) * sy + (y >> BSHIFT) * sz + (z >> BSHIFT)
            ugi = np.uint64(gi)
            if ugi >= vol:
                break  # float overshoot past the grid's margin: never seen, but stay in bounds
            touched[ugi] = 1
            flat[ugi * np.uint64(2 * WORDS) + np.uint64(WORDS + (z & BMASK))] |= _U1 << np.uint64(
                (x & BMASK) | ((y & BMASK) << BSHIFT))
            # advance along the axis whose border comes first (OctoMap's tie order)
            if t0 < t1:
                if t0 < t2:
                    x += s0
                    t0 += e0
                    cx -= 1
                    if cx < 0:
                        break  # left the (convex) box: OctoMap stops clearing this ray here
                else:
                    z += s2
                    t2 += e2
                    cz -= 1
                    if cz < 0:
                        break
            else:
                if t1 < t2:
                    y += s1
                    t1 += e1
                    cy -= 1
                    if cy < 0:
                        break
                else:
                    z += s2
                    t2 += e2
                    cz -= 1
                    if cz < 0:
                        break
            left -= 1
            if left == 0 and x == ex and y == ey and z == ez:
                break
            if min(t0, min(t1, t2)) > flen:
                break
            guard -= 1
            if guard < 0:
                break


@njit(cache=True, nogil=True)
def _dense_collect(g, dense, touched, finalize):
    """The touched bricks of the dense grid as ``(bkeys, masks)``; clears what it read, so
    the scratch grid is all zero again for the next scan."""
    vol = g[3] * g[4] * g[5]
    m = 0
    for gi in range(vol):
        if touched[gi]:
            m += 1
    keys = np.empty(m, dtype=np.int64)
    masks = np.empty((m, 2 * WORDS), dtype=np.uint64)
    j = 0
    sy = g[4] * g[5]
    sz = g[5]
    for gi in range(vol):
        if not touched[gi]:
            continue
        touched[gi] = 0
        bx = gi // sy
        rem = gi - bx * sy
        by = rem // sz
        bz = rem - by * sz
        keys[j] = _pack(bx + g[0], by + g[1], bz + g[2])
        for w in range(2 * WORDS):
            masks[j, w] = dense[gi, w]
            dense[gi, w] = 0
        if finalize:
            for w in range(WORDS):
                masks[j, WORDS + w] &= ~masks[j, w]
        j += 1
    return keys, masks


def trace_scan_dense(origin, ends, hit, resolution, resfac, finalize, box, pbox, use_box,
                     scratch):
    """:func:`trace_scan` through a reusable dense scratch grid: same result, a fraction of
    the work per ray step.  ``scratch`` is a list ``[dense, touched]`` (all zero, or None) that
    is grown here as needed; returns None when the scan's brick box is too large for it."""
    g = scan_grid(origin, ends, resfac)
    vol = int(g[3] * g[4] * g[5])
    if vol > DENSE_MAX_BRICKS or min(g[3], g[4], g[5]) <= 0:
        return None
    if scratch[0] is None or scratch[0].shape[0] < vol:
        cap = max(vol, 1 << 14)
        scratch[0] = np.zeros((cap, 2 * WORDS), dtype=np.uint64)
        scratch[1] = np.zeros(cap, dtype=np.uint8)
    _dense_rays(origin, ends, hit, resolution, resfac, g, scratch[0], scratch[1], box, pbox,
                use_box)
    return _dense_collect(g, scratch[0], scratch[1], finalize)


@njit(cache=True, nogil=True)
def trace_scan(origin, ends, hit, resolution, resfac, finalize, box, pbox, use_box):
    """Cells one scan touches, as per-brick bit masks (OctoMap's computeUpdate).

    Endpoints of hits are flagged "occupied"; every cell a ray traverses (3D-DDA as OctoMap's
    computeRayKeys: origin cell included, end cell excluded) is flagged "free"; the free mask
    finally loses every occupied bit, so an endpoint is never cleared in the same scan.

    With ``use_box`` (OctoMap 1.10's ``useBBXLimit``): an endpoint is marked only when the
    point lies in ``pbox`` = (min xyz, max xyz) float32; a ray marks cells from the origin on
    while they are inside the key box ``box`` = (min keys, max keys) and stops at the first one
    outside, so a ray from an origin outside the box marks nothing.

    Returns ``(bkeys (B,) int64, masks (B, 2*WORDS) uint64)``: words ``0..WORDS-1`` occupied,
    ``WORDS..2*WORDS-1`` free.  Nothing global is touched, so the caller can apply the result
    brick by brick with streaming memory access.
    """
    cap = 4096
    lkeys = np.empty(cap, dtype=np.int64)
    lmarks = np.zeros((cap, 2 * WORDS), dtype=np.uint64)
    lh_keys = np.full(2 * cap, -1, dtype=np.int64)
    lh_vals = np.full(2 * cap, -1, dtype=np.int32)
    st = np.zeros(3, dtype=np.int64)
    # A dense brick grid over the scan's bounding box replaces hashing for local lookups when
    # it is small (always with a range limit); very long rays fall back to the hash.
    g = np.zeros(6, dtype=np.int64)
    lo_b = np.empty(3, dtype=np.int64)
    hi_b = np.empty(3, dtype=np.int64)
    for d in range(3):
        k = _key(origin[d], resfac)
        lo_b[d] = k
        hi_b[d] = k
    for i in range(ends.shape[0]):
        for d in range(3):
            k = _key(ends[i, d], resfac)
            lo_b[d] = min(lo_b[d], k)
            hi_b[d] = max(hi_b[d], k)
    vol = 1
    for d in range(3):
        g[d] = (max(lo_b[d], 0) >> BSHIFT) - 1
        g[3 + d] = (min(hi_b[d], KEY_LIMIT - 1) >> BSHIFT) - g[d] + 2
        vol *= max(g[3 + d], 1)
    if vol > (1 << 24):
        g[3] = 0
        g[4] = 0
        g[5] = 0
        vol = 0
    grid = np.full(vol, -1, dtype=np.int32)
    while True:
        _trace_inner(origin, ends, hit, resolution, resfac, lkeys, lmarks, lh_keys, lh_vals, st,
                     grid, g, box, pbox, use_box)
        if st[0] == 2:
            break
        lh_keys, lh_vals, lkeys, lmarks = _local_grow(lh_keys, lh_vals, lkeys, lmarks, st[2])
    nl = st[2]
    if finalize:
        for j in range(nl):
            for w in range(WORDS):
                lmarks[j, WORDS + w] &= ~lmarks[j, w]
    return lkeys[:nl], lmarks[:nl]


@njit(cache=True, nogil=True)
def split_halves(origin, ends, hit, resfac):
    """Split a scan's rays by the sign of their direction along x or y, whichever balances
    the two halves' DDA steps (the tracing work) better.

    Returns ``(axis, ends_a, hit_a, ends_b, hit_b)``: half a has ``end[axis] >= origin[axis]``.
    """
    n = ends.shape[0]
    # the DDA's step count is the key distance, ~ the L1 length (exact enough to balance)
    sums = np.zeros(4, dtype=np.float64)  # x >= o, x < o, y >= o, y < o
    for i in range(n):
        dx = ends[i, 0] - origin[0]
        dy = ends[i, 1] - origin[1]
        st = abs(dx) + abs(dy) + abs(ends[i, 2] - origin[2])
        sums[0 if dx >= 0 else 1] += st
        sums[2 if dy >= 0 else 3] += st
    axis = 0 if abs(sums[0] - sums[1]) <= abs(sums[2] - sums[3]) else 1
    na = 0
    for i in range(n):
        if ends[i, axis] >= origin[axis]:
            na += 1
    ea = np.empty((na, 3), dtype=ends.dtype)
    ha = np.empty(na, dtype=np.bool_)
    eb = np.empty((n - na, 3), dtype=ends.dtype)
    hb = np.empty(n - na, dtype=np.bool_)
    ia = 0
    ib = 0
    for i in range(n):
        if ends[i, axis] >= origin[axis]:
            for d in range(3):
                ea[ia, d] = ends[i, d]
            ha[ia] = hit[i]
            ia += 1
        else:
            for d in range(3):
                eb[ib, d] = ends[i, d]
            hb[ib] = hit[i]
            ib += 1
    return axis, ea, ha, eb, hb


@njit(cache=True, nogil=True)
def merge_slab(ka, ma, kb, mb, axis, slab):
    """Join the traces of the two half-spaces of one scan (see :func:`split_halves`) in place.

    Only bricks whose coordinate along ``axis`` equals ``slab`` (the origin's brick) can be in
    both halves: such a brick of half b is OR-ed into half a's row and its own row zeroed
    (:func:`apply_masks` skips all-zero rows).  Returns how many bricks were joined.
    """
    na = ka.shape[0]
    shift = 16 * axis
    cap = 16
    while cap < 4 * (na + 1):
        cap *= 2
    hk = np.full(cap, -1, dtype=np.int64)
    hv = np.full(cap, -1, dtype=np.int32)
    for i in range(na):
        if ((ka[i] >> shift) & 0xFFFF) == slab:
            s = _local_slot(hk, ka[i])
            hk[s] = ka[i]
            hv[s] = i
    joined = 0
    for i in range(kb.shape[0]):
        if ((kb[i] >> shift) & 0xFFFF) == slab:
            s = _local_slot(hk, kb[i])
            if hk[s] == kb[i]:
                j = hv[s]
                for w in range(2 * WORDS):
                    ma[j, w] |= mb[i, w]
                    mb[i, w] = 0
                joined += 1
    return joined


@njit(cache=True)
def alloc_bricks(hkeys, hvals, hbits, bkeys, meta, cap_b, lkeys, bidx, isnew, start):
    """Brick index of every key in ``lkeys`` into ``bidx``, registering absent ones (``isnew``;
    their cells are initialised by :func:`apply_masks`, in parallel).  Returns the index of the
    first key not done (capacity) or len(lkeys)."""
    nl = lkeys.shape[0]
    cap_h = hkeys.shape[0] // 2
    mask = hkeys.shape[0] - 1
    for j in range(start, nl):
        if meta[M_NB] + 1 > cap_b or meta[M_NB] + 1 > cap_h:
            return j
        bkey = lkeys[j]
        s = _slot(bkey, hbits)
        while True:
            k = hkeys[s]
            if k == bkey or k == -1:
                break
            s = (s + 1) & mask
        if hkeys[s] == bkey:
            bidx[j] = hvals[s]
            isnew[j] = False
        else:
            b = meta[M_NB]
            meta[M_NB] = b + 1
            hkeys[s] = bkey
            hvals[s] = b
            bkeys[b] = bkey
            bidx[j] = b
            isnew[j] = True
    return nl


@njit(cache=True, nogil=True)
def apply_masks(lo, ver, bver, bocc, bknown, bidx, isnew, lmarks, j0, j1, delta_hit,
                delta_miss, clamp_lo, clamp_hi, thr, version):
    """Apply :func:`trace_scan`'s masks of bricks ``j0..j1-1``: one hit per occupied bit, one
    miss per free bit, each as OctoMap's ``updateNodeLogOdds`` (skip when already at the
    clamping bound in the update's direction, add, clamp).  Touches only those bricks, so
    disjoint ranges may run in parallel.  Returns (known cells added, occupied cells added).
    """
    # Flat views and unsigned indices: numba then emits no negative-index wraparound per access,
    # which is a measurable share of this loop's instructions.
    flo = lo.reshape(-1)
    fver = ver.reshape(-1)
    fmk = lmarks.reshape(-1)
    n_known = 0
    n_occ = 0
    for j in range(j0, j1):
        row = np.uint64(j) * np.uint64(2 * WORDS)
        anyb = np.uint64(0)
        for w in range(2 * WORDS):
            anyb |= fmk[row + np.uint64(w)]
        if anyb == 0:
            continue  # a brick joined into the other half's trace (merge_slab)
        b = bidx[j]
        base = np.uint64(b) * np.uint64(BCELLS)
        if j + 2 < j1:
            # The cells of a brick are updated through data-dependent branches, whose
            # mispredictions squash the loads queued behind them; prefetching the next
            # brick but one's marked cache lines (16 cells each) now keeps those misses in flight.
            nbase = np.uint64(bidx[j + 2]) * np.uint64(BCELLS)
            nrow = np.uint64(j + 2) * np.uint64(2 * WORDS)
            for w in range(WORDS):
                word = fmk[nrow + np.uint64(w)] | fmk[nrow + np.uint64(WORDS + w)]
                for q in range(4):
                    if (word >> np.uint64(16 * q)) & np.uint64(0xFFFF):
                        _prefetch(flo, nbase + np.uint64(w * 64 + q * 16))
        if isnew[j]:
            for c in range(BCELLS):
                flo[base + np.uint64(c)] = np.float32(np.nan)
        d_known = 0
        d_occ = 0
        changed = False
        mrow = np.uint64(j) * np.uint64(2 * WORDS)
        for half in range(2):
            delta = delta_hit if half == 0 else delta_miss
            up = half == 0
            for w in range(WORDS):
                word = fmk[mrow + np.uint64(half * WORDS + w)]
                if half == 1:
                    word &= ~fmk[mrow + np.uint64(w)]  # an endpoint is never also cleared
                wbase = base + np.uint64(w * 64)
                while word:
                    ci = wbase + np.uint64(trailing_zeros(word))
                    word &= word - _U1
                    old = flo[ci]
                    if old != old:
                        old_cls = 0
                        new = np.float32(0.0) + delta
                        d_known += 1
                    else:
                        if up:
                            if old >= clamp_hi:
                                continue
                        elif old <= clamp_lo:
                            continue
                        old_cls = 1 if old >= thr else -1
                        new = old + delta
                    if new < clamp_lo:
                        new = clamp_lo
                    elif new > clamp_hi:
                        new = clamp_hi
                    flo[ci] = new
                    new_cls = 1 if new >= thr else -1
                    if new_cls != old_cls:
                        fver[ci] = version
                        changed = True
                        if new_cls == 1:
                            d_occ += 1
                        elif old_cls == 1:
                            d_occ -= 1
        if changed:
            bver[b] = version
        bknown[b] += d_known
        bocc[b] += d_occ
        n_known += d_known
        n_occ += d_occ
    return n_known, n_occ


@njit(cache=True)
def set_cells(hkeys, hvals, hbits, bkeys, lo, ver, bver, bocc, bknown, meta,
              keys, values, thr, version, start):
    """Overwrite cells: ``values[i]`` is the new log-odds, NaN deletes the cell (unknown).

    ``keys`` (K, 3) int64 OctoMap keys; out-of-range keys are skipped.  Returns the index of the
    first cell not done (capacity), or K.
    """
    n = keys.shape[0]
    cap_b = lo.shape[0]
    cap_h = hkeys.shape[0] // 2
    for i in range(start, n):
        kx = keys[i, 0]
        ky = keys[i, 1]
        kz = keys[i, 2]
        if kx < 0 or ky < 0 or kz < 0 or kx >= KEY_LIMIT or ky >= KEY_LIMIT or kz >= KEY_LIMIT:
            continue
        v = values[i]
        bkey = _pack(kx >> BSHIFT, ky >> BSHIFT, kz >> BSHIFT)
        if v != v:
            b = find_brick(hkeys, hvals, hbits, bkey)
            if b < 0:
                continue
        else:
            if meta[M_NB] + 1 > cap_b or meta[M_NB] + 1 > cap_h:
                return i
            b = get_or_create(hkeys, hvals, hbits, bkeys, lo, ver, meta, bkey)
        c = _cell(kx, ky, kz)
        old = lo[b, c]
        old_cls = _cls(old, thr)
        new_cls = _cls(v, thr)
        lo[b, c] = v
        if old_cls == 0 and new_cls != 0:
            bknown[b] += 1
            meta[M_KNOWN] += 1
        elif old_cls != 0 and new_cls == 0:
            bknown[b] -= 1
            meta[M_KNOWN] -= 1
        if old_cls != new_cls:
            ver[b, c] = version
            bver[b] = version
            if new_cls == 1:
                bocc[b] += 1
                meta[M_OCC] += 1
            elif old_cls == 1:
                bocc[b] -= 1
                meta[M_OCC] -= 1
    return n


@njit(cache=True)
def lookup(hkeys, hvals, hbits, lo, keys):
    """Log-odds at each key (NaN where unknown or out of the key range)."""
    n = keys.shape[0]
    out = np.empty(n, dtype=np.float32)
    for i in range(n):
        kx = keys[i, 0]
        ky = keys[i, 1]
        kz = keys[i, 2]
        out[i] = np.float32(np.nan)
        if kx < 0 or ky < 0 or kz < 0 or kx >= KEY_LIMIT or ky >= KEY_LIMIT or kz >= KEY_LIMIT:
            continue
        b = find_brick(hkeys, hvals, hbits, _pack(kx >> BSHIFT, ky >> BSHIFT, kz >> BSHIFT))
        if b >= 0:
            out[i] = lo[b, _cell(kx, ky, kz)]
    return out


@njit(cache=True)
def export_cells(bkeys, lo, ver, meta, which, thr, token):
    """Keys (K, 3) int64, log-odds (K,) float32 of selected cells.

    ``which``: 0 all known, 1 occupied, -1 free, 2 changed since ``token`` (class change version
    > token; unknown cells included only when token > 0).
    """
    nb = meta[M_NB]
    count = 0
    for phase in range(2):
        if phase == 1:
            keys = np.empty((count, 3), dtype=np.int64)
            vals = np.empty(count, dtype=np.float32)
            count = 0
        for b in range(nb):
            bk = bkeys[b]
            bx = (bk & 0xFFFF) << BSHIFT
            by = ((bk >> 16) & 0xFFFF) << BSHIFT
            bz = ((bk >> 32) & 0xFFFF) << BSHIFT
            for c in range(BCELLS):
                v = lo[b, c]
                cl = _cls(v, thr)
                if which == 0:
                    take = cl != 0
                elif which == 2:
                    take = ver[b, c] > token and (cl != 0 or token > 0)
                else:
                    take = cl == which
                if not take:
                    continue
                if phase == 1:
                    keys[count, 0] = bx | (c & BMASK)
                    keys[count, 1] = by | ((c >> BSHIFT) & BMASK)
                    keys[count, 2] = bz | ((c >> (2 * BSHIFT)) & BMASK)
                    vals[count] = v
                count += 1
    return keys, vals


@njit(cache=True)
def changed_bricks(bver, nb, token):
    """Indices of bricks with a class change after ``token``."""
    return np.nonzero(bver[:nb] > token)[0]


@njit(cache=True)
def export_changed(bkeys, lo, ver, bidx, thr, token):
    """Like :func:`export_cells` (which=2) restricted to bricks ``bidx``."""
    count = 0
    for phase in range(2):
        if phase == 1:
            keys = np.empty((count, 3), dtype=np.int64)
            vals = np.empty(count, dtype=np.float32)
            count = 0
        for j in range(bidx.shape[0]):
            b = bidx[j]
            bk = bkeys[b]
            bx = (bk & 0xFFFF) << BSHIFT
            by = ((bk >> 16) & 0xFFFF) << BSHIFT
            bz = ((bk >> 32) & 0xFFFF) << BSHIFT
            for c in range(BCELLS):
                if ver[b, c] <= token:
                    continue
                v = lo[b, c]
                if v != v and token <= 0:
                    continue
                if phase == 1:
                    keys[count, 0] = bx | (c & BMASK)
                    keys[count, 1] = by | ((c >> BSHIFT) & BMASK)
                    keys[count, 2] = bz | ((c >> (2 * BSHIFT)) & BMASK)
                    vals[count] = v
                count += 1
    return keys, vals


# --------------------------------------------------------------------------- shape queries


@njit(cache=True, inline="always")
def _seg_point_dist2(ax, ay, az, bx, by, bz, px, py, pz):
    ux = bx - ax
    uy = by - ay
    uz = bz - az
    uu = ux * ux + uy * uy + uz * uz
    t = 0.0
    if uu > 0.0:
        t = ((px - ax) * ux + (py - ay) * uy + (pz - az) * uz) / uu
        t = min(1.0, max(0.0, t))
    dx = ax + t * ux - px
    dy = ay + t * uy - py
    dz = az + t * uz - pz
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, inline="always")
def _point_box_dist2(px, py, pz, cx, cy, cz, h):
    dx = max(abs(px - cx) - h, 0.0)
    dy = max(abs(py - cy) - h, 0.0)
    dz = max(abs(pz - cz) - h, 0.0)
    return dx * dx + dy * dy + dz * dz


@njit(cache=True)
def _seg_box_dist2(ax, ay, az, bx, by, bz, cx, cy, cz, h):
    """Squared distance between segment a-b and the cube of half-size h at c (convex in t)."""
    lo_t = 0.0
    hi_t = 1.0
    ux = bx - ax
    uy = by - ay
    uz = bz - az
    # golden-section search: the distance to a convex set along a line is convex
    g = 0.6180339887498949
    t1 = hi_t - g * (hi_t - lo_t)
    t2 = lo_t + g * (hi_t - lo_t)
    f1 = _point_box_dist2(ax + t1 * ux, ay + t1 * uy, az + t1 * uz, cx, cy, cz, h)
    f2 = _point_box_dist2(ax + t2 * ux, ay + t2 * uy, az + t2 * uz, cx, cy, cz, h)
    for _ in range(60):
        if f1 <= f2:
            hi_t = t2
            t2 = t1
            f2 = f1
            t1 = hi_t - g * (hi_t - lo_t)
            f1 = _point_box_dist2(ax + t1 * ux, ay + t1 * uy, az + t1 * uz, cx, cy, cz, h)
        else:
            lo_t = t1
            t1 = t2
            f1 = f2
            t2 = lo_t + g * (hi_t - lo_t)
            f2 = _point_box_dist2(ax + t2 * ux, ay + t2 * uy, az + t2 * uz, cx, cy, cz, h)
        if f1 == 0.0 or f2 == 0.0:
            return 0.0
    f0 = _point_box_dist2(ax, ay, az, cx, cy, cz, h)
    fe = _point_box_dist2(bx, by, bz, cx, cy, cz, h)
    return min(min(f1, f2), min(f0, fe))


@njit(cache=True)
def query_shape(hkeys, hvals, hbits, lo, bocc, kmin, kmax, kind, params, resolution, thr,
                first_only):
    """Occupied cells in the key box ``kmin..kmax`` that pass the shape test ``kind``.

    kind 0: the cell cube intersects the axis box (key box already exact);
    kind 1: vertical cylinder, params = (cx, cy, radius) (z range via the key box);
    kind 2: capsule, params = (ax, ay, az, bx, by, bz, radius);
    kind 3: cell centre within params[3] of point params[0:3].
    Returns keys (K, 3) of matches; with ``first_only`` stops at the first.
    """
    h = 0.5 * resolution
    out = np.empty((16, 3), dtype=np.int64)
    count = 0
    for i in range(3):
        kmin[i] = max(kmin[i], 0)
        kmax[i] = min(kmax[i], KEY_LIMIT - 1)
        if kmin[i] > kmax[i]:
            return out[:0]
    bdiag = 0.87 * BSIZE * resolution  # half-diagonal of a brick, slightly rounded up
    for bx in range(kmin[0] >> BSHIFT, (kmax[0] >> BSHIFT) + 1):
        for by in range(kmin[1] >> BSHIFT, (kmax[1] >> BSHIFT) + 1):
            for bz in range(kmin[2] >> BSHIFT, (kmax[2] >> BSHIFT) + 1):
                b = find_brick(hkeys, hvals, hbits, _pack(bx, by, bz))
                if b < 0 or bocc[b] == 0:
                    continue
                if kind == 2:
                    bcx = ((bx << BSHIFT) - KEY_OFFSET + 0.5 * BSIZE) * resolution
                    bcy = ((by << BSHIFT) - KEY_OFFSET + 0.5 * BSIZE) * resolution
                    bcz = ((bz << BSHIFT) - KEY_OFFSET + 0.5 * BSIZE) * resolution
                    rr = params[6] + bdiag
                    if _seg_point_dist2(params[0], params[1], params[2], params[3], params[4],
                                        params[5], bcx, bcy, bcz) > rr * rr:
                        continue
                x0 = max(kmin[0], bx << BSHIFT)
                x1 = min(kmax[0], (bx << BSHIFT) + BMASK)
                y0 = max(kmin[1], by << BSHIFT)
                y1 = min(kmax[1], (by << BSHIFT) + BMASK)
                z0 = max(kmin[2], bz << BSHIFT)
                z1 = min(kmax[2], (bz << BSHIFT) + BMASK)
                for kz in range(z0, z1 + 1):
                    for ky in range(y0, y1 + 1):
                        for kx in range(x0, x1 + 1):
                            v = lo[b, _cell(kx, ky, kz)]
                            if not (v >= thr):
                                continue
                            cx = (kx - KEY_OFFSET + 0.5) * resolution
                            cy = (ky - KEY_OFFSET + 0.5) * resolution
                            cz = (kz - KEY_OFFSET + 0.5) * resolution
                            if kind == 1:
                                ddx = max(abs(cx - params[0]) - h, 0.0)
                                ddy = max(abs(cy - params[1]) - h, 0.0)
                                if ddx * ddx + ddy * ddy > params[2] * params[2]:
                                    continue
                            elif kind == 2:
                                r = params[6]
                                d2c = _seg_point_dist2(params[0], params[1], params[2],
                                                       params[3], params[4], params[5],
                                                       cx, cy, cz)
                                if d2c > (r + 0.87 * resolution) ** 2:
                                    continue
                                if d2c > r * r:
                                    d2 = _seg_box_dist2(params[0], params[1], params[2],
                                                        params[3], params[4], params[5],
                                                        cx, cy, cz, h)
                                    if d2 > r * r:
                                        continue
                            elif kind == 3:
                                ddx = cx - params[0]
                                ddy = cy - params[1]
                                ddz = cz - params[2]
                                if ddx * ddx + ddy * ddy + ddz * ddz > params[3] * params[3]:
                                    continue
                            if count == out.shape[0]:
                                bigger = np.empty((2 * count, 3), dtype=np.int64)
                                bigger[:count] = out
                                out = bigger
                            out[count, 0] = kx
                            out[count, 1] = ky
                            out[count, 2] = kz
                            count += 1
                            if first_only:
                                return out[:count]
    return out[:count]


# --------------------------------------------------------------------------- .bt tree walk


@njit(cache=True)
def bt_walk(data, offset, fill, leaf_prefix, leaf_level, leaf_code):
    """Walk OctoMap's binary tree (pre-order, 2 bytes per inner node, 2 bits per child).

    With ``fill`` False only counts; with ``fill`` True writes the leaves.  Returns
    (status, n_leaves, n_nodes, end_offset): status 0 ok, 1 truncated, 2 too deep.
    """
    n = data.shape[0]
    st_pref = np.zeros(17, dtype=np.int64)
    st_level = np.zeros(17, dtype=np.int64)
    st_word = np.zeros(17, dtype=np.int64)
    st_i = np.zeros(17, dtype=np.int64)
    pos = offset
    if pos + 2 > n:
        return 1, 0, 0, pos
    nleaves = 0
    nnodes = 1
    top = 0
    st_pref[0] = 0
    st_level[0] = 16
    st_word[0] = np.int64(data[pos]) | (np.int64(data[pos + 1]) << 8)
    st_i[0] = 0
    pos += 2
    # leaves of the root
    for ch in range(8):
        code = (st_word[0] >> (2 * ch)) & 3
        if code != 0:
            nnodes += 1
        if code == 1 or code == 2:
            if fill:
                leaf_prefix[nleaves] = ch
                leaf_level[nleaves] = 15
                leaf_code[nleaves] = code
            nleaves += 1
    while top >= 0:
        word = st_word[top]
        found = -1
        for ch in range(st_i[top], 8):
            if ((word >> (2 * ch)) & 3) == 3:
                found = ch
                break
        if found < 0:
            top -= 1
            continue
        st_i[top] = found + 1
        level = st_level[top] - 1  # level of the child node
        if level < 1:
            return 2, nleaves, nnodes, pos
        if pos + 2 > n:
            return 1, nleaves, nnodes, pos
        pref = (st_pref[top] << 3) | found
        w = np.int64(data[pos]) | (np.int64(data[pos + 1]) << 8)
        pos += 2
        top += 1
        st_pref[top] = pref
        st_level[top] = level
        st_word[top] = w
        st_i[top] = 0
        for ch in range(8):
            code = (w >> (2 * ch)) & 3
            if code != 0:
                nnodes += 1
            if code == 1 or code == 2:
                if fill:
                    leaf_prefix[nleaves] = (pref << 3) | ch
                    leaf_level[nleaves] = level - 1
                    leaf_code[nleaves] = code
                nleaves += 1
    return 0, nleaves, nnodes, pos


@njit(cache=True)
def expand_leaves(leaf_prefix, leaf_level, leaf_code, total, v_free, v_occ):
    """Cells (keys (total, 3) int64, log-odds) covered by leaves (Morton prefix at a level)."""
    keys = np.empty((total, 3), dtype=np.int64)
    vals = np.empty(total, dtype=np.float32)
    j = 0
    for i in range(leaf_prefix.shape[0]):
        level = leaf_level[i]
        base = leaf_prefix[i] << (3 * level)
        v = v_free if leaf_code[i] == 1 else v_occ
        for m in range(np.int64(1) << (3 * level)):
            code = base | m
            x = np.int64(0)
            y = np.int64(0)
            z = np.int64(0)
            for bit in range(16):
                x |= ((code >> (3 * bit)) & 1) << bit
                y |= ((code >> (3 * bit + 1)) & 1) << bit
                z |= ((code >> (3 * bit + 2)) & 1) << bit
            keys[j, 0] = x
            keys[j, 1] = y
            keys[j, 2] = z
            vals[j] = v
            j += 1
    return keys, vals
