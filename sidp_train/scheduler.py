"""The NavDP diffusion schedule: DDPM training/sampling and DDIM over an explicit timestep list.

NavDP (see ``shared/docs/FORMATS.md``) trains with 10 DDPM timesteps, the
``squaredcos_cap_v2`` beta schedule, ``clip_sample=True`` and epsilon prediction, and
samples with all 10 DDPM steps. SIDP (paper, "Efficient Inference of SIDP") samples
deterministically with DDIM in 3, 5 or 10 steps. This module reproduces diffusers'
``DDPMScheduler.step`` (variance type ``fixed_small``) and ``DDIMScheduler.step`` without
depending on diffusers, with one deliberate difference: DDIM steps from each listed
timestep to the *next listed* one. diffusers' DDIM uses ``prev = t - T // n``, which is
wrong for lists that are not evenly spaced by ``T // n`` (n = 3, 4, 6-9 when T = 10).

Glossary: B batch, ``*`` any trailing sample shape (NavDP: H = 24 waypoints x 3),
T ``num_train_timesteps``; timesteps are integers in ``[0, T)``, 0 the least noisy.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "FINAL_TIMESTEP",
    "DiffusionSchedule",
    "ddim_timesteps",
    "squaredcos_cap_v2_betas",
]

# ``t_prev`` value meaning "step to the clean sample": alpha_cumprod_prev = 1.
FINAL_TIMESTEP = -1

ModelFn = Callable[[Tensor, Tensor], Tensor]


def squaredcos_cap_v2_betas(num_train_timesteps: int = 10, max_beta: float = 0.999) -> np.ndarray:
    """Betas of the ``squaredcos_cap_v2`` schedule (Nichol & Dhariwal 2021, improved DDPM).

    Same discretisation as diffusers' ``betas_for_alpha_bar`` with
    ``alpha_bar(t) = cos((t + 0.008) / 1.008 * pi / 2) ** 2``:
    ``beta_i = min(1 - alpha_bar((i + 1) / T) / alpha_bar(i / T), max_beta)``.

    Returns:
        (T,) float64, unitless, in (0, max_beta].
    """
    if int(num_train_timesteps) != num_train_timesteps or num_train_timesteps < 1:
        raise ValueError(f"num_train_timesteps must be a positive integer, got {num_train_timesteps!r}")
    if not 0.0 < max_beta < 1.0:
        raise ValueError(f"max_beta must lie in (0, 1), got {max_beta!r}")
    t = np.arange(int(num_train_timesteps) + 1, dtype=np.float64) / num_train_timesteps
    alpha_bar = np.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    return np.minimum(1.0 - alpha_bar[1:] / alpha_bar[:-1], max_beta)


def ddim_timesteps(n_steps: int, num_train_timesteps: int = 10) -> list[int]:
    """An explicit, strictly descending DDIM timestep list of ``n_steps`` entries.

    The list is ``floor(linspace(T - 1, 0, n) + 0.5)`` (round half up, so the result does
    not depend on numpy's round-half-to-even): it always starts at ``T - 1`` (the noise
    level the sampler starts from) and, for ``n >= 2``, ends at 0. For ``n = 1`` it is
    ``[T - 1]``: one step from pure noise straight to the clean sample. Entries are unique
    for any ``1 <= n <= T`` because the linspace spacing ``(T - 1) / (n - 1)`` is >= 1.
    Examples for T = 10: n = 3 -> [9, 5, 0]; n = 5 -> [9, 7, 5, 2, 0]; n = 10 -> [9, ..., 0].

    Returns:
        list of n Python ints in ``[0, T)``, strictly descending.
    """
    if int(num_train_timesteps) != num_train_timesteps or num_train_timesteps < 1:
        raise ValueError(f"num_train_timesteps must be a positive integer, got {num_train_timesteps!r}")
    if int(n_steps) != n_steps or not 1 <= n_steps <= num_train_timesteps:
        raise ValueError(f"n_steps must be an integer in [1, {num_train_timesteps}], got {n_steps!r}")
    grid = np.floor(np.linspace(num_train_timesteps - 1, 0, int(n_steps)) + 0.5).astype(np.int64)
    return [int(t) for t in grid]


def _randn_like(x: Tensor, generator: torch.Generator | None) -> Tensor:
    """Standard normal noise shaped like ``x``, drawn as diffusers' ``randn_tensor`` does.

    diffusers draws on the generator's device and then moves the result, so the same
    seeded CPU generator gives the same noise here and there.
    """
    gen_device = generator.device if generator is not None else x.device
    return torch.randn(x.shape, generator=generator, device=gen_device, dtype=x.dtype).to(x.device)


@dataclass(frozen=True)
class DiffusionSchedule:
    """A frozen diffusion schedule with DDPM / DDIM steps and a sampler.

    Fields:
        num_train_timesteps: T, the number of training noise levels (NavDP: 10).
        clip_sample: clamp the predicted clean sample x0 to ``+-clip_sample_range`` in every
            step. NavDP's labels are per-waypoint deltas x 4, so the clamp bounds each step
            to 0.25 m (0.25 rad).
        clip_sample_range: the clamp bound, in label units.
        prediction_type: only ``"epsilon"`` (NavDP's) is supported.
        max_beta: cap of the beta schedule (diffusers' default 0.999).

    Buffers (computed in float64, stored as float32 CPU tensors, shape (T,)):
        betas, alphas (= 1 - betas), alphas_cumprod (= cumprod(alphas)).
        For T = 10, alphas_cumprod = [0.972, 0.899, 0.787, 0.647, 0.494, 0.341, 0.203,
        0.094, 0.024, 2e-5] (FORMATS.md).

    Step methods take a Python int timestep shared by the whole batch (as diffusers does)
    and work on any device/dtype: the scalar coefficients follow ``x_t``.
    """

    num_train_timesteps: int = 10
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    prediction_type: str = "epsilon"
    max_beta: float = 0.999
    betas: Tensor = field(init=False, repr=False, compare=False)
    alphas: Tensor = field(init=False, repr=False, compare=False)
    alphas_cumprod: Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if int(self.num_train_timesteps) != self.num_train_timesteps or self.num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be a positive integer, got {self.num_train_timesteps!r}")
        if not (math.isfinite(self.clip_sample_range) and self.clip_sample_range > 0):
            raise ValueError(f"clip_sample_range must be a positive finite number, got {self.clip_sample_range!r}")
        if self.prediction_type != "epsilon":
            raise ValueError(
                f"prediction_type must be 'epsilon' (NavDP's parameterisation), got {self.prediction_type!r}"
            )
        betas = squaredcos_cap_v2_betas(int(self.num_train_timesteps), self.max_beta)
        alphas = 1.0 - betas
        alphas_cumprod = np.cumprod(alphas)
        object.__setattr__(self, "betas", torch.from_numpy(betas).to(torch.float32))
        object.__setattr__(self, "alphas", torch.from_numpy(alphas).to(torch.float32))
        object.__setattr__(self, "alphas_cumprod", torch.from_numpy(alphas_cumprod).to(torch.float32))

    # -- helpers ---------------------------------------------------------------------------

    def _check_t(self, t: int, name: str = "t", allow_final: bool = False) -> int:
        t_int = int(t)
        low = FINAL_TIMESTEP if allow_final else 0
        if t_int != t or not low <= t_int < self.num_train_timesteps:
            raise ValueError(f"{name} must be an integer in [{low}, {self.num_train_timesteps}), got {t!r}")
        return t_int

    def _acp(self, t: int, like: Tensor) -> Tensor:
        """alpha_cumprod at ``t`` as a 0-d tensor on ``like``'s device/dtype; 1 for t = -1."""
        if t == FINAL_TIMESTEP:
            return torch.ones((), device=like.device, dtype=like.dtype)
        return self.alphas_cumprod[t].to(device=like.device, dtype=like.dtype)

    def _pred_x0(self, eps: Tensor, x_t: Tensor, acp_t: Tensor) -> Tensor:
        # DDPM paper eq. 15 / DDIM eq. 12: x0 = (x_t - sqrt(1 - acp) eps) / sqrt(acp).
        x0 = (x_t - (1 - acp_t) ** 0.5 * eps) / acp_t**0.5
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_sample_range, self.clip_sample_range)
        return x0

    # -- forward process -------------------------------------------------------------------

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """q(x_t | x0): ``sqrt(acp_t) x0 + sqrt(1 - acp_t) noise``.

        Args:
            x0: (B, *) clean samples (NavDP: (B, 24, 3) scaled deltas).
            noise: (B, *) standard normal noise.
            t: (B,) long, per-sample timesteps in [0, T).
        Returns:
            (B, *) noisy samples, x0's dtype and device.
        """
        if x0.shape != noise.shape:
            raise ValueError(f"x0 and noise shapes differ: {tuple(x0.shape)} vs {tuple(noise.shape)}")
        t = torch.as_tensor(t, device=x0.device).long().reshape(-1)
        if t.numel() != x0.shape[0]:
            raise ValueError(f"t must hold one timestep per sample ({x0.shape[0]}), got shape {tuple(t.shape)}")
        if bool(((t < 0) | (t >= self.num_train_timesteps)).any()):
            raise ValueError(f"t must lie in [0, {self.num_train_timesteps}), got {t.tolist()}")
        acp = self.alphas_cumprod.to(device=x0.device, dtype=x0.dtype)[t]
        acp = acp.reshape(-1, *([1] * (x0.dim() - 1)))
        return acp**0.5 * x0 + (1 - acp) ** 0.5 * noise

    # -- reverse steps ---------------------------------------------------------------------

    def ddpm_step(
        self,
        eps: Tensor,
        t: int,
        x_t: Tensor,
        generator: torch.Generator | None = None,
        variance_noise: Tensor | None = None,
    ) -> Tensor:
        """One ancestral DDPM step t -> t - 1 (diffusers ``DDPMScheduler.step``, ``fixed_small``).

        ``x_{t-1} = c0 * clip(x0_hat) + ct * x_t + sigma_t * z`` with DDPM eq. 7's posterior
        mean coefficients and ``sigma_t^2 = (1 - acp_{t-1}) / (1 - acp_t) * beta_t``
        (clamped at 1e-20 as diffusers does); no noise is added at t = 0.

        Args:
            eps: (B, *) predicted noise.
            t: current timestep, int in [0, T).
            x_t: (B, *) current sample.
            generator: draws z (same draw as diffusers with the same generator state).
            variance_noise: (B, *) explicit z instead of drawing it (for reproducible tests).
        Returns:
            (B, *) x_{t-1}.
        """
        t = self._check_t(t)
        acp_t = self._acp(t, x_t)
        acp_prev = self._acp(t - 1 if t > 0 else FINAL_TIMESTEP, x_t)
        beta_prod_t = 1 - acp_t
        beta_prod_prev = 1 - acp_prev
        alpha_t = acp_t / acp_prev
        beta_t = 1 - alpha_t

        x0 = self._pred_x0(eps, x_t, acp_t)
        mean = (acp_prev**0.5 * beta_t / beta_prod_t) * x0 + (alpha_t**0.5 * beta_prod_prev / beta_prod_t) * x_t
        if t == 0:
            return mean
        if variance_noise is None:
            variance_noise = _randn_like(eps, generator)
        elif variance_noise.shape != x_t.shape:
            raise ValueError(f"variance_noise shape {tuple(variance_noise.shape)} != x_t shape {tuple(x_t.shape)}")
        variance = torch.clamp(beta_prod_prev / beta_prod_t * beta_t, min=1e-20)
        return mean + variance**0.5 * variance_noise

    def ddim_step(
        self,
        eps: Tensor,
        t: int,
        t_prev: int,
        x_t: Tensor,
        eta: float = 0.0,
        generator: torch.Generator | None = None,
        variance_noise: Tensor | None = None,
    ) -> Tensor:
        """One DDIM step t -> t_prev (DDIM eq. 12; diffusers ``DDIMScheduler.step``).

        ``t_prev = -1`` (``FINAL_TIMESTEP``) means the clean sample: alpha_cumprod_prev = 1,
        diffusers' ``set_alpha_to_one=True``, so the last step returns the clipped x0
        prediction exactly. (diffusers' other choice, acp_prev = acp_0 = 0.972, would leave
        a noise term of std sqrt(1 - 0.972) = 0.17 in the output.)

        Args:
            eps: (B, *) predicted noise.
            t: current timestep, int in [0, T).
            t_prev: target timestep, int in [-1, t).
            x_t: (B, *) current sample.
            eta: DDIM stochasticity; 0 is deterministic (SIDP's choice).
            generator / variance_noise: noise for eta > 0, as in ``ddpm_step``.
        Returns:
            (B, *) x_{t_prev}.
        """
        t = self._check_t(t)
        t_prev = self._check_t(t_prev, "t_prev", allow_final=True)
        if t_prev >= t:
            raise ValueError(f"t_prev must be below t (t={t}), got {t_prev}")
        if not (math.isfinite(eta) and eta >= 0):
            raise ValueError(f"eta must be a non-negative finite number, got {eta!r}")
        acp_t = self._acp(t, x_t)
        acp_prev = self._acp(t_prev, x_t)
        x0 = self._pred_x0(eps, x_t, acp_t)
        # DDIM eq. 16: sigma^2 = (1 - acp_prev) / (1 - acp_t) * (1 - acp_t / acp_prev).
        variance = (1 - acp_prev) / (1 - acp_t) * (1 - acp_t / acp_prev)
        std = eta * variance**0.5
        # Clamp: with eta > 1 the direction term's radicand could turn negative.
        direction = torch.clamp(1 - acp_prev - std**2, min=0.0) ** 0.5 * eps
        x_prev = acp_prev**0.5 * x0 + direction
        if eta > 0:
            if variance_noise is None:
                variance_noise = _randn_like(eps, generator)
            x_prev = x_prev + std * variance_noise
        return x_prev

    # -- sampler ---------------------------------------------------------------------------

    def sample(
        self,
        model_fn: ModelFn,
        shape: Sequence[int],
        timesteps: Sequence[int],
        method: str = "ddim",
        generator: torch.Generator | None = None,
        eta: float = 0.0,
        init_noise: Tensor | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """Sample from N(0, I) noise through an explicit, strictly descending timestep list.

        DDIM steps from each listed timestep to the next listed one, and from the last to the
        clean sample (-1). DDPM is the ancestral chain and only accepts the full list
        ``[T-1, ..., 0]`` (NavDP's inference): skipping levels would need a respaced beta
        schedule, which NavDP was not trained or evaluated with.

        Args:
            model_fn: ``(x_t (B, *), t (B,) long) -> eps (B, *)``.
            shape: (B, *) of the samples.
            timesteps: e.g. ``ddim_timesteps(5)``; ints in [0, T), strictly descending.
            method: "ddim" or "ddpm".
            generator: draws the initial noise (and DDPM / eta > 0 step noise).
            eta: DDIM stochasticity (ignored by DDPM).
            init_noise: (B, *) explicit x_T instead of drawing it.
        Returns:
            (B, *) samples x_0 (label units; clipped to +-clip_sample_range when clip_sample).
        """
        steps = [int(t) for t in timesteps]
        if not steps:
            raise ValueError("timesteps must not be empty")
        if any(s != t for s, t in zip(steps, timesteps)):
            raise ValueError(f"timesteps must be integers, got {list(timesteps)!r}")
        if any(not 0 <= t < self.num_train_timesteps for t in steps):
            raise ValueError(f"timesteps must lie in [0, {self.num_train_timesteps}), got {steps}")
        if any(a <= b for a, b in zip(steps, steps[1:])):
            raise ValueError(f"timesteps must be strictly descending, got {steps}")
        if method == "ddpm":
            full = list(range(self.num_train_timesteps - 1, -1, -1))
            if steps != full:
                raise ValueError(
                    f"DDPM samples through every timestep {full}; got {steps}. Use method='ddim' for fewer steps."
                )
        elif method != "ddim":
            raise ValueError(f"method must be 'ddim' or 'ddpm', got {method!r}")

        if init_noise is None:
            gen_device = generator.device if generator is not None else device
            x = torch.randn(tuple(shape), generator=generator, device=gen_device, dtype=dtype)
            x = x.to(device) if device is not None else x
        else:
            if tuple(init_noise.shape) != tuple(shape):
                raise ValueError(f"init_noise shape {tuple(init_noise.shape)} != shape {tuple(shape)}")
            x = init_noise
        batch = x.shape[0]
        for i, t in enumerate(steps):
            t_batch = torch.full((batch,), t, dtype=torch.long, device=x.device)
            eps = model_fn(x, t_batch)
            if method == "ddpm":
                x = self.ddpm_step(eps, t, x, generator=generator)
            else:
                t_prev = steps[i + 1] if i + 1 < len(steps) else FINAL_TIMESTEP
                x = self.ddim_step(eps, t, t_prev, x, eta=eta, generator=generator)
        return x
