"""Stage ``sample-goals``: point goals with difficulty labels, goal-agnostic goals and
per-goal geodesic distance fields, from a scene's navigation maps.

Rules (each an option of ``GoalConfig``; in the spirit of the Habitat PointNav generator):

- A start whose base cell is not traversable (inside or too close to an obstacle) is
  skipped and counted (``skipped_starts``), never an error unless every start is skipped.
- Point goals: traversable cells on the start's island with geodesic distance (fast
  marching, scikit-fmm, metres) in [min_geodesic_m, max_geodesic_m]; a pair with
  geodesic/Euclidean ratio r < straight_ratio is kept with probability
  20 (r - 0.98)^2 (near-straight pairs are down-sampled).
- Difficulty: the geodesic bin (easy [1, 3), medium [3, 6), hard [6, inf) m by default);
  a pair whose detour ratio is at least ``detour_promote_ratio`` moves up one level.
- Goal-agnostic goals: traversable, reachable cells on the start's island within
  +-agnostic_half_angle_deg of the start heading and agnostic_range_m away (Euclidean).
- Geodesic fields: per goal, the fast-marching distance to the goal over the scene's
  traversable cells, stored in centimetres as uint16 (65535 = unreachable), cropped to
  the traversable bounding box. ``distance()`` returns metres, +inf where unreachable.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sidp_data import layout
from sidp_data.errors import InputDataError, StoreError

GOALS_DIR = "goals"
GEODESIC = "geodesic"
GEODESIC_CM = "geodesic/distance_cm"
GEODESIC_UNREACHABLE = 65535
KIND_POINT, KIND_AGNOSTIC = "point", "agnostic"

# Fast marching from a point: phi is initialised as |x - start| - r0, so skfmm starts
# from a circle of radius r0 with sub-cell accuracy; r0 is added back.
FMM_SEED_RADIUS_CELLS = 3.0


@dataclass(frozen=True)
class GoalConfig:
    """Options of ``sidp-data sample-goals``."""

    goals_per_start: int = 16
    mix: tuple[tuple[str, float], ...] = (("easy", 0.4), ("medium", 0.4), ("hard", 0.2))
    bins_m: tuple[tuple[str, float, float], ...] = (("easy", 1.0, 3.0), ("medium", 3.0, 6.0), ("hard", 6.0, float("inf")))
    min_geodesic_m: float = 1.0
    max_geodesic_m: float = 30.0
    straight_ratio: float = 1.1
    detour_promote_ratio: float = 1.5
    agnostic_per_start: int = 4
    agnostic_half_angle_deg: float = 60.0
    agnostic_range_m: tuple[float, float] = (3.0, 5.0)
    strict_quotas: bool = False  # a difficulty a scene cannot fill is an error, not a warning
    seed: int = 0

    def __post_init__(self):
        if self.goals_per_start < 0 or self.agnostic_per_start < 0:
            raise ValueError("goals_per_start and agnostic_per_start must be >= 0")
        if self.goals_per_start == 0 and self.agnostic_per_start == 0:
            raise ValueError("nothing to sample: goals_per_start and agnostic_per_start are both 0")
        names = [b[0] for b in self.bins_m]
        if len(set(names)) != len(names):
            raise ValueError(f"bins_m has repeated names: {names}")
        for name, lo, hi in self.bins_m:
            if not lo < hi:
                raise ValueError(f"bin '{name}' must have lo < hi, got [{lo}, {hi})")
        edges = sorted(self.bins_m, key=lambda b: b[1])
        for a, b in zip(edges, edges[1:]):
            if a[2] > b[1]:
                raise ValueError(f"bins '{a[0]}' and '{b[0]}' overlap")
        weights = dict(self.mix)
        unknown = set(weights) - set(names)
        if unknown:
            raise ValueError(f"mix names {sorted(unknown)} are not bins (bins: {names})")
        if any(w < 0 for w in weights.values()) or abs(sum(weights.values()) - 1.0) > 1e-6:
            raise ValueError(f"mix weights must be >= 0 and sum to 1, got {weights}")
        if not 0 < self.min_geodesic_m < self.max_geodesic_m:
            raise ValueError(f"need 0 < min_geodesic_m < max_geodesic_m, got {self.min_geodesic_m}, {self.max_geodesic_m}")
        for name, w in weights.items():
            lo, hi = next((b[1], b[2]) for b in self.bins_m if b[0] == name)
            if w > 0 and (hi <= self.min_geodesic_m or lo >= self.max_geodesic_m):
                raise ValueError(f"bin '{name}' [{lo}, {hi}) m lies outside the geodesic range "
                                 f"[{self.min_geodesic_m}, {self.max_geodesic_m}] m: its quota can never be met")
        lo, hi = self.agnostic_range_m
        if not 0 < lo < hi:
            raise ValueError(f"agnostic_range_m must be 0 < lo < hi, got {self.agnostic_range_m}")
        if not 0 < self.agnostic_half_angle_deg <= 180:
            raise ValueError(f"agnostic_half_angle_deg must be in (0, 180], got {self.agnostic_half_angle_deg}")

    def quotas(self) -> dict[str, int]:
        """Goals per difficulty for one start: largest-remainder rounding of the mix."""
        w = dict(self.mix)
        raw = {k: self.goals_per_start * v for k, v in w.items()}
        q = {k: int(np.floor(v)) for k, v in raw.items()}
        rest = self.goals_per_start - sum(q.values())
        for k in sorted(raw, key=lambda k: raw[k] - q[k], reverse=True)[:rest]:
            q[k] += 1
        return q


# -- fields -----------------------------------------------------------------------------
def geodesic_from(traversable: np.ndarray, cell_m: float, origin_xy_m: np.ndarray, point_xy_m) -> np.ndarray:
    """(X, Y) fast-marching distance (metres) from ``point_xy_m`` through traversable cells;
    +inf where unreachable (other islands, obstacles)."""
    import skfmm

    X, Y = traversable.shape
    xs = origin_xy_m[0] + cell_m * np.arange(X)
    ys = origin_xy_m[1] + cell_m * np.arange(Y)
    r0 = FMM_SEED_RADIUS_CELLS * cell_m
    phi = np.hypot(xs[:, None] - point_xy_m[0], ys[None, :] - point_xy_m[1]) - r0
    # The initial front is the circle, cut where an obstacle hides it from the point: a
    # cell near the circle that does not see the point gets phi > 0 (outside the front),
    # so the front cannot jump an obstacle corner next to the point; masked cells are skipped.
    near = (phi <= 2.0 * cell_m) & traversable
    ni, nj = np.nonzero(near)
    if ni.size:
        f = np.linspace(0.0, 1.0, 9)[None, :]
        px = point_xy_m[0] + f * (xs[ni][:, None] - point_xy_m[0])
        py = point_xy_m[1] + f * (ys[nj][:, None] - point_xy_m[1])
        ci = np.clip(np.round((px - origin_xy_m[0]) / cell_m).astype(int), 0, X - 1)
        cj = np.clip(np.round((py - origin_xy_m[1]) / cell_m).astype(int), 0, Y - 1)
        hidden = ~traversable[ci, cj].all(axis=1)
        phi[ni[hidden], nj[hidden]] = np.maximum(phi[ni[hidden], nj[hidden]], 0.0) + cell_m
    seed = (phi <= 0) & traversable
    if not seed.any():
        return np.full((X, Y), np.inf)
    mask = ~traversable
    try:
        d = skfmm.distance(np.ma.MaskedArray(phi, mask), dx=cell_m)
    except ValueError:  # the zero contour is fully masked: nothing reachable
        return np.full((X, Y), np.inf)
    out = np.ma.filled(d.astype(np.float64), np.inf) + r0
    out[seed] = np.hypot(xs[:, None] - point_xy_m[0], ys[None, :] - point_xy_m[1])[seed]
    out[~traversable] = np.inf
    return out


def fill_unreachable(field: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y) field with +inf -> (field with 0 where unreachable, float32 reachability 0/1):
    the two planes ``bilinear_lookup`` blends, so the answer near an island's edge is the
    bilinear blend of the reachable corners only (weights renormalised)."""
    reach = np.isfinite(field)
    return np.where(reach, field, 0.0).astype(np.float32), reach.astype(np.float32)


def _bilinear_chunk(filled, reach, origin, inv_cell, pts, out):
    X, Y = filled.shape
    fi = ((pts[:, 0] - origin[0]) * inv_cell).astype(np.float32)
    fj = ((pts[:, 1] - origin[1]) * inv_cell).astype(np.float32)
    inside = (fi >= 0) & (fi <= X - 1) & (fj >= 0) & (fj <= Y - 1)  # False for NaN
    i0 = np.clip(np.nan_to_num(fi, nan=-1.0).astype(np.int32), 0, max(X - 2, 0))
    j0 = np.clip(np.nan_to_num(fj, nan=-1.0).astype(np.int32), 0, max(Y - 2, 0))
    tx = fi - i0
    ty = fj - j0
    k = i0 * Y + j0

    def blend(flat):
        v00, v01, v10, v11 = flat[k], flat[k + 1], flat[k + Y], flat[k + Y + 1]
        a = v00 + ty * (v01 - v00)
        b = v10 + ty * (v11 - v10)
        return a + tx * (b - a)

    num = blend(filled.reshape(-1))
    den = blend(reach.reshape(-1))
    ok = inside & (den > 1e-6)
    out[:] = np.where(ok, num / np.maximum(den, np.float32(1e-6)), np.float32(np.inf))


def bilinear_lookup(filled: np.ndarray, reachable: np.ndarray, origin_xy_m, cell_m: float, points_xy_m) -> np.ndarray:
    """Bilinear lookup at (N, 2) world points over reachable cells only (weights
    renormalised), from the planes of ``fill_unreachable``; +inf where no surrounding cell
    is reachable, outside the grid, or the point is NaN. Two threads over chunks: numpy
    releases the GIL in these kernels."""
    from concurrent.futures import ThreadPoolExecutor

    pts = np.asarray(points_xy_m, np.float64).reshape(-1, 2)
    out = np.empty(len(pts), np.float32)
    origin = np.asarray(origin_xy_m, np.float64)
    step = 1 << 18
    chunks = [slice(i, min(i + step, len(pts))) for i in range(0, len(pts), step)]
    if len(chunks) <= 1:
        _bilinear_chunk(filled, reachable, origin, 1.0 / cell_m, pts, out)
        return out
    with ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as ex:
        list(ex.map(lambda c: _bilinear_chunk(filled, reachable, origin, 1.0 / cell_m, pts[c], out[c]), chunks))
    return out


class GeodesicField:
    """Distance to one goal over the scene's navigation grid (metres, +inf unreachable)."""

    def __init__(self, distance_m: np.ndarray, origin_xy_m, cell_m: float, goal_id: int):
        self.distance_m = distance_m
        self.origin_xy_m = np.asarray(origin_xy_m, np.float64)
        self.cell_m = float(cell_m)
        self.goal_id = goal_id
        self._filled, self._reach = fill_unreachable(distance_m)

    def distance(self, points_xy_m) -> np.ndarray:
        """(N, 2) world x, y (metres) -> (N,) float32 geodesic distance to the goal, bilinear
        between cell centres; +inf where none of the four surrounding cells is reachable or the
        point lies outside the grid. Never NaN."""
        return bilinear_lookup(self._filled, self._reach, self.origin_xy_m, self.cell_m, points_xy_m)


class GeodesicFields:
    """All of a scene's goal fields, for batched lookup in training (numpy or torch)."""

    def __init__(self, array, attrs: dict):
        self._array = array
        self.attrs = attrs
        self.origin_xy_m = np.asarray(attrs["origin_xy_m"], np.float64)
        self.cell_m = float(attrs["cell_m"])
        self._cache: dict[int, GeodesicField] = {}
        self._torch = {}

    def __len__(self) -> int:
        return int(self._array.shape[0])

    @staticmethod
    def _decode(raw: np.ndarray) -> np.ndarray:
        out = raw.astype(np.float32) / 100.0
        out[raw == GEODESIC_UNREACHABLE] = np.inf
        return out

    def field(self, goal_id: int) -> GeodesicField:
        if not 0 <= goal_id < len(self):
            raise StoreError(None, f"goal {goal_id} out of range: the scene has {len(self)} goals")
        if goal_id not in self._cache:
            self._cache[goal_id] = GeodesicField(self._decode(self._array[goal_id]), self.origin_xy_m, self.cell_m, goal_id)
        return self._cache[goal_id]

    def distance_torch(self, goal_ids, points_xy_m, unreachable_m: float = float("inf")):
        """Batched: goal_ids (B,) long, points (B, P, 2) world metres -> (B, P) distances,
        the same definition as ``GeodesicField.distance`` (``unreachable_m`` where that is inf)."""
        import torch

        dev = points_xy_m.device
        if dev not in self._torch:
            filled, reach = zip(*(fill_unreachable(self._decode(self._array[g])) for g in range(len(self))))
            self._torch[dev] = (torch.from_numpy(np.stack(filled)).to(dev), torch.from_numpy(np.stack(reach)).to(dev))
        F, R = self._torch[dev]
        G, X, Y = F.shape
        origin = torch.tensor(self.origin_xy_m, dtype=torch.float32, device=dev)
        ij = (points_xy_m.to(torch.float32) - origin) / self.cell_m
        fi, fj = ij[..., 0], ij[..., 1]
        inside = (fi >= 0) & (fi <= X - 1) & (fj >= 0) & (fj <= Y - 1)
        fi, fj = torch.nan_to_num(fi, nan=-1.0), torch.nan_to_num(fj, nan=-1.0)
        i0 = torch.floor(fi).long().clamp(0, X - 2)
        j0 = torch.floor(fj).long().clamp(0, Y - 2)
        tx, ty = fi - i0, fj - j0
        base = goal_ids.long().reshape(-1, *([1] * (fi.dim() - 1))) * (X * Y)
        k = base + i0 * Y + j0

        def blend(flat):
            v00, v01, v10, v11 = flat[k], flat[k + 1], flat[k + Y], flat[k + Y + 1]
            a = v00 + ty * (v01 - v00)
            b = v10 + ty * (v11 - v10)
            return a + tx * (b - a)

        den = blend(R.reshape(-1))
        val = blend(F.reshape(-1)) / den.clamp(min=1e-6)
        ok = inside & (den > 1e-6)
        return torch.where(ok, val, torch.full_like(val, unreachable_m))


# -- sampling ---------------------------------------------------------------------------
@dataclass
class SceneGoals:
    scene_id: str
    rows: list[dict]
    fields_cm: np.ndarray  # (G, Xc, Yc) uint16
    crop_origin_xy_m: np.ndarray
    cell_m: float
    skipped_starts: int
    shortfall: dict[str, int] = field(default_factory=dict)
    requested: dict[str, int] = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def _difficulty(geo: np.ndarray, ratio: np.ndarray, cfg: GoalConfig) -> np.ndarray:
    bins = sorted(cfg.bins_m, key=lambda b: b[1])
    names = [b[0] for b in bins]
    level = np.full(geo.shape, -1)
    for k, (_, lo, hi) in enumerate(bins):
        level[(geo >= lo) & (geo < hi)] = k
    promote = (ratio >= cfg.detour_promote_ratio) & (level >= 0)
    level = np.where(promote, np.minimum(level + 1, len(bins) - 1), level)
    return np.array([names[k] if k >= 0 else "" for k in level.ravel()], dtype=object).reshape(geo.shape)


def sample_scene_goals(scene_id: str, traversable: np.ndarray, island: np.ndarray, origin_xy_m, cell_m: float,
                       starts: list[dict], cfg: GoalConfig) -> SceneGoals:
    """Sample goals for every start of one scene. ``starts``: dicts with start_id, base_x_m,
    base_y_m, base_yaw_rad (starts.parquet rows). Pure arrays in, rows out: testable on
    hand-made grids."""
    t0 = time.perf_counter()
    if not traversable.any():
        raise InputDataError(None, f"scene '{scene_id}' has no traversable cell")
    origin_xy_m = np.asarray(origin_xy_m, np.float64)
    rng = np.random.default_rng([cfg.seed, int.from_bytes(scene_id.encode()[:8].ljust(8, b"\0"), "little")])
    X, Y = traversable.shape
    xs = origin_xy_m[0] + cell_m * np.arange(X)
    ys = origin_xy_m[1] + cell_m * np.arange(Y)
    quotas = cfg.quotas()
    requested = {k: 0 for k in quotas}
    got = {k: 0 for k in quotas}
    rows: list[dict] = []
    goal_cells: list[tuple[float, float]] = []
    skipped = 0
    n_labelled = 0
    label_s = 0.0
    for st in starts:
        sx, sy, syaw = st["base_x_m"], st["base_y_m"], st["base_yaw_rad"]
        ci, cj = int(round((sx - origin_xy_m[0]) / cell_m)), int(round((sy - origin_xy_m[1]) / cell_m))
        if not (0 <= ci < X and 0 <= cj < Y) or not traversable[ci, cj]:
            skipped += 1
            continue
        tl = time.perf_counter()
        geo = geodesic_from(traversable, cell_m, origin_xy_m, (sx, sy))
        same = (island == island[ci, cj]) & np.isfinite(geo)
        cand_i, cand_j = np.nonzero(same)
        gx, gy = xs[cand_i], ys[cand_j]
        g = geo[cand_i, cand_j]
        e = np.hypot(gx - sx, gy - sy)
        ratio = g / np.maximum(e, 1e-9)
        n_labelled += len(g)
        # Arrival heading: along the distance-from-start gradient at the goal.
        gi, gj = np.gradient(np.where(np.isfinite(geo), geo, np.nan), cell_m)
        for k, n in quotas.items():
            requested[k] += n
        if cfg.goals_per_start:
            ok = (g >= cfg.min_geodesic_m) & (g <= cfg.max_geodesic_m) & (e > 0)
            near = ok & (ratio < cfg.straight_ratio)
            keep_p = np.clip(20.0 * (ratio - 0.98) ** 2, 0.0, 1.0)
            ok &= ~near | (rng.random(len(g)) < keep_p)
            diff = _difficulty(g, ratio, cfg)
            for k, n in quotas.items():
                pool = np.flatnonzero(ok & (diff == k))
                take = rng.choice(pool, size=min(n, len(pool)), replace=False) if n and len(pool) else np.zeros(0, int)
                got[k] += len(take)
                for c in take:
                    rows.append(_row(scene_id, st, KIND_POINT, gx[c], gy[c], gi[cand_i[c], cand_j[c]], gj[cand_i[c], cand_j[c]],
                                     g[c], e[c], k))
        label_s += time.perf_counter() - tl
        if cfg.agnostic_per_start:
            bearing = np.arctan2(gy - sy, gx - sx) - syaw
            bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
            lo, hi = cfg.agnostic_range_m
            ok = (e >= lo) & (e <= hi) & (np.abs(bearing) <= np.deg2rad(cfg.agnostic_half_angle_deg))
            pool = np.flatnonzero(ok)
            take = rng.choice(pool, size=min(cfg.agnostic_per_start, len(pool)), replace=False) if len(pool) else []
            for c in take:
                rows.append(_row(scene_id, st, KIND_AGNOSTIC, gx[c], gy[c], gi[cand_i[c], cand_j[c]], gj[cand_i[c], cand_j[c]],
                                 g[c], e[c], KIND_AGNOSTIC))
            got.setdefault(KIND_AGNOSTIC, 0)
            got[KIND_AGNOSTIC] += len(take)
            requested[KIND_AGNOSTIC] = requested.get(KIND_AGNOSTIC, 0) + cfg.agnostic_per_start
    if skipped == len(starts):
        raise InputDataError(None, f"scene '{scene_id}': all {len(starts)} starts lie outside the traversable map (inside or too close to obstacles)")
    shortfall = {k: requested[k] - got.get(k, 0) for k in requested if requested[k] > got.get(k, 0)}
    if shortfall and cfg.strict_quotas:
        raise InputDataError(None, f"scene '{scene_id}' cannot fill its quotas: " + ", ".join(
            f"{k} {got.get(k, 0)}/{requested[k]}" for k in shortfall))
    for gid, r in enumerate(rows):
        r["goal_id"] = gid
    # Distance-to-goal fields, cropped to the traversable bounding box.
    ii, jj = np.nonzero(traversable)
    i0, i1, j0, j1 = ii.min(), ii.max() + 1, jj.min(), jj.max() + 1
    crop_origin = origin_xy_m + cell_m * np.array([i0, j0])
    tf = time.perf_counter()
    fields = np.full((len(rows), i1 - i0, j1 - j0), GEODESIC_UNREACHABLE, np.uint16)
    sub = traversable[i0:i1, j0:j1]
    for gid, r in enumerate(rows):
        d = geodesic_from(sub, cell_m, crop_origin, (r["goal_x_m"], r["goal_y_m"]))
        cm = np.round(d * 100.0)
        fields[gid] = np.where(np.isfinite(cm) & (cm < GEODESIC_UNREACHABLE), cm, GEODESIC_UNREACHABLE).astype(np.uint16)
    stats = {"seconds": time.perf_counter() - t0, "label_seconds": label_s, "field_seconds": time.perf_counter() - tf,
             "candidates_labelled": n_labelled, "goals": len(rows)}
    return SceneGoals(scene_id, rows, fields, crop_origin, cell_m, skipped, shortfall, requested, stats)


def _row(scene_id, st, kind, gx, gy, grad_x, grad_y, geo, euc, difficulty) -> dict:
    sx, sy, syaw = st["base_x_m"], st["base_y_m"], st["base_yaw_rad"]
    yaw = float(np.arctan2(grad_y, grad_x)) if np.isfinite(grad_x) and np.isfinite(grad_y) and (grad_x or grad_y) \
        else float(np.arctan2(gy - sy, gx - sx))
    c, s = np.cos(syaw), np.sin(syaw)
    dx, dy = gx - sx, gy - sy
    return {
        "scene_id": scene_id, "goal_id": -1, "start_id": int(st["start_id"]), "kind": kind,
        "goal_x_m": float(gx), "goal_y_m": float(gy), "goal_yaw_rad": yaw,
        "goal_x_base_m": float(c * dx + s * dy), "goal_y_base_m": float(-s * dx + c * dy),
        "goal_yaw_base_rad": float((yaw - syaw + np.pi) % (2 * np.pi) - np.pi),
        "geodesic_m": float(geo), "euclidean_m": float(euc), "ratio": float(geo / max(euc, 1e-9)),
        "difficulty": difficulty,
    }


# -- store ------------------------------------------------------------------------------
def goals_table_path(root: Path, scene_id: str) -> Path:
    return Path(root) / GOALS_DIR / f"{scene_id}.parquet"


def write_scene_goals(root: Path, sg: SceneGoals, cfg: GoalConfig) -> None:
    """Fields into scenes/<id>/geodesic (staged, then renamed), then the goal table (tmp, rename)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    import zarr

    from sidp_data.schema import GOALS_SCHEMA
    from sidp_data.store import zarr_codecs

    scene_dir = Path(root) / layout.SCENES_DIR / sg.scene_id
    staging = scene_dir / f".staging-{uuid.uuid4().hex[:8]}"
    g = zarr.open_group(str(staging), mode="w", zarr_format=3)
    G, Xc, Yc = sg.fields_cm.shape
    g.create_array(GEODESIC_CM, data=sg.fields_cm, chunks=(1, max(Xc, 1), max(Yc, 1)), compressors=zarr_codecs("field"),
                   fill_value=GEODESIC_UNREACHABLE, attributes={
                       "unit": "cm", "unreachable": GEODESIC_UNREACHABLE, "origin_xy_m": [float(v) for v in sg.crop_origin_xy_m],
                       "cell_m": sg.cell_m, "frame": "world", "meaning": "fast-marching distance to goal_id over traversable cells"})
    dst = scene_dir / GEODESIC
    old = None
    if dst.exists():
        old = scene_dir / f".old-{GEODESIC}-{uuid.uuid4().hex[:8]}"
        os.replace(dst, old)
    os.replace(staging / GEODESIC, dst)
    shutil.rmtree(staging, ignore_errors=True)
    if old:
        shutil.rmtree(old, ignore_errors=True)
    zarr.consolidate_metadata(str(scene_dir))
    out = goals_table_path(root, sg.scene_id)
    out.parent.mkdir(exist_ok=True)
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}")
    pq.write_table(pa.Table.from_pylist(sg.rows, schema=GOALS_SCHEMA), tmp)
    os.replace(tmp, out)


@dataclass
class GoalsReport:
    scenes: dict[str, SceneGoals]
    warnings: list[str]
    previews: list[Path]


def sample_goals(store_path, cfg: GoalConfig, *, scenes: list[str] | None = None, preview_dir: Path | None = None) -> GoalsReport:
    """Sample goals for the chosen scenes (default all). All scenes are computed before
    anything is written: bad input anywhere leaves the store unchanged."""
    from sidp_data.store import Store, store_lock, update_header_stage

    store = Store.open(store_path)
    with store_lock(store.root, stage="sample-goals"):
        ids = list(scenes) if scenes else store.scenes
        for sid in ids:
            store._check_scene(sid)
        navs = {sid: store.nav(sid) for sid in ids}  # a scene without maps fails here, naming it
        results = {}
        warnings = []
        for sid in ids:
            nav = navs[sid]
            try:
                sg = sample_scene_goals(sid, nav.traversable, nav.island, nav.origin_xy_m, nav.voxel_size_m,
                                        store.start_table(sid).to_pylist(), cfg)
            except InputDataError as err:
                raise InputDataError(store.root / layout.SCENES_DIR / sid, err.problem) from None
            if sg.skipped_starts:
                warnings.append(f"{sid}: skipped {sg.skipped_starts} starts whose base cell is not traversable")
            if sg.shortfall:
                warnings.append(f"{sid}: could not fill " + ", ".join(
                    f"{k} ({sg.requested[k] - n}/{sg.requested[k]} goals)" for k, n in sg.shortfall.items()))
            results[sid] = sg
        previews = []
        for sid, sg in results.items():
            write_scene_goals(store.root, sg, cfg)
        if preview_dir is not None:
            from sidp_data.preview import write_goals_preview

            for sid in results:
                previews.append(write_goals_preview(Store.open(store.root), sid, Path(preview_dir) / f"{sid}_goals.png"))
        update_header_stage(store.root, "sample-goals", {**json.loads(json.dumps(asdict(cfg))), "scenes": ids})
        return GoalsReport(results, warnings, previews)
