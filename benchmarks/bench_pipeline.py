"""Pipeline throughput: scenes per minute of the demo recipe (pipelines/demo.toml) with 1 and
2 process-pool workers, and the Ray executor's overhead against the pool on the same machine.

    python benchmarks/bench_pipeline.py [--scenes 4] [--workers 2]

The synth stage (serial, in the driver, once) is timed apart; every executor then builds the
same scenes from the same raw data into its own fresh work folder and store, so the figures
are the per-scene tasks (import, build-esdf, sample-goals) plus the merge and publish. The Ray
run is timed twice: with its start-up (what `--executor ray` costs from a cold start) and on
an instance that is already running (what a cluster job costs per scene). The stores of all
runs are compared file by file at the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")


def tree_sha256(root: Path) -> dict[str, str]:
    skip = {"store.json", "manifest.parquet"}  # created_utc differs between runs
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name not in skip}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=4, help="scenes of the demo recipe's synth stage (the recipe says 2)")
    ap.add_argument("--workers", type=int, default=2, help="pool size of the parallel runs and CPUs of the local Ray")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray runs")
    ap.add_argument("--repeat", type=int, default=2, help="runs per configuration; the fastest is reported")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder (raw data, stores)")
    args = ap.parse_args()

    from sidp_data.pipeline import ensure_synth, load_recipe, run_pipeline

    base = load_recipe(REPO / "pipelines" / "demo.toml")
    tmp = Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    raw = tmp / "raw"
    synth_cfg = dataclasses.replace(base.synth, scenes=args.scenes)
    recipe = dataclasses.replace(base, synth=synth_cfg, source_root=raw)
    print(f"demo recipe, {args.scenes} scenes x {synth_cfg.episodes_per_scene} episodes, voxel "
          f"{recipe.maps.voxel_size_m} m, {os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.1f}), in {tmp}")
    t = time.perf_counter()
    ensure_synth(synth_cfg, raw)
    synth_s = time.perf_counter() - t
    print(f"synth (serial, once):              {synth_s:7.1f} s  ({synth_s / args.scenes:.1f} s/scene)")

    runs: dict[str, dict] = {}  # label -> the fastest of --repeat runs (a shared machine is noisy)
    try:
        import ray
    except ImportError:
        ray = None
        if not args.no_ray:
            print("ray: not installed (pip install 'sidp[ray]'); its runs are skipped")
    configs = [("pool, 1 worker", "local", 1, False), (f"pool, {args.workers} workers", "local", args.workers, False)]
    if ray is not None and not args.no_ray:
        configs += [(f"ray, {args.workers} CPUs, cold start", "ray", args.workers, False),
                    (f"ray, {args.workers} CPUs, running", "ray", args.workers, True)]
    init_s = []
    for rep_i in range(args.repeat):
        for label, executor, workers, warm in configs:
            r = recipe.with_paths(store=tmp / f"{label}-{rep_i}" / "store", work_dir=tmp / f"{label}-{rep_i}" / "work")
            if warm:
                t = time.perf_counter()
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
                init_s.append(time.perf_counter() - t)
            try:
                t0 = time.perf_counter()
                rep = run_pipeline(r, executor=executor, workers=workers)
                wall = time.perf_counter() - t0
            finally:
                if warm:
                    ray.shutdown()
            assert rep.store is not None and len(rep.built) == args.scenes, [rep.results[s].reason for s in rep.failed]
            if label not in runs or wall < runs[label]["wall"]:
                runs[label] = {"wall": wall, "per_scene": wall / args.scenes, "store": rep.store,
                               "tasks": rep.timings_s["scenes"], "merge": rep.timings_s.get("merge", 0.0)}
    print(f"best of {args.repeat} runs each:")
    for label, v in runs.items():
        print(f"{label:<34} {v['wall']:7.1f} s  {v['per_scene']:6.2f} s/scene  {60 / v['per_scene']:6.1f} scenes/min"
              f"  (tasks {v['tasks']:.1f} s, merge+publish {v['merge']:.1f} s)")
    pool = runs[f"pool, {args.workers} workers"]
    print(f"speed-up {args.workers} workers vs 1:            {runs['pool, 1 worker']['wall'] / pool['wall']:.2f}x")
    if init_s:
        print(f"ray.init (local, {args.workers} CPUs):            {min(init_s):7.1f} s")
    for label in [c[0] for c in configs if c[1] == "ray"]:
        over = runs[label]["per_scene"] - pool["per_scene"]
        print(f"ray overhead, {label[5:]:<20} {over:+7.2f} s/scene  ({100 * over / pool['per_scene']:+.0f} % vs the pool)")

    ref = tree_sha256(runs["pool, 1 worker"]["store"])
    same = all(tree_sha256(v["store"]) == ref for v in runs.values())
    print(f"stores identical across runs ({len(ref)} files): {'yes' if same else 'NO'}; "
          f"load average at the end {os.getloadavg()[0]:.1f}")
    if not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    if not same:
        sys.exit(1)


if __name__ == "__main__":  # the process pool spawns workers that import this file
    main()
