"""Numba kernels of the block-sparse voxel map (each has a plain-Python/numpy twin in ``reference.py``).

Storage (see ``voxel_map.py`` for the owner object):

* Blocks of ``8^3`` voxels (1.6 m at 0.2 m). A block is addressed by its integer block coordinates
  through an open-addressing hash table (``hkeys`` int64, ``hvals`` int32, linear probing, load <= 0.5)
  that maps the packed key to a *slot*; every per-voxel field is a flat array of ``capacity * 512``
  entries and voxel ``(i, j, k)`` lives at ``slot * 512 + ((i & 7) << 6 | (j & 7) << 3 | (k & 7))``.
* ``blk`` int32 ``(capacity, 8)``: block coordinates, number of occupied voxels, number of observed
  voxels, dirty flag (the surface classes of the block must be recomputed), neighbour blocks to mark
  dirty (bit mask, expanded lazily), number of voxels seen free (512: ray casting crosses the block at
  block resolution).
* ``meta`` int64 ``(4,)``: ``[n_blocks, n_dirty, 0, 0]``; ``dlist`` int32 ``(capacity,)``: dirty slots.
* ``flags`` uint8 per voxel: bit 0 seen free, bit 1 occupied, bit 2 inspected (sensed within
  ``d_sensed``), bits 3-4 surface class (0 none, 1 floor, 2 wall, 3 ceiling).
* ``hits`` uint8 (frames whose cloud ended in the voxel, saturating), ``weight`` uint32 (TSDF-style
  weight in units of 2^-16, saturating), ``min_mm`` uint16 (minimum inspection distance in mm, 65535 =
  never), ``cam`` uint8 (camera index that achieved it, 255 = none), ``nviews`` uint8 (inspection calls
  that hit the voxel, saturating).

Every update is an OR of bits, a saturating sum of non-negative integers or an integer minimum, so the
state after a set of frames does not depend on their order (``tests/test_mapping_analytic.py``).

Kernels that need a new block and find the pool or the hash table full return a status instead of
growing (numba cannot resize the caller's arrays); ``voxel_map.py`` grows and resumes. Resuming is exact
because a ray does its only non-idempotent updates (hit count, weight) after every block it needs exists.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# --- layout constants -------------------------------------------------------------------------------
BLOCK_SHIFT = 3
BLOCK_SIDE = 1 << BLOCK_SHIFT
BLOCK_VOXELS = BLOCK_SIDE**3
LOCAL_MASK = BLOCK_SIDE - 1

FREE = np.uint8(1)
OCC = np.uint8(2)
INSPECTED = np.uint8(4)
CLASS_SHIFT = 3
CLASS_MASK = np.uint8(0b11000)
# set on a voxel while one mark_inspected call has counted it (its view, or its gain), cleared before the
# call returns: the call's "seen" set costs a bit test on the flags the walk has just read, where a hash
# set took a probe per hit
SEEN = np.uint8(32)

CLS_NONE = 0
CLS_FLOOR = 1
CLS_WALL = 2
CLS_CEILING = 3

STATE_UNKNOWN = 0
STATE_FREE = 1
STATE_OCCUPIED = 2

MIN_MM_NEVER = 65535
CAM_NONE = 255
WEIGHT_ONE = 65536  # weight fixed point: 2^-16 units

EMPTY = -1
# Block keys pack 21 bits per axis (+-2^20 blocks); bundling keys pack 20 bits per axis (+-2^19 voxels,
# +-104 km at 0.2 m), bit 60 tells a max-range (free-only) end from a hit end.
_BOFF = 1 << 20
_VOFF = 1 << 19
VOXEL_LIMIT = _VOFF - 1
_TRUNC_BIT = 1 << 60

_M1 = np.uint64(0xFF51AFD7ED558CCD)
_HSHIFT = np.uint64(40)

# status codes of kernels that may need more blocks
ST_OK = 0
ST_NEED_BLOCKS = 1

UNKNOWN_FREE = 0  # unknown space is traversable
UNKNOWN_CENTRELINE = 1  # the segment itself must run through observed free space (default)
UNKNOWN_OCCUPIED = 2  # any unknown voxel within the collision radius blocks


# --- small helpers ----------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _entries(R):
    """The nine entries of a (3, 3) matrix, row by row (scalars for the hot loops)."""
    return R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2]


@njit(cache=True, inline="always")
def vidx(x, inv_vs):
    """Voxel index of a coordinate (m): floor(x / voxel_size), computed as floor(x * (1/voxel))."""
    return np.int64(math.floor(x * inv_vs))


@njit(cache=True, inline="always")
def vidx_lanes(x, inv_vs):
    """``vidx`` for vectorised loops: floor in float64, then through int32 (AVX2 has no float64 -> int64
    vector conversion, so a loop using ``vidx`` is scalarised there). Equal to ``vidx`` for
    |x / voxel| < 2^31, i.e. everywhere a map can reach (``MapParams`` extent); callers must not rely on
    the value outside it (e.g. non-finite x, whose key they replace)."""
    return np.int64(np.int32(np.floor(x * inv_vs)))


@njit(cache=True, inline="always")
def _hmix(key, mask):
    """Table index of a packed key: multiplicative hashing, bits 40+ of key x odd constant (every key bit
    below them reaches them; keys pack the z index in their low bits, so low product bits would ignore x).
    One multiply on the look-up path: the ray walks do a look-up per block they cross. Tables of up to
    2^24 entries use all their slots; larger ones stay correct, with longer probes."""
    x = np.uint64(key) * _M1
    return np.int64((x >> _HSHIFT) & np.uint64(mask))


@njit(cache=True, inline="always")
def bkey(bx, by, bz):
    return ((bx + _BOFF) << 42) | ((by + _BOFF) << 21) | (bz + _BOFF)


@njit(cache=True, inline="always")
def vkey(i, j, k):
    return ((i + _VOFF) << 40) | ((j + _VOFF) << 20) | (k + _VOFF)


@njit(cache=True, inline="always")
def local_index(i, j, k):
    return ((i & LOCAL_MASK) << 6) | ((j & LOCAL_MASK) << 3) | (k & LOCAL_MASK)


@njit(cache=True)
def get_slot(hkeys, hvals, bx, by, bz):
    """Slot of block (bx, by, bz) or -1 when the block is not allocated."""
    key = bkey(bx, by, bz)
    mask = hkeys.shape[0] - 1
    h = _hmix(key, mask)
    while True:
        kk = hkeys[h]
        if kk == key:
            return np.int64(hvals[h])
        if kk == EMPTY:
            return np.int64(-1)
        h = (h + 1) & mask


@njit(cache=True)
def hash_insert(hkeys, hvals, key, slot):
    mask = hkeys.shape[0] - 1
    h = _hmix(key, mask)
    while hkeys[h] != EMPTY:
        h = (h + 1) & mask
    hkeys[h] = key
    hvals[h] = slot


@njit(cache=True)
def rehash(blk, n_blocks, hkeys, hvals):
    """Fill empty tables ``hkeys``/``hvals`` (all -1) with the ``n_blocks`` allocated blocks."""
    for s in range(n_blocks):
        hash_insert(hkeys, hvals, bkey(np.int64(blk[s, 0]), np.int64(blk[s, 1]), np.int64(blk[s, 2])), s)


@njit(cache=True, inline="always")
def _set_dirty(blk, dlist, meta, slot):
    if blk[slot, 5] == 0:
        blk[slot, 5] = 1
        dlist[meta[1]] = slot
        meta[1] += 1


@njit(cache=True)
def alloc_slot(hkeys, hvals, blk, dlist, meta, bx, by, bz):
    """Slot of block (bx, by, bz), allocating it if needed; -2 when the pool or the table is full."""
    key = bkey(bx, by, bz)
    mask = hkeys.shape[0] - 1
    h = _hmix(key, mask)
    while True:
        kk = hkeys[h]
        if kk == key:
            return np.int64(hvals[h])
        if kk == EMPTY:
            break
        h = (h + 1) & mask
    n = meta[0]
    if n >= blk.shape[0] or 2 * (n + 1) > hkeys.shape[0]:
        return np.int64(-2)
    hkeys[h] = key
    hvals[h] = n
    blk[n, 0] = bx
    blk[n, 1] = by
    blk[n, 2] = bz
    blk[n, 3] = 0
    blk[n, 4] = 0
    blk[n, 5] = 0
    blk[n, 6] = 0
    blk[n, 7] = 0
    meta[0] = n + 1
    _set_dirty(blk, dlist, meta, n)
    return np.int64(n)


_COLUMN_BIT = 1 << 27


@njit(cache=True, inline="always")
def _dirty_neighbourhood(hkeys, hvals, blk, dlist, meta, slot, i, j, k):
    """Voxel (i, j, k) of block ``slot`` changed state: its block and the blocks of its 26 neighbours must
    be reclassified. Only the own block is marked here; the neighbour blocks are recorded as bits of
    blk[slot, 6] (bit (dx+1)*9 + (dy+1)*3 + (dz+1)) and expanded once per block by ``classify_dirty``
    (one hash look-up per neighbour block instead of per voxel)."""
    _set_dirty(blk, dlist, meta, slot)
    li = i & LOCAL_MASK
    lj = j & LOCAL_MASK
    lk = k & LOCAL_MASK
    ex = -1 if li == 0 else (1 if li == LOCAL_MASK else 0)
    ey = -1 if lj == 0 else (1 if lj == LOCAL_MASK else 0)
    ez = -1 if lk == 0 else (1 if lk == LOCAL_MASK else 0)
    if ex != 0 or ey != 0 or ez != 0:
        mask = 0
        for a in range(2 if ex != 0 else 1):
            for b in range(2 if ey != 0 else 1):
                for c in range(2 if ez != 0 else 1):
                    if a + b + c > 0:
                        mask |= 1 << ((a * ex + 1) * 9 + (b * ey + 1) * 3 + (c * ez + 1))
        blk[slot, 6] |= mask


@njit(cache=True)
def _expand_dirty(hkeys, hvals, blk, dlist, meta, col_n):
    """Mark dirty the neighbour blocks recorded in blk[:, 6] of the dirty blocks (see above)."""
    n0 = meta[1]
    for q in range(n0):
        slot = dlist[q]
        mask = blk[slot, 6]
        if mask == 0:
            continue
        blk[slot, 6] = 0
        bx = np.int64(blk[slot, 0])
        by = np.int64(blk[slot, 1])
        bz = np.int64(blk[slot, 2])
        for bit in range(27):
            if (mask >> bit) & 1:
                s = get_slot(hkeys, hvals, bx + bit // 9 - 1, by + (bit // 3) % 3 - 1, bz + bit % 3 - 1)
                if s >= 0:
                    _set_dirty(blk, dlist, meta, s)
        if mask & _COLUMN_BIT:
            # a voxel of this block became occupied: the floor test of voxels up to col_n above it changes
            for bz2 in range(bz + 1, ((bz << BLOCK_SHIFT) + LOCAL_MASK + col_n) // BLOCK_SIDE + 1):
                s = get_slot(hkeys, hvals, bx, by, bz2)
                if s >= 0:
                    _set_dirty(blk, dlist, meta, s)


@njit(cache=True, inline="always")
def _dda_axis(i, ie, o, d, vs):
    """Per-axis DDA set-up: (step, t_max, t_delta, n_steps) with t in [0, 1] over the segment."""
    if ie > i:
        inv = 1.0 / d
        return 1, ((i + 1) * vs - o) * inv, vs * inv, ie - i
    if ie < i:
        inv = 1.0 / d
        return -1, (i * vs - o) * inv, -vs * inv, i - ie
    return 0, np.inf, np.inf, 0


@njit(cache=True)
def dda_voxels(o, e, vs, inv_vs):
    """Voxels (K, 3) int64 crossed by the segment o -> e (3D-DDA, 6-connected), and entry t (K,) in [0,1].

    The walk takes exactly |di| + |dj| + |dk| unit steps from the voxel of ``o`` to the voxel of ``e``
    (the Voxblox ``castRay`` scheme), so it always ends in the end point's voxel whatever the rounding.
    The next crossing of axis a is at t = t0_a + m_a * dt_a after m_a steps on a (computed, not
    accumulated, so that walkers can jump over empty blocks exactly); the smallest t steps first, ties
    go x, then y, then z. This is the definition the other walkers reproduce voxel for voxel.
    """
    i = vidx(o[0], inv_vs)
    j = vidx(o[1], inv_vs)
    k = vidx(o[2], inv_vs)
    ie = vidx(e[0], inv_vs)
    je = vidx(e[1], inv_vs)
    ke = vidx(e[2], inv_vs)
    sx, tmx, tdx, nx = _dda_axis(i, ie, o[0], e[0] - o[0], vs)
    sy, tmy, tdy, ny = _dda_axis(j, je, o[1], e[1] - o[1], vs)
    sz, tmz, tdz, nz = _dda_axis(k, ke, o[2], e[2] - o[2], vs)
    total = nx + ny + nz
    out = np.empty((total + 1, 3), np.int64)
    tt = np.empty(total + 1, np.float64)
    out[0, 0] = i
    out[0, 1] = j
    out[0, 2] = k
    tt[0] = 0.0
    mx = 0
    my = 0
    mz = 0
    Tx = tmx if nx > 0 else np.inf
    Ty = tmy if ny > 0 else np.inf
    Tz = tmz if nz > 0 else np.inf
    for s in range(1, total + 1):
        if Tx <= Ty and Tx <= Tz:
            bt = Tx
            i += sx
            mx += 1
            nx -= 1
            Tx = tmx + mx * tdx if nx > 0 else np.inf
        elif Ty <= Tz:
            bt = Ty
            j += sy
            my += 1
            ny -= 1
            Ty = tmy + my * tdy if ny > 0 else np.inf
        else:
            bt = Tz
            k += sz
            mz += 1
            nz -= 1
            Tz = tmz + mz * tdz if nz > 0 else np.inf
        out[s, 0] = i
        out[s, 1] = j
        out[s, 2] = k
        tt[s] = bt
    return out, tt


# --- integration: bundling (one ray per distinct end voxel) ------------------------------------------
_KEY_INVALID = -2  # non-finite point or invalid pixel
_KEY_FAR = -3  # beyond max range: the key is computed from the cut end point


@njit(cache=True)
def _bundle_insert(tkeys, key):
    """Find-or-insert ``key`` in the bundling set; returns (position, is_new)."""
    mask = tkeys.shape[0] - 1
    h = _hmix(key, mask)
    while True:
        kk = tkeys[h]
        if kk == key:
            return h, False
        if kk == EMPTY:
            tkeys[h] = key
            return h, True
        h = (h + 1) & mask


@njit(cache=True)
def _bundle_alloc(cap):
    tkeys = np.full(cap, EMPTY, np.int64)
    tidx = np.empty(cap, np.int32)
    ends = np.empty((cap // 2, 3), np.float64)
    ends_hit = np.empty(cap // 2, np.uint8)
    ends_count = np.empty(cap // 2, np.int32)
    used = np.empty(cap // 2, np.int64)
    return tkeys, tidx, ends, ends_hit, ends_count, used


@njit(cache=True)
def _bundle_grow(tkeys, tidx, ends, ends_hit, ends_count, used, m, need):
    """Grow the set so that ``need`` more entries keep its load <= 0.5."""
    cap = tkeys.shape[0]
    while 2 * (m + need) >= cap:
        cap *= 2
    nk, ni, ne, nh, nc, nused = _bundle_alloc(cap)
    for q in range(m):
        h, _ = _bundle_insert(nk, tkeys[used[q]])
        ni[h] = tidx[used[q]]
        nused[q] = h
    ne[:m] = ends[:m]
    nh[:m] = ends_hit[:m]
    nc[:m] = ends_count[:m]
    return nk, ni, ne, nh, nc, nused


@njit(cache=True, inline="always")
def _bundle_commit(key, x, y, z, ox, oy, oz, max_range, inv_vs, tkeys, tidx, ends, ends_hit, ends_count, used,
                   m, prev, pe, run):
    """Handle a point whose key differs from the previous one; returns (m, prev, pe, run)."""
    hit = 1
    if key == _KEY_FAR:
        dx = x - ox
        dy = y - oy
        dz = z - oz
        s = max_range / math.sqrt(dx * dx + dy * dy + dz * dz)
        x = ox + dx * s
        y = oy + dy * s
        z = oz + dz * s
        hit = 0
        key = vkey(vidx(x, inv_vs), vidx(y, inv_vs), vidx(z, inv_vs)) | _TRUNC_BIT
        if key == prev:
            return m, prev, pe, run + 1
    if pe >= 0:
        ends_count[pe] += run
    h, new = _bundle_insert(tkeys, key)
    if new:
        e = m
        tidx[h] = m
        used[m] = h
        ends[m, 0] = x
        ends[m, 1] = y
        ends[m, 2] = z
        ends_hit[m] = hit
        ends_count[m] = 0
        m += 1
    else:
        e = tidx[h]
    return m, key, e, 1


@njit(cache=True)
def _bundle_scan_points(points, c0, kb, n, ox, oy, oz, max_range, inv_vs, tkeys, tidx, ends, ends_hit,
                        ends_count, used, st):
    """Second pass over keyed points[c0:c0+n]: runs of equal keys, set look-ups only on a change.

    ``st`` = [m, prev_key, prev_entry]. The caller guarantees room for ``n`` new entries. The run length
    is kept in a register (a read-modify-write of ends_count per point would serialise the loop).
    """
    m = st[0]
    prev = st[1]
    pe = st[2]
    run = 0
    for u in range(n):
        key = kb[u]
        if key == prev:
            run += 1
            continue
        if key == _KEY_INVALID:
            continue
        m, prev, pe, run = _bundle_commit(key, np.float64(points[c0 + u, 0]), np.float64(points[c0 + u, 1]),
                                          np.float64(points[c0 + u, 2]), ox, oy, oz, max_range, inv_vs, tkeys,
                                          tidx, ends, ends_hit, ends_count, used, m, prev, pe, run)
    if pe >= 0:
        ends_count[pe] += run
    st[0] = m
    st[1] = prev
    st[2] = pe


@njit(cache=True)
def _bundle_scan_xyz(xs, ys, zs, kb, n, ox, oy, oz, max_range, inv_vs, tkeys, tidx, ends, ends_hit, ends_count,
                     used, st):
    """``_bundle_scan_points`` for points held in three coordinate rows (a back-projected depth row)."""
    m = st[0]
    prev = st[1]
    pe = st[2]
    run = 0
    for u in range(n):
        key = kb[u]
        if key == prev:
            run += 1
            continue
        if key == _KEY_INVALID:
            continue
        m, prev, pe, run = _bundle_commit(key, xs[u], ys[u], zs[u], ox, oy, oz, max_range, inv_vs, tkeys, tidx,
                                          ends, ends_hit, ends_count, used, m, prev, pe, run)
    if pe >= 0:
        ends_count[pe] += run
    st[0] = m
    st[1] = prev
    st[2] = pe


@njit(cache=True, inline="always")
def _point_key(x, y, z, ox, oy, oz, maxr2, inv_vs):
    """Bundling key of a world point: its voxel key, or _KEY_FAR / _KEY_INVALID (branch-free friendly)."""
    dx = x - ox
    dy = y - oy
    dz = z - oz
    r2 = dx * dx + dy * dy + dz * dz
    key = vkey(vidx_lanes(x, inv_vs), vidx_lanes(y, inv_vs), vidx_lanes(z, inv_vs))
    if r2 > maxr2:
        key = _KEY_FAR
    if not (r2 < np.inf):  # non-finite coordinate (nan or inf)
        key = _KEY_INVALID
    return key


@njit(cache=True)
def _bundle_points64(points, origin, max_range, inv_vs):
    """``bundle_points`` in float64 only (the reference of its float32 pass)."""
    CH = 1024
    tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_alloc(4096)
    st = np.array([0, -1, -1], np.int64)
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    maxr2 = max_range * max_range
    kb = np.empty(CH, np.int64)
    N = points.shape[0]
    for c0 in range(0, N, CH):
        n = min(CH, N - c0)
        for u in range(n):
            kb[u] = _point_key(np.float64(points[c0 + u, 0]), np.float64(points[c0 + u, 1]),
                               np.float64(points[c0 + u, 2]), ox, oy, oz, maxr2, inv_vs)
        if 2 * (st[0] + n) >= tkeys.shape[0]:
            tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_grow(
                tkeys, tidx, ends, ends_hit, ends_count, used, st[0], n)
        _bundle_scan_points(points, c0, kb, n, ox, oy, oz, max_range, inv_vs, tkeys, tidx, ends, ends_hit,
                            ends_count, used, st)
    m = st[0]
    return ends[:m].copy(), ends_hit[:m].copy(), ends_count[:m].copy()


# Clouds (world or sensor frame) and depth images take a float32 first pass: the point relative to the sensor,
# in voxel units (R / voxel, rounded to float32, applied in float32, plus the sensor's fractional voxel
# position), gives the voxel offset from the sensor's voxel in eight SIMD lanes (AVX2) where float64 gives four;
# a point beyond max range gets the voxel of its cut end point the same way. A point within _F32_EDGE voxel of
# a voxel face, or whose range is within 1e-4 of max_range, or that is non-finite, gets _REL_EXACT and is
# decided by the float64 expression of the reference (the float32 error is below 1e-4 voxel for the
# |offset| < _REL_OFF that fit): the result is bit-identical to the float64 pass (tests check it). Measured
# (benchmarks/mapping_speed.py): a 640 x 480 depth frame in ~0.75 of the float64 pass's time, world clouds and
# the simulator's small far-clip-heavy clouds about even (their float64 set look-ups dominate). A range that does
# not fit the packed offsets takes the float64 pass.
_REL_OFF = 512  # relative voxel offsets in (-512, 512) pack into 10 bits per axis of an int32
_REL_EXACT = -4  # the float32 pass cannot decide this point: float64 does
_REL_NONE = -5  # "no previous relative key" (the previous end was a max-range cut)
_F32_EDGE = 1e-3  # voxel units
_REL_TRUNC = 1 << 30  # flag of a relative key: the voxel of a point cut at max_range (a free-only end)

# count trailing zeros of a one-bit uint64 by a de Bruijn multiply (the change-flag scan of bundle_depth)
_DEBRUIJN64 = np.uint64(0x03F79D71B4CB0A89)
_CTZ64 = np.zeros(64, np.int64)
for _i in range(64):
    _CTZ64[((1 << _i) * 0x03F79D71B4CB0A89 & 0xFFFFFFFFFFFFFFFF) >> 58] = _i
del _i


@njit(cache=True, inline="always")
def _rel_fits(max_range, inv_vs):
    return max_range * inv_vs + 4.0 < _REL_OFF - 1


@njit(cache=True, inline="always")
def _rel_setup(R, t, scale, max_range, inv_vs):
    """float32 pass constants: (R * scale / voxel) entries, the sensor voxel (io, jo, ko) and its fractional
    position, max_range^2 in voxel units with its undecided band, the face margin."""
    s = scale * inv_vs
    a = np.empty(9, np.float32)
    for q in range(3):
        for p in range(3):
            a[3 * q + p] = np.float32(R[q, p] * s)
    io = vidx(t[0], inv_vs)
    jo = vidx(t[1], inv_vs)
    ko = vidx(t[2], inv_vs)
    fo = np.empty(3, np.float32)
    fo[0] = np.float32(t[0] * inv_vs - io)
    fo[1] = np.float32(t[1] * inv_vs - jo)
    fo[2] = np.float32(t[2] * inv_vs - ko)
    mr2 = (max_range * inv_vs) ** 2
    lim = np.empty(4, np.float32)
    lim[0] = np.float32(mr2)
    lim[1] = np.float32(mr2 * (1.0 - 1e-4))
    lim[2] = np.float32(mr2 * (1.0 + 1e-4))
    lim[3] = np.float32(0.5 - _F32_EDGE)
    return a, io, jo, ko, fo, lim


@njit(cache=True, inline="always")
def _rel_key(x, y, z, fox, foy, foz, maxr2, r2lo, r2hi, half_in):
    """float32 relative key of a sensor-relative point in voxel units (branch-free for the SIMD loop)."""
    gx = x + fox
    gy = y + foy
    gz = z + foz
    fx = np.floor(gx)
    fy = np.floor(gy)
    fz = np.floor(gz)
    off = np.int32(_REL_OFF)
    key = ((np.int32(fx) + off) << np.int32(20)) | ((np.int32(fy) + off) << np.int32(10)) | (np.int32(fz) + off)
    r2 = x * x + y * y + z * z
    if r2 > maxr2:
        key = np.int32(_KEY_FAR)
    h = np.float32(0.5)
    edge = max(abs(gx - fx - h), max(abs(gy - fy - h), abs(gz - fz - h)))
    if (r2 < r2hi and (edge > half_in or r2 > r2lo)) or not (r2 < np.float32(1e30)):
        key = np.int32(_REL_EXACT)
    return key


@njit(cache=True, inline="always")
def _rel_far_key(x, y, z, fox, foy, foz, mr, half_in):
    """``_rel_key`` of a point beyond max range (``mr`` in voxel units), cut at max range: the voxel of its
    free-only end, flagged _REL_TRUNC (a run of far-clip returns that end in one voxel then needs no float64
    work), or _REL_EXACT near a face. Only used on points _rel_key called far (finite, beyond max range)."""
    s = mr / np.sqrt(max(x * x + y * y + z * z, np.float32(1e-30)))
    gx = x * s + fox
    gy = y * s + foy
    gz = z * s + foz
    fx = np.floor(gx)
    fy = np.floor(gy)
    fz = np.floor(gz)
    off = np.int32(_REL_OFF)
    key = (np.int32(_REL_TRUNC) | ((np.int32(fx) + off) << np.int32(20)) | ((np.int32(fy) + off) << np.int32(10))
           | (np.int32(fz) + off))
    h = np.float32(0.5)
    if max(abs(gx - fx - h), max(abs(gy - fy - h), abs(gz - fz - h))) > half_in:
        key = np.int32(_REL_EXACT)
    return key


@njit(cache=True, inline="always")
def _rel_any_far(kb, n):
    """Whether kb[:n] holds a _KEY_FAR (a loop of its own: counting in the key loop keeps that one scalar)."""
    nfar = 0
    for u in range(n):
        nfar += kb[u] == _KEY_FAR
    return nfar > 0


@njit(cache=True, inline="always")
def _rel_cut_far(kb, n, xs, ys, zs, a, fo, mr, half_in):
    """Replace the _KEY_FAR keys of kb[:n] by the cut voxels (``_rel_far_key``) of the points (xs, ys, zs)[:n]
    moved by ``a`` (R / voxel, row by row); branch-free."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8]
    for u in range(n):
        px = xs[u]
        py = ys[u]
        pz = zs[u]
        tk = _rel_far_key(a00 * px + a01 * py + a02 * pz, a10 * px + a11 * py + a12 * pz,
                          a20 * px + a21 * py + a22 * pz, fo[0], fo[1], fo[2], mr, half_in)
        k = kb[u]
        kb[u] = tk if k == _KEY_FAR else k


@njit(cache=True, inline="always")
def _rel_step(key, x, y, z, io, jo, ko, ox, oy, oz, maxr2, max_range, inv_vs, tkeys, tidx, ends, ends_hit,
              ends_count, used, m, prev, prel, pe, run):
    """Second pass of a point whose relative key ``key`` differs from ``prel`` and is not invalid; (x, y, z)
    is its float64 world point. Returns (m, prev, prel, pe, run)."""
    if key == _REL_EXACT:
        ak = _point_key(x, y, z, ox, oy, oz, maxr2, inv_vs)
        if ak == _KEY_INVALID:
            return m, prev, prel, pe, run
        if ak == prev:
            return m, prev, prel, pe, run + 1
        if ak >= 0:
            key = np.int32(((vidx(x, inv_vs) - io + _REL_OFF) << 20) | ((vidx(y, inv_vs) - jo + _REL_OFF) << 10)
                           | (vidx(z, inv_vs) - ko + _REL_OFF))
        else:
            key = np.int32(_KEY_FAR)
    elif key == _KEY_FAR or (key & _REL_TRUNC) != 0:
        ak = np.int64(_KEY_FAR)  # _bundle_commit cuts it at max range in float64
    else:
        ak = vkey(io + np.int64(key >> 20) - _REL_OFF, jo + np.int64((key >> 10) & 1023) - _REL_OFF,
                  ko + np.int64(key & 1023) - _REL_OFF)
    m, prev, pe, run = _bundle_commit(ak, x, y, z, ox, oy, oz, max_range, inv_vs, tkeys, tidx, ends, ends_hit,
                                      ends_count, used, m, prev, pe, run)
    return m, prev, (key if key != _KEY_FAR else np.int32(_REL_NONE)), pe, run


@njit(cache=True)
def _bundle_points_tf64(points, R, t, max_range, inv_vs):
    """``bundle_points_tf`` in float64 only (the reference of its float32 pass)."""
    CH = 1024
    tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_alloc(4096)
    st = np.array([0, -1, -1], np.int64)
    ox = t[0]
    oy = t[1]
    oz = t[2]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _entries(R)
    maxr2 = max_range * max_range
    xs = np.empty(CH, np.float64)
    ys = np.empty(CH, np.float64)
    zs = np.empty(CH, np.float64)
    kb = np.empty(CH, np.int64)
    N = points.shape[0]
    for c0 in range(0, N, CH):
        n = min(CH, N - c0)
        for u in range(n):
            px = np.float64(points[c0 + u, 0])
            py = np.float64(points[c0 + u, 1])
            pz = np.float64(points[c0 + u, 2])
            x = r00 * px + r01 * py + r02 * pz + ox
            y = r10 * px + r11 * py + r12 * pz + oy
            z = r20 * px + r21 * py + r22 * pz + oz
            xs[u] = x
            ys[u] = y
            zs[u] = z
            kb[u] = _point_key(x, y, z, ox, oy, oz, maxr2, inv_vs)
        if 2 * (st[0] + n) >= tkeys.shape[0]:
            tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_grow(
                tkeys, tidx, ends, ends_hit, ends_count, used, st[0], n)
        _bundle_scan_xyz(xs, ys, zs, kb, n, ox, oy, oz, max_range, inv_vs, tkeys, tidx, ends, ends_hit, ends_count,
                         used, st)
    m = st[0]
    return ends[:m].copy(), ends_hit[:m].copy(), ends_count[:m].copy()


@njit(cache=True)
def _bundle_cloud32(points, R, t, max_range, inv_vs, world):
    """The float32 pass of ``bundle_points`` (``world``: points in the world frame, R unused, t = origin) and of
    ``bundle_points_tf`` (sensor-frame points, world = R @ p + t)."""
    CH = 1024
    tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_alloc(4096)
    ox = t[0]
    oy = t[1]
    oz = t[2]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _entries(R)
    maxr2 = max_range * max_range
    a, io, jo, ko, fo, lim = _rel_setup(np.eye(3) if world else R, t, 1.0, max_range, inv_vs)
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8]
    fox, foy, foz = fo[0], fo[1], fo[2]
    maxr2f, r2lo, r2hi, half_in = lim[0], lim[1], lim[2], lim[3]
    mr = np.float32(max_range * inv_vs)
    kb = np.empty(CH, np.int32)
    xs = np.empty(CH, np.float32)
    ys = np.empty(CH, np.float32)
    zs = np.empty(CH, np.float32)
    m, prev, prel, pe, run = 0, np.int64(-1), np.int32(_REL_NONE), -1, 0
    N = points.shape[0]
    for c0 in range(0, N, CH):
        n = min(CH, N - c0)
        # rows to columns (strided loads would keep the next loop scalar); world points relative to the origin
        if world:
            for u in range(n):
                xs[u] = np.float32(np.float64(points[c0 + u, 0]) - ox)
                ys[u] = np.float32(np.float64(points[c0 + u, 1]) - oy)
                zs[u] = np.float32(np.float64(points[c0 + u, 2]) - oz)
        else:
            for u in range(n):
                xs[u] = np.float32(points[c0 + u, 0])
                ys[u] = np.float32(points[c0 + u, 1])
                zs[u] = np.float32(points[c0 + u, 2])
        for u in range(n):  # branch-free: vectorised
            px = xs[u]
            py = ys[u]
            pz = zs[u]
            key = _rel_key(a00 * px + a01 * py + a02 * pz, a10 * px + a11 * py + a12 * pz,
                           a20 * px + a21 * py + a22 * pz, fox, foy, foz, maxr2f, r2lo, r2hi, half_in)
            if px != px or py != py or pz != pz:  # nan in, nan out (inf and overflow: float64 decides)
                key = np.int32(_KEY_INVALID)
            kb[u] = key
        if _rel_any_far(kb, n):  # far-clip returns ("no return" pixels)
            _rel_cut_far(kb, n, xs, ys, zs, a, fo, mr, half_in)
        if 2 * (m + n) >= tkeys.shape[0]:
            tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_grow(
                tkeys, tidx, ends, ends_hit, ends_count, used, m, n)
        for u in range(n):
            key = kb[u]
            if key == prel:
                run += 1
                continue
            if key == _KEY_INVALID:
                continue
            px = np.float64(points[c0 + u, 0])
            py = np.float64(points[c0 + u, 1])
            pz = np.float64(points[c0 + u, 2])
            if not world:
                px, py, pz = (r00 * px + r01 * py + r02 * pz + ox, r10 * px + r11 * py + r12 * pz + oy,
                              r20 * px + r21 * py + r22 * pz + oz)
            m, prev, prel, pe, run = _rel_step(key, px, py, pz, io, jo, ko, ox, oy, oz, maxr2, max_range, inv_vs,
                                               tkeys, tidx, ends, ends_hit, ends_count, used, m, prev, prel, pe, run)
    if pe >= 0:
        ends_count[pe] += run
    return ends[:m].copy(), ends_hit[:m].copy(), ends_count[:m].copy()


@njit(cache=True)
def bundle_points(points, origin, max_range, inv_vs):
    """Distinct end voxels of a cloud: one representative end point per (voxel, hit/max-range) pair.

    Parameters
    ----------
    points : (N, 3) float32/float64, world frame (m). Non-finite rows are skipped.
    origin : (3,) float64 sensor origin, world frame (m).
    max_range : float (m); a farther point contributes a free-only ray cut at ``max_range``.

    Returns
    -------
    ends (M, 3) float64 (first point of the cloud that fell in the voxel, or its cut end point),
    ends_hit (M,) uint8 (1 = the ray ends on a surface), ends_count (M,) int32 (points bundled).
    Entries are in order of first appearance. The first pass is float32 (see ``_REL_OFF``), the result
    bit-identical to the float64 one.
    """
    if not _rel_fits(max_range, inv_vs):
        return _bundle_points64(points, origin, max_range, inv_vs)
    return _bundle_cloud32(points, np.eye(3), origin, max_range, inv_vs, True)



@njit(cache=True)
def bundle_points_tf(points, R, t, max_range, inv_vs):
    """``bundle_points`` of sensor-frame points (N, 3) mapped to the world as R @ p + t (R (3, 3), t (3,)
    = world_from_sensor; the sensor origin is t), the transform fused into the float32 first pass;
    bit-identical to ``bundle_points`` of the float64 world points (R00 p0 + R01 p1 + R02 p2 + t0, ...)."""
    if not _rel_fits(max_range, inv_vs):
        return _bundle_points_tf64(points, R, t, max_range, inv_vs)
    return _bundle_cloud32(points, R, t, max_range, inv_vs, False)


@njit(cache=True)
def _bundle_depth64(depth, depth_scale, fx, fy, cx, cy, R, t, max_range, inv_vs):
    """``bundle_depth`` in float64 only (the reference of its float32 pass)."""
    H = depth.shape[0]
    W = depth.shape[1]
    tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_alloc(4096)
    st = np.array([0, -1, -1], np.int64)
    ox = t[0]
    oy = t[1]
    oz = t[2]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _entries(R)
    maxr2 = max_range * max_range
    xr = np.empty(W, np.float64)
    for u in range(W):
        xr[u] = (u - cx) / fx
    xs = np.empty(W, np.float64)
    ys = np.empty(W, np.float64)
    zs = np.empty(W, np.float64)
    kb = np.empty(W, np.int64)
    for v in range(H):
        yr = (v - cy) / fy
        for u in range(W):  # branch-free so that LLVM vectorises it
            zc = np.float64(depth[v, u]) * depth_scale
            xc = xr[u] * zc
            yc = yr * zc
            x = r00 * xc + r01 * yc + r02 * zc + ox
            y = r10 * xc + r11 * yc + r12 * zc + oy
            z = r20 * xc + r21 * yc + r22 * zc + oz
            xs[u] = x
            ys[u] = y
            zs[u] = z
            key = _point_key(x, y, z, ox, oy, oz, maxr2, inv_vs)
            if not (zc > 0.0):
                key = _KEY_INVALID
            kb[u] = key
        if 2 * (st[0] + W) >= tkeys.shape[0]:
            tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_grow(
                tkeys, tidx, ends, ends_hit, ends_count, used, st[0], W)
        _bundle_scan_xyz(xs, ys, zs, kb, W, ox, oy, oz, max_range, inv_vs, tkeys, tidx, ends, ends_hit, ends_count,
                         used, st)
    m = st[0]
    return ends[:m].copy(), ends_hit[:m].copy(), ends_count[:m].copy()


@njit(cache=True)
def bundle_depth(depth, depth_scale, fx, fy, cx, cy, R, t, max_range, inv_vs):
    """``bundle_points`` fused with back-projection of a depth image (pinhole, optical frame z forward).

    ``depth`` (H, W) float32/float64/uint16, metres = depth * depth_scale, <= 0 or non-finite = invalid;
    ``R`` (3, 3) and ``t`` (3,) = world_from_camera. Pixel (u, v) is back-projected with the OpenCV /
    Open3D convention x = (u - cx) z / fx, y = (v - cy) z / fy. The first pass is float32 (see ``_REL_OFF``),
    the result bit-identical to ``bundle_points`` of the float64 points
    (R00 xc + R01 yc + R02 zc + t0, ...) with zc = depth * depth_scale, xc = ((u - cx) / fx) zc, yc likewise.
    """
    if not (_rel_fits(max_range, inv_vs) and 1e-30 < depth_scale < 1e30):  # (d * scale never underflows)
        return _bundle_depth64(depth, depth_scale, fx, fy, cx, cy, R, t, max_range, inv_vs)
    H = depth.shape[0]
    W = depth.shape[1]
    tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_alloc(4096)
    ox = t[0]
    oy = t[1]
    oz = t[2]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _entries(R)
    maxr2 = max_range * max_range
    a, io, jo, ko, fo, lim = _rel_setup(R, t, depth_scale, max_range, inv_vs)
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8]
    fox, foy, foz = fo[0], fo[1], fo[2]
    maxr2f, r2lo, r2hi, half_in = lim[0], lim[1], lim[2], lim[3]
    xr = np.empty(W, np.float64)
    xrf = np.empty(W, np.float32)
    for u in range(W):
        xr[u] = (u - cx) / fx
        xrf[u] = np.float32(xr[u])
    mr = np.float32(max_range * inv_vs)
    kb = np.empty(W, np.int32)
    nw = (W + 7) // 8
    ch64 = np.zeros(nw, np.uint64)  # key-change flags, one byte per pixel (bytes past W stay 0)
    ch = ch64.view(np.uint8)
    xs = np.empty(W, np.float32)
    ys = np.empty(W, np.float32)
    zs = np.empty(W, np.float32)
    m, prev, prel, pe, run = 0, np.int64(-1), np.int32(_REL_NONE), -1, 0
    for v in range(H if W > 0 else 0):  # (an empty row has no runs to scan)
        yr = (v - cy) / fy
        yrf = np.float32(yr)
        for u in range(W):  # branch-free: vectorised
            d = depth[v, u]
            zc = np.float32(d)
            xc = xrf[u] * zc
            yc = yrf * zc
            key = _rel_key(a00 * xc + a01 * yc + a02 * zc, a10 * xc + a11 * yc + a12 * zc,
                           a20 * xc + a21 * yc + a22 * zc, fox, foy, foz, maxr2f, r2lo, r2hi, half_in)
            if not (zc > np.float32(0.0)):
                # a positive float64 depth below float32's range: float64 decides
                key = np.int32(_REL_EXACT) if d > 0 else np.int32(_KEY_INVALID)
            kb[u] = key
        if _rel_any_far(kb, W):  # pixels beyond max range
            for u in range(W):
                zc = np.float32(depth[v, u])
                xs[u] = xrf[u] * zc
                ys[u] = yrf * zc
                zs[u] = zc
            _rel_cut_far(kb, W, xs, ys, zs, a, fo, mr, half_in)
        if 2 * (m + W) >= tkeys.shape[0]:
            tkeys, tidx, ends, ends_hit, ends_count, used = _bundle_grow(
                tkeys, tidx, ends, ends_hit, ends_count, used, m, W)
        # Runs of equal keys: one flag byte per key change (a vectorised compare), the changes found eight
        # flags at a time (count trailing zeros of the flag word), then one step per run instead of a test
        # per pixel. A run of key == prel only lengthens the open run; invalid pixels are skipped; a run of
        # another key takes pixel steps until its first pixel is committed (an _REL_EXACT run: every pixel).
        for u in range(1, W):
            ch[u] = kb[u] != kb[u - 1]
        s0 = 0
        for wi in range(nw + 1):
            word = ch64[wi] if wi < nw else np.uint64(1)  # the last word: the end of the row
            while word != np.uint64(0):
                low = word & (~word + np.uint64(1))
                word ^= low
                c = wi * 8 + (_CTZ64[np.int64((low * _DEBRUIJN64) >> np.uint64(58))] >> 3) if wi < nw else W
                key = kb[s0]
                if key == prel:
                    run += c - s0
                elif key != _KEY_INVALID:
                    for u in range(s0, c):
                        if key == prel:
                            run += c - u
                            break
                        zc = np.float64(depth[v, u]) * depth_scale
                        if not (zc > 0.0):  # a float64 depth too small for float32 (_REL_EXACT) that underflows
                            continue
                        xc = xr[u] * zc
                        yc = yr * zc
                        m, prev, prel, pe, run = _rel_step(
                            key, r00 * xc + r01 * yc + r02 * zc + ox, r10 * xc + r11 * yc + r12 * zc + oy,
                            r20 * xc + r21 * yc + r22 * zc + oz, io, jo, ko, ox, oy, oz, maxr2, max_range, inv_vs,
                            tkeys, tidx, ends, ends_hit, ends_count, used, m, prev, prel, pe, run)
                s0 = c
    if pe >= 0:
        ends_count[pe] += run
    return ends[:m].copy(), ends_hit[:m].copy(), ends_count[:m].copy()


# --- integration: ray casting into the map -----------------------------------------------------------
# The three walkers below (cast_rays, raycast, mark_inspected) visit exactly the voxels of ``dda_voxels``
# (same set-up, same tie-breaking: an exhausted axis gets t_max = inf, which is the "smallest t_max among
# axes with steps left" rule), but keep the flat voxel index incrementally and look the block up only when
# the step leaves the block.
@njit(cache=True)
def cast_rays(hkeys, hvals, blk, dlist, meta, flags, hits, weight, ends, ends_hit, ends_count, origin, vs,
              inv_vs, start, min_hits, wmax_q, col_n, counters, bseen, bhit, now):
    """Cast rays origin -> ends[start:]; free along, hit at the end of hit rays. Every block a ray passes
    gets ``bseen[slot] = now`` (the map's odometer, see ``VoxelMap.odometer_m``), every block a ray ends
    in with a hit ``bhit[slot] = now``.

    Blocks whose voxels are all free already (``blk[slot, 7]`` counts a block's free voxels) are crossed at
    block resolution, as ``_first_occupied`` crosses blocks without occupied voxels: a ray changes nothing
    in them but ``bseen`` (and its end voxel, if it ends there with a hit). The voxels changed are the same.

    Returns (next_ray, status): status ST_NEED_BLOCKS means ray ``next_ray`` needs a block that does not
    fit; grow and call again with ``start = next_ray``. ``counters`` int64 (4,) accumulates
    [rays, voxel visits, newly observed voxels, newly occupied voxels].
    """
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    i0 = vidx(ox, inv_vs)
    j0 = vidx(oy, inv_vs)
    k0 = vidx(oz, inv_vs)
    for r in range(start, ends.shape[0]):
        ex = ends[r, 0]
        ey = ends[r, 1]
        ez = ends[r, 2]
        hit = ends_hit[r] == 1
        i = i0
        j = j0
        k = k0
        sx, tmx, tdx, nx = _dda_axis(i, vidx(ex, inv_vs), ox, ex - ox, vs)
        sy, tmy, tdy, ny = _dda_axis(j, vidx(ey, inv_vs), oy, ey - oy, vs)
        sz, tmz, tdz, nz = _dda_axis(k, vidx(ez, inv_vs), oz, ez - oz, vs)
        total = nx + ny + nz
        mx = 0
        my = 0
        mz = 0
        Tx = tmx if nx > 0 else np.inf
        Ty = tmy if ny > 0 else np.inf
        Tz = tmz if nz > 0 else np.inf
        # block-level crossings need finite crossing times (a segment component so small that 1 / d overflows
        # gives inf or nan ones): such a ray walks voxel by voxel
        can_skip = ((nx == 0 or abs(tmx) + tdx < np.inf) and (ny == 0 or abs(tmy) + tdy < np.inf)
                    and (nz == 0 or abs(tmz) + tdz < np.inf))
        itx = abs(ex - ox) * inv_vs  # ~ 1 / t_delta: seeds _n_before's estimate only
        ity = abs(ey - oy) * inv_vs
        itz = abs(ez - oz) * inv_vs
        slot = alloc_slot(hkeys, hvals, blk, dlist, meta, i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)
        if slot < 0:
            return r, ST_NEED_BLOCKS
        bseen[slot] = now
        v = slot * BLOCK_VOXELS + local_index(i, j, k)
        skip = can_skip and blk[slot, 7] == BLOCK_VOXELS
        while True:
            if skip:
                # as in _first_occupied: each axis' next block crossing by its event number in the voxel walk
                bi, bj, bk, bx_m, by_m, bz_m, Nx, Ny, Nz, Ex, Ey, Ez = _block_walk_start(
                    i, j, k, sx, sy, sz, mx, my, mz, nx, ny, nz, tmx, tmy, tmz, tdx, tdy, tdz)
                sl = slot
                ends_here = False
                while True:
                    axis, E, bi, bj, bk, bx_m, by_m, bz_m, Ex, Ey, Ez = _next_crossing(
                        sx, sy, sz, bi, bj, bk, bx_m, by_m, bz_m, Nx, Ny, Nz, Ex, Ey, Ez, tmx, tmy, tmz, tdx, tdy,
                        tdz)
                    if axis < 0:
                        ends_here = True  # no crossing left: the ray ends in this (all free) block
                        break
                    sl = get_slot(hkeys, hvals, bi, bj, bk)
                    if sl < 0 or blk[sl, 7] != BLOCK_VOXELS:
                        break
                    bseen[sl] = now
                if ends_here:
                    if not hit:
                        break  # every voxel left on the ray is free already
                    # straight to the end voxel, the hit
                    i += sx * nx
                    j += sy * ny
                    k += sz * nz
                    mx += nx
                    my += ny
                    mz += nz
                    nx = 0
                    ny = 0
                    nz = 0
                    slot = sl
                else:
                    # enter block (bi, bj, bk) at event E of ``axis``: every axis' crossings up to that event
                    i, j, k, mx, my, mz, nx, ny, nz, Tx, Ty, Tz = _enter_block(
                        axis, E, i, j, k, sx, sy, sz, bx_m, by_m, bz_m, mx, my, mz, nx, ny, nz, tmx, tmy, tmz, tdx,
                        tdy, tdz, itx, ity, itz)
                    if sl < 0:
                        sl = alloc_slot(hkeys, hvals, blk, dlist, meta, bi, bj, bk)
                        if sl < 0:
                            return r, ST_NEED_BLOCKS
                    bseen[sl] = now
                    slot = sl
                v = slot * BLOCK_VOXELS + local_index(i, j, k)
                skip = False
            last = nx + ny + nz == 0
            if last and hit:
                bhit[slot] = now
                h = np.int64(hits[v])
                if h < 255:
                    h += 1
                    hits[v] = h
                rr2 = (ex - ox) ** 2 + (ey - oy) ** 2 + (ez - oz) ** 2
                # weight of the bundled points, 1/r^2 each (Voxblox use_const_weight=false), saturating
                wq = wmax_q
                if rr2 > 0.0:
                    wqf = ends_count[r] * WEIGHT_ONE / rr2
                    if wqf < wmax_q:
                        wq = np.int64(wqf + 0.5)
                w = np.int64(weight[v]) + wq
                weight[v] = min(w, wmax_q)
                f = flags[v]
                if (f & OCC) == 0 and h >= min_hits:
                    flags[v] = f | OCC
                    blk[slot, 3] += 1
                    if (f & FREE) == 0:
                        blk[slot, 4] += 1
                        counters[2] += 1
                    counters[3] += 1
                    _dirty_neighbourhood(hkeys, hvals, blk, dlist, meta, slot, i, j, k)
                    blk[slot, 6] |= _COLUMN_BIT
                break
            f = flags[v]
            if (f & FREE) == 0:
                flags[v] = f | FREE
                blk[slot, 7] += 1
                if (f & OCC) == 0:
                    blk[slot, 4] += 1
                    counters[2] += 1
                    _dirty_neighbourhood(hkeys, hvals, blk, dlist, meta, slot, i, j, k)
            if last:
                break
            moved = False
            if Tx <= Ty and Tx <= Tz:
                i += sx
                mx += 1
                nx -= 1
                Tx = tmx + mx * tdx if nx > 0 else np.inf
                if (i & LOCAL_MASK) == (0 if sx > 0 else LOCAL_MASK):
                    moved = True
                else:
                    v += sx * 64
            elif Ty <= Tz:
                j += sy
                my += 1
                ny -= 1
                Ty = tmy + my * tdy if ny > 0 else np.inf
                if (j & LOCAL_MASK) == (0 if sy > 0 else LOCAL_MASK):
                    moved = True
                else:
                    v += sy * 8
            else:
                k += sz
                mz += 1
                nz -= 1
                Tz = tmz + mz * tdz if nz > 0 else np.inf
                if (k & LOCAL_MASK) == (0 if sz > 0 else LOCAL_MASK):
                    moved = True
                else:
                    v += sz
            if moved:
                slot = alloc_slot(hkeys, hvals, blk, dlist, meta, i >> BLOCK_SHIFT, j >> BLOCK_SHIFT,
                                  k >> BLOCK_SHIFT)
                if slot < 0:
                    return r, ST_NEED_BLOCKS
                bseen[slot] = now
                v = slot * BLOCK_VOXELS + local_index(i, j, k)
                skip = can_skip and blk[slot, 7] == BLOCK_VOXELS
        counters[0] += 1
        counters[1] += total + 1
    return ends.shape[0], ST_OK


# --- neighbourhood helpers (classification, wall detection) ------------------------------------------
@njit(cache=True)
def neighbour_slots(hkeys, hvals, bx, by, bz, out):
    """out[(dx+1)*9 + (dy+1)*3 + (dz+1)] = slot of block (bx+dx, by+dy, bz+dz) or -1."""
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                out[(dx + 1) * 9 + (dy + 1) * 3 + (dz + 1)] = get_slot(hkeys, hvals, bx + dx, by + dy, bz + dz)


@njit(cache=True, inline="always")
def _flags_nb(flags, nb, bx, by, bz, i, j, k):
    """Flags of voxel (i, j, k) known to lie in a block neighbouring (bx, by, bz); 0 if not allocated."""
    q = ((i >> BLOCK_SHIFT) - bx + 1) * 9 + ((j >> BLOCK_SHIFT) - by + 1) * 3 + ((k >> BLOCK_SHIFT) - bz + 1)
    s = nb[q]
    if s < 0:
        return np.uint8(0)
    return flags[s * BLOCK_VOXELS + local_index(i, j, k)]


@njit(cache=True, inline="always")
def _free_sum(fl, c, s1, s2):
    """Sum of unit offsets (and count) to the free, not occupied neighbours of the voxel whose flags are
    ``fl[c]``, neighbour (dx, dy, dz) at ``fl[c + dx s1 + dy s2 + dz]`` (summed in this loop order)."""
    sx = 0.0
    sy = 0.0
    sz = 0.0
    n = 0
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                if dx == 0 and dy == 0 and dz == 0:
                    continue
                f = fl[c + dx * s1 + dy * s2 + dz]
                if (f & FREE) != 0 and (f & OCC) == 0:
                    inv = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
                    sx += dx * inv
                    sy += dy * inv
                    sz += dz * inv
                    n += 1
    return sx, sy, sz, n


@njit(cache=True)
def free_side_normal(flags, nb, bx, by, bz, i, j, k, loc):
    """Unit vector towards the free side of voxel (i, j, k): normalised sum of unit offsets to its 26
    neighbours that are free (and not occupied). Returns (nx, ny, nz, n_free); zeros if none is free.
    ``loc``: (27,) uint8 scratch (the neighbourhood's flags)."""
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                loc[(dx + 1) * 9 + (dy + 1) * 3 + dz + 1] = _flags_nb(flags, nb, bx, by, bz, i + dx, j + dy, k + dz)
    sx, sy, sz, n = _free_sum(loc, 13, 9, 3)
    norm = math.sqrt(sx * sx + sy * sy + sz * sz)
    if norm < 1e-9:
        return 0.0, 0.0, 0.0, n
    return sx / norm, sy / norm, sz / norm, n


@njit(cache=True)
def voxel_flags(hkeys, hvals, flags, i, j, k):
    s = get_slot(hkeys, hvals, i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)
    if s < 0:
        return np.uint8(0)
    return flags[s * BLOCK_VOXELS + local_index(i, j, k)]


PAD = BLOCK_SIDE + 2  # a block's voxels with a one-voxel border from its neighbours (classification)


@njit(cache=True, inline="always")
def _pad_index(li, lj, lk):
    return ((li + 1) * PAD + lj + 1) * PAD + lk + 1


@njit(cache=True)
def gather_padded(flags, nb, pad):
    """pad[_pad_index(li, lj, lk)] = flags of local voxel (li, lj, lk), li, lj, lk in -1 .. BLOCK_SIDE, of the
    block whose :func:`neighbour_slots` are ``nb`` (0 in missing blocks): every neighbour of a block's voxel
    at a constant offset, so classifying a block costs no block look-up per neighbour."""
    for a in range(PAD):
        dx = -1 if a == 0 else (1 if a == PAD - 1 else 0)
        li = (a - 1) & LOCAL_MASK
        for b in range(PAD):
            dy = -1 if b == 0 else (1 if b == PAD - 1 else 0)
            lj = (b - 1) & LOCAL_MASK
            row = (a * PAD + b) * PAD
            for c in range(PAD):
                dz = -1 if c == 0 else (1 if c == PAD - 1 else 0)
                s = nb[(dx + 1) * 9 + (dy + 1) * 3 + (dz + 1)]
                pad[row + c] = 0 if s < 0 else flags[s * BLOCK_VOXELS + (li << 6) + (lj << 3) + ((c - 1) & LOCAL_MASK)]


@njit(cache=True, inline="always")
def _classify_padded(flags, pad, p, colsl, bz, i, j, k, cos_floor, cos_ceiling, col_n, band_n):
    """Surface class of occupied voxel (i, j, k) of block column (., ., bz), at ``pad[p]`` (see
    :func:`gather_padded`; ``colsl[m]``: slot of block (i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, bz - m)).

    Floor: a voxel of the 3 x 3 layer above is free, the free-side normal (:func:`free_side_normal`, summed
    in its order) is within acos(cos_floor) of +z (a loose test: a floor seen at a grazing angle has free
    neighbours towards the sensor too) and the lowest occupied voxel found scanning down ``col_n`` voxels
    is at most ``band_n`` voxels below (roughly horizontal, near the bottom of the cross-section).
    Ceiling: free-side normal within acos(cos_ceiling) of -z. Wall: everything else (also no free
    neighbour: a surface seen only edge-on still gives gain).
    """
    sx, sy, sz, n = _free_sum(pad, p, PAD * PAD, PAD)
    if n == 0:
        return CLS_WALL
    norm = math.sqrt(sx * sx + sy * sy + sz * sz)
    nz = 0.0 if norm < 1e-9 else sz / norm
    open_above = False
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            f = pad[p + (dx * PAD + dy) * PAD + 1]
            if (f & FREE) != 0 and (f & OCC) == 0:
                open_above = True
    if nz >= cos_floor and open_above:
        # the lowest occupied voxel within col_n below is at most band_n below <=> none in (band_n, col_n]
        for d in range(band_n + 1, col_n + 1):
            kk = k - d
            s = colsl[bz - (kk >> BLOCK_SHIFT)]
            if s >= 0 and (flags[s * BLOCK_VOXELS + local_index(i, j, kk)] & OCC) != 0:
                return CLS_WALL
        return CLS_FLOOR
    if nz <= -cos_ceiling:
        return CLS_CEILING
    return CLS_WALL


@njit(cache=True)
def classify_dirty(hkeys, hvals, blk, dlist, meta, flags, cos_floor, cos_ceiling, col_n, band_n):
    """Recompute the surface class of every voxel of the dirty blocks; clears the dirty list."""
    _expand_dirty(hkeys, hvals, blk, dlist, meta, col_n)
    nb = np.empty(27, np.int64)
    colsl = np.empty((LOCAL_MASK + col_n) // BLOCK_SIDE + 2, np.int64)
    pad = np.empty(PAD * PAD * PAD, np.uint8)
    keep = ~CLASS_MASK
    for q in range(meta[1]):
        slot = dlist[q]
        blk[slot, 5] = 0
        bx = np.int64(blk[slot, 0])
        by = np.int64(blk[slot, 1])
        bz = np.int64(blk[slot, 2])
        base = slot * BLOCK_VOXELS
        if blk[slot, 3] == 0:
            for lv in range(BLOCK_VOXELS):
                flags[base + lv] &= keep
            continue
        neighbour_slots(hkeys, hvals, bx, by, bz, nb)
        gather_padded(flags, nb, pad)
        colsl[0] = slot
        colsl[1] = nb[12]  # (0, 0, -1)
        for m in range(2, colsl.shape[0]):
            colsl[m] = get_slot(hkeys, hvals, bx, by, bz - m)
        for li in range(BLOCK_SIDE):
            for lj in range(BLOCK_SIDE):
                for lk in range(BLOCK_SIDE):
                    v = base + (li << 6) + (lj << 3) + lk
                    f = flags[v]
                    c = 0
                    if (f & OCC) != 0:
                        c = _classify_padded(flags, pad, _pad_index(li, lj, lk), colsl, bz, (bx << BLOCK_SHIFT) + li,
                                             (by << BLOCK_SHIFT) + lj, (bz << BLOCK_SHIFT) + lk, cos_floor,
                                             cos_ceiling, col_n, band_n)
                    flags[v] = (f & keep) | np.uint8(c << CLASS_SHIFT)
    meta[1] = 0


# --- queries ---------------------------------------------------------------------------------------------
@njit(cache=True)
def states_at(hkeys, hvals, flags, points, inv_vs):
    """Exposed state (0 unknown, 1 free, 2 occupied) of the voxels holding points (N, 3)."""
    out = np.zeros(points.shape[0], np.uint8)
    for p in range(points.shape[0]):
        x = points[p, 0]
        y = points[p, 1]
        z = points[p, 2]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            continue
        f = voxel_flags(hkeys, hvals, flags, vidx(x, inv_vs), vidx(y, inv_vs), vidx(z, inv_vs))
        if (f & OCC) != 0:
            out[p] = STATE_OCCUPIED
        elif (f & FREE) != 0:
            out[p] = STATE_FREE
    return out


@njit(cache=True, inline="always")
def _base_of(hkeys, hvals, i, j, k):
    """Flat index of voxel (i, j, k), or -1 when its block is not allocated."""
    s = get_slot(hkeys, hvals, i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)
    if s < 0:
        return np.int64(-1)
    return s * BLOCK_VOXELS + local_index(i, j, k)


@njit(cache=True)
def lookup_voxels(hkeys, hvals, flags, hits, weight, min_mm, ijk):
    """Raw fields of voxels ijk (N, 3): flags, hits, weight (2^-16), min distance (mm); zeros / 65535 for
    voxels in missing blocks."""
    n = ijk.shape[0]
    f_out = np.zeros(n, np.uint8)
    h_out = np.zeros(n, np.uint8)
    w_out = np.zeros(n, np.uint32)
    m_out = np.full(n, MIN_MM_NEVER, np.uint16)
    for q in range(n):
        i = ijk[q, 0]
        j = ijk[q, 1]
        k = ijk[q, 2]
        s = get_slot(hkeys, hvals, i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)
        if s < 0:
            continue
        v = s * BLOCK_VOXELS + local_index(i, j, k)
        f_out[q] = flags[v]
        h_out[q] = hits[v]
        w_out[q] = weight[v]
        m_out[q] = min_mm[v]
    return f_out, h_out, w_out, m_out


@njit(cache=True, inline="always")
def _before(tm0, m, td, E, first):
    """Is this axis' event number m (at t = tm0 + m td) before the event at time E (``first``: ties win)?"""
    t = tm0 + m * td
    return t < E or (t == E and first)


@njit(cache=True, inline="always")
def _n_before(tm0, m, td, inv_td, n, E, first):
    """How many of this axis' next n events (numbers m, m+1, ...) come before the event at time E.

    ``inv_td`` only seeds the estimate (1 / td, approximately); the count is then corrected with the exact
    event times, so the result does not depend on its rounding."""
    if n <= 0:
        return 0
    x = (E - tm0) * inv_td - m
    c = 0
    if x > 0.0:
        c = np.int64(min(x, float(n)))
    c = min(c + 1, n)
    while c > 0 and not _before(tm0, m + c - 1, td, E, first):
        c -= 1
    while c < n and _before(tm0, m + c, td, E, first):
        c += 1
    return c


@njit(cache=True, inline="always")
def _block_walk_start(i, j, k, sx, sy, sz, mx, my, mz, nx, ny, nz, tmx, tmy, tmz, tdx, tdy, tdz):
    """State of a block-level walk from voxel (i, j, k) after (mx, my, mz) steps with (nx, ny, nz) left:
    block (bi, bj, bk); each axis' next block-boundary crossing by its event number in the voxel walk (bx_m:
    the step into the next block on x, at t = tmx + bx_m tdx, the voxel walk's own formula); the axes' step
    totals (Nx, Ny, Nz); and the crossings' times (Ex, Ey, Ez; inf when the ray ends first)."""
    bx_m = mx + ((LOCAL_MASK - (i & LOCAL_MASK)) if sx > 0 else (i & LOCAL_MASK))
    by_m = my + ((LOCAL_MASK - (j & LOCAL_MASK)) if sy > 0 else (j & LOCAL_MASK))
    bz_m = mz + ((LOCAL_MASK - (k & LOCAL_MASK)) if sz > 0 else (k & LOCAL_MASK))
    Nx = mx + nx
    Ny = my + ny
    Nz = mz + nz
    return (i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT, bx_m, by_m, bz_m, Nx, Ny, Nz,
            tmx + bx_m * tdx if bx_m < Nx else np.inf, tmy + by_m * tdy if by_m < Ny else np.inf,
            tmz + bz_m * tdz if bz_m < Nz else np.inf)


@njit(cache=True, inline="always")
def _next_crossing(sx, sy, sz, bi, bj, bk, bx_m, by_m, bz_m, Nx, Ny, Nz, Ex, Ey, Ez, tmx, tmy, tmz, tdx, tdy, tdz):
    """One step of a block-level walk: the earliest of the axes' next block crossings (ties x, then y, then z,
    as in the voxel walk). Returns (axis, E, bi, bj, bk, bx_m, by_m, bz_m, Ex, Ey, Ez) after it; axis -1 (and
    nothing moved) when no crossing is left (the ray ends in the current block) or a crossing time is nan (a
    segment component so small that 1 / d overflows gives inf * 0; the walk would not end)."""
    if Ex <= Ey and Ex <= Ez:
        if not Ex < np.inf:
            return -1, Ex, bi, bj, bk, bx_m, by_m, bz_m, Ex, Ey, Ez
        m = bx_m + BLOCK_SIDE
        return 0, Ex, bi + sx, bj, bk, m, by_m, bz_m, tmx + m * tdx if m < Nx else np.inf, Ey, Ez
    if Ey <= Ez:
        if not Ey < np.inf:
            return -1, Ey, bi, bj, bk, bx_m, by_m, bz_m, Ex, Ey, Ez
        m = by_m + BLOCK_SIDE
        return 1, Ey, bi, bj + sy, bk, bx_m, m, bz_m, Ex, tmy + m * tdy if m < Ny else np.inf, Ez
    if not Ez < np.inf:
        return -1, Ez, bi, bj, bk, bx_m, by_m, bz_m, Ex, Ey, Ez
    m = bz_m + BLOCK_SIDE
    return 2, Ez, bi, bj, bk + sz, bx_m, by_m, m, Ex, Ey, tmz + m * tdz if m < Nz else np.inf


@njit(cache=True, inline="always")
def _enter_block(axis, E, i, j, k, sx, sy, sz, bx_m, by_m, bz_m, mx, my, mz, nx, ny, nz, tmx, tmy, tmz, tdx, tdy, tdz,
                 itx, ity, itz):
    """The voxel walk's state (i, j, k, m?, n?, T?) just after block-crossing event E of ``axis`` (whose event
    number is its b?_m - BLOCK_SIDE: the block walk has moved b?_m on to the next crossing): that axis' steps
    up to and including it, the other axes' by :func:`_n_before` with the walk's tie order (x, y, z)."""
    if axis == 0:
        cx = bx_m - BLOCK_SIDE + 1 - mx
        cy = _n_before(tmy, my, tdy, ity, ny, E, False)
        cz = _n_before(tmz, mz, tdz, itz, nz, E, False)
    elif axis == 1:
        cx = _n_before(tmx, mx, tdx, itx, nx, E, True)
        cy = by_m - BLOCK_SIDE + 1 - my
        cz = _n_before(tmz, mz, tdz, itz, nz, E, False)
    else:
        cx = _n_before(tmx, mx, tdx, itx, nx, E, True)
        cy = _n_before(tmy, my, tdy, ity, ny, E, True)
        cz = bz_m - BLOCK_SIDE + 1 - mz
    mx += cx
    my += cy
    mz += cz
    nx -= cx
    ny -= cy
    nz -= cz
    return (i + sx * cx, j + sy * cy, k + sz * cz, mx, my, mz, nx, ny, nz,
            tmx + mx * tdx if nx > 0 else np.inf, tmy + my * tdy if ny > 0 else np.inf,
            tmz + mz * tdz if nz > 0 else np.inf)


@njit(cache=True, inline="always")
def _block_base(hkeys, hvals, blk, i, j, k):
    """(flat index of voxel (i, j, k) or -1, block can be skipped: missing or without occupied voxel)."""
    s = get_slot(hkeys, hvals, i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)
    if s < 0:
        return np.int64(-1), True
    return s * BLOCK_VOXELS + local_index(i, j, k), blk[s, 3] == 0


@njit(cache=True, inline="always")
def _first_occupied(hkeys, hvals, blk, flags, ox, oy, oz, i, j, k, v, skip, dx, dy, dz, length, vs, inv_vs,
                    near_m):
    """Walk a unit ray of ``length`` m from (ox, oy, oz); returns (flat index, i, j, k, entry distance m)
    of the first occupied voxel entered at >= ``near_m`` m (nearer ones are passed through; 0: none),
    flat index -1 if none. (i, j, k) is the voxel of the origin, (v, skip) its ``_block_base`` (shared by
    all rays of a camera, so computed once by the caller).

    Visits the voxels of ``dda_voxels`` in order, but walks over blocks that are missing or hold no
    occupied voxel at block resolution, up to the event where the ray enters a block with occupied voxels
    (exact: block boundaries are crossing events of the voxel walk, with its t formula and tie order, and
    the voxel state at the entry counts each axis' crossings before that event).
    """
    ex = ox + dx * length
    ey = oy + dy * length
    ez = oz + dz * length
    if not abs(ex) + abs(ey) + abs(ez) < np.inf:
        # a non-finite origin, direction or length: no hit (its voxel indices would be garbage, and a walk
        # over ~2^63 crossings would not end)
        return np.int64(-1), i, j, k, np.inf
    sx, tmx, tdx, nx = _dda_axis(i, vidx(ex, inv_vs), ox, ex - ox, vs)
    sy, tmy, tdy, ny = _dda_axis(j, vidx(ey, inv_vs), oy, ey - oy, vs)
    sz, tmz, tdz, nz = _dda_axis(k, vidx(ez, inv_vs), oz, ez - oz, vs)
    mx = 0
    my = 0
    mz = 0
    Tx = tmx if nx > 0 else np.inf
    Ty = tmy if ny > 0 else np.inf
    Tz = tmz if nz > 0 else np.inf
    # 1 / t_delta = |segment component| / voxel, no division needed (only seeds _n_before's estimate)
    itx = abs(ex - ox) * inv_vs
    ity = abs(ey - oy) * inv_vs
    itz = abs(ez - oz) * inv_vs
    bt = 0.0
    while True:
        if skip:
            # Block-level walk over missing / occupancy-free blocks. Each axis' next block-boundary crossing
            # is tracked by its event number (bx_m: the crossing into the next block on x; t = tmx + bx_m
            # tdx, the voxel walk's own formula), so a skipped block costs a comparison and a look-up; the
            # voxel state is rebuilt once, where the ray enters a block with occupied voxels.
            bi, bj, bk, bx_m, by_m, bz_m, Nx, Ny, Nz, Ex, Ey, Ez = _block_walk_start(
                i, j, k, sx, sy, sz, mx, my, mz, nx, ny, nz, tmx, tmy, tmz, tdx, tdy, tdz)
            while True:
                axis, E, bi, bj, bk, bx_m, by_m, bz_m, Ex, Ey, Ez = _next_crossing(
                    sx, sy, sz, bi, bj, bk, bx_m, by_m, bz_m, Nx, Ny, Nz, Ex, Ey, Ez, tmx, tmy, tmz, tdx, tdy, tdz)
                if axis < 0:
                    return np.int64(-1), i, j, k, np.inf  # the ray ends in a skipped block (or has nan times)
                sl = get_slot(hkeys, hvals, bi, bj, bk)
                if sl >= 0 and blk[sl, 3] != 0:
                    break
            # enter the block at event E of ``axis``: the crossings of every axis up to that event
            i, j, k, mx, my, mz, nx, ny, nz, Tx, Ty, Tz = _enter_block(
                axis, E, i, j, k, sx, sy, sz, bx_m, by_m, bz_m, mx, my, mz, nx, ny, nz, tmx, tmy, tmz, tdx, tdy, tdz,
                itx, ity, itz)
            bt = E
            v = sl * BLOCK_VOXELS + local_index(i, j, k)
            skip = False
        if (flags[v] & OCC) != 0:
            d = max(bt, 0.0) * length
            if d >= near_m:
                return v, i, j, k, d
        if nx + ny + nz == 0:
            break
        moved = False
        if Tx <= Ty and Tx <= Tz:
            bt = Tx
            i += sx
            mx += 1
            nx -= 1
            Tx = tmx + mx * tdx if nx > 0 else np.inf
            if (i & LOCAL_MASK) == (0 if sx > 0 else LOCAL_MASK):
                moved = True
            else:
                v += sx * 64
        elif Ty <= Tz:
            bt = Ty
            j += sy
            my += 1
            ny -= 1
            Ty = tmy + my * tdy if ny > 0 else np.inf
            if (j & LOCAL_MASK) == (0 if sy > 0 else LOCAL_MASK):
                moved = True
            else:
                v += sy * 8
        else:
            bt = Tz
            k += sz
            mz += 1
            nz -= 1
            Tz = tmz + mz * tdz if nz > 0 else np.inf
            if (k & LOCAL_MASK) == (0 if sz > 0 else LOCAL_MASK):
                moved = True
            else:
                v += sz
        if moved:
            v, skip = _block_base(hkeys, hvals, blk, i, j, k)
    return np.int64(-1), i, j, k, np.inf


@njit(cache=True)
def raycast(hkeys, hvals, blk, flags, origins, dirs, max_dist, vs, inv_vs):
    """First occupied voxel along each ray (origins (R,3) or (1,3), dirs (R,3) any length).

    Returns ijk (R, 3) int64, distance (R,) float64 = distance along the ray to where it enters the hit
    voxel (0 if it starts inside), hit (R,) bool. Rays without a hit within max_dist get -1 / inf.
    """
    R = dirs.shape[0]
    ijk = np.full((R, 3), -1, np.int64)
    dist = np.full(R, np.inf)
    hit = np.zeros(R, np.bool_)
    ox, oy, oz, i0, j0, k0, v0, skip0 = 0.0, 0.0, 0.0, np.int64(0), np.int64(0), np.int64(0), np.int64(-1), True
    for r in range(R):
        q = r if origins.shape[0] > 1 else 0
        dx = dirs[r, 0]
        dy = dirs[r, 1]
        dz = dirs[r, 2]
        if r == 0 or origins.shape[0] > 1:
            ox = origins[q, 0]
            oy = origins[q, 1]
            oz = origins[q, 2]
            i0 = vidx(ox, inv_vs)
            j0 = vidx(oy, inv_vs)
            k0 = vidx(oz, inv_vs)
            v0, skip0 = _block_base(hkeys, hvals, blk, i0, j0, k0)
        nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not nrm > 0.0:
            continue
        inv = 1.0 / nrm
        v, i, j, k, d = _first_occupied(hkeys, hvals, blk, flags, ox, oy, oz, i0, j0, k0, v0, skip0,
                                        dx * inv, dy * inv, dz * inv, max_dist, vs, inv_vs, 0.0)
        if v >= 0:
            ijk[r, 0] = i
            ijk[r, 1] = j
            ijk[r, 2] = k
            dist[r] = d
            hit[r] = True
    return ijk, dist, hit


@njit(cache=True, inline="always")
def _sensed_along(hkeys, hvals, min_mm, ox, oy, oz, dx, dy, dz, d, near_n, d_sensed_mm, vs, inv_vs):
    """Was a voxel within ``near_n`` voxel steps of the hit (entered at ``d``) along the unit ray sensed?"""
    for k in range(1, near_n + 1):
        for sgn in (-1.0, 1.0):
            t = d + 0.5 * vs + sgn * k * vs
            if t <= 0.0:
                continue
            b = _base_of(hkeys, hvals, vidx(ox + t * dx, inv_vs), vidx(oy + t * dy, inv_vs), vidx(oz + t * dz, inv_vs))
            if b >= 0 and min_mm[b] <= d_sensed_mm:
                return True
    return False


@njit(cache=True)
def mark_inspected(hkeys, hvals, blk, flags, min_mm, cam, nviews, origins, dirs, cam_idx, max_dist, d_sensed,
                   count_only, vs, inv_vs, seen, out_ijk, out_dist, out_v, near_n, near_m):
    """Gain (paper Eq. 5-6) of inspection rays, and optionally record the sensing in the map.

    Each ray (unit-normalised here) walks to its first occupied voxel within ``max_dist`` (unknown and
    free voxels are passed through). The hit distance d (m, where the ray enters the voxel) is rounded to
    mm. A voxel gives gain 1 - once per call - if it is not floor, d <= d_sensed and its stored minimum
    sensing distance is > d_sensed (it was not sensed before). Unless ``count_only``, every hit voxel
    gets min distance / camera (ties: lower camera index), the inspected flag if d <= d_sensed, and one
    more view per call. ``seen`` (>= R,) int64 is scratch: the voxels the call flagged ``SEEN`` (all cleared
    on return). ``out_ijk`` (R, 3) int64 / ``out_dist`` (R,) float64, when
    of length R (else length 0), receive what :func:`raycast` returns for the same rays (the walk is shared:
    the replay needs both), and ``out_v`` (R,) int64 the hit's flat voxel index (the replay's coverage table
    keys its rows by it; voxel slots never move). Occupied voxels entered nearer than ``near_m`` m are passed
    through, as if free (see ``mapping.voxel_map.mark_inspected``). Returns the gain (int).
    """
    record = out_dist.shape[0] == dirs.shape[0]
    d_sensed_mm = np.int64(d_sensed * 1000.0 + 0.5)
    length = max_dist
    if count_only and d_sensed + 0.001 < max_dist:
        # a voxel entered at d <= d_sensed (mm-rounded) is visited by a walk to d_sensed + 1 mm: stop there
        length = d_sensed + 0.001
    R = dirs.shape[0]
    gain = 0
    nseen = 0
    ox, oy, oz, i0, j0, k0, v0, skip0 = 0.0, 0.0, 0.0, np.int64(0), np.int64(0), np.int64(0), np.int64(-1), True
    for r in range(R):
        q = r if origins.shape[0] > 1 else 0
        c = cam_idx[r if cam_idx.shape[0] > 1 else 0]
        dx = dirs[r, 0]
        dy = dirs[r, 1]
        dz = dirs[r, 2]
        # rays of one camera share its centre: look the origin's block up again only when it changes
        if r == 0 or (origins.shape[0] > 1 and (origins[q, 0] != ox or origins[q, 1] != oy or origins[q, 2] != oz)):
            ox = origins[q, 0]
            oy = origins[q, 1]
            oz = origins[q, 2]
            i0 = vidx(ox, inv_vs)
            j0 = vidx(oy, inv_vs)
            k0 = vidx(oz, inv_vs)
            v0, skip0 = _block_base(hkeys, hvals, blk, i0, j0, k0)
        nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not nrm > 0.0:
            continue
        inv = 1.0 / nrm
        v, vi, vj, vk, d = _first_occupied(hkeys, hvals, blk, flags, ox, oy, oz, i0, j0, k0, v0,
                                           skip0, dx * inv, dy * inv, dz * inv, length, vs, inv_vs, near_m)
        if v < 0:
            continue
        if record:
            out_ijk[r, 0] = vi
            out_ijk[r, 1] = vj
            out_ijk[r, 2] = vk
            out_dist[r] = d
            out_v[r] = v
        f = flags[v]
        d_mm = np.int64(d * 1000.0 + 0.5)
        not_floor = ((f & CLASS_MASK) >> CLASS_SHIFT) != CLS_FLOOR
        if count_only:
            if d_mm <= d_sensed_mm and not_floor and min_mm[v] > d_sensed_mm and (f & SEEN) == 0:
                if near_n > 0 and _sensed_along(hkeys, hvals, min_mm, ox, oy, oz, dx * inv, dy * inv, dz * inv, d,
                                                near_n, d_sensed_mm, vs, inv_vs):
                    continue
                flags[v] = f | SEEN
                seen[nseen] = v
                nseen += 1
                gain += 1
        else:
            if d_mm <= d_sensed_mm and not_floor and min_mm[v] > d_sensed_mm:
                gain += 1
            if (f & SEEN) == 0:  # one view per call
                f |= SEEN
                seen[nseen] = v
                nseen += 1
                if nviews[v] < 255:
                    nviews[v] += 1
            dm = min(d_mm, MIN_MM_NEVER - 1)
            if dm < min_mm[v] or (dm == min_mm[v] and c < cam[v]):
                min_mm[v] = dm
                cam[v] = c
            if d_mm <= d_sensed_mm:
                f |= INSPECTED
            flags[v] = f
    for u in range(nseen):
        flags[seen[u]] &= ~SEEN
    return gain


@njit(cache=True, inline="always")
def _seg_d2(px, py, pz, ax, ay, az, ux, uy, uz, uu):
    """Squared distance from p to the segment a + t u, t in [0, 1] (uu = |u|^2)."""
    wx = px - ax
    wy = py - ay
    wz = pz - az
    t = 0.0
    if uu > 0.0:
        t = (wx * ux + wy * uy + wz * uz) / uu
        t = min(max(t, 0.0), 1.0)
    qx = wx - t * ux
    qy = wy - t * uy
    qz = wz - t * uz
    return qx * qx + qy * qy + qz * qz


@njit(cache=True)
def _seg_free(hkeys, hvals, blk, flags, a, b, radius, unknown_mode, vs, inv_vs, bseen, stale_before, bhit, now,
              margin_per_m, margin_max):
    """One segment a -> b ((3,) each) of :func:`segments_free`; True = free."""
    r2 = radius * radius
    rmax = radius + max(0.0, margin_max)
    half_diag = 0.5 * BLOCK_SIDE * vs * math.sqrt(3.0)
    ax = a[0]
    ay = a[1]
    az = a[2]
    ux = b[0] - ax
    uy = b[1] - ay
    uz = b[2] - az
    uu = ux * ux + uy * uy + uz * uz
    free = True
    if unknown_mode == UNKNOWN_CENTRELINE:
        path, _tt = dda_voxels(a, b, vs, inv_vs)
        for q in range(path.shape[0]):
            f = voxel_flags(hkeys, hvals, flags, path[q, 0], path[q, 1], path[q, 2])
            if (f & (FREE | OCC)) == 0 or (f & OCC) != 0:
                free = False
                break
            qs = get_slot(hkeys, hvals, path[q, 0] >> BLOCK_SHIFT, path[q, 1] >> BLOCK_SHIFT,
                          path[q, 2] >> BLOCK_SHIFT)
            if bseen[qs] < stale_before:
                free = False
                break
    if free:
        i0 = vidx(min(ax, ax + ux) - rmax, inv_vs)
        i1 = vidx(max(ax, ax + ux) + rmax, inv_vs)
        j0 = vidx(min(ay, ay + uy) - rmax, inv_vs)
        j1 = vidx(max(ay, ay + uy) + rmax, inv_vs)
        k0 = vidx(min(az, az + uz) - rmax, inv_vs)
        k1 = vidx(max(az, az + uz) + rmax, inv_vs)
        bsz = BLOCK_SIDE * vs
        for bx in range(i0 >> BLOCK_SHIFT, (i1 >> BLOCK_SHIFT) + 1):
            if not free:
                break
            for by in range(j0 >> BLOCK_SHIFT, (j1 >> BLOCK_SHIFT) + 1):
                if not free:
                    break
                for bz in range(k0 >> BLOCK_SHIFT, (k1 >> BLOCK_SHIFT) + 1):
                    cxb = (bx + 0.5) * bsz
                    cyb = (by + 0.5) * bsz
                    czb = (bz + 0.5) * bsz
                    db = math.sqrt(_seg_d2(cxb, cyb, czb, ax, ay, az, ux, uy, uz, uu))
                    if db > rmax + half_diag:
                        continue
                    slot = get_slot(hkeys, hvals, bx, by, bz)
                    stale = slot >= 0 and unknown_mode == UNKNOWN_OCCUPIED and bseen[slot] < stale_before
                    ro2 = r2  # occupied voxels of this block block within sqrt(ro2)
                    if slot >= 0 and blk[slot, 3] > 0 and margin_per_m > 0.0:
                        ro = radius + min(margin_max, margin_per_m * max(0.0, now - bhit[slot]))
                        ro2 = ro * ro
                    if db > math.sqrt(max(ro2, r2)) + half_diag:
                        continue
                    if slot < 0:
                        if unknown_mode != UNKNOWN_OCCUPIED:
                            continue
                    elif blk[slot, 3] == 0 and (unknown_mode != UNKNOWN_OCCUPIED
                                                or (blk[slot, 4] == BLOCK_VOXELS and not stale)):
                        continue
                    for i in range(max(i0, bx << BLOCK_SHIFT), min(i1, (bx << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                        for j in range(max(j0, by << BLOCK_SHIFT),
                                       min(j1, (by << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                            for k in range(max(k0, bz << BLOCK_SHIFT),
                                           min(k1, (bz << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                                vd2 = _seg_d2((i + 0.5) * vs, (j + 0.5) * vs, (k + 0.5) * vs, ax, ay, az,
                                              ux, uy, uz, uu)
                                if vd2 > r2 and vd2 > ro2:
                                    continue
                                if slot < 0:
                                    if vd2 > r2:
                                        continue
                                    free = False
                                    break
                                f = flags[slot * BLOCK_VOXELS + local_index(i, j, k)]
                                if (f & OCC) != 0:
                                    if vd2 <= ro2:
                                        free = False
                                        break
                                    continue
                                if vd2 <= r2 and (stale or (unknown_mode == UNKNOWN_OCCUPIED and (f & FREE) == 0)):
                                    free = False
                                    break
                            if not free:
                                break
                        if not free:
                            break
                    if not free:
                        break
    return free


@njit(cache=True)
def segments_free(hkeys, hvals, blk, flags, A, B, radius, unknown_mode, vs, inv_vs, bseen, stale_before, bhit, now,
                  margin_per_m, margin_max):
    """Collision check of segments A[s] -> B[s] (K, 3) against voxels whose centre lies within ``radius``.

    A segment is blocked by an occupied voxel whose centre is within ``radius`` of it, and depending on
    ``unknown_mode`` by unknown voxels: UNKNOWN_FREE never, UNKNOWN_CENTRELINE when a voxel the segment
    itself crosses is unknown, UNKNOWN_OCCUPIED when any voxel within ``radius`` is unknown.
    With UNKNOWN_CENTRELINE / UNKNOWN_OCCUPIED, the free voxels of a block last passed by a ray before
    ``stale_before`` (``bseen``, the map's odometer) count as unknown: drifting odometry has moved the
    vehicle's frame since (occupied voxels still block). Occupied voxels of a block last hit by a ray
    ``a`` odometer metres ago (``bhit``) block within ``radius + min(margin_max, margin_per_m * a)``: the
    surface has moved by the drift since in the vehicle's frame. Returns (K,) bool (True = free).
    """
    K = A.shape[0]
    out = np.ones(K, np.bool_)
    for s in range(K):
        out[s] = _seg_free(hkeys, hvals, blk, flags, A[s], B[s], radius, unknown_mode, vs, inv_vs, bseen,
                           stale_before, bhit, now, margin_per_m, margin_max)
    return out


@njit(cache=True)
def planner_segment_free(hkeys, hvals, blk, flags, a, b, robot, has_robot, radius, clearing_radius, margin_per_m,
                         margin_max, clearance, stale_before, vs, inv_vs, bseen, bhit, now):
    """The tree planners' edge check (``SegmentChecker``) in one call; True = free.

    1. No occupied voxel centre within ``radius`` of a -> b (unknown passes).
    2. Beyond the clearing sphere (``clearing_radius`` around ``robot``, where unknown counts as free: the
       depth camera cannot see the vehicle's surroundings): with ``margin_per_m`` and ``margin_max`` > 0,
       occupied voxels of blocks last hit ``x`` odometer metres ago block within radius + min(margin_max,
       margin_per_m x) (drift since the surface was seen).
    3. Beyond it too: no unknown voxel (nor free voxel of a block no ray passed since ``stale_before``)
       within ``clearance``; when ``clearance`` is smaller than the voxel half-diagonal the centreline
       must also run through observed free voxels.
    """
    if not _seg_free(hkeys, hvals, blk, flags, a, b, radius, UNKNOWN_FREE, vs, inv_vs, bseen, stale_before,
                     bhit, now, 0.0, 0.0):
        return False
    start = a
    if has_robot:
        dx = b[0] - a[0]
        dy = b[1] - a[1]
        dz = b[2] - a[2]
        L2 = dx * dx + dy * dy + dz * dz
        if L2 > 1e-18:
            # leave the clearing sphere: the largest t in [0, 1] with |a + t d - robot| <= R
            fx = a[0] - robot[0]
            fy = a[1] - robot[1]
            fz = a[2] - robot[2]
            Bq = 2.0 * (fx * dx + fy * dy + fz * dz)
            Cq = fx * fx + fy * fy + fz * fz - clearing_radius * clearing_radius
            disc = Bq * Bq - 4.0 * L2 * Cq
            if Cq <= 0.0 and disc >= 0.0:
                t_exit = (-Bq + math.sqrt(disc)) / (2.0 * L2)
                if t_exit >= 1.0:
                    return True
                t = max(0.0, t_exit)
                start = np.empty(3)
                start[0] = a[0] + t * dx
                start[1] = a[1] + t * dy
                start[2] = a[2] + t * dz
    if margin_per_m > 0.0 and margin_max > 0.0:
        if not _seg_free(hkeys, hvals, blk, flags, start, b, radius, UNKNOWN_FREE, vs, inv_vs, bseen,
                         stale_before, bhit, now, margin_per_m, margin_max):
            return False
    if clearance >= 0.5 * math.sqrt(3.0) * vs:
        # every voxel the segment crosses has its centre within the clearance: this one check also requires
        # the centreline to run through observed free voxels
        return _seg_free(hkeys, hvals, blk, flags, start, b, clearance, UNKNOWN_OCCUPIED, vs, inv_vs, bseen,
                         stale_before, bhit, now, 0.0, 0.0)
    if not _seg_free(hkeys, hvals, blk, flags, start, b, 0.0, UNKNOWN_CENTRELINE, vs, inv_vs, bseen,
                     stale_before, bhit, now, 0.0, 0.0):
        return False
    return clearance <= 0.0 or _seg_free(hkeys, hvals, blk, flags, start, b, clearance, UNKNOWN_OCCUPIED, vs,
                                         inv_vs, bseen, stale_before, bhit, now, 0.0, 0.0)


@njit(cache=True)
def nearest_occupied(hkeys, hvals, blk, flags, px, py, pz, radius, vs, inv_vs):
    """(distance m, centre x, y, z) of the occupied voxel whose centre is nearest to p within ``radius``;
    distance inf if there is none."""
    best = np.inf
    bx_ = 0.0
    by_ = 0.0
    bz_ = 0.0
    i0 = vidx(px - radius, inv_vs)
    i1 = vidx(px + radius, inv_vs)
    j0 = vidx(py - radius, inv_vs)
    j1 = vidx(py + radius, inv_vs)
    k0 = vidx(pz - radius, inv_vs)
    k1 = vidx(pz + radius, inv_vs)
    r2 = radius * radius
    for bx in range(i0 >> BLOCK_SHIFT, (i1 >> BLOCK_SHIFT) + 1):
        for by in range(j0 >> BLOCK_SHIFT, (j1 >> BLOCK_SHIFT) + 1):
            for bz in range(k0 >> BLOCK_SHIFT, (k1 >> BLOCK_SHIFT) + 1):
                slot = get_slot(hkeys, hvals, bx, by, bz)
                if slot < 0 or blk[slot, 3] == 0:
                    continue
                for i in range(max(i0, bx << BLOCK_SHIFT), min(i1, (bx << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                    for j in range(max(j0, by << BLOCK_SHIFT), min(j1, (by << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                        for k in range(max(k0, bz << BLOCK_SHIFT), min(k1, (bz << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                            if (flags[slot * BLOCK_VOXELS + local_index(i, j, k)] & OCC) == 0:
                                continue
                            cx = (i + 0.5) * vs
                            cy = (j + 0.5) * vs
                            cz = (k + 0.5) * vs
                            d2 = (cx - px) ** 2 + (cy - py) ** 2 + (cz - pz) ** 2
                            if d2 <= r2 and d2 < best:
                                best = d2
                                bx_ = cx
                                by_ = cy
                                bz_ = cz
    return math.sqrt(best), bx_, by_, bz_


@njit(cache=True)
def surface_planes(hkeys, hvals, blk, flags, hits, pts, half, min_hits, max_flat, vs, inv_vs, c_out, n_out):
    """Local plane of the map at each point (P, 3): the occupied voxels with ``hits >= min_hits`` in the
    (2 half + 1)^3 voxels around the point's voxel; their centroid into ``c_out`` and the unit eigenvector of
    the smallest eigenvalue of their scatter (the plane normal, sign towards the point) into ``n_out``.
    Returns found (P,) bool: at least 6 voxels and a flat scatter (middle eigenvalue >= 0.05 voxel^2, smallest /
    middle <= ``max_flat``)."""
    P = pts.shape[0]
    found = np.zeros(P, np.bool_)
    S = np.empty((3, 3), np.float64)
    for u in range(P):
        px = pts[u, 0]
        py = pts[u, 1]
        pz = pts[u, 2]
        ic = vidx(px, inv_vs)
        jc = vidx(py, inv_vs)
        kc = vidx(pz, inv_vs)
        i0 = ic - half
        i1 = ic + half
        j0 = jc - half
        j1 = jc + half
        k0 = kc - half
        k1 = kc + half
        n = 0
        # sums relative to the point's voxel centre (small numbers: no cancellation)
        ox = (ic + 0.5) * vs
        oy = (jc + 0.5) * vs
        oz = (kc + 0.5) * vs
        sx = 0.0
        sy = 0.0
        sz = 0.0
        sxx = 0.0
        sxy = 0.0
        sxz = 0.0
        syy = 0.0
        syz = 0.0
        szz = 0.0
        for bx in range(i0 >> BLOCK_SHIFT, (i1 >> BLOCK_SHIFT) + 1):
            for by in range(j0 >> BLOCK_SHIFT, (j1 >> BLOCK_SHIFT) + 1):
                for bz in range(k0 >> BLOCK_SHIFT, (k1 >> BLOCK_SHIFT) + 1):
                    slot = get_slot(hkeys, hvals, bx, by, bz)
                    if slot < 0 or blk[slot, 3] == 0:
                        continue
                    for i in range(max(i0, bx << BLOCK_SHIFT), min(i1, (bx << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                        for j in range(max(j0, by << BLOCK_SHIFT), min(j1, (by << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                            for k in range(max(k0, bz << BLOCK_SHIFT),
                                           min(k1, (bz << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                                v = slot * BLOCK_VOXELS + local_index(i, j, k)
                                if (flags[v] & OCC) == 0 or hits[v] < min_hits:
                                    continue
                                x = (i - ic) * vs
                                y = (j - jc) * vs
                                z = (k - kc) * vs
                                n += 1
                                sx += x
                                sy += y
                                sz += z
                                sxx += x * x
                                sxy += x * y
                                sxz += x * z
                                syy += y * y
                                syz += y * z
                                szz += z * z
        if n < 6:
            continue
        mx = sx / n
        my = sy / n
        mz = sz / n
        S[0, 0] = sxx / n - mx * mx
        S[0, 1] = sxy / n - mx * my
        S[0, 2] = sxz / n - mx * mz
        S[1, 1] = syy / n - my * my
        S[1, 2] = syz / n - my * mz
        S[2, 2] = szz / n - mz * mz
        S[1, 0] = S[0, 1]
        S[2, 0] = S[0, 2]
        S[2, 1] = S[1, 2]
        w, V = np.linalg.eigh(S)
        # a plane needs spread in two directions (a line of voxels has none in the second)
        if not (w[1] >= 0.05 * vs * vs and w[0] <= max_flat * w[1]):
            continue
        cx = ox + mx
        cy = oy + my
        cz = oz + mz
        nx = V[0, 0]
        ny = V[1, 0]
        nz = V[2, 0]
        if nx * (px - cx) + ny * (py - cy) + nz * (pz - cz) < 0.0:
            nx = -nx
            ny = -ny
            nz = -nz
        c_out[u, 0] = cx
        c_out[u, 1] = cy
        c_out[u, 2] = cz
        n_out[u, 0] = nx
        n_out[u, 1] = ny
        n_out[u, 2] = nz
        found[u] = True
    return found


@njit(cache=True)
def gather_surface(hkeys, hvals, blk, flags, lo, hi):
    """Occupied voxels with lo <= ijk <= hi (inclusive, (3,) int64): ijk (K,3), free-side normals (K,3),
    surface class (K,) uint8."""
    cap = 1024
    ijk = np.empty((cap, 3), np.int64)
    nrm = np.empty((cap, 3), np.float64)
    cls = np.empty(cap, np.uint8)
    m = 0
    nb = np.empty(27, np.int64)
    loc = np.empty(27, np.uint8)
    for bx in range(lo[0] >> BLOCK_SHIFT, (hi[0] >> BLOCK_SHIFT) + 1):
        for by in range(lo[1] >> BLOCK_SHIFT, (hi[1] >> BLOCK_SHIFT) + 1):
            for bz in range(lo[2] >> BLOCK_SHIFT, (hi[2] >> BLOCK_SHIFT) + 1):
                slot = get_slot(hkeys, hvals, bx, by, bz)
                if slot < 0 or blk[slot, 3] == 0:
                    continue
                neighbour_slots(hkeys, hvals, bx, by, bz, nb)
                for i in range(max(lo[0], bx << BLOCK_SHIFT), min(hi[0], (bx << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                    for j in range(max(lo[1], by << BLOCK_SHIFT), min(hi[1], (by << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                        for k in range(max(lo[2], bz << BLOCK_SHIFT),
                                       min(hi[2], (bz << BLOCK_SHIFT) + LOCAL_MASK) + 1):
                            f = flags[slot * BLOCK_VOXELS + local_index(i, j, k)]
                            if (f & OCC) == 0:
                                continue
                            if m == cap:
                                cap *= 2
                                a = np.empty((cap, 3), np.int64)
                                a[:m] = ijk[:m]
                                ijk = a
                                b = np.empty((cap, 3), np.float64)
                                b[:m] = nrm[:m]
                                nrm = b
                                c = np.empty(cap, np.uint8)
                                c[:m] = cls[:m]
                                cls = c
                            gx, gy, gz, _n = free_side_normal(flags, nb, bx, by, bz, i, j, k, loc)
                            ijk[m, 0] = i
                            ijk[m, 1] = j
                            ijk[m, 2] = k
                            nrm[m, 0] = gx
                            nrm[m, 1] = gy
                            nrm[m, 2] = gz
                            cls[m] = (f & CLASS_MASK) >> CLASS_SHIFT
                            m += 1
    return ijk[:m].copy(), nrm[:m].copy(), cls[:m].copy()


@njit(cache=True)
def yaw_rays(origins_base, dirs_base, px, py, pz, yaw, O, D):
    """Rays of a rig in the map for base_link at (px, py, pz) with ``yaw`` and level attitude: O = Rz o + p,
    D = Rz d, written into O and D ((R, 3) each; the planner's gain calls this thousands of times per
    second, and the numpy version costs more than the ray walk it feeds)."""
    c = math.cos(yaw)
    s = math.sin(yaw)
    for r in range(dirs_base.shape[0]):
        ox = origins_base[r, 0]
        oy = origins_base[r, 1]
        O[r, 0] = c * ox - s * oy + px
        O[r, 1] = s * ox + c * oy + py
        O[r, 2] = origins_base[r, 2] + pz
        dx = dirs_base[r, 0]
        dy = dirs_base[r, 1]
        D[r, 0] = c * dx - s * dy
        D[r, 1] = s * dx + c * dy
        D[r, 2] = dirs_base[r, 2]


@njit(cache=True)
def pose_rays(origins_base, dirs_base, R, t, O, D):
    """Rays of a rig in the map for base_link pose (R (3, 3), t (3,)): O = R o + t, D = R d, written into O
    and D ((R, 3) each) in one pass; numpy's two (R, 3) x (3, 3) products cost ~4x (a capture's 3536 rays:
    88 -> 20 us). Sums in the order r0 x + r1 y + r2 z (+ t), so a yaw-only R gives ``yaw_rays``' values."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _entries(R)
    for r in range(dirs_base.shape[0]):
        x = origins_base[r, 0]
        y = origins_base[r, 1]
        z = origins_base[r, 2]
        O[r, 0] = r00 * x + r01 * y + r02 * z + t[0]
        O[r, 1] = r10 * x + r11 * y + r12 * z + t[1]
        O[r, 2] = r20 * x + r21 * y + r22 * z + t[2]
        x = dirs_base[r, 0]
        y = dirs_base[r, 1]
        z = dirs_base[r, 2]
        D[r, 0] = r00 * x + r01 * y + r02 * z
        D[r, 1] = r10 * x + r11 * y + r12 * z
        D[r, 2] = r20 * x + r21 * y + r22 * z


@njit(cache=True)
def posed_marks(hkeys, hvals, blk, flags, min_mm, cam, nviews, origins_base, dirs_base, cam_idx, R, t, O, D, max_dist,
                d_sensed, vs, inv_vs, seen, out_ijk, out_dist, out_v, near_m):
    """``pose_rays`` then ``mark_inspected(..., hits)`` (recording) in one call, ``out_ijk`` / ``out_dist`` /
    ``out_v`` reset to -1 / inf / -1 first (the replay's per-trigger path: one dispatch, no allocation)."""
    pose_rays(origins_base, dirs_base, R, t, O, D)
    out_ijk[:] = -1
    out_dist[:] = np.inf
    out_v[:] = -1
    return mark_inspected(hkeys, hvals, blk, flags, min_mm, cam, nviews, O, D, cam_idx, max_dist, d_sensed, False, vs,
                          inv_vs, seen, out_ijk, out_dist, out_v, 0, near_m)


@njit(cache=True)
def yawed_gain(hkeys, hvals, blk, flags, min_mm, cam, nviews, origins_base, dirs_base, cam_idx, px, py, pz, yaw, O,
               D, max_dist, d_sensed, vs, inv_vs, seen, near_n, near_m):
    """``yaw_rays`` then ``mark_inspected(..., count_only=True)`` in one call (the planner's hot path: one
    dispatch from Python instead of two, the second with 21 arguments to unbox)."""
    yaw_rays(origins_base, dirs_base, px, py, pz, yaw, O, D)
    return mark_inspected(hkeys, hvals, blk, flags, min_mm, cam, nviews, O, D, cam_idx, max_dist, d_sensed, True,
                          vs, inv_vs, seen, np.empty((0, 3), np.int64), np.empty(0), np.empty(0, np.int64), near_n,
                          near_m)
