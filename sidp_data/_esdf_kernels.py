"""Compiled (numba) loops of ``sidp_data.esdf``: surface rasterisation and the certified bounds.

Why compiled: both are per-sample / per-voxel loops with a few branches, which numpy can only
express as several full-size temporaries per step (measured: 0.07 s to rasterise and 0.07 s of
bound arithmetic on the 2.4 M-voxel benchmark room, a third of the build). The mathematics is
documented in ``sidp_data.esdf``; these functions follow it line by line, in float64.

``cache=True`` keeps the machine code next to this file, so only the first process on a
machine pays the compilation (a few seconds).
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
    """Mark ``mask`` (X, Y, Z) bool at the voxels holding a sample of the triangles.

    ``v_idx`` (V, 3) float64 vertices in voxel index coordinates, ``faces`` (F, 3) int64.
    The sample layout is ``sidp_data.esdf.surface_samples``'s: rows parallel to the longest
    edge, ``row_spacing`` apart, each sampled at most ``along_spacing`` apart, ends included;
    float64 throughout. Faces are split into ``n_chunks`` parallel chunks; concurrent writes
    only ever store True. Returns the number of samples.
    """
    n_faces = faces.shape[0]
    counts = np.zeros(n_chunks, dtype=np.int64)
    for ch in prange(n_chunks):
        f_lo = ch * n_faces // n_chunks
        f_hi = (ch + 1) * n_faces // n_chunks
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
        counts[ch] = n
    return counts.sum()


@njit(cache=True, parallel=True, nogil=True)
def _certify_blocks(out, q_rel, d2, s, h, need, slack):
    """Fill the NaN voxels of ``out`` whose distance two bounds pin to within h/2 (in place).

    Lattice of spacing ``s`` voxels; node (a, b, c) sits at voxel (a s, b s, c s). ``q_rel``
    (nx, ny, nz, 3) float32: closest point minus node position, metres; ``d2`` (nx, ny, nz)
    float32 squared node distances; ``need`` (nx - 1, ny - 1, nz - 1) bool: the blocks to
    visit (their 8 corners are queried). For voxel x in a block (weights w_c):

    * U = min_c |x - q_c|;
    * L^2 = sum_c w_c d_c^2 - sum_c w_c |x - c|^2 (Jensen, see ``sidp_data.esdf``).

    Where U - L <= h - ``slack`` the midpoint is written. Returns the number of voxels written.
    """
    nbx = need.shape[0]
    written = np.zeros(nbx, dtype=np.int64)
    for bx in prange(nbx):
        written[bx] = _certify_slab(out, q_rel, d2, s, h, need, slack, bx)
    return written.sum()


@njit(cache=True)
def _certify_slab(out, q_rel, d2, s, h, need, slack, bx):
    """``certify_blocks`` for the blocks of one x index ``bx``; returns the voxels written.

    Corner c = 4 cx + 2 cy + cz. The sums over corners are hoisted out of the voxel loops: the
    x terms per i, the y terms per (i, j), so the innermost loop does 8 subtractions for U and
    one interpolation for L.
    """
    X, Y, Z = out.shape
    nby, nbz = need.shape[1], need.shape[2]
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
            if not need[bx, by, bz]:
                continue
            x0, y0, z0 = bx * s, by * s, bz * s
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
                        if not math.isnan(out[xi, yj, zk]):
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
                        if up - lo <= h - slack:
                            out[xi, yj, zk] = 0.5 * (up + lo)
                            n_w += 1
    return n_w


@njit(cache=True, parallel=True, nogil=True)
def _open_blocks(out, s):
    """(ceil(X / s), ceil(Y / s), ceil(Z / s)) bool: the blocks of ``s`` voxels holding a NaN."""
    X, Y, Z = out.shape
    nbx, nby, nbz = -(-X // s), -(-Y // s), -(-Z // s)
    res = np.zeros((nbx, nby, nbz), dtype=np.bool_)
    for bx in prange(nbx):
        for xi in range(bx * s, min(X, bx * s + s)):
            for yj in range(Y):
                by = yj // s
                for zk in range(Z):
                    if math.isnan(out[xi, yj, zk]):
                        res[bx, by, zk // s] = True
    return res


def _one_launch_at_a_time(kernel):
    """``kernel`` behind ``_LAUNCH`` (the work queue takes one parallel launch at a time)."""

    @functools.wraps(kernel)
    def launch(*args):
        with _LAUNCH:
            return kernel(*args)

    return launch


rasterise_triangles = _one_launch_at_a_time(_rasterise_triangles)
certify_blocks = _one_launch_at_a_time(_certify_blocks)
open_blocks = _one_launch_at_a_time(_open_blocks)
