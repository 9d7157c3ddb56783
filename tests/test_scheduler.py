"""The NavDP diffusion schedule against FORMATS.md, diffusers and a perfect-oracle closed form."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sidp_train.scheduler import FINAL_TIMESTEP, DiffusionSchedule, ddim_timesteps, squaredcos_cap_v2_betas

T = 10
# FORMATS.md quotes alphas_cumprod to 3 decimals (t = 0..9).
FORMATS_ACP = [0.972, 0.899, 0.787, 0.647, 0.494, 0.341, 0.203, 0.094, 0.024, 2e-5]
FORMATS_DECIMALS_ATOL = 5e-4
# diffusers cumprods in float32, we in float64 and cast: the buffers differ by < 1e-9 absolute
# (relative 1.3e-5 at t = 9 where acp = 2e-5); 1e-6 is the brief's bar.
SCHEDULE_ATOL = 1e-6
# A step divides by sqrt(acp_t) (1/223 at t = 9), so the 1.3e-5 relative buffer difference
# shows up as ~1e-6 in a step's output; 1e-5 leaves a margin without hiding a wrong formula
# (a wrong coefficient moves outputs by > 1e-2).
STEP_ATOL = 1e-5
# Perfect-oracle recovery: float32 round-off through <= 10 steps.
ORACLE_ATOL = 1e-4

SHAPE = (4, 24, 3)  # NavDP: B x H waypoints x (x, y, theta)


def _diffusers():
    """diffusers, the reference implementation, or a skip (importorskip that also skips a
    broken install: diffusers pulls huggingface_hub, httpx2, ... at import)."""
    try:
        import diffusers
    except ImportError as exc:
        pytest.skip(f"diffusers is not importable ({exc}); reference comparisons skipped")
    return diffusers


def _x_eps(seed: int = 0, scale: float = 1.5):
    g = torch.Generator().manual_seed(seed)
    x = scale * torch.randn(SHAPE, generator=g)
    eps = torch.randn(SHAPE, generator=g)
    return x, eps


def test_alphas_cumprod_match_formats_md():
    sched = DiffusionSchedule()
    np.testing.assert_allclose(sched.alphas_cumprod.numpy(), FORMATS_ACP, atol=FORMATS_DECIMALS_ATOL)
    assert sched.betas.dtype == sched.alphas.dtype == sched.alphas_cumprod.dtype == torch.float32
    betas = squaredcos_cap_v2_betas(T)
    assert betas.dtype == np.float64 and betas.shape == (T,)
    np.testing.assert_allclose(np.cumprod(1 - betas), sched.alphas_cumprod.numpy(), rtol=1e-6)


def test_schedule_matches_diffusers():
    diffusers = _diffusers()
    ref = diffusers.DDPMScheduler(num_train_timesteps=T, beta_schedule="squaredcos_cap_v2")
    sched = DiffusionSchedule()
    torch.testing.assert_close(sched.betas, ref.betas, atol=SCHEDULE_ATOL, rtol=0)
    torch.testing.assert_close(sched.alphas_cumprod, ref.alphas_cumprod, atol=SCHEDULE_ATOL, rtol=0)
    for n in (3, 5, 10):
        betas = squaredcos_cap_v2_betas(n)
        ref_n = diffusers.DDPMScheduler(num_train_timesteps=n, beta_schedule="squaredcos_cap_v2")
        np.testing.assert_allclose(betas, ref_n.betas.numpy(), atol=SCHEDULE_ATOL)


def test_add_noise_matches_diffusers_and_closed_form():
    diffusers = _diffusers()
    ref = diffusers.DDPMScheduler(num_train_timesteps=T, beta_schedule="squaredcos_cap_v2")
    sched = DiffusionSchedule()
    x0, noise = _x_eps(1)
    t = torch.tensor([0, 3, 7, 9])
    out = sched.add_noise(x0, noise, t)
    torch.testing.assert_close(out, ref.add_noise(x0, noise, t), atol=STEP_ATOL, rtol=0)
    acp = sched.alphas_cumprod[t].reshape(-1, 1, 1)
    torch.testing.assert_close(out, acp.sqrt() * x0 + (1 - acp).sqrt() * noise)


@pytest.mark.parametrize("t", range(T))
def test_ddpm_step_matches_diffusers(t):
    diffusers = _diffusers()
    ref = diffusers.DDPMScheduler(num_train_timesteps=T, beta_schedule="squaredcos_cap_v2")
    assert ref.config.clip_sample and ref.config.variance_type == "fixed_small"
    sched = DiffusionSchedule()
    x, eps = _x_eps(t)
    # Same generator state on both sides: the step noise must be the same draw.
    expected = ref.step(eps, t, x, generator=torch.Generator().manual_seed(123)).prev_sample
    got = sched.ddpm_step(eps, t, x, generator=torch.Generator().manual_seed(123))
    torch.testing.assert_close(got, expected, atol=STEP_ATOL, rtol=0)
    # Explicit noise reproduces the generator draw.
    z = torch.randn(SHAPE, generator=torch.Generator().manual_seed(123))
    torch.testing.assert_close(sched.ddpm_step(eps, t, x, variance_noise=z), got)


def _ddim_reference(diffusers, t: int, t_prev: int, x, eps, eta=0.0, variance_noise=None):
    """diffusers' DDIMScheduler.step for an arbitrary (t, t_prev) pair.

    diffusers steps to ``t - T // n``, which cannot express every pair (e.g. 9 -> 5). With
    n = T it steps to t - 1, so the table entry at t - 1 is overwritten with the value at
    t_prev (1 for the final step): diffusers' own formula, evaluated at our pair.
    """
    ref = diffusers.DDIMScheduler(
        num_train_timesteps=T, beta_schedule="squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True
    )
    ref.set_timesteps(T)
    if t - 1 != t_prev and t >= 1:
        acp = ref.alphas_cumprod.clone()
        acp[t - 1] = 1.0 if t_prev == FINAL_TIMESTEP else acp[t_prev]
        ref.alphas_cumprod = acp
    return ref.step(eps, t, x, eta=eta, variance_noise=variance_noise).prev_sample


@pytest.mark.parametrize("n", [2, 3, 5, 10])
def test_ddim_step_matches_unpatched_diffusers_where_it_can_express_the_gap(n):
    diffusers = _diffusers()
    ref = diffusers.DDIMScheduler(
        num_train_timesteps=T, beta_schedule="squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True
    )
    ref.set_timesteps(n)
    gap = T // n
    sched = DiffusionSchedule()
    for t in range(T):
        x, eps = _x_eps(t)
        expected = ref.step(eps, t, x, eta=0.0).prev_sample
        got = sched.ddim_step(eps, t, max(t - gap, FINAL_TIMESTEP), x)
        torch.testing.assert_close(got, expected, atol=STEP_ATOL, rtol=0)


@pytest.mark.parametrize("n", range(1, T + 1))
def test_ddim_step_matches_diffusers_on_every_listed_pair(n):
    diffusers = _diffusers()
    sched = DiffusionSchedule()
    steps = ddim_timesteps(n)
    for t, t_prev in zip(steps, steps[1:] + [FINAL_TIMESTEP]):
        x, eps = _x_eps(t + 10 * n)
        expected = _ddim_reference(diffusers, t, t_prev, x, eps)
        torch.testing.assert_close(sched.ddim_step(eps, t, t_prev, x), expected, atol=STEP_ATOL, rtol=0)


def test_ddim_step_with_eta_matches_diffusers():
    diffusers = _diffusers()
    sched = DiffusionSchedule()
    x, eps = _x_eps(5)
    z = torch.randn(SHAPE, generator=torch.Generator().manual_seed(9))
    for t, t_prev in [(9, 5), (5, 0), (7, 3)]:
        expected = _ddim_reference(diffusers, t, t_prev, x, eps, eta=0.5, variance_noise=z)
        got = sched.ddim_step(eps, t, t_prev, x, eta=0.5, variance_noise=z)
        torch.testing.assert_close(got, expected, atol=STEP_ATOL, rtol=0)


def test_ddim_final_step_returns_clipped_x0():
    sched = DiffusionSchedule()
    x, eps = _x_eps(2, scale=3.0)
    acp = sched.alphas_cumprod[4]
    x0 = ((x - (1 - acp).sqrt() * eps) / acp.sqrt()).clamp(-1, 1)
    torch.testing.assert_close(sched.ddim_step(eps, 4, FINAL_TIMESTEP, x), x0)


def _oracle(sched: DiffusionSchedule, x0: torch.Tensor):
    """eps that makes x_t consistent with the known x0 at every noise level."""

    def model_fn(x_t, t_batch):
        acp = sched.alphas_cumprod[t_batch].reshape(-1, *([1] * (x_t.dim() - 1)))
        return (x_t - acp.sqrt() * x0) / (1 - acp).sqrt()

    return model_fn


@pytest.mark.parametrize("n", [3, 5, 10])
def test_ddim_with_perfect_oracle_recovers_x0(n):
    sched = DiffusionSchedule()
    # Inside the clip range, so clipping never alters the oracle's x0.
    x0 = 0.9 * torch.rand(SHAPE, generator=torch.Generator().manual_seed(n)) * 2 - 0.9
    out = sched.sample(_oracle(sched, x0), SHAPE, ddim_timesteps(n), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, x0, atol=ORACLE_ATOL, rtol=0)


def test_ddpm_with_perfect_oracle_recovers_x0():
    sched = DiffusionSchedule()
    x0 = torch.linspace(-0.8, 0.8, int(np.prod(SHAPE))).reshape(SHAPE)
    out = sched.sample(
        _oracle(sched, x0), SHAPE, list(range(T - 1, -1, -1)), method="ddpm", generator=torch.Generator().manual_seed(3)
    )
    torch.testing.assert_close(out, x0, atol=ORACLE_ATOL, rtol=0)


def test_sample_steps_to_the_next_listed_timestep(monkeypatch):
    sched = DiffusionSchedule()
    seen = []

    def model_fn(x_t, t_batch):
        assert t_batch.dtype == torch.long and t_batch.shape == (SHAPE[0],)
        seen.append(int(t_batch[0]))
        return torch.zeros_like(x_t)

    calls = []
    original = DiffusionSchedule.ddim_step

    def spy(self, eps, t, t_prev, x_t, **kw):
        calls.append((t, t_prev))
        return original(self, eps, t, t_prev, x_t, **kw)

    monkeypatch.setattr(DiffusionSchedule, "ddim_step", spy)
    sched.sample(model_fn, SHAPE, [9, 5, 0])
    assert seen == [9, 5, 0]
    assert calls == [(9, 5), (5, 0), (0, FINAL_TIMESTEP)]


def test_sample_is_reproducible_and_uses_init_noise():
    sched = DiffusionSchedule()
    model_fn = lambda x, t: 0.1 * x  # noqa: E731
    a = sched.sample(model_fn, SHAPE, ddim_timesteps(5), generator=torch.Generator().manual_seed(4))
    b = sched.sample(model_fn, SHAPE, ddim_timesteps(5), generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b)
    noise = torch.randn(SHAPE, generator=torch.Generator().manual_seed(4))
    c = sched.sample(model_fn, SHAPE, ddim_timesteps(5), init_noise=noise)
    torch.testing.assert_close(a, c)
    assert float(a.abs().max()) <= 1.0 + 1e-6


@pytest.mark.parametrize("n", range(1, T + 1))
def test_ddim_timesteps_properties(n):
    steps = ddim_timesteps(n, T)
    assert len(steps) == n and len(set(steps)) == n
    assert all(isinstance(t, int) for t in steps)
    assert steps[0] == T - 1
    assert all(a > b for a, b in zip(steps, steps[1:]))
    if n >= 2:
        assert steps[-1] == 0
    # Evenly spaced within rounding: each entry within half a step of the linspace.
    np.testing.assert_array_less(np.abs(np.array(steps) - np.linspace(T - 1, 0, n)), 0.5 + 1e-9)


def test_ddim_timesteps_other_horizons_and_known_lists():
    assert ddim_timesteps(3) == [9, 5, 0]
    assert ddim_timesteps(5) == [9, 7, 5, 2, 0]
    assert ddim_timesteps(10) == list(range(9, -1, -1))
    for big_t in (1, 7, 50, 1000):
        for n in {1, min(2, big_t), big_t // 3 or 1, big_t}:
            steps = ddim_timesteps(n, big_t)
            assert len(set(steps)) == n and steps[0] == big_t - 1
            assert all(a > b for a, b in zip(steps, steps[1:]))
    with pytest.raises(ValueError, match="n_steps"):
        ddim_timesteps(0)
    with pytest.raises(ValueError, match="n_steps"):
        ddim_timesteps(11)


def test_refusals():
    sched = DiffusionSchedule()
    model_fn = lambda x, t: torch.zeros_like(x)  # noqa: E731
    with pytest.raises(ValueError, match="DDPM samples through every timestep"):
        sched.sample(model_fn, SHAPE, [9, 5, 0], method="ddpm")
    with pytest.raises(ValueError, match="strictly descending"):
        sched.sample(model_fn, SHAPE, [9, 9, 0])
    with pytest.raises(ValueError, match="strictly descending"):
        sched.sample(model_fn, SHAPE, [0, 5, 9])
    with pytest.raises(ValueError, match=r"lie in \[0, 10\)"):
        sched.sample(model_fn, SHAPE, [10, 0])
    with pytest.raises(ValueError, match="method"):
        sched.sample(model_fn, SHAPE, [9, 0], method="euler")
    x, eps = _x_eps()
    with pytest.raises(ValueError, match="t_prev must be below t"):
        sched.ddim_step(eps, 3, 3, x)
    with pytest.raises(ValueError, match="t must be an integer"):
        sched.ddpm_step(eps, 10, x)
    with pytest.raises(ValueError, match="prediction_type"):
        DiffusionSchedule(prediction_type="v_prediction")
    with pytest.raises(ValueError, match="num_train_timesteps"):
        DiffusionSchedule(num_train_timesteps=0)
    with pytest.raises(ValueError, match="clip_sample_range"):
        DiffusionSchedule(clip_sample_range=0.0)
    with pytest.raises(ValueError, match=r"t must lie in"):
        sched.add_noise(x, eps, torch.tensor([0, 1, 2, 10]))
