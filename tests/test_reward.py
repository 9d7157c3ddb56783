"""Table I reward: hand-computed cases with a wall / pillar ESDF and a Euclidean geodesic."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sidp_train.reward import RewardConfig, compute_reward, densify, path_length

CFG = RewardConfig()
# Hand-computed values are exact in binary or to float32 round-off of a few terms of size <= 20.
REWARD_ATOL = 1e-5
# Points produced by interpolation lie on the polyline up to float32 round-off of metre-scale values.
ON_PATH_ATOL = 1e-5

WALL_X_M = 3.0


def wall_esdf(points_xyz: torch.Tensor) -> torch.Tensor:
    """A wall filling x >= 3 m: signed distance 3 - x (positive on the free side)."""
    return WALL_X_M - points_xyz[..., 0]


def pillar_esdf(centre_xy=(1.0, 0.0), radius_m=0.1):
    c = torch.tensor(centre_xy)

    def fn(points_xyz):
        return torch.linalg.vector_norm(points_xyz[..., :2] - c, dim=-1) - radius_m

    return fn


def euclid_geodesic(goal_xy: torch.Tensor, detour_m: float = 0.0):
    def fn(points_xy):
        return torch.linalg.vector_norm(points_xy - goal_xy[:, None, :], dim=-1) + detour_m

    return fn


def one(path, start=(0.0, 0.0), goal=(2.0, 0.0), esdf=wall_esdf, detour_m=0.0, cfg=CFG):
    """Reward of a single path (B = N = 1); d_init is the geodesic start-goal distance."""
    paths = torch.tensor(path, dtype=torch.float32)[None, None]
    start_t = torch.tensor([start], dtype=torch.float32)
    goal_t = torch.tensor([goal], dtype=torch.float32)
    d_init = torch.linalg.vector_norm(goal_t - start_t, dim=-1) + detour_m
    out = compute_reward(paths, start_t, goal_t, d_init, esdf, euclid_geodesic(goal_t, detour_m), cfg)
    return {k: v[0, 0].item() for k, v in out.items()}


def test_straight_path_to_the_goal():
    r = one([(0.5, 0), (1.0, 0), (1.5, 0), (2.0, 0)])
    assert not r["collided"]
    assert r["collision"] == 0.0
    assert r["path_length_m"] == pytest.approx(2.0, abs=REWARD_ATOL)
    assert r["step"] == pytest.approx(-0.5 * 2.0 / 2.0, abs=REWARD_ATOL)
    assert r["progress"] == pytest.approx(5.0 * (2.0 - 0.0), abs=REWARD_ATOL)  # metres, not normalised
    assert r["dock"] == pytest.approx(10.0 * math.exp(0.0), abs=REWARD_ATOL)
    assert r["total"] == pytest.approx(0.0 - 0.5 + 10.0 + 10.0, abs=REWARD_ATOL)


def test_path_through_the_wall_collides():
    r = one([(1.0, 0), (2.0, 0), (3.0, 0), (4.0, 0)], goal=(4.0, 0.0))
    assert r["collided"] and r["collision"] == -10.0
    assert r["total"] == pytest.approx(-10.0 - 0.5 * 4 / 4 + 5.0 * 4 + 10.0, abs=REWARD_ATOL)


def test_collision_threshold_is_the_robot_radius():
    # ESDF exactly 0.25 m (= robot radius) is not a collision; 0.2 m is.
    assert not one([(2.75, 0.0)], goal=(2.75, 1.0))["collided"]
    assert one([(2.8, 0.0)], goal=(2.8, 1.0))["collided"]


def test_collision_between_waypoints_and_on_the_first_segment_is_found():
    # One waypoint, 2 m from the start: both ends are 0.9 m from the pillar at (1, 0), the
    # segment from the start passes through it. Only densification can see this.
    r = one([(2.0, 0.0)], esdf=pillar_esdf())
    assert r["collided"]
    # The same segment displaced sideways by 0.4 m clears the pillar (0.3 m > 0.25 m).
    assert not one([(2.0, 0.4)], start=(0.0, 0.4), esdf=pillar_esdf())["collided"]


def test_path_stopping_short():
    r = one([(0.5, 0), (1.0, 0)], goal=(4.0, 0.0))
    assert not r["collided"]
    assert r["step"] == pytest.approx(-0.5 * 1.0 / 4.0, abs=REWARD_ATOL)
    assert r["progress"] == pytest.approx(5.0 * (4.0 - 3.0), abs=REWARD_ATOL)
    assert r["dock"] == 0.0
    assert r["total"] == pytest.approx(-0.125 + 5.0, abs=REWARD_ATOL)
    normalised = one([(0.5, 0), (1.0, 0)], goal=(4.0, 0.0), cfg=RewardConfig(progress_normalised=True))
    assert normalised["progress"] == pytest.approx(5.0 * (4.0 - 3.0) / 4.0, abs=REWARD_ATOL)


def test_docking_region_and_shape():
    far_wall = lambda p: 100.0 - p[..., 0]  # noqa: E731
    r = one([(1.0, 0), (2.0, 0), (3.0, 0), (3.7, 0)], goal=(4.0, 0.0), esdf=far_wall)
    assert r["dock"] == pytest.approx(10.0 * math.exp(-5.0 * (0.3 / 4.0) ** 2), abs=REWARD_ATOL)
    # delta_fine is exclusive: exactly 0.5 m from the goal does not dock.
    assert one([(3.5, 0.0)], goal=(4.0, 0.0), esdf=far_wall)["dock"] == 0.0


def test_dock_distance_option():
    # Geodesic = Euclidean + 1 m (a detour): 0.3 m from the goal in a straight line but
    # 1.3 m along the floor, so only the Euclidean variant docks.
    far_wall = lambda p: 100.0 - p[..., 0]  # noqa: E731
    path = [(1.0, 0), (2.0, 0), (3.0, 0), (3.7, 0)]
    assert one(path, goal=(4.0, 0.0), esdf=far_wall, detour_m=1.0)["dock"] == 0.0
    euclid = one(path, goal=(4.0, 0.0), esdf=far_wall, detour_m=1.0, cfg=RewardConfig(dock_distance="euclidean"))
    assert euclid["dock"] == pytest.approx(10.0 * math.exp(-5.0 * (0.3 / 5.0) ** 2), abs=REWARD_ATOL)


def _reference(path_h2, start, goal, d_init, esdf_np, geo_np, cfg=CFG, samples_per_segment=400):
    """Per-path numpy loop: brute-force densification, then Table I term by term."""
    poly = np.vstack([start, path_h2])
    pts = np.concatenate(
        [a + np.linspace(0, 1, samples_per_segment)[:, None] * (b - a) for a, b in zip(poly[:-1], poly[1:])]
    )
    collided = bool((esdf_np(pts) < cfg.robot_radius_m).any())
    length = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())
    d_t = float(geo_np(path_h2[-1], goal))
    if not np.isfinite(d_t):
        d_t_eff, dock = d_init + length, 0.0
    else:
        d_t_eff = d_t
        dock = cfg.lambda_dock * math.exp(-5 * (d_t / d_init) ** 2) if d_t < cfg.dock_radius_m else 0.0
    col = -cfg.lambda_col * collided
    step = -cfg.lambda_step * length / d_init
    prog = cfg.lambda_prog * (d_init - d_t_eff)
    return dict(collision=col, step=step, progress=prog, dock=dock, total=col + step + prog + dock)


def test_batch_matches_per_path_loop_and_reference():
    g = torch.Generator().manual_seed(0)
    batch, n, h = 3, 4, 5
    start = torch.rand(batch, 2, generator=g) * 2.0
    # Steps of up to ~0.35 m mostly towards +x, some paths reaching the wall or the pillar.
    steps = torch.rand(batch, n, h, 2, generator=g) * torch.tensor([0.6, 0.4]) - torch.tensor([0.0, 0.2])
    paths = start[:, None, None, :] + steps.cumsum(dim=2)
    paths[1, 2] = torch.linspace(0.1, 0.5, h)[:, None] * torch.tensor([1.0, 0.0]) + start[1]  # a near-goal path
    goal = start + torch.tensor([[2.0, 0.3], [0.5, 0.0], [1.5, -0.5]])
    d_init = torch.linalg.vector_norm(goal - start, dim=-1)

    pillar = pillar_esdf(centre_xy=(float(start[0, 0]) + 1.0, float(start[0, 1])), radius_m=0.2)
    esdf = lambda p: torch.minimum(wall_esdf(p), pillar(p))  # noqa: E731
    out = compute_reward(paths, start, goal, d_init, esdf, euclid_geodesic(goal), CFG)
    for key in ("collision", "step", "progress", "dock", "total"):
        assert out[key].shape == (batch, n)

    c = np.array([float(start[0, 0]) + 1.0, float(start[0, 1])])
    esdf_np = lambda p: np.minimum(WALL_X_M - p[:, 0], np.linalg.norm(p - c, axis=1) - 0.2)  # noqa: E731
    geo_np = lambda p, q: np.linalg.norm(p - q)  # noqa: E731
    n_collided = 0
    for b in range(batch):
        for i in range(n):
            single = compute_reward(
                paths[b : b + 1, i : i + 1], start[b : b + 1], goal[b : b + 1], d_init[b : b + 1],
                esdf, euclid_geodesic(goal[b : b + 1]), CFG,
            )
            ref = _reference(paths[b, i].double().numpy(), start[b].double().numpy(), goal[b].double().numpy(),
                             float(d_init[b]), esdf_np, geo_np)
            for key in ("collision", "step", "progress", "dock", "total"):
                torch.testing.assert_close(out[key][b, i], single[key][0, 0])
                assert float(out[key][b, i]) == pytest.approx(ref[key], abs=REWARD_ATOL), (b, i, key)
            n_collided += bool(out["collided"][b, i])
    # The case is informative: some paths collide, some do not, one docks.
    assert 0 < n_collided < batch * n
    assert float(out["dock"].max()) > 0


def test_unreachable_end_stays_finite():
    goal = torch.tensor([[2.0, 0.0]])
    start = torch.zeros(1, 2)

    def geo(points_xy):  # y > 1 m is another island; NaN marks a broken lookup
        d = torch.linalg.vector_norm(points_xy - goal[:, None], dim=-1)
        d = torch.where(points_xy[..., 1] > 1.0, torch.full_like(d, math.inf), d)
        return torch.where(points_xy[..., 1] < -1.0, torch.full_like(d, math.nan), d)

    paths = torch.tensor([[[[0.0, 0.75], [0.0, 1.5]], [[0.0, -0.75], [0.0, -1.5]], [[1.0, 0.0], [2.0, 0.0]]]])
    out = compute_reward(paths, start, goal, torch.tensor([2.0]), wall_esdf, geo, CFG)
    for key in ("collision", "step", "progress", "dock", "total"):
        assert torch.isfinite(out[key]).all(), key
    assert out["progress"][0, :2].tolist() == pytest.approx([-5.0 * 1.5, -5.0 * 1.5])
    assert out["dock"][0, :2].tolist() == [0.0, 0.0]
    assert math.isinf(out["d_final_m"][0, 0])
    # An unreachable end is worse than any reachable end of the same length.
    assert out["total"][0, 0] < out["total"][0, 2]


def test_nan_esdf_counts_as_collision():
    def nan_esdf(p):  # unknown beyond x = 0.9 m
        return torch.where(p[..., 0] > 0.9, torch.full_like(p[..., 0], math.nan), 10.0 - p[..., 0])

    assert one([(0.5, 0.0), (1.0, 0.0)], esdf=nan_esdf)["collided"]
    assert not one([(0.5, 0.0), (0.8, 0.0)], esdf=nan_esdf)["collided"]


def test_esdf_is_queried_at_collision_height():
    seen = []

    def esdf(p):
        seen.append(p)
        return torch.full(p.shape[:-1], 5.0)

    one([(1.0, 0.0)], esdf=esdf, cfg=RewardConfig(collision_height_m=0.3))
    assert seen[0].shape[-1] == 3
    assert torch.all(seen[0][..., 2] == 0.3)


def test_densify_properties():
    g = torch.Generator().manual_seed(1)
    batch, n, h, step = 2, 3, 6, 0.05
    start = torch.rand(batch, 2, generator=g)
    paths = start[:, None, None] + (torch.rand(batch, n, h, 2, generator=g) - 0.3).cumsum(2)
    paths[0, 1] = start[0]  # a zero-length path (all waypoints at the start)
    dense = densify(paths, start, step)
    assert dense.shape[:2] == (batch, n) and dense.shape[-1] == 2
    length = path_length(paths, start)
    assert dense.shape[2] == math.ceil(float(length.max()) / step) + 1 + h + 1
    gaps = torch.linalg.vector_norm(dense.diff(dim=2), dim=-1)
    assert float(gaps.max()) <= step + ON_PATH_ATOL
    # Starts at the start, ends (and pads) at the final waypoint, holds every waypoint exactly.
    torch.testing.assert_close(dense[:, :, 0], start[:, None].expand(batch, n, 2))
    torch.testing.assert_close(dense[:, :, -1], paths[:, :, -1])
    d_to_wp = torch.linalg.vector_norm(dense[:, :, :, None] - paths[:, :, None], dim=-1).amin(dim=2)
    assert float(d_to_wp.max()) <= ON_PATH_ATOL
    # Arc length of the densified polyline equals the path's: all points lie on it, in order.
    torch.testing.assert_close(gaps.sum(-1), length, atol=1e-4, rtol=0)
    assert torch.all(dense[0, 1] == start[0])


def test_input_and_config_refusals():
    paths = torch.zeros(1, 1, 2, 2)
    start = torch.zeros(1, 2)
    goal = torch.ones(1, 2)
    with pytest.raises(ValueError, match="d_init_m must be finite and > 0"):
        compute_reward(paths, start, goal, torch.tensor([0.0]), wall_esdf, euclid_geodesic(goal))
    with pytest.raises(ValueError, match="d_init_m must be finite and > 0"):
        compute_reward(paths, start, goal, torch.tensor([math.inf]), wall_esdf, euclid_geodesic(goal))
    with pytest.raises(ValueError, match=r"paths_xy must have shape"):
        compute_reward(torch.zeros(1, 2, 2), start, goal, torch.tensor([1.0]), wall_esdf, euclid_geodesic(goal))
    with pytest.raises(ValueError, match="step_m"):
        densify(paths, start, 0.0)
    for kwargs, pattern in [
        (dict(lambda_col=-1.0), r"lambda_col must be >= 0, got -1.0"),
        (dict(robot_radius_m=0.0), r"robot_radius_m must be > 0, got 0.0"),
        (dict(densify_step_m=math.nan), r"densify_step_m must be a finite number, got nan"),
        (dict(dock_distance="manhattan"), r"dock_distance must be one of .* got 'manhattan'"),
        (dict(progress_normalised=1), r"progress_normalised must be a bool, got 1"),
        (dict(collision_mode="ignore"), r"collision_mode must be one of .* got 'ignore'"),
    ]:
        with pytest.raises(ValueError, match=pattern):
            RewardConfig(**kwargs)


TERMINAL = RewardConfig(collision_mode="terminal")


def test_literal_reward_prefers_cutting_through_a_wall():
    """Table I literal (the default): a path through the wall to the goal outscores a safe path
    that stops 2 m short. This is what made SIDP's targets collide; the default stays literal."""
    through = one([(1.0, 0), (2.0, 0), (3.0, 0), (4.0, 0)], goal=(4.0, 0.0))
    safe_short = one([(1.0, 0), (2.0, 0)], goal=(4.0, 0.0))
    assert through["collided"] and not safe_short["collided"]
    assert through["total"] > safe_short["total"]


def test_terminal_collision_mode_scores_the_path_up_to_the_crash():
    # Wall at x >= 3, radius 0.25: the first colliding point is at x = 2.75, so the path ends at
    # its last waypoint before that, (2, 0): 2 m long, 2 m from the goal, no docking.
    r = one([(1.0, 0), (2.0, 0), (3.0, 0), (4.0, 0)], goal=(4.0, 0.0), cfg=TERMINAL)
    assert r["collided"] and r["collision"] == -10.0
    assert r["path_length_m"] == pytest.approx(2.0, abs=REWARD_ATOL)
    assert r["d_final_m"] == pytest.approx(2.0, abs=REWARD_ATOL)
    assert r["step"] == pytest.approx(-0.5 * 2.0 / 4.0, abs=REWARD_ATOL)
    assert r["progress"] == pytest.approx(5.0 * 2.0, abs=REWARD_ATOL)
    assert r["dock"] == 0.0
    assert r["total"] == pytest.approx(-10.0 - 0.25 + 10.0, abs=REWARD_ATOL)
    # Exactly lambda_col below the collision-free path that stops where it crashed.
    safe = one([(1.0, 0), (2.0, 0)], goal=(4.0, 0.0), cfg=TERMINAL)
    assert not safe["collided"]
    assert r["total"] == pytest.approx(safe["total"] - 10.0, abs=REWARD_ATOL)
    # ... so the safe path that stops short now wins, unlike the literal reward.
    assert safe["total"] > r["total"]
    # A first segment that collides ends the path at the start: no progress, no length.
    r0 = one([(3.0, 0), (4.0, 0)], goal=(4.0, 0.0), cfg=TERMINAL)
    assert r0["path_length_m"] == 0.0 and r0["progress"] == pytest.approx(0.0, abs=REWARD_ATOL) and r0["dock"] == 0.0
    # A colliding path never docks, even when its pre-crash end is near the goal.
    # Pillar at (1.6, 0), radius 0.1: points with x > 1.25 collide; the last waypoint before the
    # crash, (1.1, 0), is 0.1 m from the goal.
    near = one([(0.5, 0), (1.0, 0), (1.1, 0.0), (2.0, 0.0)], goal=(1.2, 0.0), esdf=pillar_esdf((1.6, 0.0), 0.1), cfg=TERMINAL)
    assert near["collided"] and near["d_final_m"] == pytest.approx(0.1, abs=REWARD_ATOL) and near["dock"] == 0.0


def test_terminal_mode_leaves_collision_free_paths_unchanged():
    gen = torch.Generator().manual_seed(0)
    scale = torch.linspace(0.3, 1.5, 8)[None, :, None, None]
    paths = torch.cumsum(torch.rand(2, 8, 24, 2, generator=gen) * 0.1 * scale, dim=2)
    start = torch.zeros(2, 2)
    goal = torch.tensor([[2.0, 1.0], [1.0, 2.5]])
    d_init = torch.linalg.vector_norm(goal, dim=-1)
    esdf = lambda p: 1.5 - p[..., 0]  # noqa: E731  (a wall at x >= 1.5 m)
    a = compute_reward(paths, start, goal, d_init, esdf, euclid_geodesic(goal), CFG)
    b = compute_reward(paths, start, goal, d_init, esdf, euclid_geodesic(goal), TERMINAL)
    free = ~a["collided"]
    assert free.any() and (~free).any()
    for k in ("total", "step", "progress", "dock", "path_length_m", "d_final_m"):
        assert torch.allclose(a[k][free], b[k][free]), k
    assert torch.equal(a["collided"], b["collided"])
    assert bool((b["path_length_m"][~free] < a["path_length_m"][~free] + 1e-6).all())
    assert bool((b["dock"][~free] == 0).all())
