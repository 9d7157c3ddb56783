"""SIDP's trajectory reward (paper, Table I "Reward Components"), batched over candidates.

    r = r_col + r_step + r_prog + r_dock
    r_col  = -lambda_col  * I(collision)
    r_step = -lambda_step * L_path / d_init
    r_prog =  lambda_prog * Delta d_geo                          ("geodesic distance reduction")
    r_dock =  lambda_dock * psi(d_t) * I(d_t < delta_fine),   psi(d) = exp(-5 (d / d_init)^2)

with the paper's settings lambda_col = 10, lambda_step = 0.5, lambda_prog = 5,
lambda_dock = 10, delta_fine = 0.5 m. Collision is "approximated by querying ESDF values
along self-predicted paths" (paper, "Training Scenario Construction").

Decisions where Table I leaves room (each one a config field, so it can be overridden):

- Progress is *not* normalised: Table I writes ``r_prog = lambda_prog * Delta d_geo`` with
  "Delta d_geo is geodesic distance reduction", i.e. ``d_init - d_t`` in metres, while the
  step cost next to it is written with an explicit ``/ d_init``. ``progress_normalised=True``
  gives ``lambda_prog * (d_init - d_t) / d_init`` instead.
- ``d_t`` in the docking term is the *geodesic* distance at the final waypoint: Table I
  defines "d_init, d_t: start and terminal distances to goal" in the same line as the
  geodesic reduction, and ``Delta d_geo = d_init - d_t`` only reads consistently if both are
  geodesic. ``dock_distance="euclidean"`` uses the straight-line distance instead (they agree
  within 0.5 m of the goal unless a thin wall separates the end from the goal).
- Unreachable ends (geodesic +inf or NaN, e.g. a final waypoint inside furniture or on
  another island) count as ``d_t = d_init + L_path``: the largest d_t the end of a
  walkable path of that length can have (triangle inequality, d_t <= L_path + d_init),
  so an unreachable end is never better than a reachable one of the same length, and the
  reward stays finite and of the usual scale (no 1e6 placeholder swamping the softmax).
  Such an end never docks (with either ``dock_distance``).
- A densified point whose ESDF is NaN counts as a collision (an unknown is not free).
- ``collision_mode``: Table I adds ``-lambda_col`` to a colliding path and scores its
  progress, step cost and docking on the whole path ("penalty", the default and the paper
  literal). With the literal weights a path that cuts through an obstacle to the goal then
  outscores every collision-free path that stops more than ~2 m short (progress pays 5 per
  metre and docking up to 10, the collision costs 10), so the self-imitation targets drift
  towards colliding paths (measured on the synthetic benchmark: the collision rate of
  fresh samples rises). ``collision_mode="terminal"`` reads the collision as the end of the
  episode, as in an executed rollout where the robot stops at the crash: L_path, d_t,
  progress and docking are measured on the path up to its last waypoint before the first
  colliding point (the start if the first segment collides), and a colliding path never
  docks (it did not arrive). A colliding path then scores at least lambda_col below the
  collision-free path that stops where it crashed. Same weights, same terms.

Glossary: B scenarios (start-goal pairs), N candidate paths per scenario, H waypoints per
path (NavDP: 24), M densified points per path. All coordinates are world-frame metres
(z-up); paths hold (x, y) of the waypoints *after* the start, which is given separately.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import torch
from torch import Tensor

__all__ = ["RewardConfig", "compute_reward", "densify", "path_length"]

# (..., 3) world points [x, y, z] in metres -> (...) signed distance in metres, positive in free space.
EsdfFn = Callable[[Tensor], Tensor]
# (B, P, 2) world points [x, y] in metres -> (B, P) geodesic distance to scenario b's goal, metres (+inf unreachable).
GeodesicFn = Callable[[Tensor], Tensor]

_DOCK_DISTANCES = ("geodesic", "euclidean")
_COLLISION_MODES = ("penalty", "terminal")


@dataclass(frozen=True)
class RewardConfig:
    """Weights and geometry of the SIDP reward.

    Fields:
        lambda_col, lambda_step, lambda_prog, lambda_dock: Table I's weights (>= 0).
        robot_radius_m: a densified path point collides when its ESDF is below this (not in
            the paper; 0.25 m is a typical indoor base's half width).
        dock_radius_m: delta_fine, the docking region around the goal (Table I: 0.5 m).
        dock_sharpness: the 5 in psi(d) = exp(-5 (d / d_init)^2) (Table I).
        densify_step_m: the largest gap between checked points along a path; 0.05 m keeps
            every point of a path within 0.025 m of a check, a tenth of the robot radius.
        collision_height_m: z at which the ESDF is looked up (world frame, floor at z = 0;
            not in the paper: 0.5 m lies within a ground robot's body height and inside the
            near-floor slice, z up to ~0.7 m, that InternData-N1's point clouds cover).
        progress_normalised: divide the progress term by d_init (not the paper's form).
        dock_distance: "geodesic" (default, see module docstring) or "euclidean".
        collision_mode: "penalty" (default, Table I literal: the whole path is scored and a
            collision costs lambda_col) or "terminal" (the path ends at its last waypoint
            before the first collision and a colliding path never docks; see module docstring).
    """

    lambda_col: float = 10.0
    lambda_step: float = 0.5
    lambda_prog: float = 5.0
    lambda_dock: float = 10.0
    robot_radius_m: float = 0.25
    dock_radius_m: float = 0.5
    dock_sharpness: float = 5.0
    densify_step_m: float = 0.05
    collision_height_m: float = 0.5
    progress_normalised: bool = False
    dock_distance: str = "geodesic"
    collision_mode: str = "penalty"

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "progress_normalised":
                if not isinstance(value, bool):
                    raise ValueError(f"progress_normalised must be a bool, got {value!r}")
            elif f.name == "dock_distance":
                if value not in _DOCK_DISTANCES:
                    raise ValueError(f"dock_distance must be one of {_DOCK_DISTANCES}, got {value!r}")
            elif f.name == "collision_mode":
                if value not in _COLLISION_MODES:
                    raise ValueError(f"collision_mode must be one of {_COLLISION_MODES}, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
            elif f.name.startswith("lambda_") or f.name == "dock_sharpness":
                if value < 0:
                    raise ValueError(f"{f.name} must be >= 0, got {value!r}")
            elif f.name != "collision_height_m" and value <= 0:
                raise ValueError(f"{f.name} must be > 0, got {value!r}")


def _with_start(paths_xy: Tensor, start_xy: Tensor) -> Tensor:
    """(B, N, H, 2) paths and (B, 2) starts -> (B, N, H + 1, 2) polylines from the start."""
    if paths_xy.dim() != 4 or paths_xy.shape[-1] != 2 or paths_xy.shape[2] < 1:
        raise ValueError(f"paths_xy must have shape (B, N, H>=1, 2), got {tuple(paths_xy.shape)}")
    if not bool(torch.isfinite(paths_xy).all()):
        raise ValueError("paths_xy holds non-finite coordinates (a diverged sampler?)")
    batch, n_paths = paths_xy.shape[:2]
    if tuple(start_xy.shape) != (batch, 2):
        raise ValueError(f"start_xy must have shape ({batch}, 2), got {tuple(start_xy.shape)}")
    start = start_xy.to(paths_xy)[:, None, None, :].expand(batch, n_paths, 1, 2)
    return torch.cat([start, paths_xy], dim=2)


def path_length(paths_xy: Tensor, start_xy: Tensor) -> Tensor:
    """Polyline length from the start through all H waypoints.

    Args:
        paths_xy: (B, N, H, 2) metres. start_xy: (B, 2) metres.
    Returns:
        (B, N) metres.
    """
    poly = _with_start(paths_xy, start_xy)
    return torch.linalg.vector_norm(poly.diff(dim=2), dim=-1).sum(-1)


def densify(paths_xy: Tensor, start_xy: Tensor, step_m: float) -> Tensor:
    """Points along each path, including the segment from the start to waypoint 1.

    The points are the start, every waypoint, and points every ``step_m`` of arc length,
    merged in arc-length order, so consecutive points are at most ``step_m`` apart and every
    waypoint (where a path turns) is checked exactly. M is fixed for the batch:
    ``ceil(L_max / step_m) + 1 + (H + 1)`` with L_max the longest path; shorter paths are
    padded by repeating their final waypoint (harmless for collision checks).

    Args:
        paths_xy: (B, N, H, 2) world metres. start_xy: (B, 2) world metres. step_m: > 0.
    Returns:
        (B, N, M, 2) world metres, paths_xy's dtype.
    """
    return _densify(paths_xy, start_xy, step_m)[0]


def _densify(paths_xy: Tensor, start_xy: Tensor, step_m: float) -> tuple[Tensor, Tensor, Tensor]:
    """``densify``'s points (B, N, M, 2), their arc lengths (B, N, M) and the waypoints' arc
    lengths (B, N, H + 1), start first (0)."""
    if not (math.isfinite(step_m) and step_m > 0):
        raise ValueError(f"step_m must be a positive finite number, got {step_m!r}")
    poly = _with_start(paths_xy, start_xy)  # (B, N, H+1, 2)
    seg = poly.diff(dim=2)  # (B, N, H, 2)
    seg_len = torch.linalg.vector_norm(seg, dim=-1)  # (B, N, H)
    cum = torch.cat([torch.zeros_like(seg_len[..., :1]), seg_len.cumsum(-1)], dim=-1)  # (B, N, H+1)
    total = cum[..., -1:]  # (B, N, 1)

    n_uniform = int(math.ceil(float(total.max()) / step_m)) + 1 if total.numel() else 1
    grid = torch.arange(n_uniform, device=poly.device, dtype=poly.dtype) * step_m
    s_uniform = torch.minimum(grid.expand(*total.shape[:-1], n_uniform), total)
    s_all, _ = torch.sort(torch.cat([s_uniform, cum], dim=-1), dim=-1)  # (B, N, M)

    # Segment holding each arc length: the first whose end is >= s; a zero-length segment
    # gives frac = 0, i.e. its (repeated) start point.
    seg_idx = torch.searchsorted(cum[..., 1:].contiguous(), s_all.contiguous()).clamp_(max=seg.shape[2] - 1)
    s0 = torch.gather(cum, -1, seg_idx)
    length = torch.gather(seg_len, -1, seg_idx)
    frac = torch.where(length > 0, (s_all - s0) / length.clamp_min(torch.finfo(poly.dtype).tiny), 0.0).clamp_(0, 1)
    idx2 = seg_idx[..., None].expand(*seg_idx.shape, 2)
    p0 = torch.gather(poly, 2, idx2)
    d = torch.gather(seg, 2, idx2)
    return p0 + frac[..., None] * d, s_all, cum


@torch.no_grad()
def compute_reward(
    paths_xy: Tensor,
    start_xy: Tensor,
    goal_xy: Tensor,
    d_init_m: Tensor,
    esdf_fn: EsdfFn,
    geodesic_fn: GeodesicFn,
    cfg: RewardConfig = RewardConfig(),
) -> dict[str, Tensor]:
    """Table I's reward for N candidate paths in each of B scenarios.

    Rewards are constants for the SIDP loss (the importance weights do not depend on theta),
    so this runs without autograd.

    Args:
        paths_xy: (B, N, H, 2) waypoints after the start, world metres.
        start_xy: (B, 2) start positions, world metres.
        goal_xy: (B, 2) goal positions, world metres (used by ``dock_distance="euclidean"``).
        d_init_m: (B,) geodesic start-to-goal distance, metres; finite and > 0.
        esdf_fn: (..., 3) world points -> (...) signed distance, metres (positive = free).
        geodesic_fn: (B, P, 2) world points -> (B, P) geodesic distance to each goal, metres;
            +inf where unreachable.
        cfg: weights and geometry.
    Returns:
        dict of (B, N) tensors: "collision", "step", "progress", "dock", "total" (reward
        units), and the diagnostics "collided" (bool), "path_length_m", "d_final_m" (the
        geodesic distance at the final waypoint, +inf where unreachable). With
        ``collision_mode="terminal"`` a colliding path's length and final waypoint are those of
        its part before the crash.
    """
    batch, n_paths = paths_xy.shape[:2]
    dtype, device = paths_xy.dtype, paths_xy.device
    if tuple(goal_xy.shape) != (batch, 2):
        raise ValueError(f"goal_xy must have shape ({batch}, 2), got {tuple(goal_xy.shape)}")
    d_init = torch.as_tensor(d_init_m, dtype=dtype, device=device)
    if tuple(d_init.shape) != (batch,):
        raise ValueError(f"d_init_m must have shape ({batch},), got {tuple(d_init.shape)}")
    bad = ~(torch.isfinite(d_init) & (d_init > 0))
    if bool(bad.any()):
        raise ValueError(
            f"d_init_m must be finite and > 0 (the step cost and docking divide by it); "
            f"scenarios {bad.nonzero().flatten().tolist()} have {d_init[bad].tolist()}"
        )

    # Safety: any densified point closer to an obstacle than the robot radius.
    dense, s_dense, s_way = _densify(paths_xy, start_xy, cfg.densify_step_m)  # (B, N, M, 2), (B, N, M), (B, N, H+1)
    z = torch.full_like(dense[..., :1], cfg.collision_height_m)
    esdf = esdf_fn(torch.cat([dense, z], dim=-1))
    if tuple(esdf.shape) != tuple(dense.shape[:-1]):
        raise ValueError(f"esdf_fn must return shape {tuple(dense.shape[:-1])}, got {tuple(esdf.shape)}")
    # ~(d >= r) rather than d < r: a NaN ESDF counts as a collision.
    hit = ~(esdf.to(dtype) >= cfg.robot_radius_m)  # (B, N, M)
    collided = hit.any(dim=-1)
    r_col = -cfg.lambda_col * collided.to(dtype)

    end_xy = paths_xy[:, :, -1, :]
    if cfg.collision_mode == "terminal":
        # The path ends at its last waypoint strictly before the first colliding point.
        s_hit = torch.where(hit, s_dense, torch.full_like(s_dense, math.inf)).amin(dim=-1)  # (B, N), inf if free
        n_before = (s_way[..., 1:] < s_hit[..., None]).sum(-1)  # waypoints passed before the crash, 0..H
        poly = _with_start(paths_xy, start_xy)
        end_xy = torch.where(collided[..., None], torch.gather(poly, 2, n_before[..., None, None].expand(
            *n_before.shape, 1, 2))[:, :, 0], end_xy)
        length_m = torch.where(collided, torch.gather(s_way, 2, n_before[..., None])[..., 0], s_way[..., -1])
    else:
        length_m = path_length(paths_xy, start_xy)
    r_step = -cfg.lambda_step * length_m / d_init[:, None]

    d_final = geodesic_fn(end_xy)
    if tuple(d_final.shape) != (batch, n_paths):
        raise ValueError(f"geodesic_fn must return shape ({batch}, {n_paths}), got {tuple(d_final.shape)}")
    d_final = d_final.to(dtype)
    reachable = torch.isfinite(d_final)
    d_final_eff = torch.where(reachable, d_final, d_init[:, None] + length_m)
    progress_m = d_init[:, None] - d_final_eff
    if cfg.progress_normalised:
        progress_m = progress_m / d_init[:, None]
    r_prog = cfg.lambda_prog * progress_m

    if cfg.dock_distance == "geodesic":
        d_dock = d_final_eff
    else:
        d_dock = torch.linalg.vector_norm(end_xy - goal_xy.to(paths_xy)[:, None, :], dim=-1)
    docked = reachable & (d_dock < cfg.dock_radius_m)
    if cfg.collision_mode == "terminal":
        docked = docked & ~collided
    psi = torch.exp(-cfg.dock_sharpness * (d_dock / d_init[:, None]) ** 2)
    r_dock = cfg.lambda_dock * torch.where(docked, psi, torch.zeros_like(psi))

    return {
        "collision": r_col,
        "step": r_step,
        "progress": r_prog,
        "dock": r_dock,
        "total": r_col + r_step + r_prog + r_dock,
        "collided": collided,
        "path_length_m": length_m,
        "d_final_m": d_final,
    }
