"""Top-k softmax weights, ESS, curriculum gate and the weighted epsilon loss on fixed numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sidp_train.selfimitation import (
    SelfImitationConfig,
    curriculum_admit,
    effective_sample_size,
    topk_softmax_weights,
    uniform_weights,
    weighted_epsilon_loss,
)

# float32 softmax / mean of a handful of O(1) numbers.
WEIGHT_ATOL = 1e-6

REWARDS = torch.tensor(
    [
        [1.0, 5.0, -10.0, 3.0, 4.0, 0.0],
        [-2.0, -1.0, -3.0, -4.0, -5.0, -6.0],
        [0.5, 0.4, 0.3, 0.2, 0.1, 0.0],
    ]
)


def _softmax_closed_form(values, tau):
    e = np.exp(np.asarray(values, dtype=np.float64) / tau)
    return e / e.sum()


def test_topk_indices_and_weights():
    idx, w = topk_softmax_weights(REWARDS, k=3, tau=1.0)
    assert idx.dtype == torch.long and idx.shape == (3, 3)
    assert idx.tolist() == [[1, 4, 3], [1, 0, 2], [0, 1, 2]]
    for b, values in enumerate([[5.0, 4.0, 3.0], [-1.0, -2.0, -3.0], [0.5, 0.4, 0.3]]):
        np.testing.assert_allclose(w[b].numpy(), _softmax_closed_form(values, 1.0), atol=WEIGHT_ATOL)
    torch.testing.assert_close(w.sum(1), torch.ones(3))
    _, w_hot = topk_softmax_weights(REWARDS, k=3, tau=0.5)
    np.testing.assert_allclose(w_hot[0].numpy(), _softmax_closed_form([5.0, 4.0, 3.0], 0.5), atol=WEIGHT_ATOL)


def test_topk_weights_are_stable_for_large_rewards():
    big = torch.tensor([[1000.0, 999.0, -1000.0], [-1e4, -1e4 - 1.0, -2e4]])
    _, w = topk_softmax_weights(big, k=2, tau=0.01)
    assert torch.isfinite(w).all()
    np.testing.assert_allclose(w[0].numpy(), _softmax_closed_form([0.0, -100.0], 1.0), atol=WEIGHT_ATOL)
    _, w = topk_softmax_weights(big, k=2, tau=1.0)
    np.testing.assert_allclose(w[1].numpy(), _softmax_closed_form([0.0, -1.0], 1.0), atol=WEIGHT_ATOL)


def test_effective_sample_size_bounds():
    k = 4
    _, w = topk_softmax_weights(REWARDS, k=k, tau=1.0)
    ess = effective_sample_size(w)
    assert ess.shape == (3,)
    assert torch.all(ess >= 1.0 - WEIGHT_ATOL) and torch.all(ess <= k + WEIGHT_ATOL)
    torch.testing.assert_close(effective_sample_size(uniform_weights(3, k)), torch.full((3,), float(k)))
    one_hot = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(effective_sample_size(one_hot), torch.tensor([1.0]))
    # A higher temperature flattens the weights: ESS grows towards k.
    _, w_cold = topk_softmax_weights(REWARDS, k=k, tau=0.1)
    _, w_warm = topk_softmax_weights(REWARDS, k=k, tau=10.0)
    assert torch.all(effective_sample_size(w_cold) < effective_sample_size(w_warm))


def test_uniform_weights():
    w = uniform_weights(2, 4, dtype=torch.float64)
    assert w.shape == (2, 4) and w.dtype == torch.float64
    assert torch.all(w == 0.25)


def test_curriculum_gate_on_crafted_rows():
    rows = torch.tensor(
        [
            [2.0, -5.0, 0.0],  # feasible and discriminative: admitted
            [-1.0, -12.0, -11.0],  # best is below tau_max: every candidate fails
            [19.5, 19.4, 19.0],  # all alike (range 0.5 < 1): no ranking signal
            [0.0, -1.0, -0.5],  # both thresholds met with equality: admitted (>=)
        ]
    )
    admitted = curriculum_admit(rows, tau_max=0.0, tau_range=1.0)
    assert admitted.dtype == torch.bool
    assert admitted.tolist() == [True, False, False, True]
    assert curriculum_admit(rows, tau_max=-100.0, tau_range=0.0).all()


def test_weighted_loss_equals_hand_computation():
    b, k, h = 3, 2, 4
    eps = torch.zeros(b, k, h, 3)
    # Constant errors: candidate (b, i) has squared error c_bi everywhere.
    c = torch.tensor([[1.0, 4.0], [9.0, 16.0], [25.0, 36.0]])
    eps_pred = c.sqrt()[:, :, None, None].expand(b, k, h, 3).clone().requires_grad_(True)
    weights = torch.tensor([[0.75, 0.25], [0.5, 0.5], [0.1, 0.9]])
    mask = torch.tensor([True, True, False])
    loss = weighted_epsilon_loss(eps_pred, eps, weights, mask)
    expected = ((0.75 * 1 + 0.25 * 4) + (0.5 * 9 + 0.5 * 16)) / 2
    assert loss.item() == pytest.approx(expected, abs=WEIGHT_ATOL)
    loss.backward()
    # d loss / d eps_pred = w * 2 (eps_pred - eps) / (H * 3) / n_admitted; zero for the masked row.
    grad = eps_pred.grad
    torch.testing.assert_close(grad[0, 0], torch.full((h, 3), 0.75 * 2 * 1.0 / (h * 3) / 2))
    assert torch.all(grad[2] == 0)


def test_weighted_loss_with_nothing_admitted_is_zero_and_differentiable():
    eps_pred = torch.randn(2, 3, 24, 3, requires_grad=True)
    nothing = torch.zeros(2, dtype=torch.bool)
    loss = weighted_epsilon_loss(eps_pred, torch.zeros(2, 3, 24, 3), uniform_weights(2, 3), nothing)
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.all(eps_pred.grad == 0)


def test_weights_are_treated_as_constants():
    weights = torch.tensor([[0.5, 0.5]], requires_grad=True)
    eps_pred = torch.ones(1, 2, 4, 3, requires_grad=True)
    weighted_epsilon_loss(eps_pred, torch.zeros(1, 2, 4, 3), weights, torch.tensor([True])).backward()
    assert weights.grad is None


def test_refusals():
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, N=6\], got 7"):
        topk_softmax_weights(REWARDS, k=7, tau=1.0)
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, N=6\], got 0"):
        topk_softmax_weights(REWARDS, k=0, tau=1.0)
    with pytest.raises(ValueError, match="tau must be a positive finite number, got 0.0"):
        topk_softmax_weights(REWARDS, k=2, tau=0.0)
    with pytest.raises(ValueError, match="finite"):
        topk_softmax_weights(torch.tensor([[1.0, math.nan]]), k=1, tau=1.0)
    with pytest.raises(ValueError, match="mask"):
        weighted_epsilon_loss(torch.zeros(2, 1, 4, 3), torch.zeros(2, 1, 4, 3), torch.ones(2, 1), torch.ones(2))


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(tau=0.0), r"tau must be > 0, got 0.0"),
        (dict(tau=-1.0), r"tau must be > 0, got -1.0"),
        (dict(top_k=17), r"top_k must be <= n_candidates \(16\), got 17"),
        (dict(top_k=0), r"top_k must be an integer >= 1, got 0"),
        (dict(n_candidates=8, top_k=9), r"top_k must be <= n_candidates \(8\), got 9"),
        (dict(agnostic_share=1.5), r"agnostic_share must lie in \[0, 1\], got 1.5"),
        (dict(tau_range=-1.0), r"tau_range must be >= 0"),
        (dict(tau_max=math.inf), r"tau_max must be a finite number, got inf"),
    ],
)
def test_config_refusals(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        SelfImitationConfig(**kwargs)


def test_config_defaults():
    cfg = SelfImitationConfig()
    assert (cfg.n_candidates, cfg.top_k, cfg.tau) == (16, 4, 1.0)
    assert (cfg.tau_max, cfg.tau_range, cfg.agnostic_share) == (0.0, 1.0, 0.25)
