"""One-shot evaluation metrics (SR, SPL, CR, DTG, EA, RSR) and the visual corruptions for RSR.

Definitions follow the SIDP paper's "Evaluation Metrics" (see also FORMATS.md):

- SR: reached within 0.5 m of the goal "without any collision" (NavDP's closed-loop
  benchmark uses 1.5 m: ``radius_m`` is an option).
- SPL = (1/N) sum_i S_i L_i / max(P_i, L_i), L the geodesic shortest distance, P the path length.
- CR: share of episodes with at least one collision. DTG: mean final Euclidean distance.
- EA: area of the union of 16 sampled trajectories, each swept 0.2 m wide.
- RSR = SR_perturbed / SR_clean x 100 %, with ImageNet-C style corruptions (severity 1-5).

SR, SPL and CR are returned as fractions in [0, 1] (the paper prints them in %); RSR is in
percent, as its formula says. Arrays are numpy; E = episodes.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.ndimage

__all__ = [
    "DEPTH_CORRUPTION_SEVERITY",
    "RGB_CORRUPTION_SEVERITY",
    "collision_rate",
    "corrupt_depth",
    "corrupt_rgb",
    "distance_to_goal",
    "explored_area",
    "rsr",
    "spl",
    "success",
]

# Parameter per severity 1..5, from ImageNet-C (Hendrycks & Dietterich, ICLR 2019,
# hendrycks/robustness ImageNet-C/imagenet_c corruptions.py, the 224 x 224 ImageNet set):
#   gaussian_noise: std of additive noise on intensities scaled to [0, 1];
#   gaussian_blur:  Gaussian sigma in pixels (skimage ``gaussian``: mode "nearest", truncate 4);
#                   ImageNet-C's sigmas are for 224 px images, the size NavDP's encoders see
#                   after letterboxing: corrupt the letterboxed image to match them;
#   brightness:     added to the HSV value channel (then clipped to [0, 1]).
RGB_CORRUPTION_SEVERITY: dict[str, tuple[float, ...]] = {
    "gaussian_noise": (0.08, 0.12, 0.18, 0.26, 0.38),
    "gaussian_blur": (1.0, 2.0, 3.0, 4.0, 6.0),
    "brightness": (0.1, 0.2, 0.3, 0.4, 0.5),
}
# Share of valid depth pixels set to 0 (= invalid, the store's convention) per severity.
# ImageNet-C has no depth corruption; this table is this project's choice (inferred, not
# from the paper): roughly geometric like ImageNet-C's noise steps, up to half of the
# pixels at severity 5, the order of the holes stereo depth leaves on textureless surfaces.
DEPTH_CORRUPTION_SEVERITY: dict[str, tuple[float, ...]] = {
    "dropout": (0.05, 0.1, 0.2, 0.35, 0.5),
}

# explored_area cuts segments into pieces at most this many swept widths long, so each
# piece fits a small window of cells: it sets the cost, not the result.
_EA_PIECE_WIDTHS = 2.0


def _as_xy(a, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (E, 2), got {arr.shape}")
    return arr


def _as_1d(a, name: str, n: int | None = None, dtype=np.float64) -> np.ndarray:
    arr = np.asarray(a, dtype=dtype)
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n):
        want = f"({n},)" if n is not None else "(E,)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty: a metric over zero episodes is undefined")
    return arr


def success(final_xy, goal_xy, collided, radius_m: float = 0.5) -> np.ndarray:
    """Per-episode success: final position within ``radius_m`` of the goal and no collision.

    Args:
        final_xy, goal_xy: (E, 2) metres, same frame. collided: (E,) bool.
        radius_m: success radius (paper: 0.5 m; "within" is inclusive).
    Returns:
        (E,) bool.
    """
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m must be a positive finite number, got {radius_m!r}")
    final = _as_xy(final_xy, "final_xy")
    goal = _as_xy(goal_xy, "goal_xy")
    if final.shape != goal.shape:
        raise ValueError(f"final_xy and goal_xy shapes differ: {final.shape} vs {goal.shape}")
    hit = _as_1d(collided, "collided", final.shape[0], dtype=bool)
    return (np.linalg.norm(final - goal, axis=1) <= radius_m) & ~hit


def spl(success, geodesic_shortest_m, path_length_m) -> float:
    """Success weighted by path length, a fraction in [0, 1].

    Args:
        success: (E,) bool, e.g. from ``success(...)`` (the name shadows it in here only).
        geodesic_shortest_m: (E,) L_i, finite, > 0 (a start on the goal makes
            L / max(P, L) undefined; goal samplers reject goals under 1 m anyway).
        path_length_m: (E,) P_i, finite, >= 0.
    """
    s = _as_1d(success, "success", dtype=bool)
    shortest = _as_1d(geodesic_shortest_m, "geodesic_shortest_m", s.shape[0])
    taken = _as_1d(path_length_m, "path_length_m", s.shape[0])
    if not (np.isfinite(shortest).all() and (shortest > 0).all()):
        raise ValueError("geodesic_shortest_m must be finite and > 0 for every episode")
    if not (np.isfinite(taken).all() and (taken >= 0).all()):
        raise ValueError("path_length_m must be finite and >= 0 for every episode")
    return float(np.mean(s * shortest / np.maximum(taken, shortest)))


def collision_rate(collided) -> float:
    """Share of episodes with at least one collision, a fraction in [0, 1]. collided: (E,) bool."""
    return float(np.mean(_as_1d(collided, "collided", dtype=bool)))


def distance_to_goal(final_xy, goal_xy) -> float:
    """Mean Euclidean distance from the final position to the goal, metres. Inputs (E, 2) metres."""
    final = _as_xy(final_xy, "final_xy")
    goal = _as_xy(goal_xy, "goal_xy")
    if final.shape != goal.shape or final.shape[0] == 0:
        raise ValueError(f"final_xy and goal_xy must be non-empty and alike, got {final.shape} and {goal.shape}")
    return float(np.mean(np.linalg.norm(final - goal, axis=1)))


def _polylines(paths_xy, start_xy) -> list[np.ndarray]:
    if isinstance(paths_xy, (list, tuple)):
        polys = [np.asarray(p, dtype=np.float64) for p in paths_xy]
    else:
        arr = np.asarray(paths_xy, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[-1] != 2:
            raise ValueError(f"paths_xy must have shape (P, H, 2) or be a list of (H_i, 2), got {arr.shape}")
        polys = list(arr)
    for i, p in enumerate(polys):
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"polyline {i} must have shape (H, 2), got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"polyline {i} holds non-finite coordinates")
    if start_xy is not None:
        start = np.asarray(start_xy, dtype=np.float64).reshape(1, 2)
        polys = [np.vstack([start, p]) for p in polys]
    return polys


def explored_area(paths_xy, width_m: float = 0.2, cell_m: float = 0.005, start_xy=None) -> float:
    """Area of the union of polylines swept ``width_m`` wide (EA), square metres.

    The swept shape of a polyline is the union of one rectangle per segment (flat ends: a
    1 m segment covers exactly 0.2 m^2) and a disc of diameter ``width_m`` at every interior
    vertex (round joins, so a turning path leaves no wedge gap). Path ends are flat, not
    round: round caps would add pi (w/2)^2 = 0.031 m^2 per path, 16 % of a 1 m segment.

    Rasterisation: a grid cell of side ``cell_m`` (centres at (i + 0.5) cell_m in the paths'
    frame) counts when its centre lies in the shape. Axis-aligned strips whose width is a
    multiple of ``cell_m`` come out exact. Measured relative error on a 1 m segment (500
    random angles and offsets; 400 placements at the lattice-aligned slopes 1, 1/2, 1/3, 2/3,
    the worst case):

        cell_m   random: max / rms    aligned slopes: max
        0.02     2.6 % / 0.37 %       6.6 %
        0.01     2.5 % / 0.20 %       3.0 %
        0.005    0.5 % / 0.04 %       1.3 %

    hence the default 0.005 m: within 2 % at any angle. The worst case grows like
    perimeter x cell_m / 2. Cost: 16 NavDP-like paths of 24 waypoints take ~0.13 s on
    2 CPU cores (0.04 s at 0.01 m); no Python loop over points (only over the P polylines).

    Args:
        paths_xy: (P, H, 2) array or a list of (H_i, 2) polylines, metres (NavDP: 16 x 24).
        width_m: swept width (paper: 0.2 m).
        cell_m: raster cell, metres.
        start_xy: optional (2,) point prepended to every polyline (NavDP waypoints exclude
            the start, so pass the robot position to include the first segment).
    Returns:
        area in m^2 (float). Polylines with fewer than 2 distinct points contribute nothing.
    """
    for name, value in (("width_m", width_m), ("cell_m", cell_m)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    polys = _polylines(paths_xy, start_xy)
    if not polys:
        return 0.0
    half_w = width_m / 2.0
    a = np.concatenate([p[:-1] for p in polys])
    b = np.concatenate([p[1:] for p in polys])
    joins = np.concatenate([p[1:-1] for p in polys if len(p) >= 3] or [np.zeros((0, 2))])
    seg_len = np.linalg.norm(b - a, axis=1)
    nonzero = seg_len > 0
    a, b, seg_len = a[nonzero], b[nonzero], seg_len[nonzero]
    if a.shape[0] == 0:
        return 0.0

    # Long segments are cut into collinear pieces so every piece fits one small window of cells.
    piece_max_m = _EA_PIECE_WIDTHS * width_m
    n_sub = np.maximum(np.ceil(seg_len / piece_max_m).astype(np.int64), 1)
    seg_id = np.repeat(np.arange(a.shape[0]), n_sub)
    j = np.arange(int(n_sub.sum())) - np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
    d = (b - a)[seg_id] / n_sub[seg_id, None]  # (Q, 2) piece vector
    pa = a[seg_id] + j[:, None] * d  # (Q, 2) piece start
    piece_len = seg_len[seg_id] / n_sub[seg_id]

    covered = [_rect_cells(pa, d, piece_len, half_w, cell_m, piece_max_m)]
    if joins.shape[0]:
        covered.append(_disc_cells(joins, half_w, cell_m))
    cells = np.concatenate(covered)
    if cells.shape[0] == 0:
        return 0.0
    lo = cells.min(axis=0)
    grid = np.zeros(tuple(cells.max(axis=0) - lo + 1), dtype=bool)
    grid[cells[:, 0] - lo[0], cells[:, 1] - lo[1]] = True
    return float(grid.sum()) * cell_m**2


def _rect_cells(pa, d, length, half_w, cell_m, piece_max_m) -> np.ndarray:
    """(K, 2) int64 cell indices whose centres lie in the pieces' rectangles (inclusive)."""
    radius = int(math.ceil((piece_max_m / 2 + half_w) / cell_m)) + 1
    off = np.arange(-radius, radius + 1)
    mid_idx = np.floor((pa + d / 2) / cell_m).astype(np.int64)  # (Q, 2)
    # Cell centre minus piece start, separable in the two window axes.
    base = (mid_idx + 0.5) * cell_m - pa  # (Q, 2)
    vx = base[:, 0, None] + off[None] * cell_m  # (Q, W)
    vy = base[:, 1, None] + off[None] * cell_m  # (Q, W)
    ux, uy = d[:, 0] / length, d[:, 1] / length  # unit direction
    along = (vx * ux[:, None])[:, :, None] + (vy * uy[:, None])[:, None, :]  # (Q, W, W)
    across = (vx * uy[:, None])[:, :, None] - (vy * ux[:, None])[:, None, :]
    inside = (along >= 0) & (along <= length[:, None, None]) & (np.abs(across) <= half_w)
    q, i, k = np.nonzero(inside)
    return np.stack([mid_idx[q, 0] + off[i], mid_idx[q, 1] + off[k]], axis=1)


def _disc_cells(centres, half_w, cell_m) -> np.ndarray:
    """(K, 2) int64 cell indices whose centres lie within ``half_w`` of a join vertex."""
    radius = int(math.ceil(half_w / cell_m)) + 1
    off = np.arange(-radius, radius + 1)
    idx = np.floor(centres / cell_m).astype(np.int64)
    base = (idx + 0.5) * cell_m - centres
    vx = base[:, 0, None] + off[None] * cell_m
    vy = base[:, 1, None] + off[None] * cell_m
    inside = (vx**2)[:, :, None] + (vy**2)[:, None, :] <= half_w**2
    q, i, k = np.nonzero(inside)
    return np.stack([idx[q, 0] + off[i], idx[q, 1] + off[k]], axis=1)


def rsr(sr_perturbed, sr_clean):
    """Relative success retention, percent: ``100 * SR_perturbed / SR_clean``.

    Both rates in the same unit (fractions or percent); scalars or broadcastable arrays.
    Where SR_clean = 0 the result is NaN: retention of nothing is undefined, and 0 (or 100)
    would put a number on an experiment that measured nothing; NaN propagates into any
    mean, so such a cell cannot silently pull an mRSR up or down.
    """
    p = np.asarray(sr_perturbed, dtype=np.float64)
    c = np.asarray(sr_clean, dtype=np.float64)
    if (p < 0).any() or (c < 0).any() or not (np.isfinite(p).all() and np.isfinite(c).all()):
        raise ValueError("success rates must be finite and >= 0")
    out = np.divide(100.0 * p, c, out=np.full(np.broadcast(p, c).shape, np.nan), where=c > 0)
    return float(out) if out.ndim == 0 else out


def _check_severity(severity) -> int:
    if isinstance(severity, bool) or not isinstance(severity, (int, np.integer)) or not 1 <= severity <= 5:
        raise ValueError(f"severity must be an integer in 1..5 (ImageNet-C levels), got {severity!r}")
    return int(severity)


def corrupt_rgb(rgb, kind: str, severity: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """ImageNet-C style corruption of RGB images.

    Args:
        rgb: (..., H, W, 3) uint8 images (any leading batch dims, e.g. the 8 memory frames).
        kind: "gaussian_noise", "gaussian_blur" or "brightness" (RGB_CORRUPTION_SEVERITY).
        severity: 1..5.
        rng: needed by "gaussian_noise"; the same seed gives nested corruptions across
            severities (the same noise field, scaled).
    Returns:
        (..., H, W, 3) uint8, rounded to the nearest level (ImageNet-C truncates; rounding
        keeps a severity-1 corruption from darkening the image by half a level on average).
    """
    if kind not in RGB_CORRUPTION_SEVERITY:
        raise ValueError(f"kind must be one of {sorted(RGB_CORRUPTION_SEVERITY)}, got {kind!r}")
    c = RGB_CORRUPTION_SEVERITY[kind][_check_severity(severity) - 1]
    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.ndim < 3 or img.shape[-1] != 3:
        raise ValueError(f"rgb must be uint8 with shape (..., H, W, 3), got {img.dtype} {img.shape}")
    x = img.astype(np.float32) / 255.0
    if kind == "gaussian_noise":
        if rng is None:
            raise ValueError("gaussian_noise needs an rng (np.random.Generator) for reproducible corruptions")
        x = x + rng.normal(scale=c, size=x.shape).astype(np.float32)
    elif kind == "gaussian_blur":
        sigma = (0.0,) * (x.ndim - 3) + (c, c, 0.0)
        x = scipy.ndimage.gaussian_filter(x, sigma=sigma, mode="nearest", truncate=4.0)
    else:
        # HSV value = max channel; raising V with H and S fixed scales the RGB triple by
        # V_new / V (black, S = 0 by convention, becomes grey V_new): skimage's rgb2hsv ->
        # hsv2rgb round trip without the colour-space conversion.
        v = x.max(axis=-1, keepdims=True)
        v_new = np.clip(v + c, 0.0, 1.0)
        scale = np.divide(v_new, v, out=np.zeros_like(v), where=v > 0)
        x = np.where(v > 0, x * scale, v_new)
    return np.rint(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def corrupt_depth(depth_m, kind: str = "dropout", severity: int = 1, rng: np.random.Generator | None = None):
    """Depth corruption for RSR: drop a share of valid pixels to 0 (invalid).

    Args:
        depth_m: (..., H, W) float metres, 0 = invalid (stays 0).
        kind: "dropout" (DEPTH_CORRUPTION_SEVERITY).
        severity: 1..5.
        rng: required; the same seed gives nested masks across severities.
    Returns:
        (..., H, W) float32 metres.
    """
    if kind not in DEPTH_CORRUPTION_SEVERITY:
        raise ValueError(f"kind must be one of {sorted(DEPTH_CORRUPTION_SEVERITY)}, got {kind!r}")
    share = DEPTH_CORRUPTION_SEVERITY[kind][_check_severity(severity) - 1]
    if rng is None:
        raise ValueError("corrupt_depth needs an rng (np.random.Generator) for reproducible corruptions")
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim < 2:
        raise ValueError(f"depth_m must have shape (..., H, W), got {depth.shape}")
    drop = rng.random(depth.shape) < share
    return np.where(drop, np.float32(0.0), depth).astype(np.float32)

