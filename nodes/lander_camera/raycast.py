"""Ray casting of prioritised heightfield layers (numba, tiles of pixels on a work queue).

Along a ray, the layers' sample rectangles cut the ray parameter into segments, each seen
through the highest-priority layer covering it; the layer is traversed with the max
pyramid of the ray's level of detail (quadtree empty-space skipping, one level up after
each step) down to the level of detail of the pixel footprint, where the ray meets the
bilinear patch exactly (a quadratic in t). A cell whose maximum the ray dips below is not
simply entered at a finer level: the ray first advances to where it comes down to that
maximum (nothing in the cell can be hit before), which halves the steps of the descent. A
ray that starts a segment or a patch below the surface hits there: that closes the seams
between layers and between levels of detail (a vertical wall instead of a crack).

The image is traced in square tiles of pixels that the threads take from an atomic
counter (a dynamic schedule: on a shared machine a thread that loses its core for a while
does not hold up the frame, and the neighbouring rays of a tile read the same cells, which
keeps them in the cache); each block of pixels of a tile (``Renderer.block``) first gets a
common free distance.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

from nodes.lib.rays import INF, slab

_POW2 = 2.0 ** np.arange(64)  # cell sizes of the levels (no division per step)
_IPOW2 = 2.0 ** -np.arange(64.0)


@njit(cache=True, inline="always")
def _at(flat, off, nc, r, c):
    return flat[off + r * nc + c]


@njit(cache=True, inline="always")
def bilinear_level(flat, off, nr, nc, u, v):
    """Bilinear sample of one pyramid level at level coordinates (u = col, v = row)."""
    if u < 0.0:
        u = 0.0
    if v < 0.0:
        v = 0.0
    if u > nc - 1:
        u = nc - 1.0
    if v > nr - 1:
        v = nr - 1.0
    j = min(int(u), nc - 2) if nc > 1 else 0
    i = min(int(v), nr - 2) if nr > 1 else 0
    a = u - j
    b = v - i
    j1 = min(j + 1, nc - 1)
    i1 = min(i + 1, nr - 1)
    h00 = flat[off + i * nc + j]
    h01 = flat[off + i * nc + j1]
    h10 = flat[off + i1 * nc + j]
    h11 = flat[off + i1 * nc + j1]
    return (h00 * (1 - a) + h01 * a) * (1 - b) + (h10 * (1 - a) + h11 * a) * b


@njit(cache=True, fastmath=True, inline="always")
def _traverse(hflat, mflat, hoff, hshape, moff, nlev, lp, li, ox, oy, oz, dx, dy, dz, t0, t1, pix):
    """First hit of the ray with layer ``li`` in [t0, t1].

    Returns (t, level, u, v, steps): t < 0 = none; u, v the hit in level-0 sample units.
    """
    res = lp[li, 2]
    inv = 1.0 / res
    u0 = (ox - lp[li, 0]) * inv
    v0 = (lp[li, 1] - oy) * inv
    du = dx * inv
    dv = -dy * inv
    idu = 1.0 / du if du != 0.0 else INF
    idv = 1.0 / dv if dv != 0.0 else INF
    K = nlev[li] - 1
    level = K
    t = t0
    # start where the ray comes down to the layer's highest point
    zmax = lp[li, 8]
    if oz + t * dz > zmax:
        if dz >= 0.0:
            return -1.0, 0, 0.0, 0.0, 0
        t = (oz - zmax) / (-dz)
    eps = 1e-7
    it = 0
    # level of detail: lod(t) = round(log2(t pix / res)); t_lod is where it next grows
    k = pix * inv
    lod = 0
    t_lod = INF
    if k > 0.0:
        t_lod = math.sqrt(2.0) / k
        while t >= t_lod and lod < K:
            lod += 1
            t_lod *= 2.0
        if lod >= K:
            t_lod = INF
    # start three levels above the level of detail (cells of ~8 pixel footprints): after
    # the block's free distance the terrain is about that near, and a pass climbs a level
    # per step anyway (measured: fewer steps than sizing the start by the ray's run
    # through the layer's height range, above all low over the terrain)
    level = min(lod + 3, K)
    while t < t1 and it < 100000:
        it += 1
        while t >= t_lod:
            lod += 1
            t_lod *= 2.0
            if lod >= K:
                t_lod = INF
        if level < lod:
            level = lod
        s = _POW2[level]
        i_s = _IPOW2[level]
        mr = hshape[li, level, 0] - 1
        mc = hshape[li, level, 1] - 1
        u = u0 + t * du
        v = v0 + t * dv
        ci = int(v * i_s) if v > 0.0 else 0
        cj = int(u * i_s) if u > 0.0 else 0
        if ci > mr - 1:
            ci = mr - 1
        if cj > mc - 1:
            cj = mc - 1
        if ci < 0:
            ci = 0
        if cj < 0:
            cj = 0
        # exit of the cell
        if du > 0.0:
            tx = ((cj + 1) * s - u0) * idu
        elif du < 0.0:
            tx = (cj * s - u0) * idu
        else:
            tx = INF
        if dv > 0.0:
            ty = ((ci + 1) * s - v0) * idv
        elif dv < 0.0:
            ty = (ci * s - v0) * idv
        else:
            ty = INF
        te = min(tx, ty, t1)
        if te < t:
            te = t
        za = oz + t * dz
        zb = oz + te * dz
        M = mflat[moff[li, lod, level] + ci * mc + cj]
        if min(za, zb) > M:
            t = te + eps
            if level < K:
                level += 1
            continue
        if level > lod:
            # the ray is above the cell's maximum until it comes down to it: nothing in
            # the cell's children can be hit before (a tighter safe distance)
            if za > M:
                t = (oz - M) / (-dz)
            level = max(lod, level - 3)
            continue
        # exact bilinear patch of this level between t and te
        nc = mc + 1
        off = hoff[li, level] + ci * nc + cj
        h00 = hflat[off]
        h01 = hflat[off + 1]
        h10 = hflat[off + nc]
        h11 = hflat[off + nc + 1]
        A0 = u * i_s - cj
        B0 = v * i_s - ci
        A1 = du * i_s
        B1 = dv * i_s
        p = h01 - h00
        q = h10 - h00
        r = h00 - h01 - h10 + h11
        c0 = za - (h00 + p * A0 + q * B0 + r * A0 * B0)
        if c0 <= 0.0:
            return t, level, u, v, it
        c1 = dz - (p * A1 + q * B1 + r * (A0 * B1 + A1 * B0))
        c2 = -r * A1 * B1
        # this level of detail holds until t_lod: the patch is tested up to there (the
        # level seen at each t is lod(t), whatever steps led there)
        if te > t_lod:
            te = t_lod
        L = te - t
        root = -1.0
        if abs(c2) * L < 1e-9 * (abs(c1) + 1e-30):
            if c1 < 0.0:
                root = -c0 / c1
        else:
            disc = c1 * c1 - 4.0 * c2 * c0
            if disc >= 0.0:
                sq = math.sqrt(disc)
                # numerically stable pair of roots
                qq = -0.5 * (c1 + (sq if c1 >= 0.0 else -sq))
                r1 = qq / c2
                r2 = c0 / qq if qq != 0.0 else INF
                lo_r = min(r1, r2)
                hi_r = max(r1, r2)
                if lo_r >= 0.0:
                    root = lo_r
                elif hi_r >= 0.0:
                    root = hi_r
        if root >= 0.0 and root <= L:
            th = t + root
            return th, level, u0 + th * du, v0 + th * dv, it
        t = te + eps
        if level < K:
            level += 1
    return -1.0, 0, 0.0, 0.0, it


@njit(cache=True, inline="always")
def _slab_inv(o, d, inv_d, lo, hi):
    """``slab`` with 1 / d given (any value when d = 0)."""
    if d != 0.0:
        a = (lo - o) * inv_d
        b = (hi - o) * inv_d
        return min(a, b), max(a, b)
    if lo <= o <= hi:
        return -INF, INF
    return INF, -INF


@njit(cache=True, fastmath=True, inline="always")
def cast_ray(
    hflat, mflat, hoff, hshape, moff, nlev, lp, ox, oy, oz, dx, dy, dz, pix, a, b, t_start
):
    """First hit of a ray with the prioritised layers: (t, layer, level, u, v, steps), t < 0 = miss.

    a, b: scratch arrays of n_layers floats (the ray's entry and exit of each layer);
    t_start: a distance before which the ray is known to be free (``_block_bound``).
    """
    if t_start >= INF:
        return -1.0, -1, 0, 0.0, 0.0, 0
    n = lp.shape[0]
    idx = 1.0 / dx if dx != 0.0 else 0.0
    idy = 1.0 / dy if dy != 0.0 else 0.0
    for li in range(n):
        ax, bx = _slab_inv(ox, dx, idx, lp[li, 3], lp[li, 4])
        ay, by = _slab_inv(oy, dy, idy, lp[li, 5], lp[li, 6])
        a[li] = max(ax, ay, 0.0)
        b[li] = min(bx, by)
    t = t_start
    steps = 0
    while True:
        act = -1
        for li in range(n):  # index 0 is the highest priority
            if a[li] <= t < b[li]:
                act = li
                break
        if act < 0:
            nxt = INF
            for li in range(n):
                if a[li] > t and a[li] < b[li] and a[li] < nxt:
                    nxt = a[li]
            if nxt >= INF:
                return -1.0, -1, 0, 0.0, 0.0, steps
            t = nxt
            continue
        end = b[act]
        for li in range(act):
            if a[li] > t and a[li] < b[li] and a[li] < end:
                end = a[li]
        th, lev, u, v, it = _traverse(
            hflat, mflat, hoff, hshape, moff, nlev, lp, act, ox, oy, oz, dx, dy, dz, t, end, pix
        )
        steps += it
        if th >= 0.0:
            return th, act, lev, u, v, steps
        t = end + 1e-7


@njit(cache=True, fastmath=True, inline="always")
def _block_bound(mflat, hshape, moff, nlev, lp, li, ox, oy, oz, dx, dy, dz, theta):
    """A distance before which no ray within angle ``theta`` of (dx, dy, dz) meets layer li.

    A ray at angle <= theta from the centre ray is, at distance t, within t theta of it;
    so no such ray meets the surface in a cell step [t, te] if the centre ray stays
    te theta above the max of the 3x3 cells around it, at a level whose cells are at least
    te theta wide (level-0 max pyramid). INF: none of the rays meets the layer.
    """
    res = lp[li, 2]
    inv = 1.0 / res
    u0 = (ox - lp[li, 0]) * inv
    v0 = (lp[li, 1] - oy) * inv
    du = dx * inv
    dv = -dy * inv
    K = nlev[li] - 1
    zmax = lp[li, 8]
    t = 0.0
    if oz > zmax:
        descent = theta - dz  # how fast the lowest ray of the block comes down
        if descent <= 0.0:
            return INF
        t = (oz - zmax) / descent
    top = float(1 << K)
    ta_u, tb_u = slab(u0, du, -top, hshape[li, 0, 1] - 1.0 + top)
    ta_v, tb_v = slab(v0, dv, -top, hshape[li, 0, 0] - 1.0 + top)
    t_end = min(tb_u, tb_v)
    t = max(t, ta_u, ta_v)
    if t >= t_end:
        return INF
    th = theta * inv  # block radius per unit t, in level-0 cells
    level = K
    it = 0
    while t < t_end and it < 10000:
        it += 1
        s = float(1 << level)
        mr = max(hshape[li, level, 0] - 1, 1)
        mc = max(hshape[li, level, 1] - 1, 1)
        u = u0 + t * du
        v = v0 + t * dv
        ci = int(math.floor(v / s))
        cj = int(math.floor(u / s))
        if du > 0.0:
            tx = ((cj + 1) * s - u0) / du
        elif du < 0.0:
            tx = (cj * s - u0) / du
        else:
            tx = INF
        if dv > 0.0:
            ty = ((ci + 1) * s - v0) / dv
        elif dv < 0.0:
            ty = (ci * s - v0) / dv
        else:
            ty = INF
        te = min(tx, ty, t_end)
        if te < t:
            te = t
        r = te * th
        if s < r:  # cells too small for the block at this distance
            if level >= K:
                return t
            level += 1
            continue
        if ci < -1 or cj < -1 or ci > mr or cj > mc:
            M = -INF  # the 3x3 cells are all outside the layer
        else:
            M = -INF
            off = moff[li, 0, level]
            for ii in range(max(ci - 1, 0), min(ci + 1, mr - 1) + 1):
                for jj in range(max(cj - 1, 0), min(cj + 1, mc - 1) + 1):
                    M = max(M, mflat[off + ii * mc + jj])
        if min(oz + t * dz, oz + te * dz) - te * theta > M:
            t = te + 1e-7
            if level < K:
                level += 1
            continue
        # the lowest ray of the block, oz + t' (dz - theta), is above M until it comes down
        # to it (within this cell: the test above failed): advance there
        descent = theta - dz
        if descent > 0.0 and oz + t * dz - t * theta > M:
            t = (oz - M) / descent
        if level > 0 and 0.5 * s >= r:
            level -= 1
            continue
        return t
    return t if t < t_end else INF


N_PHASE = 4096


def phase_table(n: int = N_PHASE) -> np.ndarray:
    """McEwen's (1996) L(g) of the lunar-Lambert law on n + 1 steps of cos g in [-1, 1]."""
    g = np.degrees(np.arccos(np.linspace(-1.0, 1.0, n + 1)))
    return 1.0 - 0.019 * g + 2.42e-4 * g**2 - 1.46e-6 * g**3


@njit(cache=True, inline="always")
def _lunar_lambert(cos_i, cos_e, cos_g, table):
    """Lunar-Lambert reflectance I/F per unit albedo; L(g) from ``phase_table``."""
    if cos_i <= 0.0:
        return 0.0
    if cos_e < 1e-3:
        cos_e = 1e-3
    n = table.shape[0] - 1
    q = (min(1.0, max(-1.0, cos_g)) + 1.0) * 0.5 * n
    k = min(int(q), n - 1)
    f = q - k
    Lg = table[k] * (1.0 - f) + table[k + 1] * f
    return 2.0 * Lg * cos_i / (cos_i + cos_e) + (1.0 - Lg) * cos_i


@intrinsic
def _fetch_add(typingctx, counter, idx):
    """Atomic ``counter[idx] += 1`` returning the old value (int64 array): a work queue."""
    if not (isinstance(counter, types.Array) and counter.dtype == types.int64):
        return None
    sig = types.int64(counter, types.intp)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        one = context.get_constant(types.int64, 1)
        return builder.atomic_rmw("add", ptr, one, "monotonic")

    return sig, codegen


@njit(cache=True, fastmath=True, inline="always")
def _block_free(dirs, Rt, ox, oy, oz, pix, mflat, hshape, moff, nlev, lp, y0, y1, x0, x1):
    """The common free distance of the rays of pixels [y0, y1) x [x0, x1) (``_block_bound``)."""
    sx = sy = sz = 0.0
    for y in range(y0, y1):
        for x in range(x0, x1):
            sx += dirs[y, x, 0]
            sy += dirs[y, x, 1]
            sz += dirs[y, x, 2]
    nn = math.sqrt(sx * sx + sy * sy + sz * sz)
    sx, sy, sz = sx / nn, sy / nn, sz / nn
    cmin = 1.0
    for y in range(y0, y1):
        for x in range(x0, x1):
            cmin = min(cmin, sx * dirs[y, x, 0] + sy * dirs[y, x, 1] + sz * dirs[y, x, 2])
    # + the float32 rays' error, + the reach of the level-of-detail filters
    theta = math.acos(min(1.0, max(-1.0, cmin))) + 1e-6 + 3.0 * pix
    cdx = Rt[0, 0] * sx + Rt[0, 1] * sy + Rt[0, 2] * sz
    cdy = Rt[1, 0] * sx + Rt[1, 1] * sy + Rt[1, 2] * sz
    cdz = Rt[2, 0] * sx + Rt[2, 1] * sy + Rt[2, 2] * sz
    tf = INF
    for li in range(lp.shape[0]):
        tf = min(
            tf, _block_bound(mflat, hshape, moff, nlev, lp, li, ox, oy, oz, cdx, cdy, cdz, theta)
        )
    return tf


@njit(cache=True, fastmath=True, inline="always")
def _shade(gflat, lflat, hshape, hoff, lp, li, lev, u, v, dx, dy, dz, sun, albedo, phase, ambient):
    """I/F of a hit at the level of detail of the hit (band-limited normal and shadow):
    the height gradient of the patch corners (central differences, ``scene.gflat``)
    interpolated bilinearly (a normal continuous across patches), the lit fraction
    bilinearly. ``ambient``: diffuse irradiance (fraction of the solar one) from the upper
    hemisphere, reflected as Lambert (I/F = A ambient (1 + n_z) / 2; see ``photometry``)."""
    s = float(1 << lev)
    nr = hshape[li, lev, 0]
    nc = hshape[li, lev, 1]
    off = hoff[li, lev]
    uL = min(max(u / s, 0.0), nc - 1.0)
    vL = min(max(v / s, 0.0), nr - 1.0)
    j = max(min(int(uL), nc - 2), 0)
    i = max(min(int(vL), nr - 2), 0)
    j1 = min(j + 1, nc - 1)
    i1 = min(i + 1, nr - 1)
    fa = uL - j
    fb = vL - i
    w00 = (1 - fa) * (1 - fb)
    w01 = fa * (1 - fb)
    w10 = (1 - fa) * fb
    w11 = fa * fb
    k00 = off + i * nc + j
    k01 = off + i * nc + j1
    k10 = off + i1 * nc + j
    k11 = off + i1 * nc + j1
    gx = gflat[2 * k00] * w00 + gflat[2 * k01] * w01 + gflat[2 * k10] * w10 + gflat[2 * k11] * w11
    gy = (
        gflat[2 * k00 + 1] * w00
        + gflat[2 * k01 + 1] * w01
        + gflat[2 * k10 + 1] * w10
        + gflat[2 * k11 + 1] * w11
    )
    step = s * lp[li, 2]
    hx = gx / step
    hy = -gy / step
    inv_n = 1.0 / math.sqrt(hx * hx + hy * hy + 1.0)
    nx, ny, nz = -hx * inv_n, -hy * inv_n, inv_n
    cos_i = nx * sun[0] + ny * sun[1] + nz * sun[2]
    cos_e = -(nx * dx + ny * dy + nz * dz)
    cos_g = -(sun[0] * dx + sun[1] * dy + sun[2] * dz)
    lit = lflat[k00] * w00 + lflat[k01] * w01 + lflat[k10] * w10 + lflat[k11] * w11
    return albedo * (lit * _lunar_lambert(cos_i, cos_e, cos_g, phase) + ambient * 0.5 * (1.0 + nz))


@njit(cache=True, parallel=True, fastmath=True)
def render_kernel(
    dirs,
    Rt,
    C,
    pix,
    hflat,
    lflat,
    mflat,
    gflat,
    hoff,
    hshape,
    moff,
    nlev,
    lp,
    sun,
    albedo,
    phase,
    ambient,
    tile,
    block,
    queue,
    out_rad,
    out_range,
    out_layer,
    out_steps,
):
    """Ray cast every pixel.

    dirs: (H, W, 3) float32 unit rays in the camera frame; Rt: camera -> scene rotation; C: (3,)
    camera centre; pix: footprint per metre of range (rad per pixel, 0 = always the finest
    level); hflat, lflat, mflat, gflat, hoff, hshape, moff, nlev, lp: the scene's pyramids
    (``scene.Scene``); sun: unit vector toward the sun; phase: ``phase_table()``; ambient: the
    diffuse irradiance of earthshine and light scattered by the terrain, a fraction of the solar
    irradiance (``_shade``). The image is cut into ``tile`` x ``tile`` pixel tiles (neighbouring
    rays share the cells they read: cache locality); ``queue`` is an int64 array of (at least) 2
    zeros whose length - 1 is the number of workers: each worker takes the next tile from an
    atomic counter (a dynamic schedule: a thread delayed by another process does not hold the
    frame up). In each tile, the rays of every ``block`` x ``block`` pixel block first get a
    common free distance (``_block_bound``; 0 = none). Writes I/F (out_rad), range in metres
    along the ray (out_range, NaN = sky), the layer index hit (out_layer, -1 = sky) and the
    traversal steps of the ray (out_steps, the cost).
    """
    H, W = out_rad.shape
    ox, oy, oz = C[0], C[1], C[2]
    n = lp.shape[0]
    T = max(tile, 1)
    B = block if block > 0 else T
    ntw = (W + T - 1) // T
    n_tiles = ((H + T - 1) // T) * ntw
    n_workers = queue.shape[0] - 1
    for _w in prange(n_workers):
        a = np.empty(n)
        b = np.empty(n)
        while True:
            k = _fetch_add(queue, 0)
            if k >= n_tiles:
                break
            ty = k // ntw
            y0 = ty * T
            x0 = (k - ty * ntw) * T
            y1 = min(y0 + T, H)
            x1 = min(x0 + T, W)
            for by in range(y0, y1, B):
                for bx in range(x0, x1, B):
                    ey = min(by + B, y1)
                    ex = min(bx + B, x1)
                    t_free = 0.0
                    if block > 0:
                        t_free = _block_free(
                            dirs, Rt, ox, oy, oz, pix, mflat, hshape, moff, nlev, lp, by, ey, bx, ex
                        )
                    for y in range(by, ey):
                        for x in range(bx, ex):
                            cx = dirs[y, x, 0]
                            cy = dirs[y, x, 1]
                            cz = dirs[y, x, 2]
                            dx = Rt[0, 0] * cx + Rt[0, 1] * cy + Rt[0, 2] * cz
                            dy = Rt[1, 0] * cx + Rt[1, 1] * cy + Rt[1, 2] * cz
                            dz = Rt[2, 0] * cx + Rt[2, 1] * cy + Rt[2, 2] * cz
                            nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
                            dx /= nrm
                            dy /= nrm
                            dz /= nrm
                            t, li, lev, u, v, st = cast_ray(
                                hflat,
                                mflat,
                                hoff,
                                hshape,
                                moff,
                                nlev,
                                lp,
                                ox,
                                oy,
                                oz,
                                dx,
                                dy,
                                dz,
                                pix,
                                a,
                                b,
                                t_free,
                            )
                            out_steps[y, x] = st
                            if t < 0.0:
                                out_rad[y, x] = 0.0
                                out_range[y, x] = np.nan
                                out_layer[y, x] = -1
                                continue
                            out_range[y, x] = t
                            out_layer[y, x] = li
                            out_rad[y, x] = _shade(
                                gflat,
                                lflat,
                                hshape,
                                hoff,
                                lp,
                                li,
                                lev,
                                u,
                                v,
                                dx,
                                dy,
                                dz,
                                sun,
                                albedo,
                                phase,
                                ambient,
                            )
