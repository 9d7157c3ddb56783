"""``sidp-train``: commands over a scene store (read-only)."""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from sidp_data.cli import cli_errors

app = typer.Typer(no_args_is_help=True, add_completion=False, help="SIDP training, evaluation and inference over a scene store.")
out = Console(width=None if Console().is_terminal else 140)


@app.callback()
def _root() -> None:
    """SIDP training, evaluation and inference over a scene store."""
warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")


@app.command()
@cli_errors
def inspect(
    store: Path = typer.Argument(..., help="Store folder."),
    batch_size: int = typer.Option(8, help="Batch size for the loader throughput figure."),
    batches: int = typer.Option(4, help="How many batches to time."),
):
    """Load training samples as the policy sees them (letterboxed 224x224, depth clipped to 0.1-5 m) and print shapes and loader speed."""
    import torch

    from sidp_data.store import Store
    from sidp_train.data import StartDataset

    ds = StartDataset(Store.open(store))
    if len(ds) == 0:
        raise typer.BadParameter("store holds no starts")
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    n = 0
    for b, batch in enumerate(loader):
        if b == 0:
            for k, v in batch.items():
                if isinstance(v, torch.Tensor):
                    out.print(f"{k:12s} {tuple(v.shape)} {v.dtype}")
        n += len(batch["start_id"])
        if b + 1 >= batches:
            break
    dt = time.perf_counter() - t0
    out.print(f"{len(ds)} starts in {len(ds.store.scenes)} scenes; loaded {n} samples in {dt:.2f} s ({n / dt:.1f} samples/s)")


@app.command()
@cli_errors
def run(
    store: Path = typer.Option(..., "--store", help="Scene store (read only) with ESDF, goals and geodesic fields."),
    out: Path = typer.Option(..., "--out", help="Run folder: config.json, metrics.jsonl, tensorboard/, checkpoints/."),
    mode: str = typer.Option("sidp", help="sidp (self-imitation fine-tuning) or imitation (NavDP-style pre-training)."),
    steps: int = typer.Option(100, help="Optimiser steps."),
    batch_size: int = typer.Option(8, help="Scenarios (sidp) or starts (imitation) per step."),
    lr: float = typer.Option(1e-4, help="Adam learning rate (NavDP: 1e-4)."),
    seed: int = typer.Option(0, help="Seed."),
    init_checkpoint: Optional[Path] = typer.Option(None, help="Start from these weights (e.g. an imitation run's checkpoint)."),
    scene: Optional[list[str]] = typer.Option(None, help="Train scene (repeatable); default all."),
    n_candidates: int = typer.Option(16, help="N: candidates sampled per scenario."),
    top_k: int = typer.Option(4, help="k: candidates kept (1 <= k <= N)."),
    tau: float = typer.Option(1.0, help="Softmax temperature over the top-k rewards (> 0)."),
    tau_max: float = typer.Option(0.0, help="Curriculum: admit a scenario only if its best reward >= tau_max."),
    tau_range: float = typer.Option(1.0, help="Curriculum: admit only if reward max - min >= tau_range."),
    agnostic_share: float = typer.Option(0.25, help="Share of goal-agnostic scenarios (no-goal embedding, uniform weights)."),
    ckpt_every: int = typer.Option(50, help="Checkpoint every this many steps (and at the end)."),
    device: str = typer.Option("cpu", help="torch device (cuda under torchrun uses LOCAL_RANK)."),
    no_resume: bool = typer.Option(False, help="Ignore checkpoints already in --out."),
    freeze_encoder: bool = typer.Option(False, help="Keep the observation encoder fixed (train the decoder only)."),
    collision_mode: str = typer.Option("penalty", help="Reward: penalty (Table I literal) or terminal (a path is scored "
                                       "up to its crash and never docks; see sidp_train/reward.py)."),
    sidp_imitation_weight: float = typer.Option(0.0, help="Weight of an expert (imitation) loss added to every SIDP "
                                                "step, against the self-imitation contraction; 0 = the paper."),
    sidp_imitation_batch: int = typer.Option(8, help="Starts per step for that expert loss."),
):
    """Train: imitation pre-training or SIDP fine-tuning (torchrun --nproc_per_node G for several GPUs)."""
    import os

    from sidp_train.reward import RewardConfig
    from sidp_train.selfimitation import SelfImitationConfig
    from sidp_train.train import TrainConfig, train

    if device == "cuda" and "LOCAL_RANK" in os.environ:
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    sidp = SelfImitationConfig(n_candidates=n_candidates, top_k=top_k, tau=tau, tau_max=tau_max, tau_range=tau_range,
                               agnostic_share=agnostic_share)
    from dataclasses import asdict

    cfg = TrainConfig(store=str(store), out_dir=str(out), mode=mode, steps=steps, batch_size=batch_size, lr=lr, seed=seed,
                      init_checkpoint=str(init_checkpoint) if init_checkpoint else None, scenes=tuple(scene or ()),
                      sidp=asdict(sidp), ckpt_every=ckpt_every, device=device, resume=not no_resume,
                      freeze_encoder=freeze_encoder, sidp_imitation_weight=sidp_imitation_weight,
                      sidp_imitation_batch=sidp_imitation_batch, reward=asdict(RewardConfig(collision_mode=collision_mode)))
    last = train(cfg)
    out.mkdir(parents=True, exist_ok=True)
    shown = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in last.items()}
    console_out = Console(width=140)
    console_out.print(f"finished {steps} steps in {out}: {shown}", highlight=False)


@app.command("eval")
@cli_errors
def eval_cmd(
    store: Path = typer.Option(..., "--store", help="Scene store with goals (the held-out scenes)."),
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Checkpoint to evaluate."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for eval.json and eval.csv (default: next to the checkpoint)."),
    scene: Optional[list[str]] = typer.Option(None, help="Scene (repeatable); default all."),
    method: str = typer.Option("ddim", help="ddim (one sample, no selector) or navdp (DDPM 10 steps, 16 samples, critic)."),
    ddim_steps: int = typer.Option(5, help="DDIM steps (3-10)."),
    max_episodes: int = typer.Option(200, help="At most this many start-goal pairs."),
    max_geodesic_m: float = typer.Option(4.5, help="Only goals this close (one-shot reach of 24 waypoints)."),
    success_radius_m: float = typer.Option(0.5, help="SR radius (paper 0.5 m; NavDP's closed-loop benchmark 1.5 m)."),
    no_rsr: bool = typer.Option(False, help="Skip the corruption sweep (RSR)."),
    rsr_episodes: int = typer.Option(50, help="Episodes for each corruption and severity."),
    seed: int = typer.Option(0, help="Seed."),
):
    """The paper's one-shot benchmark: SR, SPL, CR, DTG, EA and RSR; prints a table, writes CSV and JSON."""
    from rich.table import Table

    from sidp_train.evaluate import EvalConfig, evaluate, write_results

    cfg = EvalConfig(store=str(store), checkpoint=str(checkpoint), scenes=tuple(scene or ()), method=method,
                     ddim_steps=ddim_steps, max_episodes=max_episodes, max_geodesic_m=max_geodesic_m,
                     success_radius_m=success_radius_m, rsr=not no_rsr, rsr_episodes=rsr_episodes, seed=seed)
    res = evaluate(cfg)
    Console(width=140).print(f"{checkpoint} on {store}: {res['episodes']} episodes, {method}", highlight=False)
    t = Table("metric", "value")
    for k in ("SR", "SPL", "CR", "DTG", "EA", "RSR"):
        if k in res:
            t.add_row(k, f"{res[k]:.3f}")
    Console(width=140).print(t)
    j, c = write_results(res, out or Path(checkpoint).parent)
    Console(width=140).print(f"wrote {j} and {c}")


@app.command()
@cli_errors
def plan(
    store: Path = typer.Option(..., "--store", help="Scene store."),
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Policy checkpoint."),
    scene: str = typer.Option(..., "--scene", help="Scene id."),
    start: int = typer.Option(0, "--start", help="Start observation id."),
    goal: Optional[str] = typer.Option(None, help="Point goal 'x,y' in the start frame (m); default: no goal."),
    steps: int = typer.Option(5, help="DDIM steps (3-10)."),
    navdp: bool = typer.Option(False, help="NavDP-style instead: DDPM 10 steps, 16 samples, ranked by the critic."),
    picture: Optional[Path] = typer.Option(None, help="PNG of the sampled paths over the ESDF slice."),
    samples: int = typer.Option(16, help="Paths drawn in the picture (the plan itself is one inference)."),
):
    """One inference for one observation; prints the waypoints and the latency."""
    import numpy as np
    import torch

    from sidp_data.store import Store
    from sidp_train.inference import PlanConfig, plan as do_plan, sample_labels
    from sidp_train.data import label_to_path
    from sidp_train.train import policy_from_checkpoint
    from sidp_train.world import World

    st = Store.open(store)
    model, _ = policy_from_checkpoint(checkpoint)
    model.eval()
    world = World(st, [scene], need_goals=False)
    rgb, depth = world.batch_observations([(scene, start)])
    if goal:
        gx, gy = (float(v) for v in goal.split(","))
        g, ng = torch.tensor([[gx, gy, 0.0]]), torch.tensor([False])
    else:
        g, ng = torch.zeros(1, 3), torch.tensor([True])
    cfg = PlanConfig(method="navdp" if navdp else "ddim", ddim_steps=steps)
    do_plan(model, rgb, depth, g, ng, cfg)  # warm-up
    t0 = time.perf_counter()
    path = do_plan(model, rgb, depth, g, ng, cfg)[0].numpy()
    ms = (time.perf_counter() - t0) * 1e3
    con = Console(width=140)
    con.print(f"{cfg.method} ({'DDPM 10 steps, 16 samples + critic' if navdp else f'DDIM {steps} steps, 1 sample'}): {ms:.1f} ms")
    con.print("waypoints (start frame, m / rad):\n" + np.array2string(path, precision=3, suppress_small=True), highlight=False)
    if picture:
        from sidp_train.plots import plan_picture

        labels, _ = sample_labels(model, rgb, depth, g, ng, samples, "ddim" if not navdp else "ddpm", steps)
        plan_picture(st, scene, world.start_pose(scene, start), label_to_path(labels[0]).numpy(), path, picture,
                     goal_start=(g[0, :2].numpy() if goal else None))
        con.print(f"wrote {picture}")


def main() -> None:
    app()
if __name__ == "__main__":
    main()
