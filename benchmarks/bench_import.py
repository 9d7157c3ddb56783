"""Import throughput and random access to a training sample: store vs raw JPEG/PNG tree.

    python benchmarks/bench_import.py [--scenes 2] [--episodes 3] [--start-every 8] [--samples 200]

Prints: import frames/s; per-sample time of reading a training sample (8 RGB memory
frames + depth + pose, letterboxed to 224 as the policy takes it) from the store and
from the raw tree (decode 8 JPEG + 1 PNG, letterbox, pose from the parquet), their
ratio, and bytes per start on disk.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

warnings.filterwarnings("ignore", message="Consolidated metadata")


def dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--start-every", type=int, default=8)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()

    import pyarrow.parquet as pq

    import sidp_data
    from sidp_data import interndata as idn
    from sidp_data.images import letterbox
    from sidp_data.ingest import ImportConfig, import_episodes, memory_indices
    from sidp_data.synth import SynthConfig, synthesize

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_import_"))
    t = time.perf_counter()
    synthesize(work / "src", SynthConfig(scenes=args.scenes, episodes_per_scene=args.episodes, seed=1))
    print(f"synth: {args.scenes} scenes x {args.episodes} episodes in {time.perf_counter() - t:.1f} s")

    rep = import_episodes(work / "src", work / "store", ImportConfig(start_every=args.start_every), overwrite=True)
    print(f"import: {rep.frames} frames, {rep.starts} starts in {rep.seconds:.2f} s = {rep.frames_per_s:.0f} frames/s "
          f"({rep.starts / rep.seconds:.1f} starts/s)")

    store = sidp_data.open_store(work / "store")
    rows = store.start_table().to_pylist()
    scenes = {sid: idn.discover(work / "src")[i] for i, sid in enumerate(store.scenes)}
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(rows), args.samples)

    def from_store(row):
        obs = store.starts(row["scene_id"])[row["start_id"]]
        return obs.rgb_memory, obs.depth_m, obs.T_world_camera

    tables = {}

    def from_raw(row):
        sc = scenes[row["scene_id"]]
        ep = next(e for e in sc.episodes if e.episode_index == row["episode_index"])
        if ep.parquet not in tables:  # a loader keeps the episode's table, not the frames
            tables[ep.parquet] = pq.read_table(ep.parquet, columns=[idn.COL_ACTION]).column(idn.COL_ACTION)
        f = row["frame_index"]
        mem = memory_indices(np.array([f]))[0]
        rgb = letterbox(np.stack([idn.read_rgb(ep.rgb_files[i]) for i in mem]), 224)
        depth = letterbox(idn.read_depth_m(ep.depth_files[f]), 224, nearest=True)
        T = np.asarray(tables[ep.parquet][f].as_py(), np.float64).reshape(4, 4)
        return rgb, depth, T

    for fn in (from_store, from_raw):  # warm caches (file system, table) for both alike
        for k in picks[:10]:
            fn(rows[k])
    res = {}
    for name, fn in (("store", from_store), ("raw", from_raw)):
        t = time.perf_counter()
        for k in picks:
            fn(rows[k])
        res[name] = (time.perf_counter() - t) / len(picks)
    print(f"random access, one training sample: store {res['store'] * 1e3:.2f} ms, raw JPEG/PNG {res['raw'] * 1e3:.2f} ms, "
          f"store is {res['raw'] / res['store']:.1f}x faster")
    scene_bytes = sum(dir_bytes(work / "store" / "scenes" / sid) for sid in store.scenes)
    raw_bytes = dir_bytes(work / "src" / "interndata")
    print(f"disk: store {scene_bytes / rep.starts / 1e3:.0f} KB per start ({scene_bytes / 1e6:.1f} MB for {rep.starts} starts); "
          f"raw tree {raw_bytes / 1e6:.1f} MB for {rep.frames} frames")


if __name__ == "__main__":
    main()
