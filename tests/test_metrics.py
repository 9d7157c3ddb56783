"""One-shot metrics on hand-made episodes and paths; corruptions' monotonicity and contracts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sidp_train.metrics import (
    DEPTH_CORRUPTION_SEVERITY,
    RGB_CORRUPTION_SEVERITY,
    collision_rate,
    corrupt_depth,
    corrupt_rgb,
    distance_to_goal,
    explored_area,
    rsr,
    spl,
    success,
)

from conftest import rng

# The brief's bar for EA against closed forms; the measured worst case at the default
# cell (0.005 m, lattice-aligned 45 deg segments) is 1.3 %.
EA_REL_TOL = 0.02
# Cases whose edges lie on cell boundaries are exact up to float summation.
EA_EXACT_ATOL = 1e-9
SWEEP_W_M = 0.2

# 4 episodes: 0.3 m off (success), exactly 0.5 m off (success: "within" is inclusive),
# sqrt(2) m off (failure), on the goal but collided (failure).
FINAL = np.array([[0.0, 0.3], [5.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
GOAL = np.array([[0.0, 0.0], [5.0, 0.5], [0.0, 0.0], [0.0, 0.0]])
COLLIDED = np.array([False, False, False, True])


def test_success_collision_rate_distance_to_goal():
    s = success(FINAL, GOAL, COLLIDED)
    assert s.dtype == bool and s.tolist() == [True, True, False, False]
    assert success(FINAL, GOAL, COLLIDED, radius_m=1.5).tolist() == [True, True, True, False]
    assert collision_rate(COLLIDED) == 0.25
    assert distance_to_goal(FINAL, GOAL) == pytest.approx((0.3 + 0.5 + math.sqrt(2) + 0.0) / 4)


def test_spl_closed_form():
    s = success(FINAL, GOAL, COLLIDED)
    shortest = np.array([2.0, 4.0, 3.0, 5.0])
    taken = np.array([4.0, 4.0, 10.0, 5.0])
    assert spl(s, shortest, taken) == pytest.approx((2 / 4 + 4 / 4 + 0 + 0) / 4)
    # A path shorter than the geodesic (a grid artefact) caps at 1, never above.
    assert spl(np.array([True]), np.array([2.0]), np.array([1.0])) == 1.0
    with pytest.raises(ValueError, match="geodesic_shortest_m must be finite and > 0"):
        spl(np.array([True]), np.array([0.0]), np.array([1.0]))
    with pytest.raises(ValueError, match="empty"):
        spl(np.array([], dtype=bool), np.array([]), np.array([]))
    with pytest.raises(ValueError, match=r"path_length_m must have shape \(2,\)"):
        spl(np.array([True, False]), np.array([1.0, 2.0]), np.array([1.0]))


def test_rsr():
    assert rsr(0.4, 0.5) == pytest.approx(80.0)
    assert rsr(40.0, 50.0) == pytest.approx(80.0)  # unit-free: percent in, percent out
    assert math.isnan(rsr(0.0, 0.0))
    np.testing.assert_allclose(rsr(np.array([0.3, 0.2]), np.array([0.6, 0.0])), [50.0, np.nan])
    with pytest.raises(ValueError, match=">= 0"):
        rsr(-0.1, 0.5)


def test_ea_single_straight_segment():
    assert explored_area(np.array([[[0.0, 0.0], [1.0, 0.0]]])) == pytest.approx(0.2, abs=EA_EXACT_ATOL)
    # Multiples of 15 deg include the lattice-aligned worst case, 45 deg.
    for angle in np.linspace(0.0, math.pi, 13):
        seg = np.array([[[0.37, -0.21], [0.37 + math.cos(angle), -0.21 + math.sin(angle)]]])
        assert explored_area(seg) == pytest.approx(SWEEP_W_M * 1.0, rel=EA_REL_TOL), angle


def test_ea_identical_paths_count_once():
    path = np.array([[0.0, 0.0], [0.3, 0.1], [0.7, 0.0], [1.0, 0.4]])
    one = explored_area(path[None])
    assert explored_area(np.stack([path, path, path])) == pytest.approx(one, abs=EA_EXACT_ATOL)


def test_ea_perpendicular_crossing_segments():
    cross = np.array([[[-0.5, 0.0], [0.5, 0.0]], [[0.0, -0.5], [0.0, 0.5]]])
    expected = 2 * SWEEP_W_M * 1.0 - SWEEP_W_M**2
    assert explored_area(cross) == pytest.approx(expected, abs=EA_EXACT_ATOL)
    rotated = cross @ np.array([[math.cos(0.5), math.sin(0.5)], [-math.sin(0.5), math.cos(0.5)]])
    assert explored_area(rotated) == pytest.approx(expected, rel=EA_REL_TOL)


def test_ea_turn_has_a_round_join():
    # Two 1 m legs at 90 deg: two strips, minus their 0.1 x 0.1 overlap, plus the quarter
    # disc of radius 0.1 at the outer corner.
    corner = [np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])]
    expected = 2 * 0.2 - 0.1 * 0.1 + math.pi * 0.1**2 / 4
    assert explored_area(corner) == pytest.approx(expected, rel=EA_REL_TOL)


def test_ea_list_of_polylines_and_start():
    polys = [np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0.0, 2.0], [0.5, 2.0], [1.0, 2.0]])]
    assert explored_area(polys) == pytest.approx(0.4, abs=EA_EXACT_ATOL)
    # Prepending the start adds the first segment: (0,0)->(1,0) becomes (-1,0)->(0,0)->(1,0).
    assert explored_area([np.array([[0.0, 0.0], [1.0, 0.0]])], start_xy=(-1.0, 0.0)) == pytest.approx(
        0.4, abs=EA_EXACT_ATOL
    )
    assert explored_area([np.array([[1.0, 1.0]]), np.array([[2.0, 2.0], [2.0, 2.0]])]) == 0.0


def _ea_reference(polys, width_m, cell_m, offset):
    """Full-grid distance test on a finer, shifted grid (independent of the windowed code)."""
    half = width_m / 2
    allp = np.concatenate(polys)
    lo, hi = allp.min(0) - width_m, allp.max(0) + width_m
    xs = np.arange(lo[0], hi[0], cell_m) + offset[0]
    ys = np.arange(lo[1], hi[1], cell_m) + offset[1]
    pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    covered = np.zeros(len(pts), bool)
    for p in polys:
        a, b = p[:-1], p[1:]
        d = b - a
        length = np.linalg.norm(d, axis=1)
        v = pts[:, None] - a[None]
        along = (v * d[None]).sum(-1) / length
        across = np.abs(v[..., 0] * d[None, :, 1] - v[..., 1] * d[None, :, 0]) / length
        covered |= ((along >= 0) & (along <= length) & (across <= half)).any(1)
        if len(p) > 2:
            covered |= (np.linalg.norm(pts[:, None] - p[None, 1:-1], axis=-1) <= half).any(1)
    return covered.sum() * cell_m**2


def test_ea_matches_an_independent_fine_grid():
    g = rng(3)
    polys = [np.cumsum(g.uniform(-0.25, 0.3, size=(6, 2)), axis=0) for _ in range(4)]
    expected = _ea_reference(polys, SWEEP_W_M, 0.003, g.uniform(0, 0.003, 2))
    assert explored_area(polys) == pytest.approx(expected, rel=EA_REL_TOL)
    assert explored_area(polys, cell_m=0.01) == pytest.approx(expected, rel=EA_REL_TOL)


def test_ea_refusals():
    with pytest.raises(ValueError, match="width_m"):
        explored_area(np.zeros((1, 2, 2)), width_m=0.0)
    with pytest.raises(ValueError, match=r"shape \(P, H, 2\)"):
        explored_area(np.zeros((2, 2)))


def _image(seed=0, shape=(48, 64, 3)):
    # Mid-range texture: no clipping at severity 1, detail for the blur to remove.
    return rng(seed).integers(60, 196, size=shape, dtype=np.uint8)


@pytest.mark.parametrize("kind", sorted(RGB_CORRUPTION_SEVERITY))
def test_rgb_corruptions_grow_with_severity_and_keep_dtype_shape(kind):
    img = _image()
    deviations = []
    for severity in range(1, 6):
        out = corrupt_rgb(img, kind, severity, rng(1))
        assert out.dtype == np.uint8 and out.shape == img.shape
        deviations.append(np.abs(out.astype(float) - img).mean())
    assert deviations[0] > 0
    assert all(a < b for a, b in zip(deviations, deviations[1:])), deviations
    batch = np.stack([img, _image(1)])
    out = corrupt_rgb(batch, kind, 3, rng(1))
    assert out.shape == batch.shape and out.dtype == np.uint8


def test_rgb_corruption_details():
    # Blur acts per image: a batch gives the same as each image alone.
    imgs = np.stack([_image(0), _image(5)])
    np.testing.assert_array_equal(corrupt_rgb(imgs, "gaussian_blur", 2)[1], corrupt_rgb(imgs[1], "gaussian_blur", 2))
    flat = np.full((8, 8, 3), 77, np.uint8)
    np.testing.assert_array_equal(corrupt_rgb(flat, "gaussian_blur", 5), flat)
    # Brightness: black becomes grey V = c; a colour keeps its hue and saturation.
    black = np.zeros((2, 2, 3), np.uint8)
    np.testing.assert_array_equal(corrupt_rgb(black, "brightness", 3), np.full_like(black, round(0.3 * 255)))
    colour = np.array([[[100, 50, 0]]], np.uint8)
    out = corrupt_rgb(colour, "brightness", 1).astype(float)[0, 0]
    v_new = 100 / 255 + 0.1
    np.testing.assert_allclose(out, np.rint(np.array([100, 50, 0]) / 100 * v_new * 255))
    # Same seed, same noise.
    np.testing.assert_array_equal(
        corrupt_rgb(_image(), "gaussian_noise", 2, rng(4)), corrupt_rgb(_image(), "gaussian_noise", 2, rng(4))
    )


@pytest.mark.parametrize("severity", [0, 6, 2.5, True, "3"])
def test_severity_out_of_range_is_refused(severity):
    with pytest.raises(ValueError, match="severity must be an integer in 1..5"):
        corrupt_rgb(_image(), "brightness", severity, rng())
    with pytest.raises(ValueError, match="severity must be an integer in 1..5"):
        corrupt_depth(np.ones((4, 4), np.float32), "dropout", severity, rng())


def test_corruption_argument_refusals():
    with pytest.raises(ValueError, match="kind must be one of"):
        corrupt_rgb(_image(), "fog", 1, rng())
    with pytest.raises(ValueError, match="needs an rng"):
        corrupt_rgb(_image(), "gaussian_noise", 1)
    with pytest.raises(ValueError, match="uint8"):
        corrupt_rgb(_image().astype(np.float32), "brightness", 1)
    with pytest.raises(ValueError, match="kind must be one of"):
        corrupt_depth(np.ones((4, 4)), "holes", 1, rng())


def test_depth_dropout():
    depth = rng(2).uniform(0.1, 5.0, size=(2, 100, 100)).astype(np.float32)
    depth[:, :10] = 0.0  # invalid rows stay invalid
    valid = depth > 0
    previous_dropped = np.zeros_like(valid)
    for severity, share in enumerate(DEPTH_CORRUPTION_SEVERITY["dropout"], start=1):
        out = corrupt_depth(depth, "dropout", severity, rng(7))
        assert out.dtype == np.float32 and out.shape == depth.shape
        assert np.all(out[~valid] == 0)
        kept = out[valid] > 0
        np.testing.assert_array_equal(out[valid][kept], depth[valid][kept])
        # 18,000 valid pixels: binomial std <= 0.004, so 0.02 is > 5 sigma.
        assert (~kept).mean() == pytest.approx(share, abs=0.02)
        dropped = valid & (out == 0)
        assert np.all(dropped >= previous_dropped)  # same seed: nested masks
        previous_dropped = dropped
