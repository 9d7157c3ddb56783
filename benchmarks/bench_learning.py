"""It must learn: imitation pre-training, then SIDP fine-tuning, evaluated on held-out scenes.

    python benchmarks/bench_learning.py --work /tmp/learn [--imitation-steps 1500] [--sidp-steps 150]

Builds two stores from the synthetic generator with different seeds (train: --train-scenes,
held-out: --test-scenes), trains the small CPU policy by imitation on the expert paths,
fine-tunes it with SIDP from that checkpoint, and prints the one-shot benchmark (SR, SPL,
CR, DTG, EA) of both on the held-out scenes, with the time each part took.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from dataclasses import asdict
from pathlib import Path

warnings.filterwarnings("ignore", message="Consolidated metadata")


def build_store(root: Path, scenes: int, episodes: int, seed: int, voxel: float, start_every: int, goals_per_start: int):
    from sidp_data.goals import GoalConfig, sample_goals
    from sidp_data.ingest import ImportConfig, import_episodes
    from sidp_data.maps import MapsConfig, build_esdf
    from sidp_data.synth import SynthConfig, synthesize

    if (root / "store" / "goals").is_dir():
        return root / "store"
    synthesize(root / "src", SynthConfig(scenes=scenes, episodes_per_scene=episodes, seed=seed, path_length_m=(4.0, 9.0)))
    import_episodes(root / "src", root / "store", ImportConfig(start_every=start_every), overwrite=True)
    build_esdf(root / "store", MapsConfig(voxel_size_m=voxel))
    # One-shot reach is ~4.8 m: train and evaluate on goals a trajectory can reach.
    sample_goals(root / "store", GoalConfig(goals_per_start=goals_per_start, mix=(("easy", 0.6), ("medium", 0.4)),
                                             max_geodesic_m=6.0, agnostic_per_start=2, seed=seed))
    return root / "store"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=Path("/tmp/sidp_learning"))
    ap.add_argument("--train-scenes", type=int, default=6)
    ap.add_argument("--test-scenes", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--voxel-size-m", type=float, default=0.1)
    ap.add_argument("--imitation-steps", type=int, default=1500)
    ap.add_argument("--sidp-steps", type=int, default=150)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--sidp-batch-size", type=int, default=8)
    ap.add_argument("--eval-episodes", type=int, default=150)
    ap.add_argument("--sidp-lr", type=float, default=1e-4)
    ap.add_argument("--progress-normalised", action="store_true",
                    help="progress / d_init (collisions then outweigh progress; Table I's literal form does not)")
    ap.add_argument("--reuse-imitation", action="store_true", help="keep an imitation run already in --work")
    ap.add_argument("--freeze-encoder", action="store_true", help="SIDP fine-tunes the decoder only")
    args = ap.parse_args()

    from sidp_train.evaluate import EvalConfig, evaluate
    from sidp_train.reward import RewardConfig
    from sidp_train.selfimitation import SelfImitationConfig
    from sidp_train.train import TrainConfig, latest_checkpoint, train

    t0 = time.perf_counter()
    train_store = build_store(args.work / "train", args.train_scenes, args.episodes, 100, args.voxel_size_m, 4, 8)
    test_store = build_store(args.work / "test", args.test_scenes, args.episodes, 200, args.voxel_size_m, 8, 8)
    t_data = time.perf_counter() - t0
    print(f"data: {args.train_scenes} train + {args.test_scenes} held-out scenes in {t_data:.0f} s")

    t = time.perf_counter()
    im_dir = args.work / "runs" / "imitation"
    if not (args.reuse_imitation and latest_checkpoint(im_dir)):
        train(TrainConfig(store=str(train_store), out_dir=str(im_dir), mode="imitation", steps=args.imitation_steps,
                          batch_size=args.batch_size, lr=3e-4, warmup_steps=50, ckpt_every=500), progress=False)
    t_im = time.perf_counter() - t
    im_ck = latest_checkpoint(im_dir)

    t = time.perf_counter()
    si_dir = args.work / "runs" / ("sidp" + ("_norm" if args.progress_normalised else "") + ("_frozen" if args.freeze_encoder else ""))
    import shutil

    shutil.rmtree(si_dir, ignore_errors=True)
    train(TrainConfig(store=str(train_store), out_dir=str(si_dir), mode="sidp", steps=args.sidp_steps,
                      batch_size=args.sidp_batch_size, lr=args.sidp_lr, warmup_steps=10, ckpt_every=50, init_checkpoint=str(im_ck),
                      sidp=asdict(SelfImitationConfig()), freeze_encoder=args.freeze_encoder,
                      reward=asdict(RewardConfig(progress_normalised=args.progress_normalised))), progress=False)
    t_si = time.perf_counter() - t
    si_ck = latest_checkpoint(si_dir)

    rows = {}
    for name, ck in (("imitation (NavDP-style)", im_ck), ("SIDP fine-tuned", si_ck)):
        t = time.perf_counter()
        res = evaluate(EvalConfig(store=str(test_store), checkpoint=str(ck), max_episodes=args.eval_episodes, rsr=False))
        res["eval_seconds"] = time.perf_counter() - t
        rows[name] = res
    print(f"training: imitation {args.imitation_steps} steps in {t_im:.0f} s; SIDP {args.sidp_steps} steps in {t_si:.0f} s")
    print(f"{'policy':26s} {'SR':>6s} {'SPL':>6s} {'CR':>6s} {'DTG':>6s} {'EA':>6s}  (held-out, {rows[name]['episodes']} episodes, DDIM 5)")
    for name, r in rows.items():
        print(f"{name:26s} {r['SR']:6.3f} {r['SPL']:6.3f} {r['CR']:6.3f} {r['DTG']:6.2f} {r['EA']:6.2f}")
    (args.work / "learning.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
