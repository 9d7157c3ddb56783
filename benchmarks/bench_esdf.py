"""Benchmark of ``sidp_data.esdf``: speed, memory and accuracy on a synthetic furnished room.

Scene: a 10 x 10 x 3 m room of 0.1 m thick box walls, floor and ceiling, with furniture boxes
and cylinders, subdivided to >= 100k faces (trimesh.creation, concatenated: a box soup with
coincident and overlapping faces, like converted scene meshes). A seed point inside the room
stands for a robot start pose. Two grids at 0.05 m: the default one around the mesh (0.5 m
margin, 4.3 M voxels) and the room's inside (200 x 200 x 60 = 2.4 M voxels).

Printed per grid: end-to-end time and voxels/s of ``esdf_from_mesh`` (the default certified
mode, the exact mode and a band mode), Open3D ``compute_signed_distance`` over the same voxel
centres in the same run (runs interleaved; best and, for the default, median) and the speed
ratio, accuracy against Open3D ``compute_distance`` (exact unsigned distance) at
voxels at least one voxel from the surface, sign disagreements of Open3D's ray parity with the
flood fill, peak memory per voxel (tracemalloc: numpy arrays; ru_maxrss: the process, Open3D
included), and ``sample_trilinear`` points/s.

Run: ``python benchmarks/bench_esdf.py`` (about a minute on 2 cores).
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sidp_data.esdf import EsdfConfig, VoxelGrid, esdf_from_mesh, sample_trilinear  # noqa: E402

ROOM_M = (10.0, 10.0, 3.0)
WALL_M = 0.1
SEED_M = np.array([[5.0, 5.0, 1.5]])


def furnished_room(min_faces: int = 100_000, ceiling: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64, (F, 3) int64: the benchmark room, subdivided to at least ``min_faces``."""
    import trimesh
    from trimesh.transformations import rotation_matrix, translation_matrix

    lx, ly, lz = ROOM_M
    t = WALL_M
    parts = [trimesh.creation.box((lx, ly, t), translation_matrix((lx / 2, ly / 2, -t / 2)))]
    if ceiling:
        parts.append(trimesh.creation.box((lx, ly, t), translation_matrix((lx / 2, ly / 2, lz + t / 2))))
    for centre, extent in [
        ((lx / 2, -t / 2, lz / 2), (lx + 2 * t, t, lz)),
        ((lx / 2, ly + t / 2, lz / 2), (lx + 2 * t, t, lz)),
        ((-t / 2, ly / 2, lz / 2), (t, ly, lz)),
        ((lx + t / 2, ly / 2, lz / 2), (t, ly, lz)),
    ]:
        parts.append(trimesh.creation.box(extent, translation_matrix(centre)))
    rng = np.random.default_rng(0)
    for _ in range(8):  # furniture boxes, some rotated about z, standing on the floor
        c = rng.uniform(1, 9, 2)
        if np.hypot(*(c - SEED_M[0, :2])) < 1.5:
            c = c + 2.0
        e = rng.uniform(0.3, 1.5, 3)
        T = translation_matrix((c[0], c[1], e[2] / 2)) @ rotation_matrix(rng.uniform(0, np.pi), (0, 0, 1))
        parts.append(trimesh.creation.box(e, T))
    for _ in range(6):  # cylinders (table legs, bins)
        c = rng.uniform(1, 9, 2)
        if np.hypot(*(c - SEED_M[0, :2])) < 1.5:
            c = c + 2.0
        r, hgt = rng.uniform(0.1, 0.4), rng.uniform(0.4, 2.0)
        parts.append(trimesh.creation.cylinder(radius=r, height=hgt, sections=64,
                                               transform=translation_matrix((c[0], c[1], hgt / 2))))
    m = trimesh.util.concatenate(parts)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    while len(f) < min_faces:
        v, f = trimesh.remesh.subdivide(v, f)
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


def interleaved(n, fns: dict) -> dict:
    """The best of ``n`` runs (the machine is shared: the minimum is the least disturbed figure)
    of several functions whose runs take turns (a, b, c, a, b, c, ...), so that a
    slow phase of the shared machine slows them alike and their ratios stay fair. Returns
    name -> (best time, median time, output of the best run)."""
    times = {k: [] for k in fns}
    out = {}
    for _ in range(n):
        for k, fn in fns.items():
            t = time.perf_counter()
            o = fn()
            dt = time.perf_counter() - t
            if not times[k] or dt < min(times[k]):
                out[k] = o
            times[k].append(dt)
    return {k: (min(ts), float(np.median(ts)), out[k]) for k, ts in times.items()}


def best_of(n, fn):
    """(best wall time, output of that run) of ``n`` runs: the machine is shared, the minimum is
    the least disturbed figure."""
    best, _, out = interleaved(n, {"fn": fn})["fn"]
    return best, out


def _memory_child(fn, conn):
    # ru_maxrss is a high-water mark: a forked child starts at the parent's resident size, so
    # its increase is this call's peak, with Open3D's own (C++) allocations included.
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    conn.send((peak, (rss1 - rss0) * 1024))  # ru_maxrss is in KiB on Linux
    conn.close()


def peak_memory(fn):
    """(tracemalloc peak bytes, ru_maxrss increase bytes) of one call of ``fn``, in a fork."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_memory_child, args=(fn, send))
    proc.start()
    out = recv.recv()
    proc.join()
    return out


def accuracy(esdf_m, d_exact, h):
    """max, p99.9, p99 of | |esdf| - d | / h at voxels with d >= h; and its max at d < h."""
    far = d_exact >= h
    err = np.abs(np.abs(esdf_m) - d_exact) / h
    near = float(err[~far].max()) if (~far).any() else 0.0
    err = err[far]
    return float(err.max()), float(np.percentile(err, 99.9)), float(np.percentile(err, 99)), near


def bench_grid(name, v, f, grid, repeat, band_voxels):
    import open3d as o3d

    h = grid.voxel_size_m
    print(f"\n== {name}: grid {grid.shape} = {grid.n_voxels / 1e6:.2f} M voxels at {h} m, {len(f):,} faces")
    exact_cfg = EsdfConfig(voxel_size_m=h, distance_method="exact")
    cert_cfg = EsdfConfig(voxel_size_m=h)  # the default: certified within h/2
    band_cfg = EsdfConfig(voxel_size_m=h, exact_band_voxels=band_voxels)
    modes = (("exact", exact_cfg), ("certified", cert_cfg), ("band", band_cfg))

    mem = {}
    for label, cfg in modes:
        mem[label] = peak_memory(lambda: esdf_from_mesh(v, f, cfg, seeds_m=SEED_M, grid=grid))
        print(f"peak memory ({label} mode): tracemalloc {mem[label][0] / grid.n_voxels:.1f} B/voxel, "
              f"ru_maxrss increase {mem[label][1] / grid.n_voxels:.1f} B/voxel (Open3D included)")

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    centres = o3d.core.Tensor(grid.centers().reshape(-1, 3))
    runs = interleaved(repeat, {
        "exact": lambda: esdf_from_mesh(v, f, exact_cfg, seeds_m=SEED_M, grid=grid),
        "certified": lambda: esdf_from_mesh(v, f, cert_cfg, seeds_m=SEED_M, grid=grid),
        "band": lambda: esdf_from_mesh(v, f, band_cfg, seeds_m=SEED_M, grid=grid),
        "open3d": lambda: scene.compute_signed_distance(centres).numpy().reshape(grid.shape),
    })
    (t_exact, _, res), (t_cert, med_cert, res_cert) = runs["exact"], runs["certified"]
    (t_band, _, res_band), (t_o3d, med_o3d, sdf_o3d) = runs["band"], runs["open3d"]
    d_exact = scene.compute_distance(centres).numpy().reshape(grid.shape)

    st = res.stats
    sc = res_cert.stats
    print(f"esdf_from_mesh certified (default): {t_cert:.3f} s = {grid.n_voxels / t_cert / 1e6:.1f} M voxels/s "
          f"[{sc['n_node_queries'] / grid.n_voxels:.1%} lattice nodes + {sc['n_exact_queries'] / grid.n_voxels:.1%} "
          f"voxels exact; rasterise + flood thread {sc['rasterise_flood_s']:.3f} beside Open3D BVH "
          f"{sc['bvh_s']:.3f}, "
          f"sign refine {sc['sign_refine_s']:.3f}, distance {sc['distance_s']:.3f} s]; median of "
          f"{repeat} runs {med_cert:.3f} s = {grid.n_voxels / med_cert / 1e6:.1f} M voxels/s, "
          f"{med_o3d / med_cert:.2f}x Open3D's median")
    print(f"esdf_from_mesh exact: {t_exact:.3f} s = {grid.n_voxels / t_exact / 1e6:.1f} M voxels/s "
          f"[rasterise + flood thread {st['rasterise_flood_s']:.3f} beside Open3D BVH {st['bvh_s']:.3f}, "
          f"sign refine {st['sign_refine_s']:.3f}, "
          f"distance {st['distance_s']:.3f} s]")
    sb = res_band.stats
    print(f"esdf_from_mesh band {band_voxels:g} voxels: {t_band:.3f} s = {grid.n_voxels / t_band / 1e6:.1f} M voxels/s "
          f"[{sb['n_exact_queries'] / grid.n_voxels:.1%} of voxels exact; distance {sb['distance_s']:.3f} s]")
    print(f"Open3D compute_signed_distance: {t_o3d:.3f} s = {grid.n_voxels / t_o3d / 1e6:.1f} M voxels/s")
    print(f"speed ratio vs Open3D signed: exact {t_o3d / t_exact:.2f}x, certified {t_o3d / t_cert:.2f}x, "
          f"band {t_o3d / t_band:.2f}x")
    acc = {}
    for label, r in (("exact", res), ("certified", res_cert), ("band", res_band)):
        acc[label] = accuracy(r.esdf_m, d_exact, h)
        mx, p999, p99, near = acc[label]
        print(f"accuracy {label}: | |esdf| - exact | at d >= h: max {mx:.3f}, p99.9 {p999:.3f}, p99 {p99:.3f} "
              f"voxels; at d < h: max {near:.3f}")
    # Outside the closed room is unreachable from the seed (occupied here, "outside" for ray
    # parity): compare signs in the room's air only.
    air = np.ones(grid.shape, dtype=bool)
    for a in range(3):
        c = grid.axis_centers(a)
        view = [1, 1, 1]
        view[a] = -1
        air &= ((c > 0) & (c < ROOM_M[a])).reshape(view)
    far = (d_exact >= h) & air
    wrong = np.count_nonzero((sdf_o3d[far] > 0) != res.free[far])
    print(f"signs in the room at d >= h: Open3D ray parity disagrees with the flood fill at {wrong:,} voxels "
          f"({wrong / far.sum():.2%})")
    print(f"free voxels {st['n_free_voxels']:,}, surface voxels {st['n_surface_voxels']:,}, "
          f"samples {st['n_surface_samples']:,}, sign-refined {st['sign_refine_flipped']:,}")
    print("targets: >= 10 M voxels/s, >= 5x Open3D signed, <= 40 B/voxel, max error <= 0.5 voxel at d >= h "
          "(and, this library's own, <= 1 voxel nearer)")
    for label, t_run in (("exact", t_exact), ("certified", t_cert), ("band", t_band)):
        rate = grid.n_voxels / t_run / 1e6
        print(f"  {label:9s}: {rate:5.1f} M voxels/s [{'met' if rate >= 10 else 'MISSED'}], "
              f"{t_o3d / t_run:4.2f}x [{'met' if t_o3d / t_run >= 5 else 'MISSED'}], "
              f"{mem[label][0] / grid.n_voxels:4.1f} B/voxel tracemalloc "
              f"[{'met' if mem[label][0] / grid.n_voxels <= 40 else 'MISSED'}], "
              f"max error {acc[label][0]:.3f} voxel [{'met' if acc[label][0] <= 0.5 else 'MISSED'}]")
    return res_cert


def bench_trilinear(res, sizes):
    grid = res.grid
    rng = np.random.default_rng(1)
    lo, hi = grid.bounds_m
    span = hi - lo
    for n in sizes:
        # 10 % of the points outside the volume, to include the masking path.
        pts = rng.uniform(lo - 0.05 * span, hi + 0.05 * span, (n, 3))
        sample_trilinear(res.esdf_m, grid, pts[:1000], 10.0)
        t, _ = best_of(3, lambda: sample_trilinear(res.esdf_m, grid, pts, 10.0))
        print(f"sample_trilinear N={n:.0e}: {t:.3f} s = {n / t / 1e6:.1f} M points/s")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per timing; the best is reported")
    ap.add_argument("--band-voxels", type=float, default=1.0, help="exact_band_voxels of the band mode")
    ap.add_argument("--min-faces", type=int, default=100_000)
    args = ap.parse_args(argv)
    print(f"cpus: {os.cpu_count()}")
    t = time.perf_counter()
    v, f = furnished_room(args.min_faces)
    print(f"scene: {len(v):,} vertices, {len(f):,} faces, built in {time.perf_counter() - t:.1f} s")
    # Warm-up: library loading and Open3D's first-use costs stay out of the timings.
    wv, wf = furnished_room(0, ceiling=False)
    esdf_from_mesh(wv, wf, EsdfConfig(voxel_size_m=0.2))
    h = 0.05
    bounds = np.stack([v.min(0), v.max(0)])
    inside = VoxelGrid((h / 2, h / 2, h / 2), h, (200, 200, 60))  # the room's air, 2.4 M voxels
    bench_grid("room inside", v, f, inside, args.repeat, args.band_voxels)
    res = bench_grid("default grid around the mesh", v, f, VoxelGrid.around(bounds, h, 0.5),
                     args.repeat, args.band_voxels)
    bench_trilinear(res, (10**6, 10**7))


if __name__ == "__main__":
    main()
