"""Reward-guided self-imitation: top-k importance weights, curriculum gate, weighted loss.

Paper references (SIDP, Sec. "Self-Imitated Diffusion Policy" and "Complementary
Learning Strategies"):

- Importance weights (boxed eq. after "top-k truncation"): keep the k highest-reward of
  N candidates and weight them ``w_i = exp(r_i / tau) / sum_j exp(r_j / tau)`` over those k.
- Loss (boxed L_SIDP): ``sum_i w_i E_{t, eps} || eps - eps_theta(a_i^{t}, t, s) ||^2``.
- Goal-agnostic exploration: the goal is replaced by the no-goal embedding "with importance
  weights ... set to uniform" (``uniform_weights``).
- Curriculum: a scenario is admitted iff ``R_max >= tau_max and R_range >= tau_range``.

Glossary: B scenarios, N candidates per scenario, k kept candidates, H waypoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "SelfImitationConfig",
    "curriculum_admit",
    "effective_sample_size",
    "topk_softmax_weights",
    "uniform_weights",
    "weighted_epsilon_loss",
]


def _check_rewards(rewards: Tensor) -> None:
    if rewards.dim() != 2:
        raise ValueError(f"rewards must have shape (B, N), got {tuple(rewards.shape)}")
    if not bool(torch.isfinite(rewards).all()):
        # topk ranks NaN above everything and softmax turns it into NaN weights.
        raise ValueError("rewards must be finite; compute_reward never returns inf/NaN, so check the caller")


def topk_softmax_weights(rewards: Tensor, k: int, tau: float) -> tuple[Tensor, Tensor]:
    """Indices of the k best candidates and their softmax(r / tau) weights.

    Args:
        rewards: (B, N) float, reward units.
        k: 1 <= k <= N.
        tau: temperature > 0 (paper: tau = 1.0 is best).
    Returns:
        idx: (B, k) long, candidate indices in descending reward order (ties: torch.topk's order).
        weights: (B, k) float, rewards' dtype, rows sum to 1. softmax subtracts the row
            maximum, so any finite reward scale is safe.
    """
    _check_rewards(rewards)
    n = rewards.shape[1]
    if isinstance(k, bool) or int(k) != k or not 1 <= k <= n:
        raise ValueError(f"k must be an integer in [1, N={n}], got {k!r}")
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be a positive finite number, got {tau!r}")
    values, idx = torch.topk(rewards, int(k), dim=1, largest=True, sorted=True)
    return idx, torch.softmax(values / tau, dim=1)


def uniform_weights(batch: int, k: int, *, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """(B, k) weights 1 / k: goal-agnostic episodes (paper: "importance weights ... set to uniform")."""
    if int(batch) != batch or batch < 0:
        raise ValueError(f"batch must be a non-negative integer, got {batch!r}")
    if int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    return torch.full((int(batch), int(k)), 1.0 / int(k), dtype=dtype, device=device)


def effective_sample_size(weights: Tensor) -> Tensor:
    """Kish's effective sample size ``1 / sum_i w_i^2`` per row.

    Args:
        weights: (B, k) normalised weights (rows sum to 1).
    Returns:
        (B,) in [1, k]: 1 when one candidate takes all the weight, k for uniform weights.
    """
    if weights.dim() != 2:
        raise ValueError(f"weights must have shape (B, k), got {tuple(weights.shape)}")
    return 1.0 / (weights**2).sum(dim=1)


def curriculum_admit(rewards: Tensor, tau_max: float, tau_range: float) -> Tensor:
    """The reward-driven curriculum gate: ``R_max >= tau_max and R_max - R_min >= tau_range``.

    Args:
        rewards: (B, N) rewards of all N candidates of each scenario.
        tau_max, tau_range: thresholds in reward units.
    Returns:
        (B,) bool, True where the scenario is admitted to the update.
    """
    _check_rewards(rewards)
    r_max = rewards.amax(dim=1)
    r_min = rewards.amin(dim=1)
    return (r_max >= tau_max) & ((r_max - r_min) >= tau_range)


def weighted_epsilon_loss(eps_pred: Tensor, eps: Tensor, weights: Tensor, mask: Tensor) -> Tensor:
    """L_SIDP averaged over admitted scenarios.

    ``loss = mean_{b admitted} sum_i w_bi * mean_{H,3} (eps_pred_bi - eps_bi)^2``. The weights
    are constants (detached): they come from rewards of sampled paths, not from theta.
    With no admitted scenario the result is an exact 0 that still depends on eps_pred, so
    ``backward()`` works and gives zero gradients (no special case in the training step).

    Args:
        eps_pred: (B, k, H, 3) predicted noise (requires grad).
        eps: (B, k, H, 3) the noise that built the noisy inputs.
        weights: (B, k) per-candidate weights (rows sum to 1).
        mask: (B,) bool, admitted scenarios.
    Returns:
        scalar tensor, eps_pred's dtype.
    """
    if eps_pred.shape != eps.shape or eps_pred.dim() < 3:
        raise ValueError(
            f"eps_pred and eps must share a shape (B, k, ...), got {tuple(eps_pred.shape)} and {tuple(eps.shape)}"
        )
    if tuple(weights.shape) != tuple(eps_pred.shape[:2]):
        raise ValueError(f"weights must have shape {tuple(eps_pred.shape[:2])}, got {tuple(weights.shape)}")
    if tuple(mask.shape) != (eps_pred.shape[0],) or mask.dtype != torch.bool:
        raise ValueError(
            f"mask must be a bool tensor of shape ({eps_pred.shape[0]},), got {mask.dtype} {tuple(mask.shape)}"
        )
    per_candidate = (eps_pred - eps).pow(2).flatten(2).mean(dim=2)  # (B, k)
    per_scenario = (weights.detach().to(per_candidate) * per_candidate).sum(dim=1)  # (B,)
    # where() rather than a multiply: a non-admitted row holding inf must not turn into NaN.
    kept = torch.where(mask, per_scenario, torch.zeros_like(per_scenario))
    return kept.sum() / mask.sum().clamp_min(1).to(kept)


@dataclass(frozen=True)
class SelfImitationConfig:
    """Self-imitation settings (Algorithm 1's N, k, tau and the curriculum thresholds).

    Fields:
        n_candidates: N, candidates sampled per scenario. The paper gives no value; 16 is the
            NavDP benchmark agent's sample count (FORMATS.md), the budget NavDP already spends.
        top_k: k, candidates kept; 1 <= k <= N. Not given in the paper; 4 keeps a quarter.
        tau: softmax temperature (paper: "tau = 1.0 is optimal").
        tau_max: admit a scenario only if its best reward reaches this. Not given in the paper.
            0.0: with Table I's weights a collision costs 10 while progress pays 5 per metre,
            so R_max >= 0 asks for a best candidate whose progress at least pays for its step
            cost (and, if it collides, makes >= 2 m of progress): "feasible", not "diverging".
        tau_range: admit only if R_max - R_min reaches this. Not given in the paper. 1.0: a
            0.2 m progress difference (5 per metre) or a tenth of the collision penalty; flatter
            rows (all candidates alike, e.g. all docking) carry no ranking signal.
        agnostic_share: share of scenarios trained goal-agnostic with uniform weights, in
            [0, 1]. Not given in the paper; 0.25 keeps goal-conditioned updates the majority.
    """

    n_candidates: int = 16
    top_k: int = 4
    tau: float = 1.0
    tau_max: float = 0.0
    tau_range: float = 1.0
    agnostic_share: float = 0.25

    def __post_init__(self) -> None:
        for name in ("n_candidates", "top_k"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.top_k > self.n_candidates:
            raise ValueError(f"top_k must be <= n_candidates ({self.n_candidates}), got {self.top_k!r}")
        for name in ("tau", "tau_max", "tau_range", "agnostic_share"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.tau <= 0:
            raise ValueError(f"tau must be > 0, got {self.tau!r}")
        if self.tau_range < 0:
            raise ValueError(f"tau_range must be >= 0 (a reward range is never negative), got {self.tau_range!r}")
        if not 0.0 <= self.agnostic_share <= 1.0:
            raise ValueError(f"agnostic_share must lie in [0, 1], got {self.agnostic_share!r}")
