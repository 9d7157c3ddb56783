"""Compiled (numba) loops of ``sidp_data.esdf``: surface rasterisation, the flood fill, the
certified bounds (cubic and body-centred lattices), the surface-sign ray selection and
trilinear sampling.

Why compiled: these are per-sample / per-voxel loops with a few branches, which numpy can only
express as several full-size temporaries per step (measured: 0.07 s to rasterise and 0.07 s of
bound arithmetic on the 2.4 M-voxel benchmark room, a third of the build); scipy's
``ndimage.label`` holds the GIL, so it could not run beside Open3D's BVH build. The
mathematics is documented in ``sidp_data.esdf``; these functions follow it line by line.

``cache=True`` keeps the machine code next to this file, so only the first process on a
machine pays the compilation (about 15 s).
"""

from __future__ import annotations

import functools
import math
import os
import threading

import numba
import numpy as np
from numba import njit, prange

# numba's work queue: always present and safe across fork (a forked child, e.g. a
# multiprocessing worker or the benchmark's memory probe, may run the kernels again; GNU
# OpenMP aborts there), and it does not try the system TBB (which warns when it is older than
# numba wants, as Debian's is). It is not safe for concurrent launches, so every launch holds
# _LAUNCH (the kernels are short; threads calling esdf_from_mesh take turns only inside them).
# NUMBA_THREADING_LAYER in the environment, if set, wins.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"
_LAUNCH = threading.Lock()

@njit(cache=True, inline="always")
def _mark(px, py, pz, mask):
    X, Y, Z = mask.shape
    ix = np.rint(px)
    iy = np.rint(py)
    iz = np.rint(pz)
    # Range test in floats: far-away points must not wrap around an integer cast.
    if ix < 0.0 or iy < 0.0 or iz < 0.0 or ix > X - 1 or iy > Y - 1 or iz > Z - 1:
        return
    i, j, k = int(ix), int(iy), int(iz)
    mask[i, j, k] = True


@njit(cache=True, parallel=True, nogil=True)
def _rasterise_triangles(v_idx, faces, row_spacing, along_spacing, mask, n_chunks):
    """Mark ``mask`` (X, Y, Z) bool at the voxels holding a sample of the triangles
    (``_rasterise_faces``), the faces split into ``n_chunks`` parallel chunks; concurrent writes
    only ever store True. Returns the number of samples."""
    n_faces = faces.shape[0]
    counts = np.zeros(n_chunks, dtype=np.int64)
    for ch in prange(n_chunks):
        counts[ch] = _rasterise_faces(v_idx, faces, row_spacing, along_spacing, mask, ch * n_faces // n_chunks,
                                      (ch + 1) * n_faces // n_chunks)
    return counts.sum()


@njit(cache=True, nogil=True)
def _rasterise_faces(v_idx, faces, row_spacing, along_spacing, mask, f_lo, f_hi):
    """Mark ``mask`` (X, Y, Z) bool at the voxels holding a sample of the triangles
    ``f_lo .. f_hi - 1``; returns the number of samples.

    ``v_idx`` (V, 3) float64 vertices in voxel index coordinates, ``faces`` (F, 3) int64.
    The sample layout is ``sidp_data.esdf.surface_samples``'s: rows parallel to the longest
    edge, ``row_spacing`` apart, each sampled at most ``along_spacing`` apart, ends included;
    float64 throughout.
    """
    n = 0
    for fi in range(f_lo, f_hi):
        t0 = faces[fi, 0]
        t1 = faces[fi, 1]
        t2 = faces[fi, 2]
        l0 = 0.0
        l1 = 0.0
        l2 = 0.0
        for a in range(3):
            l0 += (v_idx[t1, a] - v_idx[t0, a]) ** 2
            l1 += (v_idx[t2, a] - v_idx[t1, a]) ** 2
            l2 += (v_idx[t0, a] - v_idx[t2, a]) ** 2
        # Rotate so that (A, B) is the longest edge (first maximum, as np.argmax) and C the apex.
        if l0 >= l1 and l0 >= l2:
            ia, ib, ic = t0, t1, t2
        elif l1 >= l2:
            ia, ib, ic = t1, t2, t0
        else:
            ia, ib, ic = t2, t0, t1
        ax, ay, az = v_idx[ia, 0], v_idx[ia, 1], v_idx[ia, 2]
        bax, bay, baz = v_idx[ib, 0] - ax, v_idx[ib, 1] - ay, v_idx[ib, 2] - az
        cax, cay, caz = v_idx[ic, 0] - ax, v_idx[ic, 1] - ay, v_idx[ic, 2] - az
        base = math.sqrt(bax * bax + bay * bay + baz * baz)
        cx = bay * caz - baz * cay
        cy = baz * cax - bax * caz
        cz = bax * cay - bay * cax
        area2 = math.sqrt(cx * cx + cy * cy + cz * cz)
        height = area2 / base if base > 0.0 else 0.0
        n_rows = max(int(math.ceil(height / row_spacing)), 1)
        for r in range(n_rows + 1):
            frac = r / n_rows
            p0x = ax + frac * cax
            p0y = ay + frac * cay
            p0z = az + frac * caz
            dx = bax * (1.0 - frac)
            dy = bay * (1.0 - frac)
            dz = baz * (1.0 - frac)
            n_pts = int(math.ceil((1.0 - frac) * base / along_spacing)) + 1
            denom = max(n_pts - 1, 1)
            for j in range(n_pts):
                s = j / denom
                _mark(p0x + s * dx, p0y + s * dy, p0z + s * dz, mask)
            n += n_pts
    return n


@njit(cache=True, inline="always")
def _estimate(lo, up, h, slack):
    """A value for a distance d known to lie in [lo, up] that is within h/2 of d if d >= h and
    within h of d if d < h (``sidp_data.esdf``'s accuracy contract), or NaN if no value is.

    Width <= h: the midpoint. Otherwise, if d may be below h (lo < h): with up < h any value
    within h of both ends (width <= 2 h: the midpoint); with up >= h the values in
    [up - h/2, min(lo + h, 3 h / 2)] (within h/2 of every d in [h, up] and within h of every d
    in [lo, h)), their midpoint if that interval is not empty. ``slack``: float32 rounding of
    the bounds (every inequality keeps that margin).
    """
    if up - lo <= h - slack:
        return 0.5 * (up + lo)
    if lo < h:
        if up < h - slack:  # d < h even if up is rounded low by up to ``slack``
            if up - lo <= 2.0 * h - slack:
                return 0.5 * (up + lo)
        else:
            a = up - 0.5 * h
            b = min(lo + h, 1.5 * h)
            if a <= b - slack:
                return 0.5 * (a + b)
    return np.nan


@njit(cache=True, parallel=True, nogil=True)
def _certify_blocks(out, surface, surface_value, q_rel, d2, s, h, slack, centre_mask, need_centre):
    """Write every voxel of ``out`` (X, Y, Z) float32, the first pass (``out`` may hold
    anything before): ``surface_value`` where ``surface`` is set, the distance where two
    bounds pin it (below), NaN (open) elsewhere.

    Lattice of spacing ``s`` voxels; node (a, b, c) sits at voxel (a s, b s, c s). ``q_rel``
    (nx, ny, nz, 3) float32: closest point minus node position, metres; ``d2`` (nx, ny, nz)
    float32 squared node distances (every node queried; blocks: (nx - 1, ny - 1, nz - 1)). For
    voxel x in a block (weights w_c):

    * U = min_c |x - q_c|;
    * L^2 = sum_c w_c d_c^2 - sum_c w_c |x - c|^2 (Jensen, see ``sidp_data.esdf``).

    Where the bounds allow (``_estimate``) a value is written. The voxels left open mark the
    centre nodes of the BCC level of the same spacing that they need in ``need_centre``
    ((nx + 1, ny + 1, nz + 1) bool, cubes -1 .. nx - 1): ``centre_mask`` (s^3,) int64 has, per
    offset in the block, bit 0 for the block's own centre and bit 1 + 2 a (+) / 2 + 2 a (-) for
    the neighbour along axis a (its corners are this lattice's nodes, all known). Returns the
    number of voxels written.
    """
    nbx = q_rel.shape[0] - 1
    written = np.zeros(nbx, dtype=np.int64)
    for bx in prange(nbx):
        written[bx] = _certify_slab(out, surface, surface_value, q_rel, d2, s, h, slack, bx, centre_mask,
                                    need_centre)
    return written.sum()


@njit(cache=True)
def _certify_slab(out, surface, surface_value, q_rel, d2, s, h, slack, bx, centre_mask, need_centre):
    """``certify_blocks`` for the blocks of one x index ``bx``; returns the voxels written.

    Corner c = 4 cx + 2 cy + cz. The sums over corners are hoisted out of the voxel loops: the
    x terms per i, the y terms per (i, j), so the innermost loop does 8 subtractions for U and
    one interpolation for L.
    """
    X, Y, Z = out.shape
    nby, nbz = q_rel.shape[1] - 1, q_rel.shape[2] - 1
    sh = s * h
    qc = np.empty((8, 3))
    dc = np.empty(8)
    ex2 = np.empty(8)
    exy2 = np.empty(8)
    et = np.empty(s)
    for i in range(s):
        t = i / s
        et[i] = sh * sh * t * (1.0 - t)
    n_w = 0
    for by in range(nby):
        for bz in range(nbz):
            x0, y0, z0 = bx * s, by * s, bz * s
            mask = 0
            for c in range(8):
                cx, cy, cz = c >> 2, (c >> 1) & 1, c & 1
                # Closest point relative to the block origin.
                qc[c, 0] = q_rel[bx + cx, by + cy, bz + cz, 0] + cx * sh
                qc[c, 1] = q_rel[bx + cx, by + cy, bz + cz, 1] + cy * sh
                qc[c, 2] = q_rel[bx + cx, by + cy, bz + cz, 2] + cz * sh
                dc[c] = d2[bx + cx, by + cy, bz + cz]
            for i in range(s):
                xi = x0 + i
                if xi >= X:
                    break
                tx = i / s
                ox = i * h
                for c in range(8):
                    e = ox - qc[c, 0]
                    ex2[c] = e * e
                # d2 interpolated along x: a[yz], yz = 2 cy + cz.
                a0 = dc[0] + tx * (dc[4] - dc[0])
                a1 = dc[1] + tx * (dc[5] - dc[1])
                a2 = dc[2] + tx * (dc[6] - dc[2])
                a3 = dc[3] + tx * (dc[7] - dc[3])
                for j in range(s):
                    yj = y0 + j
                    if yj >= Y:
                        break
                    ty = j / s
                    oy = j * h
                    for c in range(8):
                        e = oy - qc[c, 1]
                        exy2[c] = ex2[c] + e * e
                    b0 = a0 + ty * (a2 - a0)
                    b1 = a1 + ty * (a3 - a1)
                    eij = et[i] + et[j]
                    for k in range(s):
                        zk = z0 + k
                        if zk >= Z:
                            break
                        if surface[xi, yj, zk]:
                            out[xi, yj, zk] = surface_value
                            continue
                        tz = k / s
                        oz = k * h
                        u2 = np.inf
                        for c in range(8):
                            e = oz - qc[c, 2]
                            u2 = min(u2, exy2[c] + e * e)
                        lo2 = b0 + tz * (b1 - b0) - (eij + et[k])
                        lo = math.sqrt(lo2) if lo2 > 0.0 else 0.0
                        up = math.sqrt(u2)
                        est = _estimate(lo, up, h, slack)
                        out[xi, yj, zk] = est
                        if not math.isnan(est):
                            n_w += 1
                        else:
                            mask |= centre_mask[(i * s + j) * s + k]
            if mask:
                for bit in range(7):
                    if mask & (1 << bit):
                        a = (bit - 1) // 2
                        step = 0 if bit == 0 else (1 if bit % 2 == 1 else -1)
                        need_centre[bx + 1 + (step if a == 0 else 0), by + 1 + (step if a == 1 else 0),
                                    bz + 1 + (step if a == 2 else 0)] = True
    return n_w


# --------------------------------------------------------------------------------------------
# Body-centred (BCC) lattice of spacing s (``sidp_data.esdf._bcc_tables`` has the geometry): a
# voxel's tetrahedron depends only on its offset t in its cube, so the tables give, per offset
# and vertex, the weight, the kind (0: centre node, 1: corner node), the node index relative to
# the cube index, x - v in metres, and E(t) = sum_v w_v |x - v|^2. Corner arrays are indexed
# 0 .. nb, centre arrays 0 .. nb + 1 (cubes -1 .. nb).


@njit(cache=True, inline="always")
def _mark_need(bx, by, bz, t, tab_w, tab_kind, tab_di, need_corner, need_centre):
    """Mark the nodes (weight > 0) of the tetrahedron of the voxel at offset ``t`` in cube
    (bx, by, bz) of a BCC lattice (tables ``tab_*``): the next level's nodes, for a voxel this
    level leaves open (concurrent writes only ever store True)."""
    for v in range(4):
        if tab_w[t, v] <= 0.0:
            continue
        i0, i1, i2 = bx + tab_di[t, v, 0], by + tab_di[t, v, 1], bz + tab_di[t, v, 2]
        if tab_kind[t, v] == 0:
            need_centre[i0, i1, i2] = True
        else:
            need_corner[i0, i1, i2] = True


@njit(cache=True, parallel=True, nogil=True)
def _certify_bcc(out, s, tab_w, tab_lid, tab_e, tab_E, cq, cd2, mq, md2, h, slack, ns, n_wt, n_kind, n_di, n_need_c,
                 n_need_m):
    """Fill the NaN voxels of ``out`` whose BCC-tetrahedron bounds are within h (in place).

    ``cq``/``cd2``: corner nodes' closest point minus node position (metres) and squared
    distance; ``mq``/``md2``: the centre nodes'. The bounds are ``_certify_slab``'s over the
    tetrahedron's vertices v with barycentric weights w_v: U = min_v |x - q_v|,
    L^2 = sum_v w_v d_v^2 - E. ``tab_lid``: per offset and vertex, the node among the cube's 15
    (``_bcc_cube_nodes``). A voxel left open marks its nodes in the BCC level of spacing ``ns``
    (``_mark_need``; ``ns`` 0: none). Parallel over x-slabs of cubes. Returns the number of
    voxels written.
    """
    nbx = -(-out.shape[0] // s)
    written = np.zeros(nbx, dtype=np.int64)
    for bx in prange(nbx):
        written[bx] = _certify_bcc_slab(out, s, tab_w, tab_lid, tab_e, tab_E, cq, cd2, mq, md2, h, slack, bx, ns,
                                        n_wt, n_kind, n_di, n_need_c, n_need_m)
    return written.sum()


@njit(cache=True, inline="always")
def _bcc_cube_nodes(cq, cd2, mq, md2, bx, by, bz, lq, ld):
    """Copy the 15 nodes of BCC cube (bx, by, bz) into ``lq`` (15, 3) / ``ld`` (15,): its 8
    corners (4 cx + 2 cy + cz), its centre (8) and the centres beside it (9 + 2 a: +1 along
    axis a, 10 + 2 a: -1). Centre arrays are indexed cube + 1. Nodes no voxel of the cube uses
    may hold anything (never read)."""
    for c in range(8):
        i, j, k = bx + (c >> 2), by + ((c >> 1) & 1), bz + (c & 1)
        lq[c, 0], lq[c, 1], lq[c, 2] = cq[i, j, k, 0], cq[i, j, k, 1], cq[i, j, k, 2]
        ld[c] = cd2[i, j, k]
    for n in range(7):
        i, j, k = bx + 1, by + 1, bz + 1
        if n > 0:
            a = (n - 1) // 2
            step = 1 if n % 2 == 1 else -1
            if a == 0:
                i += step
            elif a == 1:
                j += step
            else:
                k += step
        lq[8 + n, 0], lq[8 + n, 1], lq[8 + n, 2] = mq[i, j, k, 0], mq[i, j, k, 1], mq[i, j, k, 2]
        ld[8 + n] = md2[i, j, k]


@njit(cache=True)
def _certify_bcc_slab(out, s, tab_w, tab_lid, tab_e, tab_E, cq, cd2, mq, md2, h, slack, bx, ns, n_wt, n_kind, n_di,
                      n_need_c, n_need_m):
    """``_certify_bcc`` for the cubes of x index ``bx``; returns the voxels written. A cube's
    nodes are gathered once, when it holds an open voxel."""
    X, Y, Z = out.shape
    nby, nbz = -(-Y // s), -(-Z // s)
    m = max(ns, 1)
    lq = np.empty((15, 3))
    ld = np.empty(15)
    x0 = bx * s
    x1 = min(X, x0 + s)
    n_w = 0
    for by in range(nby):
        y0 = by * s
        y1 = min(Y, y0 + s)
        for bz in range(nbz):
            z0 = bz * s
            z1 = min(Z, z0 + s)
            open_ = False
            for xi in range(x0, x1):
                for yj in range(y0, y1):
                    for zk in range(z0, z1):
                        if math.isnan(out[xi, yj, zk]):
                            open_ = True
                            break
                    if open_:
                        break
                if open_:
                    break
            if not open_:
                continue
            _bcc_cube_nodes(cq, cd2, mq, md2, bx, by, bz, lq, ld)
            for xi in range(x0, x1):
                for yj in range(y0, y1):
                    t_xy = ((xi - x0) * s + (yj - y0)) * s
                    for zk in range(z0, z1):
                        if not math.isnan(out[xi, yj, zk]):
                            continue
                        t = t_xy + zk - z0
                        u2 = np.inf
                        l2 = -tab_E[t]
                        for v in range(4):
                            w = tab_w[t, v]
                            if w <= 0.0:
                                continue
                            n = tab_lid[t, v]
                            l2 += w * ld[n]
                            f0 = tab_e[t, v, 0] - lq[n, 0]
                            f1 = tab_e[t, v, 1] - lq[n, 1]
                            f2 = tab_e[t, v, 2] - lq[n, 2]
                            u2 = min(u2, f0 * f0 + f1 * f1 + f2 * f2)
                        lo = math.sqrt(l2) if l2 > 0.0 else 0.0
                        up = math.sqrt(u2)
                        est = _estimate(lo, up, h, slack)
                        if not math.isnan(est):
                            out[xi, yj, zk] = est
                            n_w += 1
                        elif ns > 0:
                            _mark_need(xi // m, yj // m, zk // m, ((xi % m) * m + yj % m) * m + zk % m, n_wt, n_kind,
                                       n_di, n_need_c, n_need_m)
    return n_w


@njit(cache=True, nogil=True)
def _grown(stack, top, need):
    """A copy of ``stack[:top]`` with room for at least ``need`` entries."""
    out = np.empty(max(need, 2 * stack.shape[0]), dtype=stack.dtype)
    out[:top] = stack[:top]
    return out


@njit(cache=True, nogil=True)
def flood_free(surface, seeds, from_boundary, free):
    """Mark ``free`` (X, Y, Z) bool, all False on entry, at the non-surface voxels 6-connected to
    a seed: the flat indices ``seeds`` (int64), and with ``from_boundary`` every non-surface
    voxel of the grid's outer faces. A scanline fill: a popped voxel grows to its whole open run
    along z, and each open span of the four neighbouring rows beside the run is pushed once. One
    thread (it runs while Open3D builds its BVH on the other core; not parallel, so it needs no
    ``_LAUNCH``). Returns the count marked.
    """
    X, Y, Z = surface.shape
    sflat = surface.ravel()
    fflat = free.ravel()
    stack = np.empty(max(1024, seeds.shape[0] + 2 * (X * Y + Y * Z + X * Z)), dtype=np.int64)
    top = 0
    for i in range(seeds.shape[0]):
        stack[top] = seeds[i]
        top += 1
    if from_boundary:
        for xi in range(X):
            for yj in range(Y):
                side = xi == 0 or xi == X - 1 or yj == 0 or yj == Y - 1
                step = 1 if side else max(Z - 1, 1)  # inner columns: only their two ends
                for zk in range(0, Z, step):
                    stack[top] = (xi * Y + yj) * Z + zk
                    top += 1
    n = 0
    while top > 0:
        top -= 1
        c = stack[top]
        if sflat[c] or fflat[c]:
            continue
        zk = c % Z
        base = c - zk
        z0 = zk
        while z0 > 0 and not sflat[base + z0 - 1] and not fflat[base + z0 - 1]:
            z0 -= 1
        z1 = zk
        while z1 < Z - 1 and not sflat[base + z1 + 1] and not fflat[base + z1 + 1]:
            z1 += 1
        for z in range(z0, z1 + 1):
            fflat[base + z] = True
        n += z1 - z0 + 1
        row = base // Z
        xi = row // Y
        yj = row % Y
        need = top + 4 * ((z1 - z0) // 2 + 1)  # the most this run can push
        if need > stack.shape[0]:
            stack = _grown(stack, top, need)
        for nb in range(4):
            if nb == 0:
                if yj == 0:
                    continue
                nbase = base - Z
            elif nb == 1:
                if yj == Y - 1:
                    continue
                nbase = base + Z
            elif nb == 2:
                if xi == 0:
                    continue
                nbase = base - Y * Z
            else:
                if xi == X - 1:
                    continue
                nbase = base + Y * Z
            inside = False
            for z in range(z0, z1 + 1):
                open_ = not sflat[nbase + z] and not fflat[nbase + z]
                if open_ and not inside:
                    stack[top] = nbase + z
                    top += 1
                inside = open_
    return n


@njit(cache=True, nogil=True)
def node_positions(need_corner, known_corner, need_centre, s, h):
    """The BCC nodes to query: corners needed and not known, then centres needed. Returns their
    flat indices in their arrays and their positions ((N, 3) float32 metres from voxel 0:
    corner index i at i s voxels, centre index m at (m - 1) s + s/2). Marks the corners known.
    (One thread: measured faster than a parallel count-and-fill at these sizes.)"""
    hs = s // 2
    nc = 0
    for c in range(need_corner.size):
        if need_corner.flat[c] and not known_corner.flat[c]:
            nc += 1
    nm = 0
    for c in range(need_centre.size):
        if need_centre.flat[c]:
            nm += 1
    flat_c = np.empty(nc, dtype=np.int64)
    flat_m = np.empty(nm, dtype=np.int64)
    pts = np.empty((nc + nm, 3), dtype=np.float32)
    _, cy, cz = need_corner.shape
    k = 0
    for c in range(need_corner.size):
        if need_corner.flat[c] and not known_corner.flat[c]:
            known_corner.flat[c] = True
            flat_c[k] = c
            pts[k, 0] = (c // (cy * cz)) * s * h
            pts[k, 1] = ((c // cz) % cy) * s * h
            pts[k, 2] = (c % cz) * s * h
            k += 1
    _, my, mz = need_centre.shape
    j = 0
    for c in range(need_centre.size):
        if need_centre.flat[c]:
            flat_m[j] = c
            pts[k, 0] = ((c // (my * mz) - 1) * s + hs) * h
            pts[k, 1] = ((c // mz % my - 1) * s + hs) * h
            pts[k, 2] = ((c % mz - 1) * s + hs) * h
            j += 1
            k += 1
    return flat_c, flat_m, pts


@njit(cache=True, parallel=True, nogil=True)
def _scatter_nodes(flat_c, flat_m, closest, pts, cq, cd2, mq, md2):
    """Write the closest points ``closest`` (N, 3) of ``node_positions``' nodes ``pts`` into the
    corner arrays ``cq`` (.., 3, closest point minus node, metres) / ``cd2`` (squared distance)
    and the centre arrays ``mq`` / ``md2``."""
    cqf = cq.reshape(-1, 3)
    mqf = mq.reshape(-1, 3)
    nc = flat_c.shape[0]
    for t in prange(nc + flat_m.shape[0]):
        r0 = closest[t, 0] - pts[t, 0]
        r1 = closest[t, 1] - pts[t, 1]
        r2 = closest[t, 2] - pts[t, 2]
        if t < nc:
            c = flat_c[t]
            cqf[c, 0], cqf[c, 1], cqf[c, 2] = r0, r1, r2
            cd2.flat[c] = r0 * r0 + r1 * r1 + r2 * r2
        else:
            c = flat_m[t - nc]
            mqf[c, 0], mqf[c, 1], mqf[c, 2] = r0, r1, r2
            md2.flat[c] = r0 * r0 + r1 * r1 + r2 * r2


@njit(cache=True, nogil=True)
def nan_indices(flat):
    """The indices of the NaN entries of the 1-D array ``flat``, ascending."""
    n = 0
    for i in range(flat.shape[0]):
        if math.isnan(flat[i]):
            n += 1
    out = np.empty(n, dtype=np.int64)
    n = 0
    for i in range(flat.shape[0]):
        if math.isnan(flat[i]):
            out[n] = i
            n += 1
    return out


@njit(cache=True, nogil=True)
def sign_rays(cand, ijk, decided, tested, free_flat, shape, axis, step, h, overshoot):
    """The rays of one direction of ``sidp_data.esdf._refine_surface_sign``: for the undecided
    candidates (flat indices ``cand``, voxel indices ``ijk`` (N, 3), ``decided`` bool) whose neighbour at -``step`` along
    ``axis`` exists and is free, a ray from that neighbour's centre (pulled back by
    ``overshoot`` h) towards the candidate's centre, length h (Open3D layout: origin,
    direction; voxel (0, 0, 0) at the coordinate origin). ``tested`` (uint8 per candidate, bit
    2 axis + (step == -1)) skips the rays cast before: free space only grows, so a ray once
    cast from a free neighbour would give the same answer; the bits of the rays returned are
    set. Returns (indices into ``cand``, rays)."""
    _, Y, Z = shape
    strides = (Y * Z, Z, 1)
    st = strides[axis]
    n_ax = shape[axis]
    bit = np.uint8(1 << (2 * axis + (0 if step == 1 else 1)))
    sel = np.empty(cand.shape[0], dtype=np.int64)
    n = 0
    for i in range(cand.shape[0]):
        if decided[i] or tested[i] & bit:
            continue
        c = cand[i]
        coord = ijk[i, axis]
        if step == 1 and coord < 1:
            continue
        if step == -1 and coord > n_ax - 2:
            continue
        if free_flat[c - step * st]:
            tested[i] |= bit
            sel[n] = i
            n += 1
    rays = np.zeros((n, 6), dtype=np.float32)
    for r in range(n):
        for a in range(3):
            rays[r, a] = ijk[sel[r], a] * h
        rays[r, axis] -= step * h * (1.0 + overshoot)
        rays[r, 3 + axis] = step * h
    return sel[:n].copy(), rays


@njit(cache=True, parallel=True, nogil=True)
def _trilinear(field, ox, oy, oz, inv_h, pts, outside, tol, out):
    """``sidp_data.esdf.sample_trilinear``'s interpolation of ``field`` (X, Y, Z) float32, voxel
    (0, 0, 0) centred at (ox, oy, oz), at ``pts`` (N, 3) float64 into ``out`` (N,) float32.

    Points outside the hull of the voxel centres (by more than ``tol`` voxels) or not finite get
    ``outside``. The lower corner is clipped to the last cell, so a point on the far face has
    weight 1 on the last centre; an axis of one voxel interpolates nothing along it.
    """
    X, Y, Z = field.shape
    for n in prange(pts.shape[0]):
        ux = (pts[n, 0] - ox) * inv_h
        uy = (pts[n, 1] - oy) * inv_h
        uz = (pts[n, 2] - oz) * inv_h
        # NaN compares False: outside.
        if not (ux >= -tol and ux <= X - 1 + tol and uy >= -tol and uy <= Y - 1 + tol
                and uz >= -tol and uz <= Z - 1 + tol):
            out[n] = outside
            continue
        ux = min(max(ux, 0.0), X - 1.0)
        uy = min(max(uy, 0.0), Y - 1.0)
        uz = min(max(uz, 0.0), Z - 1.0)
        i = min(int(math.floor(ux)), max(X - 2, 0))
        j = min(int(math.floor(uy)), max(Y - 2, 0))
        k = min(int(math.floor(uz)), max(Z - 2, 0))
        wx, wy, wz = ux - i, uy - j, uz - k
        i1 = i + 1 if X > 1 else i
        j1 = j + 1 if Y > 1 else j
        k1 = k + 1 if Z > 1 else k
        c00 = field[i, j, k] + wz * (field[i, j, k1] - field[i, j, k])
        c01 = field[i, j1, k] + wz * (field[i, j1, k1] - field[i, j1, k])
        c10 = field[i1, j, k] + wz * (field[i1, j, k1] - field[i1, j, k])
        c11 = field[i1, j1, k] + wz * (field[i1, j1, k1] - field[i1, j1, k])
        c0 = c00 + wy * (c01 - c00)
        c1 = c10 + wy * (c11 - c10)
        out[n] = c0 + wx * (c1 - c0)


@njit(cache=True, nogil=True)
def rasterise_and_flood(v_idx, faces, row_spacing, along_spacing, surface, seeds, from_boundary, free):
    """``_rasterise_faces`` of all faces into ``surface``, ``flood_free`` into ``free``, then
    ``sign_candidates``: one GIL-free call on one thread, so that a thread can run it all beside
    Open3D's BVH build (which holds the GIL on the other core). Not parallel: needs no
    ``_LAUNCH``. Returns (samples, free voxels, candidate flat indices, their voxel indices)."""
    n_samples = _rasterise_faces(v_idx, faces, row_spacing, along_spacing, surface, 0, faces.shape[0])
    n_free = flood_free(surface, seeds, from_boundary, free)
    cand, ijk = sign_candidates(surface, free)
    return n_samples, n_free, cand, ijk


@njit(cache=True, nogil=True)
def sign_candidates(surface, free):
    """Flat indices (int64) and voxel indices ((N, 3) int32) of the surface voxels not free."""
    X, Y, Z = surface.shape
    s = surface.ravel()
    f = free.ravel()
    n = 0
    for c in range(s.shape[0]):
        if s[c] and not f[c]:
            n += 1
    cand = np.empty(n, dtype=np.int64)
    ijk = np.empty((n, 3), dtype=np.int32)
    n = 0
    for c in range(s.shape[0]):
        if s[c] and not f[c]:
            cand[n] = c
            ijk[n, 0] = c // (Y * Z)
            ijk[n, 1] = (c // Z) % Y
            ijk[n, 2] = c % Z
            n += 1
    return cand, ijk


def _one_launch_at_a_time(kernel):
    """``kernel`` behind ``_LAUNCH`` (the work queue takes one parallel launch at a time)."""

    @functools.wraps(kernel)
    def launch(*args):
        with _LAUNCH:
            return kernel(*args)

    return launch


rasterise_triangles = _one_launch_at_a_time(_rasterise_triangles)
certify_blocks = _one_launch_at_a_time(_certify_blocks)
certify_bcc = _one_launch_at_a_time(_certify_bcc)
trilinear = _one_launch_at_a_time(_trilinear)
scatter_nodes = _one_launch_at_a_time(_scatter_nodes)
