"""The policy interface (NavDP's shape) and a small CPU policy that implements it.

Glossary: B batch, M = 8 memory frames, S = 224 image side, H = 24 waypoints, D = 3
action dims (x, y, theta per-waypoint deltas x 4.0, see ``sidp_train.data``).

A bigger network (NavDP's DepthAnything ViT-S encoders and 16-layer decoder) plugs in by
subclassing ``NavPolicy`` and implementing ``encode`` and ``predict_noise`` (and
``critic`` for the generate-then-filter baseline); the trainer and evaluator only use
these three methods and ``arch``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

HORIZON = 24
ACTION_DIM = 3


class NavPolicy(nn.Module):
    """Interface: an epsilon-prediction diffusion policy over (H, 3) action labels.

    - ``encode(rgb (B, M, 3, S, S) in [0, 1], depth (B, 1, S, S) metres) -> context (B, T, C)``
    - ``predict_noise(x_t (B, H, 3), t (B,) long, context (B, T, C), goal (B, 3) start-frame
      [x_m, y_m, yaw_rad], no_goal (B,) bool) -> eps (B, H, 3)``; where ``no_goal`` the goal
      is replaced by the learned no-goal embedding (initialised to zeros, as NavDP).
    - ``critic(context, paths (B, N, H, 3) start-frame waypoints) -> (B, N)`` scores.
    """

    horizon = HORIZON
    action_dim = ACTION_DIM

    def arch(self) -> dict:
        """What identifies the architecture in a checkpoint (class name + hyper-parameters)."""
        raise NotImplementedError

    def encode(self, rgb: Tensor, depth: Tensor) -> Tensor:
        raise NotImplementedError

    def predict_noise(self, x_t: Tensor, t: Tensor, context: Tensor, goal: Tensor, no_goal: Tensor) -> Tensor:
        raise NotImplementedError

    def critic(self, context: Tensor, paths: Tensor) -> Tensor:
        raise NotImplementedError

    def encoder_parameters(self):
        """Parameters of the observation encoder (frozen by ``--freeze-encoder``)."""
        raise NotImplementedError

    def forward(self, rgb: Tensor, depth: Tensor, x_t: Tensor, t: Tensor, goal: Tensor, no_goal: Tensor,
                repeats: int = 1, critic_paths: Tensor | None = None):
        """The training pass in one call (what DDP wraps): encode the B observations, repeat
        each context ``repeats`` times for the B * repeats noisy labels, predict the noise;
        optionally score ``critic_paths`` (B, N, H, 3). Returns (eps, critic scores or None)."""
        ctx = self.encode(rgb, depth)
        eps = self.predict_noise(x_t, t, repeat_context(ctx, repeats), goal, no_goal)
        return eps, (self.critic(ctx, critic_paths) if critic_paths is not None else None)


@dataclass(frozen=True)
class SmallPolicyConfig:
    width: int = 128  # token width
    layers: int = 2  # transformer decoder layers
    heads: int = 4
    image_side: int = 64  # the encoder downsamples the 224 inputs to this first (CPU budget)
    num_train_timesteps: int = 10

    def __post_init__(self):
        if self.width % self.heads:
            raise ValueError(f"width ({self.width}) must be divisible by heads ({self.heads})")
        if self.image_side < 16:
            raise ValueError(f"image_side must be >= 16, got {self.image_side}")


def _conv_encoder(in_ch: int, width: int) -> nn.Sequential:
    def block(i, o):
        return nn.Sequential(nn.Conv2d(i, o, 3, stride=2, padding=1), nn.GroupNorm(4, o), nn.SiLU())

    return nn.Sequential(block(in_ch, 16), block(16, 32), block(32, 64), block(64, 64),
                         nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(64, width))


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
        arg = t.float()[:, None] * freq[None]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class SmallNavPolicy(NavPolicy):
    """A compact RGB-D encoder (a shared strided CNN over the 8 RGB memory frames, one over
    depth) and a causal transformer decoder over the 24 action tokens, as NavDP's head."""

    def __init__(self, cfg: SmallPolicyConfig = SmallPolicyConfig()):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.rgb_enc = _conv_encoder(3, w)
        self.depth_enc = _conv_encoder(1, w)
        self.memory_pos = nn.Parameter(torch.zeros(1, 8 + 2, w))
        self.goal_proj = nn.Linear(3, w)
        # NavDP's no-goal case is a zero embedding; a learned one starting at zero keeps it.
        self.no_goal = nn.Parameter(torch.zeros(w))
        self.time_emb = nn.Sequential(SinusoidalEmbedding(w), nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.action_in = nn.Linear(ACTION_DIM, w)
        self.action_pos = nn.Parameter(torch.zeros(1, HORIZON, w))
        layer = nn.TransformerDecoderLayer(w, cfg.heads, dim_feedforward=4 * w, dropout=0.0, batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.layers)
        self.action_out = nn.Linear(w, ACTION_DIM)
        self.register_buffer("causal", torch.triu(torch.full((HORIZON, HORIZON), float("-inf")), 1), persistent=False)
        self.critic_head = nn.Sequential(nn.Linear(w + HORIZON * ACTION_DIM, w), nn.SiLU(), nn.Linear(w, 1))
        nn.init.normal_(self.memory_pos, std=0.02)
        nn.init.normal_(self.action_pos, std=0.02)

    def arch(self) -> dict:
        return {"class": type(self).__name__, **asdict(self.cfg)}

    def encoder_parameters(self):
        return [*self.rgb_enc.parameters(), *self.depth_enc.parameters()]

    def encode(self, rgb: Tensor, depth: Tensor) -> Tensor:
        B, M = rgb.shape[:2]
        s = self.cfg.image_side
        x = nn.functional.interpolate(rgb.reshape(B * M, *rgb.shape[2:]), size=(s, s), mode="area")
        rgb_tok = self.rgb_enc(x).reshape(B, M, -1)
        d = nn.functional.interpolate(depth, size=(s, s), mode="area") / 5.0  # NavDP's depth window is 0.1-5 m
        depth_tok = self.depth_enc(d)[:, None]
        ctx = torch.cat([rgb_tok, depth_tok], dim=1)
        return ctx

    def _memory(self, context: Tensor, goal: Tensor, no_goal: Tensor) -> Tensor:
        g = self.goal_proj(goal)
        g = torch.where(no_goal[:, None], self.no_goal.expand_as(g), g)
        return torch.cat([context, g[:, None]], dim=1) + self.memory_pos[:, : context.shape[1] + 1]

    def predict_noise(self, x_t: Tensor, t: Tensor, context: Tensor, goal: Tensor, no_goal: Tensor) -> Tensor:
        mem = self._memory(context, goal, no_goal)
        h = self.action_in(x_t) + self.action_pos + self.time_emb(t)[:, None]
        h = self.decoder(h, mem, tgt_mask=self.causal)
        return self.action_out(h)

    def critic(self, context: Tensor, paths: Tensor) -> Tensor:
        B, N = paths.shape[:2]
        c = context.mean(dim=1)[:, None].expand(B, N, -1)
        return self.critic_head(torch.cat([c, paths.reshape(B, N, -1)], dim=-1)).squeeze(-1)


POLICIES = {"SmallNavPolicy": (SmallNavPolicy, SmallPolicyConfig)}


def build_policy(arch: dict) -> NavPolicy:
    """Rebuild a policy from ``arch()`` (as stored in a checkpoint)."""
    arch = dict(arch)
    name = arch.pop("class", None)
    if name not in POLICIES:
        raise ValueError(f"unknown policy class {name!r} (known: {', '.join(POLICIES)})")
    cls, cfg_cls = POLICIES[name]
    return cls(cfg_cls(**arch))


def repeat_context(context: Tensor, n: int) -> Tensor:
    """(B, T, C) -> (B * n, T, C), each scenario's context n times in a row."""
    return context.repeat_interleave(n, dim=0)
