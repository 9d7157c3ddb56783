"""It must learn: imitation pre-training, then SIDP fine-tuning, evaluated on held-out scenes.

    python benchmarks/bench_learning.py --work /tmp/learn [--imitation-steps 1500] [--sidp-steps 150]

Builds two stores from the synthetic generator with different seeds (train: --train-scenes,
held-out: --test-scenes), trains the small CPU policy by imitation on the expert paths,
fine-tunes it with SIDP from that checkpoint, and prints the one-shot benchmark (SR, SPL,
CR, DTG, EA) of both on the held-out scenes, with the time each part took.

Defaults are the paper's (Table I literal reward, Algorithm 1 without an expert term). The
deviations that the synthetic benchmark needs are options: ``--collision-mode terminal``
(a path is scored up to its crash, sidp_train/reward.py) and ``--sidp-imitation-weight``
(an expert-loss anchor against the self-imitation contraction, sidp_train/train.py).
``--eval-episodes 1000`` evaluates every held-out goal within 4.5 m (901 with the defaults);
the default 150 gives SR to +-0.02 (one standard error), too coarse to compare policies.
``--control`` also trains and evaluates imitation continued from the same checkpoint for the
same steps, lr schedule, seed and expert batch (``--sidp-imitation-batch``) as SIDP's anchor, so
that the gain SIDP owes to its self-imitation term, not to the extra expert steps, is visible.

Measured (2-core CPU, one thread per run; 6 train + 2 held-out scenes, 901 held-out goals x
eval seeds 0 and 1, DDIM 5; mean +- SE over SIDP seeds 0, 1, 2)::

    python benchmarks/bench_learning.py --work /tmp/learn --imitation-steps 1200 --sidp-steps 300 \
        --sidp-lr 5e-5 --collision-mode terminal --sidp-imitation-weight 1.0 --sidp-imitation-batch 16 \
        --tau-max 8 --n-candidates 32 --eval-episodes 1000 --eval-seeds 0 1 --control --threads 1 --seed S

    imitation (1200 steps)          SR 0.051          SPL 0.047  CR 0.651  DTG 1.13  EA 2.39
    SIDP, 300 steps                 SR 0.095 +- 0.006 SPL 0.090  CR 0.655  DTG 0.97  EA 1.80
    control (imitation continued)   SR 0.055 +- 0.004 SPL 0.051  CR 0.621  DTG 1.14  EA 2.08

SIDP - control: +0.040 +- 0.010 SR (ahead on 3/3 seeds; lr 1e-4: +0.039 +- 0.013, 3/3). About
19 min per seed (SIDP 11 min, control 1 min, evaluation of 13 checkpoints 6 min) with two runs
in parallel; imitation 1200 steps took 20 min once (2 threads, shared machine). The gain needs
250-300 steps (at 150 it is within noise); the collision rate does not fall and the spread of
the samples (EA) narrows. With the paper-literal defaults SIDP did not beat imitation here
(SR 0.047 vs 0.053 at 150 steps).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from dataclasses import asdict
from pathlib import Path

from sidp_train.selfimitation import SelfImitationConfig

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
    ap.add_argument("--imitation-dir", default="imitation", help="run folder name under <work>/runs")
    ap.add_argument("--sidp-steps", type=int, default=150)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--sidp-batch-size", type=int, default=8)
    ap.add_argument("--eval-episodes", type=int, default=150)
    ap.add_argument("--eval-seeds", type=int, nargs="+", default=[0],
                    help="evaluation seeds (DDIM start noise); figures are the mean over them")
    ap.add_argument("--sidp-lr", type=float, default=1e-4)
    ap.add_argument("--sidp-warmup", type=int, default=10)
    ap.add_argument("--progress-normalised", action="store_true",
                    help="progress / d_init (collisions then outweigh progress; Table I's literal form does not)")
    ap.add_argument("--collision-mode", choices=("penalty", "terminal"), default="penalty",
                    help="penalty: Table I literal; terminal: a path ends at its crash (see sidp_train/reward.py)")
    ap.add_argument("--n-candidates", type=int, default=SelfImitationConfig.n_candidates)
    ap.add_argument("--top-k", type=int, default=SelfImitationConfig.top_k)
    ap.add_argument("--tau", type=float, default=SelfImitationConfig.tau)
    ap.add_argument("--tau-max", type=float, default=SelfImitationConfig.tau_max)
    ap.add_argument("--tau-range", type=float, default=SelfImitationConfig.tau_range)
    ap.add_argument("--agnostic-share", type=float, default=SelfImitationConfig.agnostic_share)
    ap.add_argument("--candidate-sampler", choices=("ddpm", "ddim"), default="ddpm")
    ap.add_argument("--sidp-imitation-weight", type=float, default=0.0,
                    help="expert-loss anchor added to each SIDP step (0 = the paper's Algorithm 1; see TrainConfig)")
    ap.add_argument("--sidp-imitation-batch", type=int, default=16)
    ap.add_argument("--sidp-tag", default=None, help="SIDP run folder name under <work>/runs (default from the options)")
    ap.add_argument("--eval-every-checkpoint", action="store_true", help="also evaluate every SIDP checkpoint")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    ap.add_argument("--reuse-imitation", action="store_true", help="keep an imitation run already in --work")
    ap.add_argument("--freeze-encoder", action="store_true", help="SIDP fine-tunes the decoder only")
    ap.add_argument("--seed", type=int, default=0, help="SIDP run seed")
    ap.add_argument("--control", action="store_true",
                    help="also continue imitation from the same checkpoint for --sidp-steps steps with --sidp-lr, "
                         "--sidp-warmup, --seed and batch --sidp-imitation-batch (SIDP's expert anchor without its "
                         "self-imitation term); run folder <tag>_control, printed as a third row")
    args = ap.parse_args()

    import shutil

    import numpy as np
    import torch

    from sidp_train.evaluate import EvalConfig, evaluate
    from sidp_train.reward import RewardConfig
    from sidp_train.train import TrainConfig, latest_checkpoint, train

    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    train_store = build_store(args.work / "train", args.train_scenes, args.episodes, 100, args.voxel_size_m, 4, 8)
    test_store = build_store(args.work / "test", args.test_scenes, args.episodes, 200, args.voxel_size_m, 8, 8)
    t_data = time.perf_counter() - t0
    print(f"data: {args.train_scenes} train + {args.test_scenes} held-out scenes in {t_data:.0f} s")

    t = time.perf_counter()
    im_dir = args.work / "runs" / args.imitation_dir
    if not (args.reuse_imitation and latest_checkpoint(im_dir)):
        shutil.rmtree(im_dir, ignore_errors=True)
        train(TrainConfig(store=str(train_store), out_dir=str(im_dir), mode="imitation", steps=args.imitation_steps,
                          batch_size=args.batch_size, lr=3e-4, warmup_steps=50, ckpt_every=500), progress=False)
    t_im = time.perf_counter() - t
    im_ck = latest_checkpoint(im_dir)

    reward = RewardConfig(progress_normalised=args.progress_normalised, collision_mode=args.collision_mode)
    sidp = SelfImitationConfig(n_candidates=args.n_candidates, top_k=args.top_k, tau=args.tau, tau_max=args.tau_max,
                               tau_range=args.tau_range, agnostic_share=args.agnostic_share)
    tag = args.sidp_tag or ("sidp" + ("_norm" if args.progress_normalised else "") +
                            ("_terminal" if args.collision_mode == "terminal" else "") +
                            (f"_il{args.sidp_imitation_weight:g}" if args.sidp_imitation_weight > 0 else "") +
                            ("_frozen" if args.freeze_encoder else ""))
    si_dir = args.work / "runs" / tag
    t = time.perf_counter()
    shutil.rmtree(si_dir, ignore_errors=True)
    train(TrainConfig(store=str(train_store), out_dir=str(si_dir), mode="sidp", steps=args.sidp_steps,
                      batch_size=args.sidp_batch_size, lr=args.sidp_lr, warmup_steps=args.sidp_warmup, ckpt_every=50,
                      init_checkpoint=str(im_ck), seed=args.seed, candidate_sampler=args.candidate_sampler,
                      sidp_imitation_weight=args.sidp_imitation_weight, sidp_imitation_batch=args.sidp_imitation_batch,
                      sidp=asdict(sidp), freeze_encoder=args.freeze_encoder, reward=asdict(reward)), progress=False)
    t_si = time.perf_counter() - t
    si_ck = latest_checkpoint(si_dir)

    t_ctl, ctl_dir, ctl_ck = None, None, None
    if args.control:
        ctl_dir = args.work / "runs" / f"{tag}_control"
        t = time.perf_counter()
        shutil.rmtree(ctl_dir, ignore_errors=True)
        train(TrainConfig(store=str(train_store), out_dir=str(ctl_dir), mode="imitation", steps=args.sidp_steps,
                          batch_size=args.sidp_imitation_batch, lr=args.sidp_lr, warmup_steps=args.sidp_warmup,
                          ckpt_every=50, init_checkpoint=str(im_ck), seed=args.seed, freeze_encoder=args.freeze_encoder,
                          reward=asdict(reward)), progress=False)
        t_ctl = time.perf_counter() - t
        ctl_ck = latest_checkpoint(ctl_dir)

    def run_eval(ck) -> dict:
        t = time.perf_counter()
        per = [evaluate(EvalConfig(store=str(test_store), checkpoint=str(ck), max_episodes=args.eval_episodes, rsr=False,
                                   seed=sd)) for sd in args.eval_seeds]
        res = {k: float(np.mean([r[k] for r in per])) for k in ("SR", "SPL", "CR", "DTG", "EA")}
        res.update(episodes=per[0]["episodes"], seeds=list(args.eval_seeds), method=per[0]["method"],
                   ddim_steps=per[0]["ddim_steps"], per_seed_SR=[r["SR"] for r in per],
                   eval_seconds=time.perf_counter() - t)
        return res

    def run_rows(label: str, run_dir: Path, final, final_name: str) -> list:
        """(name, checkpoint) rows of one run: its intermediate checkpoints if asked, then the last."""
        rows_ = []
        if args.eval_every_checkpoint:
            rows_ = [(f"{label} step {c.stem[5:].lstrip('0')}", c)
                     for c in sorted((run_dir / "checkpoints").glob("step_*.pt")) if c != final]
        return rows_ + [(final_name, final)]

    rows = {}
    ckpts = [("imitation (NavDP-style)", im_ck)] + run_rows("SIDP", si_dir, si_ck, "SIDP fine-tuned")
    if args.control:
        ckpts += run_rows("control", ctl_dir, ctl_ck, "control (imitation cont.)")
    for name, ck in ckpts:
        rows[name] = run_eval(ck)
    print(f"training: imitation {args.imitation_steps} steps in {t_im:.0f} s; SIDP {args.sidp_steps} steps in {t_si:.0f} s"
          + (f"; control {args.sidp_steps} steps in {t_ctl:.0f} s" if args.control else ""))
    r0 = rows["imitation (NavDP-style)"]
    print(f"{'policy':26s} {'SR':>6s} {'SPL':>6s} {'CR':>6s} {'DTG':>6s} {'EA':>6s}  "
          f"(held-out, {r0['episodes']} episodes x {len(args.eval_seeds)} seeds, DDIM 5)")
    for name, r in rows.items():
        print(f"{name:26s} {r['SR']:6.3f} {r['SPL']:6.3f} {r['CR']:6.3f} {r['DTG']:6.2f} {r['EA']:6.2f}")
    out = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
           "seconds": {"data": t_data, "imitation": t_im, "sidp": t_si, **({"control": t_ctl} if args.control else {})},
           "rows": rows}
    (args.work / f"learning_{tag}.json").write_text(json.dumps(out, indent=2))
    # learning.json holds the latest run's rows; runs in parallel (distinct --sidp-tag) each
    # keep their own learning_<tag>.json, and the rename keeps learning.json whole.
    tmp = args.work / f".learning.json.{os.getpid()}"
    tmp.write_text(json.dumps(rows, indent=2))
    os.replace(tmp, args.work / "learning.json")


if __name__ == "__main__":
    main()
