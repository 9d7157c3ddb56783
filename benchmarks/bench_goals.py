"""Goal sampling figures: labelled goals per second per core, bytes per geodesic field,
distance lookups per second (numpy and batched torch).

    python benchmarks/bench_goals.py [--voxel-size-m 0.05] [--points 10000000]

Builds a synthetic 2-scene store (synth -> import -> build-esdf) in a temp folder first.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

warnings.filterwarnings("ignore", message="Consolidated metadata")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--voxel-size-m", type=float, default=0.05)
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--goals-per-start", type=int, default=16)
    args = ap.parse_args()

    import torch

    import sidp_data
    from sidp_data.goals import GoalConfig, sample_goals, sample_scene_goals
    from sidp_data.ingest import ImportConfig, import_episodes
    from sidp_data.maps import MapsConfig, build_esdf
    from sidp_data.synth import SynthConfig, synthesize

    work = Path(tempfile.mkdtemp(prefix="bench_goals_"))
    synthesize(work / "src", SynthConfig(scenes=2, episodes_per_scene=3, seed=2))
    import_episodes(work / "src", work / "store", ImportConfig(start_every=8))
    build_esdf(work / "store", MapsConfig(voxel_size_m=args.voxel_size_m))
    store = sidp_data.open_store(work / "store")
    cfg = GoalConfig(goals_per_start=args.goals_per_start, seed=0)

    # Labelling alone, one process (one core): fast marching from each start + labels + draws.
    torch.set_num_threads(1)
    n_goals = n_cand = 0
    label_s = 0.0
    for sid in store.scenes:
        nav = store.nav(sid)
        starts = store.start_table(sid).to_pylist()
        sg = sample_scene_goals(sid, nav.traversable, nav.island, nav.origin_xy_m, nav.voxel_size_m, starts, cfg)
        n_goals += len(sg.rows)
        n_cand += sg.stats["candidates_labelled"]
        label_s += sg.stats["label_seconds"]
    print(f"labelling: {n_goals} goals ({n_cand:,} candidate cells labelled) in {label_s:.2f} s on one core = "
          f"{n_goals / label_s:.0f} goals/s, {n_cand / label_s / 1e6:.2f} M candidates/s "
          f"(grid {args.voxel_size_m} m)")

    t = time.perf_counter()
    rep = sample_goals(work / "store", cfg)
    total = time.perf_counter() - t
    G = sum(len(sg.rows) for sg in rep.scenes.values())
    field_s = sum(sg.stats["field_seconds"] for sg in rep.scenes.values())
    size = 0
    for sid in store.scenes:
        root = work / "store" / "scenes" / sid / "geodesic"
        size += sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs)
    shape = sidp_data.open_store(work / "store").geodesic_fields(store.scenes[0])._array.shape
    print(f"fields: {G} geodesic fields, {field_s:.1f} s to compute ({field_s / G * 1e3:.1f} ms each), "
          f"{size / G / 1e3:.1f} kB per field on disk (crop {shape[1]}x{shape[2]} cells, uint16 cm, "
          f"raw {shape[1] * shape[2] * 2 / 1e3:.0f} kB); whole stage {total:.1f} s")

    store = sidp_data.open_store(work / "store")
    sid = store.scenes[0]
    f = store.geodesic(sid, 0)
    nav = store.nav(sid)
    lo = nav.origin_xy_m
    hi = lo + nav.voxel_size_m * np.array(nav.traversable.shape)
    pts = np.random.default_rng(0).uniform(lo, hi, (args.points, 2))
    torch.set_num_threads(os.cpu_count() or 1)
    f.distance(pts[:1000])
    t = time.perf_counter()
    f.distance(pts)
    dt = time.perf_counter() - t
    print(f"lookup (numpy, one field): {args.points / dt / 1e6:.1f} M points/s")
    fields = store.geodesic_fields(sid)
    B = min(64, len(fields))
    P = args.points // B
    tp = torch.from_numpy(pts[: B * P].reshape(B, P, 2)).float()
    gid = torch.arange(B)
    fields.distance_torch(gid[:2], tp[:2, :10])
    t = time.perf_counter()
    fields.distance_torch(gid, tp)
    dt = time.perf_counter() - t
    print(f"lookup (torch, {B} goals batched): {B * P / dt / 1e6:.1f} M points/s")


if __name__ == "__main__":
    main()
