"""Training and inference figures with the small policy.

    python benchmarks/bench_train.py [--store STORE] [--scenarios 64] [--candidates 16]

1. Reward evaluation for a batch of 64 scenarios x 16 candidates x 24 waypoints, as a share
   of one full SIDP training step (sampling + reward + weighted loss + backward + Adam).
2. Inference latency, same network: DDIM 5 steps with one sample and no selector (SIDP)
   against DDPM 10 steps with 16 samples ranked by the critic (NavDP); the ratio.
Without --store a small synthetic store is built first.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from dataclasses import asdict
from pathlib import Path

warnings.filterwarnings("ignore", message="Consolidated metadata")


def demo_store() -> Path:
    from sidp_data.goals import GoalConfig, sample_goals
    from sidp_data.ingest import ImportConfig, import_episodes
    from sidp_data.maps import MapsConfig, build_esdf
    from sidp_data.synth import SynthConfig, synthesize

    work = Path(tempfile.mkdtemp(prefix="bench_train_"))
    synthesize(work / "src", SynthConfig(scenes=2, episodes_per_scene=3, seed=5))
    import_episodes(work / "src", work / "store", ImportConfig(start_every=8))
    build_esdf(work / "store", MapsConfig(voxel_size_m=0.05))
    sample_goals(work / "store", GoalConfig(goals_per_start=8, seed=0))
    return work / "store"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--scenarios", type=int, default=64)
    ap.add_argument("--candidates", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import torch

    from sidp_train.inference import PlanConfig, plan
    from sidp_train.selfimitation import SelfImitationConfig
    from sidp_train.train import TrainConfig, Trainer

    store = args.store or demo_store()
    cfg = TrainConfig(store=str(store), out_dir=tempfile.mkdtemp(prefix="bench_train_run_"), batch_size=args.scenarios,
                      steps=100, resume=False, sidp=asdict(SelfImitationConfig(n_candidates=args.candidates, top_k=4,
                                                                              tau_max=-1e9, tau_range=0.0)))
    tr = Trainer(cfg, progress=False)
    step_s, reward_s = [], []
    for _ in range(args.repeats + 1):
        scen = tr._sidp_batch()
        t = time.perf_counter()
        stats = tr.sidp_step(scen)
        loss = stats.pop("loss")
        tr.optimizer.zero_grad()
        loss.backward()
        tr.optimizer.step()
        step_s.append(time.perf_counter() - t)
        reward_s.append(stats["reward_seconds"])
    step, rew = sum(step_s[1:]) / args.repeats, sum(reward_s[1:]) / args.repeats
    print(f"SIDP step, {args.scenarios} scenarios x {args.candidates} candidates x 24 waypoints: {step:.2f} s; "
          f"reward {rew * 1e3:.1f} ms = {100 * rew / step:.1f} % of the step (torch threads {torch.get_num_threads()})")

    model = tr.model.eval()
    scen = tr._sidp_batch()[:1]
    rgb, depth, goal, no_goal = tr._policy_inputs(scen)
    methods = (("ddim5", PlanConfig(method="ddim", ddim_steps=5)), ("navdp", PlanConfig(method="navdp")))
    for _, pc in methods:  # warm-up
        for _ in range(3):
            plan(model, rgb, depth, goal, no_goal, pc)
    # Interleaved rounds, best round per method: a shared machine's load shifts during the run,
    # and timing one method after the other would charge a load spike to one of them only.
    res = {name: float("inf") for name, _ in methods}
    for _ in range(6):
        for name, pc in methods:
            t = time.perf_counter()
            n = 10
            for _ in range(n):
                plan(model, rgb, depth, goal, no_goal, pc)
            res[name] = min(res[name], (time.perf_counter() - t) / n)
    print(f"inference, one observation: DDIM 5 steps x 1 sample {res['ddim5'] * 1e3:.1f} ms; DDPM 10 steps x 16 samples + critic "
          f"{res['navdp'] * 1e3:.1f} ms; speed-up {res['navdp'] / res['ddim5']:.2f}x (paper, Jetson: 2.48x)")


if __name__ == "__main__":
    main()
