"""Inference: one plan per observation, DDIM with a chosen number of steps and no selector
(SIDP), or NavDP's generate-then-filter (DDPM 10 steps, 16 samples, ranked by the critic)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sidp_train.data import label_to_path
from sidp_train.policy import NavPolicy, repeat_context
from sidp_train.scheduler import DiffusionSchedule, ddim_timesteps


@dataclass(frozen=True)
class PlanConfig:
    method: str = "ddim"  # "ddim" (SIDP: one sample, no selector) or "navdp" (DDPM + critic)
    ddim_steps: int = 5  # 3-10 (the paper's sweet spot: 5)
    navdp_samples: int = 16

    def __post_init__(self):
        if self.method not in ("ddim", "navdp"):
            raise ValueError(f"method must be 'ddim' or 'navdp', got {self.method!r}")
        if not 1 <= self.ddim_steps <= 10:
            raise ValueError(f"ddim_steps must be in 1..10, got {self.ddim_steps}")
        if self.navdp_samples < 1:
            raise ValueError(f"navdp_samples must be >= 1, got {self.navdp_samples}")


@torch.no_grad()
def sample_labels(model: NavPolicy, rgb: Tensor, depth: Tensor, goal: Tensor, no_goal: Tensor, n: int,
                  method: str, ddim_steps: int = 5, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """n samples per observation: (B, n, H, 3) labels, and the (B, T, C) context."""
    sched = DiffusionSchedule()
    B = rgb.shape[0]
    ctx = model.encode(rgb, depth)
    ctx_n, goal_n, ng_n = repeat_context(ctx, n), goal.repeat_interleave(n, 0), no_goal.repeat_interleave(n, 0)

    def eps_fn(x, t):
        return model.predict_noise(x, t, ctx_n, goal_n, ng_n)

    steps = list(range(sched.num_train_timesteps - 1, -1, -1)) if method == "ddpm" else ddim_timesteps(ddim_steps)
    x = sched.sample(eps_fn, (B * n, model.horizon, model.action_dim), steps, method=method, generator=generator,
                     device=rgb.device)
    return x.reshape(B, n, model.horizon, model.action_dim), ctx


@torch.no_grad()
def plan(model: NavPolicy, rgb: Tensor, depth: Tensor, goal: Tensor, no_goal: Tensor, cfg: PlanConfig,
         generator: torch.Generator | None = None) -> Tensor:
    """One trajectory per observation: (B, H, 3) waypoints [x_m, y_m, theta] in the start frame."""
    if cfg.method == "ddim":
        labels, _ = sample_labels(model, rgb, depth, goal, no_goal, 1, "ddim", cfg.ddim_steps, generator)
        return label_to_path(labels[:, 0])
    labels, ctx = sample_labels(model, rgb, depth, goal, no_goal, cfg.navdp_samples, "ddpm", generator=generator)
    paths = label_to_path(labels)
    best = model.critic(ctx, paths).argmax(dim=1)
    return paths[torch.arange(paths.shape[0]), best]
