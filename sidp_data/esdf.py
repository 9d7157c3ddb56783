"""Signed Euclidean distance fields (ESDF) of a scene on a voxel grid, from a mesh or obstacle points.

Conventions (``data/README.md``): world frame z-up, metres. ``origin_m`` is the *centre* of
voxel (0, 0, 0); voxel (i, j, k) is centred at ``origin_m + voxel_size_m * (i, j, k)``; arrays
are indexed ``[x, y, z]``. ESDF sign: positive in free space, negative inside obstacles.

Glossary of shapes: ``X, Y, Z`` grid shape, ``V`` vertices, ``F`` faces, ``N`` points,
``h`` the voxel size in metres.

Method (``esdf_from_mesh``), chosen by measurement (``benchmarks/bench_esdf.py``):

1. **Surface voxels.** Points are laid on every triangle in rows, so that every point of the
   surface has a sample within ``SAMPLE_COVER_RADIUS_VOXELS = 0.45`` voxels; the voxels holding a
   sample are the surface voxels. Why that is watertight: when a segment between two
   face-adjacent voxel centres crosses the surface at p, the ball of radius h/2 around p lies
   inside those two voxels, so the sample within 0.45 h of p marks one of them. A 6-connected
   flood fill therefore cannot step across any surface, however thin (a 0.1 m wall at 0.05 m).
2. **Free space = reachability, not ray parity.** Ray parity (Open3D
   ``compute_signed_distance``, trimesh) breaks on open scans and coincident faces. Free space
   is the set of non-surface voxels 6-connected to a seed (given points, or the grid's outer
   boundary when there are none). Surface voxels whose centre a ray test proves to lie on the
   seeds' side (a segment to a free neighbour that crosses no triangle) are free too, so the
   sign is right at voxel centres, not only one voxel away from the surface. Everything not
   reached counts as occupied.
3. **Distances.** By default (``EsdfConfig.distance_method="certified"``) every voxel gets a
   value proven within h/2 of the exact unsigned distance d wherever d >= h (the issue's
   contract), and within h nearer than that, by bounds from exact closest points (Open3D
   ``compute_closest_points``, relative to the grid origin for float32 precision) at lattice
   nodes. For x in a cell of nodes v with barycentric (or trilinear) weights w_v, node distances
   d_v and closest points q_v: U = min_v |x - q_v| >= d (the q_v lie on the surface) and L^2 =
   sum_v w_v d_v^2 - sum_v w_v |x - v|^2 <= d^2 (d^2 = |x|^2 - f with f(x) = max_q 2 x.q - |q|^2
   convex: Jensen). Where U - L <= h the midpoint is written; where d may be below h a value
   within h/2 of every d >= h in [L, U] and within h of the rest is written when one exists
   (``_esdf_kernels._estimate``). Lattices, coarse to fine: a cubic one of 4 voxels (all nodes),
   then body-centred (BCC: cube corners and centres, the Delaunay tetrahedra) ones of 4 and 2
   voxels, querying only the nodes of cells that hold an open voxel and reusing the coarser
   nodes. At the same node count the BCC lattice is nearer every voxel (covering radius 0.70
   against 0.87 of the cubic spacing): on the benchmark room it needs 15 % fewer queries than
   cubic 4 + 2 lattices, and with the near-surface rule 33 % fewer. Voxels holding a surface
   sample need no query: their centre is within sqrt(3)/2 h of that sample, so sqrt(3)/4 h is
   within 0.433 h. The few voxels left get exact queries. The rasterisation, flood fill and
   bound loops are compiled (``sidp_data._esdf_kernels``, numba); rasterisation, flood fill and
   the sign-test candidates run on one core in a thread beside Open3D's BVH build (which holds
   the GIL and builds on one core only, at any ``nthreads``; the thread needs about half its
   0.05 s).
   Measured on the benchmark room (2.4 M voxels inside the room, 109k faces, 2 cores): 8.8 % of
   the voxels are queried as lattice nodes and 0.01 % exactly; max error 0.500 voxel at d >= h.
   Open3D's closest-point queries (~0.5 us each, 0.12 s) and its BVH build (0.05 s) are most of
   the time; ``benchmarks/bench_esdf.py`` prints the figures against Open3D
   ``compute_signed_distance``. Both bounds are off by about (lattice spacing)^2 / distance near
   a plane, and the Jensen bound also near the medial axis, so the 2-voxel lattice is needed
   within a few voxels of the surface: the query count has a floor near 9 % of the voxels for
   this room. Measured and dropped as replacements for Open3D's queries near the surface: a
   compiled scan of the lattice nodes near each face and a compiled uniform-grid search of the
   faces near each node (0.75-1 us per node against Open3D's 0.5 us: fine tessellation puts
   hundreds of faces near some nodes), FCPW (as fast, but its results come back as Python
   objects) and libigl's AABB tree (2x slower).
   ``distance_method="exact"`` queries every voxel centre (~1x Open3D). Grid transforms
   were measured and miss the half-voxel contract away from the surface: the ``edt`` distance
   to the surface voxels is off by up to 0.78 voxel on the benchmark room (convex corners are
   the worst), a scipy feature transform with exact closest points by 0.5-0.85 voxel. With a
   finite ``EsdfConfig.exact_band_voxels`` the exact distance is computed only within that
   many voxels of the surface voxels and the ``edt`` distance is used beyond: faster, error
   bounded by ``EDT_FAR_FIELD_ERROR_BOUND_VOXELS`` (1.32 voxel, 0.78 measured).
   ``benchmarks/bench_esdf.py`` prints the figures of all three modes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sidp_data.errors import InputDataError

__all__ = [
    "VoxelGrid",
    "EsdfConfig",
    "EsdfResult",
    "esdf_from_mesh",
    "esdf_from_points",
    "sample_trilinear",
    "surface_samples",
    "SAMPLE_COVER_RADIUS_VOXELS",
    "EDT_FAR_FIELD_ERROR_BOUND_VOXELS",
    "POINTS_DEFAULT_BAND_VOXELS",
]

# Every surface point has a sample within this many voxels. Must stay below 0.5 (the
# watertightness argument in the module docstring); 0.45 leaves room for float32 rounding.
SAMPLE_COVER_RADIUS_VOXELS = 0.45
# Row layout that reaches that cover radius with the fewest samples: a point between two rows
# is at most one row spacing from the longer row and half a sample spacing along it, so
# r^2 = s_row^2 + (s_along / 2)^2; s_row * s_along is smallest at s_row = r / sqrt(2).
_ROW_SPACING_VOXELS = SAMPLE_COVER_RADIUS_VOXELS / math.sqrt(2.0)
_ALONG_SPACING_VOXELS = SAMPLE_COVER_RADIUS_VOXELS * math.sqrt(2.0)

# |edt distance to surface voxels - exact distance| <= this, in voxels: a surface voxel centre
# is within sqrt(3)/2 of a surface point (upper side), and every surface point is within
# SAMPLE_COVER_RADIUS + sqrt(3)/2 of a surface voxel centre (lower side).
EDT_FAR_FIELD_ERROR_BOUND_VOXELS = SAMPLE_COVER_RADIUS_VOXELS + math.sqrt(3.0) / 2.0

# esdf_from_points: exact distances within this many voxels of the obstacle voxels when the
# config asks for exact everywhere (see its docstring for why not everywhere).
POINTS_DEFAULT_BAND_VOXELS = 3.0

# Points per vectorised batch: bounds the temporaries of sampling (~70 bytes per point) and of
# distance queries (~30 bytes per point) independently of the grid size; big enough that the
# per-call overhead of numpy and Open3D stays under a few percent.
_BATCH_POINTS = 1 << 18
# Points this close (in voxels) outside the hull of the voxel centres still sample the hull's
# face: float rounding of a point computed at an outer centre must not turn it "outside".
_HULL_TOL_VOXELS = 1e-6
# Threads for numpy work that releases the GIL (the target machine has 2 cores).
_N_THREADS = 2
# A surface voxel is at most ~3 voxels thick (oblique planes), so its free side is reached
# from the flood-filled free space in at most 3 steps; more rounds would only let a sub-voxel
# hole in an open mesh leak sign along the surface shell.
_SIGN_REFINE_ROUNDS = 3
# Sign-test segments reach this far (in voxels) past both centres. A hit exactly at an end
# point is not reliably reported, so without it a centre lying on a face would flip to free
# and then, as a ray origin on that face, let the sign through it. With it, such centres stay
# occupied (their sign is moot, |d| < 5e-5 m at 0.05 m voxels) and block.
_RAY_OVERSHOOT = 1e-3
# Closed-mesh detection: a surface voxel farther than this from the boundary-reached free
# space is hidden inside the mesh (inner walls, floors, furniture of a closed building). A
# solid obstacle's surface shell is at most ~2 voxels thick, so none of its voxels is hidden.
_CLOSED_HIDDEN_DEPTH_VOXELS = 2.5
# ... and a closed building hides far more than this share of its surface voxels.
_CLOSED_HIDDEN_SURFACE_FRACTION = 0.01
# Certified mode: node spacings (voxels), coarse to fine, each half the one before: a cubic
# lattice at the first, then a body-centred (BCC) lattice at each.
_CERT_LEVELS = (4, 2)
# Certified mode: the value written at a voxel holding a surface sample, in voxels: the middle
# of [0, sqrt(3)/2], the range of the distance from its centre to the surface.
_SURFACE_VOXEL_DISTANCE_VOXELS = math.sqrt(3.0) / 4.0
# Margin for float32 rounding of the bounds (closest points at metre scale: ~1e-6 m).
_CERT_SLACK_M = 1e-5


@dataclass(frozen=True)
class VoxelGrid:
    """A regular grid of voxels; ``origin_m`` is the centre of voxel (0, 0, 0).

    Voxel (i, j, k) is centred at ``origin_m + voxel_size_m * (i, j, k)``; arrays on the grid
    have shape ``(X, Y, Z) = shape`` and are indexed ``[x, y, z]``.
    """

    origin_m: tuple[float, float, float]
    voxel_size_m: float
    shape: tuple[int, int, int]

    def __post_init__(self):
        origin = tuple(float(v) for v in self.origin_m)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ValueError(f"VoxelGrid.origin_m must be 3 finite numbers, got {self.origin_m!r}")
        h = float(self.voxel_size_m)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"VoxelGrid.voxel_size_m must be a finite number > 0, got {self.voxel_size_m!r}")
        shape = tuple(int(v) for v in self.shape)
        if len(shape) != 3 or min(shape) < 1 or shape != tuple(self.shape):
            raise ValueError(f"VoxelGrid.shape must be 3 integers >= 1, got {self.shape!r}")
        object.__setattr__(self, "origin_m", origin)
        object.__setattr__(self, "voxel_size_m", h)
        object.__setattr__(self, "shape", shape)

    @classmethod
    def around(cls, bounds_m: np.ndarray, voxel_size_m: float, margin_m: float = 0.5) -> "VoxelGrid":
        """The grid whose voxel centres cover ``bounds_m`` (2, 3) [min; max] plus ``margin_m``."""
        b = np.asarray(bounds_m, dtype=np.float64)
        if b.shape != (2, 3) or not np.all(np.isfinite(b)) or np.any(b[1] < b[0]):
            raise ValueError(f"bounds_m must be a finite (2, 3) array [min; max], got {bounds_m!r}")
        h = float(voxel_size_m)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"voxel_size_m must be a finite number > 0, got {voxel_size_m!r}")
        if not (math.isfinite(margin_m) and margin_m >= 0):
            raise ValueError(f"margin_m must be a finite number >= 0, got {margin_m!r}")
        lo = b[0] - margin_m
        # The last centre lies at or beyond max + margin; the 1e-9 keeps an exact multiple from
        # gaining a voxel through rounding.
        n = np.ceil((b[1] + margin_m - lo) / h - 1e-9).astype(np.int64) + 1
        return cls(tuple(lo.tolist()), h, tuple(int(v) for v in n))

    @property
    def n_voxels(self) -> int:
        return int(self.shape[0]) * int(self.shape[1]) * int(self.shape[2])

    @property
    def bounds_m(self) -> np.ndarray:
        """(2, 3) float64: the first and the last voxel centre."""
        o = np.asarray(self.origin_m)
        return np.stack([o, o + self.voxel_size_m * (np.asarray(self.shape) - 1)])

    def axis_centers(self, axis: int) -> np.ndarray:
        """(shape[axis],) float64 metres: the centre coordinates along one axis."""
        return self.origin_m[axis] + self.voxel_size_m * np.arange(self.shape[axis], dtype=np.float64)

    def centers(self) -> np.ndarray:
        """(X, Y, Z, 3) float32 metres: every voxel centre. 12 bytes per voxel: not for hot paths."""
        out = np.empty(self.shape + (3,), dtype=np.float32)
        for a in range(3):
            view = [1, 1, 1]
            view[a] = self.shape[a]
            out[..., a] = self.axis_centers(a).reshape(view)
        return out

    def centers_of(self, index: np.ndarray) -> np.ndarray:
        """(N, 3) integer voxel indices -> (N, 3) float32 metres, their centres."""
        return (np.asarray(self.origin_m) + self.voxel_size_m * np.asarray(index, dtype=np.float64)).astype(
            np.float32
        )

    def world_to_index(self, points_m) -> np.ndarray:
        """(N, 3) metres -> (N, 3) float64 continuous index coordinates (integers at centres)."""
        p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        return (p - np.asarray(self.origin_m)) / self.voxel_size_m


@dataclass(frozen=True)
class EsdfConfig:
    """How an ESDF is built; every field is validated, errors name the field and the value."""

    voxel_size_m: float = 0.05
    """Edge of a voxel, metres."""
    margin_m: float = 0.5
    """Free margin added around the mesh (or points) bounds when no grid is given, metres."""
    max_voxels: int = 200_000_000
    """Refuse grids larger than this (memory: about 10 bytes per voxel at peak)."""
    exact_band_voxels: float = math.inf
    """Exact distances at voxels within this many voxels of the surface, the edt estimate beyond
    (error <= EDT_FAR_FIELD_ERROR_BOUND_VOXELS). inf (default): ``distance_method`` everywhere,
    which meets the accuracy contract (h/2 where d >= h)."""
    distance_method: str = "certified"
    """Meshes, with ``exact_band_voxels`` inf: "certified" (default) writes a value between
    proven lower and upper bounds wherever they pin it to within h/2 of the exact distance d
    (within h where d < h) and queries the exact distance elsewhere; "exact" queries the exact
    distance at every voxel centre (about 5x slower)."""
    closed_free_fraction: float = 0.01
    """Without seeds, a mesh whose boundary-reached free space covers less than this share of
    its bounding box (and hides part of its surface) looks closed: ask for a seed. 0 disables."""

    def __post_init__(self):
        def bad(name, rule):
            return ValueError(f"EsdfConfig.{name} must be {rule}, got {getattr(self, name)!r}")

        if not _is_real(self.voxel_size_m) or not (math.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            raise bad("voxel_size_m", "a finite number > 0")
        if not _is_real(self.margin_m) or not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise bad("margin_m", "a finite number >= 0")
        is_int = isinstance(self.max_voxels, (int, np.integer)) and not isinstance(self.max_voxels, bool)
        if not is_int or self.max_voxels < 1:
            raise bad("max_voxels", "an integer >= 1")
        if not _is_real(self.exact_band_voxels) or math.isnan(self.exact_band_voxels) or self.exact_band_voxels < 0:
            raise bad("exact_band_voxels", "a number >= 0 (inf = exact everywhere)")
        if self.distance_method not in ("certified", "exact"):
            raise bad("distance_method", '"certified" or "exact"')
        if not _is_real(self.closed_free_fraction) or not (0 <= self.closed_free_fraction < 1):
            raise bad("closed_free_fraction", "a number in [0, 1)")


@dataclass
class EsdfResult:
    """An ESDF on ``grid``. ``esdf_m`` (X, Y, Z) float32 metres, + free / - occupied;
    ``free`` (X, Y, Z) bool, the voxels reached from the seeds; ``seed_source`` is "given" or
    "boundary"; ``stats`` holds timings (``*_s``) and counts."""

    grid: VoxelGrid
    esdf_m: np.ndarray
    free: np.ndarray
    seed_source: str
    stats: dict = field(default_factory=dict)


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


# --------------------------------------------------------------------------------------------
# Input checks


def _check_mesh(vertices_m, faces, source) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices_m)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputDataError(source, f"mesh vertices must have shape (V, 3), got {v.shape}")
    if f.size == 0:
        raise InputDataError(source, "mesh has no faces")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise InputDataError(source, f"mesh faces must be integer triangles (F, 3), got {f.dtype} {f.shape}")
    v = v.astype(np.float64, copy=False)
    n_bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
    if n_bad:
        raise InputDataError(source, f"mesh has {n_bad} vertices with NaN or infinite coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise InputDataError(source, f"mesh face indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    return v, f.astype(np.int64, copy=False)


def _check_points(points_m, source) -> np.ndarray:
    p = np.asarray(points_m)
    if p.size == 0:
        raise InputDataError(source, "the point cloud has no obstacle points")
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputDataError(source, f"obstacle points must have shape (N, 3), got {p.shape}")
    p = p.astype(np.float64, copy=False)
    n_bad = int(np.count_nonzero(~np.isfinite(p).all(axis=1)))
    if n_bad:
        raise InputDataError(source, f"{n_bad} obstacle points have NaN or infinite coordinates")
    return p


def _check_budget(grid: VoxelGrid, config: EsdfConfig, source) -> None:
    if grid.n_voxels > config.max_voxels:
        raise InputDataError(
            source,
            f"the ESDF grid {grid.shape} has {grid.n_voxels:,} voxels, over max_voxels={config.max_voxels:,}; "
            f"use a coarser --voxel-size-m (now {grid.voxel_size_m:g}) or tighter --bounds",
        )


# --------------------------------------------------------------------------------------------
# Surface voxels


def surface_samples(vertices: np.ndarray, faces: np.ndarray, row_spacing: float = _ROW_SPACING_VOXELS,
                    along_spacing: float = _ALONG_SPACING_VOXELS):
    """Yield (M, 3) float32 batches of points on the triangles ``vertices[faces]``, in the
    vertices' units (V, 3), (F, 3).

    Rows parallel to each triangle's longest edge, ``row_spacing`` apart, each sampled at most
    ``along_spacing`` apart (ends included): every point of a triangle is within
    sqrt(row_spacing^2 + (along_spacing / 2)^2) of a sample (0.45 voxel by default), slivers
    included, with about area / (row_spacing * along_spacing) samples.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    # Faces per batch: bounds the row arrays (~200 bytes per row); rows are split again by points.
    for f0 in range(0, len(faces), 1 << 16):
        t = vertices[faces[f0 : f0 + (1 << 16)]]
        e = np.stack([t[:, 1] - t[:, 0], t[:, 2] - t[:, 1], t[:, 0] - t[:, 2]], axis=1)
        elen = np.sqrt(np.einsum("fij,fij->fi", e, e))
        k = np.argmax(elen, axis=1)
        # Rotate vertices so that edge (a, b) is the longest and c the apex.
        order = np.stack([k, (k + 1) % 3, (k + 2) % 3], axis=1)
        t = np.take_along_axis(t, order[:, :, None], axis=1)
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        base = np.take_along_axis(elen, k[:, None], axis=1)[:, 0]
        area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        height = np.where(base > 0, area2 / np.maximum(base, 1e-300), 0.0)
        n_rows = np.maximum(np.ceil(height / row_spacing), 1).astype(np.int64)  # row 0 .. n_rows
        rows_per_face = n_rows + 1
        face_of_row = np.repeat(np.arange(len(t)), rows_per_face)
        first_row = np.cumsum(rows_per_face) - rows_per_face
        k_row = np.arange(len(face_of_row)) - first_row[face_of_row]
        frac = (k_row / n_rows[face_of_row])[:, None]
        p0 = (a[face_of_row] + frac * (c - a)[face_of_row]).astype(np.float32)
        d01 = (b - a)[face_of_row] * (1.0 - frac)  # p1 - p0: the row, parallel to the base
        row_len = (1.0 - frac[:, 0]) * base[face_of_row]
        d01 = d01.astype(np.float32)
        n_pts = np.ceil(row_len / along_spacing).astype(np.int64) + 1
        del face_of_row, k_row, frac, row_len
        # Rows per batch such that a batch holds about _BATCH_POINTS samples.
        cum = np.cumsum(n_pts)
        r0 = 0
        while r0 < len(n_pts):
            done = cum[r0 - 1] if r0 else 0
            r1 = max(int(np.searchsorted(cum, done + _BATCH_POINTS, side="right")), r0 + 1)
            npr = n_pts[r0:r1]
            row = np.repeat(np.arange(r0, r1, dtype=np.int32), npr)
            start = np.cumsum(npr) - npr
            j = np.arange(len(row), dtype=np.float32) - np.repeat(start.astype(np.float32), npr)
            j /= np.maximum(npr - 1, 1).astype(np.float32)[row - r0]
            pts = d01[row]
            pts *= j[:, None]
            pts += p0[row]
            yield pts
            r0 = r1


def _rasterise_mesh(vertices_m: np.ndarray, faces: np.ndarray, grid: VoxelGrid) -> tuple[np.ndarray, int]:
    """(X, Y, Z) bool: voxels holding a surface sample (``surface_samples``' layout, compiled:
    ``_esdf_kernels.rasterise_triangles``); and the number of samples."""
    from sidp_data import _esdf_kernels as K

    v_idx, f, n_chunks = _rasterise_inputs(vertices_m, faces, grid)
    surface = np.zeros(grid.shape, dtype=bool)
    n = K.rasterise_triangles(v_idx, f, _ROW_SPACING_VOXELS, _ALONG_SPACING_VOXELS, surface, n_chunks)
    return surface, int(n)


def _rasterise_inputs(vertices_m: np.ndarray, faces: np.ndarray, grid: VoxelGrid) -> tuple:
    """The rasteriser's inputs: vertices in voxel index coordinates (float64), faces (int64) and
    the number of parallel chunks of faces."""
    v_idx = np.ascontiguousarray(grid.world_to_index(vertices_m), dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    return v_idx, f, max(1, min(256, len(f) // 512))


def _rasterise_points(points_m: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """(X, Y, Z) bool: voxels holding at least one of the (N, 3) points."""
    surface = np.zeros(grid.shape, dtype=bool)
    for i in range(0, len(points_m), _BATCH_POINTS):
        _mark_voxels(surface, grid.world_to_index(points_m[i : i + _BATCH_POINTS]))
    return surface


def _mark_voxels(mask: np.ndarray, pts_idx: np.ndarray) -> None:
    """Set ``mask`` at the voxels holding the (N, 3) points given in index coordinates."""
    X, Y, Z = mask.shape
    ijk = np.rint(pts_idx)
    # Range test before the integer cast: far-away points must not wrap around int32.
    inside = np.all((ijk >= 0) & (ijk <= np.array([X - 1, Y - 1, Z - 1], dtype=ijk.dtype)), axis=1)
    ijk = (ijk if inside.all() else ijk[inside]).astype(np.int32)
    flat = ijk[:, 0].astype(np.int64)
    flat *= Y
    flat += ijk[:, 1]
    flat *= Z
    flat += ijk[:, 2]
    mask.reshape(-1)[flat] = True


# --------------------------------------------------------------------------------------------
# Free space


def _seed_voxels(seeds_m, grid: VoxelGrid, source, stats: dict) -> tuple[np.ndarray, str]:
    """Flat voxel indices (int64) of the seed points inside the grid, and the seed source
    ("given", or "boundary" when ``seeds_m`` is None: the fill seeds the grid's outer faces)."""
    if seeds_m is None:
        return np.zeros(0, dtype=np.int64), "boundary"
    s = np.asarray(seeds_m, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3 or len(s) == 0:
        raise InputDataError(source, f"seed points must have shape (N, 3) with N >= 1, got {s.shape}")
    finite = np.isfinite(s).all(axis=1)
    ijk = np.rint(grid.world_to_index(np.where(finite[:, None], s, 0.0))).astype(np.int64)
    inside = finite & np.all((ijk >= 0) & (ijk < np.asarray(grid.shape)), axis=1)
    stats["seeds_given"] = int(len(s))
    stats["seeds_skipped_outside"] = int(np.count_nonzero(~inside))
    return np.ravel_multi_index(tuple(ijk[inside].T), grid.shape).astype(np.int64), "given"


def _check_flood(surface: np.ndarray, seeds: np.ndarray, seed_source: str, n_free: int, source,
                 stats: dict) -> None:
    """The seed counts of ``stats``, and the errors of a fill (``_esdf_kernels.flood_free``)
    that found no free space."""
    if seed_source == "given":
        on_surface = surface.reshape(-1)[seeds]
        stats["seeds_skipped_surface"] = int(np.count_nonzero(on_surface))
        stats["seeds_used"] = int(np.count_nonzero(~on_surface))
        if stats["seeds_used"] == 0:
            raise InputDataError(
                source,
                f"none of the {stats['seeds_given']} seed points is usable ({stats['seeds_skipped_outside']} "
                f"outside the grid or not finite, {stats['seeds_skipped_surface']} on the surface); give a point "
                f"in free space",
            )
    if n_free == 0:  # only boundary seeding can reach nothing: every boundary voxel is surface
        raise InputDataError(source, "the mesh covers the whole grid boundary: no free space to seed; "
                             "give a seed (--seed-point x,y,z) or a larger --margin-m")


def _flood_free(surface: np.ndarray, grid: VoxelGrid, seeds_m, source, stats: dict) -> tuple[np.ndarray, str]:
    """(X, Y, Z) bool: non-surface voxels 6-connected to a seed; and the seed source."""
    from sidp_data import _esdf_kernels as K

    seeds, seed_source = _seed_voxels(seeds_m, grid, source, stats)
    free = np.zeros(grid.shape, dtype=bool)
    n_free = K.flood_free(surface, seeds, seed_source == "boundary", free)
    _check_flood(surface, seeds, seed_source, n_free, source, stats)
    return free, seed_source


def _check_not_closed(free: np.ndarray, surface: np.ndarray, grid: VoxelGrid, bounds_m: np.ndarray,
                      config: EsdfConfig, seed_source: str, source, stats: dict, what: str) -> None:
    """Raise when boundary seeding leaves the inside of a closed building occupied (only for
    ``seed_source`` "boundary", and unless ``config.closed_free_fraction`` is 0)."""
    if seed_source != "boundary" or config.closed_free_fraction <= 0:
        return
    lo = np.clip(np.ceil(grid.world_to_index(bounds_m[0:1])[0]).astype(np.int64), 0, np.asarray(grid.shape) - 1)
    hi = np.clip(np.floor(grid.world_to_index(bounds_m[1:2])[0]).astype(np.int64), 0, np.asarray(grid.shape) - 1)
    box = free[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1]
    frac = float(box.mean()) if box.size else 1.0
    stats["free_fraction_in_bounds"] = frac
    if frac >= config.closed_free_fraction:
        return
    # A solid obstacle is also unreached inside; a closed building hides surfaces (inner walls,
    # floors, furniture) away from the free space outside it.
    import edt

    depth = edt.edt(~free, parallel=_N_THREADS)  # voxels to the nearest free voxel
    hidden = float(np.count_nonzero(surface & (depth > _CLOSED_HIDDEN_DEPTH_VOXELS))) / max(
        1, int(np.count_nonzero(surface)))
    stats["hidden_surface_fraction"] = hidden
    if hidden > _CLOSED_HIDDEN_SURFACE_FRACTION:
        raise InputDataError(
            source,
            f"the {what} looks closed: free space seeded from the grid boundary covers {100 * frac:.2g}% of its "
            f"bounds and {100 * hidden:.2g}% of its surface is enclosed; give a seed point in free space "
            f"inside it (--seed-point x,y,z)",
        )


def _free_space(surface: np.ndarray, grid: VoxelGrid, seeds_m, bounds_m: np.ndarray, config: EsdfConfig, source,
                stats: dict, what: str) -> tuple[np.ndarray, str]:
    """Flood fill from the seeds (or the boundary), refusing a closed source seeded from outside."""
    t = time.perf_counter()
    free, seed_source = _flood_free(surface, grid, seeds_m, source, stats)
    _check_not_closed(free, surface, grid, bounds_m, config, seed_source, source, stats, what)
    stats["flood_s"] = time.perf_counter() - t
    return free, seed_source


def _refine_surface_sign(free: np.ndarray, candidates: tuple, scene, grid: VoxelGrid, stats: dict) -> None:
    """Mark free the surface voxels whose centre a free neighbour sees without crossing a triangle.

    In place on ``free``. Only surface voxels change, so a wrong ray test can move the sign by
    at most the surface shell (< 1 voxel of distance), never open a path into an obstacle.
    ``candidates``: the surface voxels not yet free, ``_esdf_kernels.sign_candidates``' (flat
    indices, voxel indices).
    """
    import open3d as o3d

    from sidp_data import _esdf_kernels as K

    h = grid.voxel_size_m
    origin = np.asarray(grid.origin_m, dtype=np.float32)
    free_flat = free.reshape(-1)
    # Work on the flat indices of the surface voxels only (a few % of the grid).
    cand, ijk = candidates
    n_rays = n_flipped = rounds = 0
    tested = np.zeros(len(cand), dtype=np.uint8)  # rays cast so far, a bit per direction
    for rounds in range(1, _SIGN_REFINE_ROUNDS + 1):
        if len(cand) == 0:
            break
        decided = np.zeros(len(cand), dtype=bool)
        for axis in range(3):
            for step in (1, -1):
                # Candidates whose neighbour at -step along the axis is free: ray from that
                # neighbour's centre to the candidate's centre.
                sel, rays = K.sign_rays(cand, ijk, decided, tested, free_flat, grid.shape, axis, step, float(h),
                                        _RAY_OVERSHOOT)
                if len(sel) == 0:
                    continue
                if origin.any():
                    rays[:, :3] += origin
                blocked = scene.test_occlusions(
                    o3d.core.Tensor(rays), tnear=0.0, tfar=1.0 + 2.0 * _RAY_OVERSHOOT).numpy()
                n_rays += len(sel)
                ok = sel[~blocked]
                decided[ok] = True
                # Gauss-Seidel: later directions of this round already see these as free.
                free_flat[cand[ok]] = True
        n_flipped += int(np.count_nonzero(decided))
        if not decided.any():
            break
        cand, ijk, tested = cand[~decided], ijk[~decided], tested[~decided]
    stats["sign_refine_rays"] = int(n_rays)
    stats["sign_refine_flipped"] = int(n_flipped)
    stats["sign_refine_rounds"] = int(rounds)


# --------------------------------------------------------------------------------------------
# Distances


def _open3d_scene(vertices_m: np.ndarray, faces: np.ndarray, build: bool = False):
    """An Open3D ``RaycastingScene`` of the triangles; ``build``: build its BVH now (Open3D
    otherwise builds it at the first query)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices_m, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    if build:
        scene.test_occlusions(o3d.core.Tensor(np.zeros((1, 6), dtype=np.float32)))
    return scene


def _slab_centers(grid: VoxelGrid, x0: int, x1: int) -> np.ndarray:
    """(x1 - x0, Y, Z, 3) float32 centres of a slab of x-slices."""
    X, Y, Z = grid.shape
    out = np.empty((x1 - x0, Y, Z, 3), dtype=np.float32)
    out[..., 0] = grid.axis_centers(0)[x0:x1].reshape(-1, 1, 1)
    out[..., 1] = grid.axis_centers(1).reshape(1, -1, 1)
    out[..., 2] = grid.axis_centers(2).reshape(1, 1, -1)
    return out


def _exact_distance_all(unsigned_query, grid: VoxelGrid) -> tuple[np.ndarray, int]:
    """(X, Y, Z) float32: ``unsigned_query((N, 3) float32) -> (N,)`` at every voxel centre."""
    X, Y, Z = grid.shape
    out = np.empty(grid.shape, dtype=np.float32)
    step = max(1, _BATCH_POINTS // (Y * Z))
    for x0 in range(0, X, step):
        x1 = min(X, x0 + step)
        c = _slab_centers(grid, x0, x1)
        out[x0:x1] = unsigned_query(c.reshape(-1, 3)).reshape(x1 - x0, Y, Z)
    return out, grid.n_voxels


def _query_nodes(closest, pts_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points at lattice nodes ``pts_m`` (N, 3) float32 metres from the grid origin:
    (N, 3) float32 closest point minus node position and (N,) its squared norm."""
    rel = closest(pts_m) - pts_m
    return rel, np.einsum("ij,ij->i", rel, rel)


def _certified_cubic(closest, shape: tuple, h: float, s: int, out: np.ndarray, surface: np.ndarray, stats: dict,
                     need_centre: np.ndarray) -> tuple:
    """Write every voxel of ``out``: the surface voxels' value at ``surface`` (see
    ``_certified_distance``), the distance where the bounds of a cubic lattice pin it down, NaN
    elsewhere.

    Exact closest points ``q_c`` are queried at every node of the lattice of spacing ``s``
    voxels. For a voxel x in a block with corners c (trilinear weights w_c):

    * upper bound U = min_c |x - q_c| (every q_c lies on the surface);
    * lower bound L = sqrt(sum_c w_c d_c^2 - sum_c w_c |x - c|^2): d^2(x) = |x|^2 - f(x) with
      f(x) = max_q (2 x.q - |q|^2) convex, so by Jensen sum_c w_c f(c) >= f(x), and
      sum_c w_c |c|^2 - |x|^2 = sum_c w_c |x - c|^2 =: E(x).

    Where U - L <= h the midpoint is within h/2 of the exact distance, and is written to ``out``
    (``_esdf_kernels.certify_blocks``; nearer than h to the surface, ``_estimate``'s wider
    rule). Any convex combination of nodes gives such bounds; the finer levels use the BCC
    tetrahedra (``_certified_bcc``). ``need_centre``: the centre nodes
    of the BCC level of spacing ``s`` (cubes -1 .. nb, as ``_next_level``'s) that the voxels left
    open need, marked here. Returns the nodes' ``(q, d2)``.
    """
    from sidp_data import _esdf_kernels as K

    nb = [-(-n // s) for n in shape]  # blocks cover voxels [0, nb * s)
    nn = [b + 1 for b in nb]
    ijk = np.indices(nn).reshape(3, -1).T
    rel, dd = _query_nodes(closest, (ijk * (s * h)).astype(np.float32))
    stats["n_node_queries"] += len(ijk)
    q = rel.reshape(nn + [3])
    d2 = dd.reshape(nn)
    K.certify_blocks(out, surface, np.float32(_SURFACE_VOXEL_DISTANCE_VOXELS * h), q, d2, s, float(h), _CERT_SLACK_M,
                     _bcc_centre_masks(s, h), need_centre)
    return q, d2


def _finer_corners(coarse: dict, s: int, nn: list) -> dict:
    """The corner nodes of the BCC level ``s`` that the level 2 s already knows: its corners
    (index a -> 2 a) and its cube centres (centre index m, position (2 m - 1) s -> 2 m - 1)."""
    # Only known or queried nodes are ever read (the kernels read the nodes that open voxels
    # mark), so the rest may hold anything.
    q = np.empty(nn + [3], dtype=np.float32)
    d2 = np.empty(nn, dtype=np.float32)
    known = np.zeros(nn, dtype=bool)
    for src, first in (("corner", 0), ("centre", 1)):
        cq, cd2, ck = coarse[src + "_q"], coarse[src + "_d2"], coarse[src + "_known"]
        # source index m covers target index 2 m - first; keep targets in [0, nn)
        m0 = first  # the first source index with a target >= 0
        take = [max(0, min(ck.shape[a] - m0, -(-(nn[a] - (2 * m0 - first)) // 2))) for a in range(3)]
        sl_src = tuple(slice(m0, m0 + take[a]) for a in range(3))
        sl_dst = tuple(slice(2 * m0 - first, 2 * m0 - first + 2 * take[a], 2) for a in range(3))
        q[sl_dst] = cq[sl_src]
        d2[sl_dst] = cd2[sl_src]
        known[sl_dst] = ck[sl_src]
    return {"corner_q": q, "corner_d2": d2, "corner_known": known}


@functools.lru_cache(maxsize=16)
def _bcc_tables(s: int, h: float) -> tuple:
    """Per-offset tetrahedra of the body-centred lattice of spacing ``s`` (even) voxels.

    Nodes: the cube corners (a s, b s, c s) and the cube centres (a s + s/2, ...). Its Delaunay
    tetrahedra join two adjacent centres C, C' with an edge E0 E1 of the face they share. A voxel
    at offset o from the centre C of its cube (o in [-s/2, s/2 - 1] per axis) lies in the one
    picked by its axes sorted by |o| (first maximum first): the dominant axis a (the face
    towards C', sign sa), then b (the edge, sign sb), then c (along the edge). With
    |o_a| >= |o_b| >= |o_c| its barycentric weights are

        C: 1 - (|o_a| + |o_b|) / s,   C': (|o_a| - |o_b|) / s,   E0, E1: (|o_b| -+ o_c) / s

    and the vertices, relative to C: C' = s sa e_a, E0 and E1 = s/2 (sa e_a + sb e_b -+ e_c).

    Returns, for the s^3 offsets t = (i s + j) s + k of a voxel in its cube and the 4 vertices:
    weights (s^3, 4) float64; kinds (s^3, 4) int64, 0 = centre node, 1 = corner node; node
    indices relative to the cube index (s^3, 4, 3) int64 (centre arrays are indexed cube + 1,
    corner arrays position / s); x - v in metres (s^3, 4, 3); and E = sum_v w_v |x - v|^2 (s^3,).
    """
    if s < 2 or s % 2:
        raise ValueError(f"a BCC lattice spacing must be even and >= 2, got {s}")
    hs = s // 2
    n = s**3
    w = np.zeros((n, 4))
    kind = np.zeros((n, 4), dtype=np.int64)
    di = np.zeros((n, 4, 3), dtype=np.int64)
    e = np.zeros((n, 4, 3))
    for i in range(s):
        for j in range(s):
            for k in range(s):
                t = (i * s + j) * s + k
                o = np.array([i, j, k]) - hs
                ax = sorted(range(3), key=lambda m: -abs(int(o[m])))  # stable: first maximum first
                a, b, c = ax
                sa = 1 if o[a] >= 0 else -1
                sb = 1 if o[b] >= 0 else -1
                aa, ab, oc = abs(int(o[a])), abs(int(o[b])), int(o[c])
                verts = []
                for wt, off, is_corner in (
                    (1.0 - (aa + ab) / s, (0, 0, 0), 0),
                    ((aa - ab) / s, (s * sa, 0, 0), 0),
                    ((ab - oc) / s, (hs * sa, hs * sb, -hs), 1),
                    ((ab + oc) / s, (hs * sa, hs * sb, hs), 1),
                ):
                    d = np.zeros(3, dtype=np.int64)
                    d[a], d[b], d[c] = off
                    verts.append((wt, d, is_corner))
                for vtx, (wt, d, is_corner) in enumerate(verts):
                    w[t, vtx] = wt
                    kind[t, vtx] = is_corner
                    di[t, vtx] = (d + hs) // s if is_corner else 1 + d // s
                    e[t, vtx] = (o - d) * h
    E = np.einsum("tv,tvk,tvk->t", w, e, e)
    return w, kind, di, e, E


@functools.lru_cache(maxsize=16)
def _bcc_local_ids(s: int, h: float) -> np.ndarray:
    """(s^3, 4) int64: per offset and vertex of ``_bcc_tables``, the node among the 15 of the
    voxel's cube (``_esdf_kernels._bcc_cube_nodes``): corner (cx, cy, cz) -> 4 cx + 2 cy + cz,
    the cube's centre -> 8, the centre at +1 / -1 along axis a -> 9 + 2 a / 10 + 2 a."""
    _, kind, di, _, _ = _bcc_tables(s, h)
    out = np.empty(kind.shape, dtype=np.int64)
    for t in range(s**3):
        for v in range(4):
            d = di[t, v]
            if kind[t, v] == 1:
                out[t, v] = 4 * d[0] + 2 * d[1] + d[2]
                continue
            off = d - 1
            nz = np.flatnonzero(off)
            out[t, v] = 8 if len(nz) == 0 else 9 + 2 * int(nz[0]) + (0 if off[nz[0]] > 0 else 1)
    return out


@functools.lru_cache(maxsize=16)
def _bcc_centre_masks(s: int, h: float) -> np.ndarray:
    """(s^3,) int64: per offset in a cube, the centre nodes its BCC tetrahedron uses with weight
    > 0 as bits (``_esdf_kernels.certify_blocks``): bit 0 the cube's own centre, bit 1 + 2 a the
    neighbour at +1 along axis a, bit 2 + 2 a the one at -1."""
    w, kind, di, _, _ = _bcc_tables(s, h)
    out = np.zeros(s**3, dtype=np.int64)
    for t in range(s**3):
        for v in range(4):
            if kind[t, v] != 0 or w[t, v] <= 0:
                continue
            off = di[t, v] - 1
            nz = np.flatnonzero(off)
            bit = 0 if len(nz) == 0 else 1 + 2 * int(nz[0]) + (0 if off[nz[0]] > 0 else 1)
            out[t] |= 1 << bit
    return out


def _next_level(shape: tuple, h: float, s: int | None) -> tuple:
    """The arguments by which a certify kernel marks the nodes of the BCC level ``s`` that the
    voxels it leaves open need: ``(s, weights, kinds, indices, need_corner, need_centre)``
    (``_bcc_tables``; corner arrays (nb + 1)^3, centre arrays (nb + 2)^3). ``s`` None: nothing
    to mark (spacing 0 and empty arrays)."""
    if s is None:
        w, kind, di = np.zeros((1, 4)), np.zeros((1, 4), dtype=np.int64), np.zeros((1, 4, 3), dtype=np.int64)
        return 0, w, kind, di, np.zeros((1, 1, 1), dtype=bool), np.zeros((1, 1, 1), dtype=bool)
    nb = [-(-n // s) for n in shape]
    w, kind, di, _, _ = _bcc_tables(s, h)
    return (s, w, kind, di, np.zeros([b + 1 for b in nb], dtype=bool), np.zeros([b + 2 for b in nb], dtype=bool))


def _certified_bcc(closest, shape: tuple, h: float, s: int, out: np.ndarray, stats: dict, corners: dict,
                   need: tuple, nxt: tuple) -> dict:
    """``_certified_cubic``'s bounds over the tetrahedra of the body-centred lattice of spacing
    ``s`` (cube corners and centres; see ``_esdf_kernels``), at the NaN voxels of ``out``.

    Only the nodes of tetrahedra holding a NaN voxel are queried (``need``: this level's
    ``(need_corner, need_centre)``, marked by the level before), and only those ``corners`` (the
    coarser levels' nodes, ``corner_known``) does not hold; ``nxt``: as ``_certified_cubic``'s.
    At the same node count the BCC lattice sits nearer every voxel than the cubic one (covering
    radius 0.70 against 0.87 of the cubic spacing), which tightens both bounds; tetrahedra:
    ``_bcc_tables``. Returns this level's nodes.
    """
    from sidp_data import _esdf_kernels as K

    need_c, need_m = need
    tab_w, _, _, tab_e, tab_E = _bcc_tables(s, h)
    # The level's own corner arrays (fresh from ``_finer_corners`` or the cubic level): filled
    # and marked known in place.
    cq, cd2, known_c = corners["corner_q"], corners["corner_d2"], corners["corner_known"]
    flat_c, flat_m, pts = K.node_positions(need_c, known_c, need_m, s, float(h))
    mq = np.empty(need_m.shape + (3,), dtype=np.float32)  # read only where queried (``need_m``)
    md2 = np.empty(need_m.shape, dtype=np.float32)
    if len(pts):
        K.scatter_nodes(flat_c, flat_m, closest(pts), pts, cq, cd2, mq, md2)  # one query for the level
    stats["n_node_queries"] += len(pts)
    K.certify_bcc(out, s, tab_w, _bcc_local_ids(s, h), tab_e, tab_E, cq, cd2, mq, md2, float(h), _CERT_SLACK_M, *nxt)
    return {"corner_q": cq, "corner_d2": cd2, "corner_known": known_c,
            "centre_q": mq, "centre_d2": md2, "centre_known": need_m}


def _certified_distance(closest, unsigned_query, grid: VoxelGrid, stats: dict,
                        surface: np.ndarray | None = None) -> np.ndarray:
    """(X, Y, Z) float32 unsigned distances within h/2 of exact where the distance d >= h, within
    h nearer (see ``_certified_cubic``): bounds from the cubic lattice of ``_CERT_LEVELS[0]``
    voxels, then from the BCC lattices of ``_CERT_LEVELS`` in the voxels still open, then exact
    queries at the voxels left (near the surface).

    ``surface`` (X, Y, Z) bool, optional: voxels known to hold a point of the surface (the
    rasterised samples). Such a voxel's centre is within sqrt(3)/2 h of that point, so
    0 <= d <= sqrt(3)/2 h there and ``_SURFACE_VOXEL_DISTANCE`` (sqrt(3)/4 h) is within
    0.433 h of d: certified without a query.
    """
    from sidp_data import _esdf_kernels as K

    h = grid.voxel_size_m
    out = np.empty(grid.shape, dtype=np.float32)  # every voxel written by the cubic level
    if surface is None:
        surface = np.zeros(grid.shape, dtype=bool)
    stats["n_surface_certified"] = int(np.count_nonzero(surface))
    stats["n_node_queries"] = 0
    levels = _CERT_LEVELS
    for a, b in zip(levels, levels[1:]):
        if a != 2 * b:
            raise ValueError(f"_CERT_LEVELS must halve from level to level, got {levels}")
    nxt = _next_level(grid.shape, h, levels[0])
    q, d2 = _certified_cubic(closest, grid.shape, h, levels[0], out, surface, stats, nxt[-1])
    level = {"corner_q": q, "corner_d2": d2, "corner_known": np.ones(d2.shape, dtype=bool)}
    for i, s in enumerate(levels):
        if i:
            level = _finer_corners(level, s, [-(-n // s) + 1 for n in grid.shape])
        need = nxt[-2:]
        nxt = _next_level(grid.shape, h, levels[i + 1] if i + 1 < len(levels) else None)
        level = _certified_bcc(closest, grid.shape, h, s, out, stats, level, need, nxt)
    del level
    flat = out.reshape(-1)
    todo = K.nan_indices(flat)
    for i in range(0, len(todo), _BATCH_POINTS):
        idx = todo[i : i + _BATCH_POINTS]
        flat[idx] = unsigned_query(grid.centers_of(np.stack(np.unravel_index(idx, grid.shape), axis=1)))
    stats["n_exact_queries"] = int(len(todo))
    return out


def _band_distance(unsigned_query, grid: VoxelGrid, far_surface: np.ndarray, crop: tuple,
                   band_voxels: float) -> tuple[np.ndarray, int]:
    """(X, Y, Z) float32: edt distance to the surface voxels, exact within ``band_voxels`` of them.

    ``far_surface[crop]`` is the grid's surface mask; ``far_surface`` may extend beyond the grid
    so that surfaces just outside it count (see ``_far_field_surface``).
    """
    import edt

    h = grid.voxel_size_m
    e = edt.edt(~far_surface, anisotropy=(h, h, h), parallel=_N_THREADS)
    out = np.ascontiguousarray(e[crop], dtype=np.float32)
    del e
    # Batches of x-slabs keep the index arrays of the band small.
    X, Y, Z = grid.shape
    step = max(1, _BATCH_POINTS // (Y * Z))
    n = 0
    limit = band_voxels * h
    for x0 in range(0, X, step):
        x1 = min(X, x0 + step)
        slab = out[x0:x1]
        ijk = np.argwhere(slab <= limit)
        if len(ijk) == 0:
            continue
        slab[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = unsigned_query(grid.centers_of(ijk + [x0, 0, 0]))
        n += len(ijk)
    return out, n


def _far_field_surface(rasterise, grid: VoxelGrid, bounds_m: np.ndarray, surface: np.ndarray,
                       max_voxels: int):
    """(mask, crop) for the edt far field, or None when it would exceed ``max_voxels``.

    The edt only sees surface voxels of its own array, so a grid that crops the scene is
    padded with the parts of the scene (``bounds_m``) that can be nearer to a grid voxel than
    the grid's own surface: those within the grid's diagonal, since every voxel is closer than
    that to any surface voxel inside the grid. ``rasterise(grid) -> mask``.
    """
    shape = np.asarray(grid.shape)
    reach = int(np.ceil(np.sqrt(np.sum((shape - 1.0) ** 2)))) + 1
    lo = np.floor(grid.world_to_index(bounds_m[0:1])[0]).astype(np.int64) - 1
    hi = np.ceil(grid.world_to_index(bounds_m[1:2])[0]).astype(np.int64) + 1
    lo = np.minimum(np.maximum(lo, -reach), 0)
    hi = np.maximum(np.minimum(hi, shape - 1 + reach), shape - 1)
    if np.all(lo == 0) and np.all(hi == shape - 1):
        return surface, (slice(None),) * 3
    pad_shape = tuple(int(v) for v in hi - lo + 1)
    if int(np.prod(pad_shape)) > max_voxels:
        return None
    origin = np.asarray(grid.origin_m) + grid.voxel_size_m * lo
    padded = rasterise(VoxelGrid(tuple(origin.tolist()), grid.voxel_size_m, pad_shape))
    crop = tuple(slice(int(-lo[a]), int(-lo[a] + shape[a])) for a in range(3))
    return padded, crop


def _local_grid(grid: VoxelGrid) -> VoxelGrid:
    """The same grid with its origin at (0, 0, 0): centres in coordinates relative to the origin."""
    return VoxelGrid((0.0, 0.0, 0.0), grid.voxel_size_m, grid.shape)


def _distances(query, local: VoxelGrid, surface: np.ndarray, rasterise, grid: VoxelGrid, bounds_m: np.ndarray,
               config: EsdfConfig, stats: dict, closest=None) -> np.ndarray:
    """(X, Y, Z) float32 unsigned distances, exact or banded as ``config`` says.

    ``query`` takes centres of ``local`` (relative to the origin); ``rasterise`` and
    ``bounds_m`` are in world coordinates, as ``grid``.
    """
    if not math.isinf(config.exact_band_voxels):
        far = _far_field_surface(rasterise, grid, bounds_m, surface, config.max_voxels)
        if far is not None:
            out, stats["n_exact_queries"] = _band_distance(query, local, far[0], far[1], config.exact_band_voxels)
            stats["distance_mode"] = f"exact within {config.exact_band_voxels:g} voxels, edt beyond"
            return out
        stats["distance_mode_note"] = "band mode needs a padded grid over max_voxels: exact everywhere"
    elif closest is not None and config.distance_method == "certified":
        out = _certified_distance(closest, query, local, stats, surface=surface)
        stats["distance_mode"] = "certified (within h/2 of exact at d >= h, h nearer)"
        return out
    out, stats["n_exact_queries"] = _exact_distance_all(query, local)
    stats["distance_mode"] = "exact"
    return out


def _signed_result(dist: np.ndarray, free: np.ndarray, grid: VoxelGrid, seed_source: str, stats: dict,
                   t_distance: float, t_start: float) -> "EsdfResult":
    """Sign ``dist`` in place (``_apply_sign``), close the timings and counts, wrap the result."""
    _apply_sign(dist, free)
    stats["distance_s"] = time.perf_counter() - t_distance
    stats["n_free_voxels"] = int(np.count_nonzero(free))
    stats["total_s"] = time.perf_counter() - t_start
    return EsdfResult(grid=grid, esdf_m=dist, free=free, seed_source=seed_source, stats=stats)


def _apply_sign(dist: np.ndarray, free: np.ndarray) -> None:
    """In place: dist (unsigned, float32) becomes + in free voxels and - elsewhere."""
    np.negative(dist, out=dist, where=~free)


# --------------------------------------------------------------------------------------------
# Public API


def esdf_from_mesh(vertices_m, faces, config: EsdfConfig, *, seeds_m: np.ndarray | None = None,
                   grid: VoxelGrid | None = None, source: str | Path | None = None) -> EsdfResult:
    """ESDF of a triangle mesh: (V, 3) float metres, (F, 3) int vertex indices.

    ``seeds_m`` (N, 3) metres: points known to be free (start poses, trajectory points). None:
    the grid's outer boundary seeds free space, right for open meshes; a mesh that then looks
    closed (a building with a roof) raises InputDataError asking for a seed. Seeds outside the
    grid or on the surface are skipped and counted in ``stats``. ``grid``: None builds one
    around the mesh with ``config.voxel_size_m`` and ``config.margin_m``. ``source``: the file
    named in error messages. The mesh need not be watertight, oriented or free of duplicates.
    """
    t_start = time.perf_counter()
    stats: dict = {}
    v, f = _check_mesh(vertices_m, faces, source)
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True  # unreferenced vertices do not widen the grid
    bounds = np.stack([v[used].min(axis=0), v[used].max(axis=0)])
    if grid is None:
        grid = VoxelGrid.around(bounds, config.voxel_size_m, config.margin_m)
    _check_budget(grid, config, source)
    stats.update(n_voxels=grid.n_voxels, n_faces=int(len(f)), shape=list(grid.shape))

    # Rasterisation, flood fill and the sign-refinement candidates (one GIL-free kernel on one
    # core, ``_esdf_kernels.rasterise_and_flood``) run in a thread while this one builds Open3D's BVH,
    # which holds the GIL on the other core (measured 8-10 ms faster than rasterising on both
    # cores first); ``ready`` says when the thread has its inputs (a thread that still needed
    # the GIL would only stall the build). Open3D works in float32: the scene and every query
    # are placed relative to the grid origin so that far-from-origin coordinates (UTM, 1e6 m:
    # 0.06 m ulp) keep their precision.
    from sidp_data import _esdf_kernels as K

    seeds, seed_source = _seed_voxels(seeds_m, grid, source, stats)
    v_idx, f64, _ = _rasterise_inputs(v, f, grid)
    surface = np.zeros(grid.shape, dtype=bool)
    free = np.zeros(grid.shape, dtype=bool)
    ready = threading.Event()

    def fill_job():
        t0 = time.perf_counter()
        ready.set()
        counts = K.rasterise_and_flood(v_idx, f64, _ROW_SPACING_VOXELS, _ALONG_SPACING_VOXELS, surface, seeds,
                                       seed_source == "boundary", free)
        return counts, time.perf_counter() - t0

    with ThreadPoolExecutor(max_workers=1) as pool:
        job = pool.submit(fill_job)
        ready.wait()
        t = time.perf_counter()
        scene = _open3d_scene(v - np.asarray(grid.origin_m), f, True)
        stats["bvh_s"] = time.perf_counter() - t
        # The thread's time includes its wait for the GIL to return (until the build ends).
        (n_samples, n_free, cand, cand_ijk), stats["rasterise_flood_s"] = job.result()
        del job  # it holds the result, sign candidates included, as long as it lives
    stats["n_surface_samples"] = int(n_samples)
    stats["n_surface_voxels"] = int(np.count_nonzero(surface))
    if stats["n_surface_voxels"] == 0:
        raise InputDataError(source, "the mesh does not intersect the ESDF grid")
    _check_flood(surface, seeds, seed_source, int(n_free), source, stats)
    _check_not_closed(free, surface, grid, bounds, config, seed_source, source, stats, "mesh")

    t = time.perf_counter()
    local = _local_grid(grid)
    _refine_surface_sign(free, (cand, cand_ijk), scene, local, stats)
    del cand, cand_ijk
    stats["sign_refine_s"] = time.perf_counter() - t

    t = time.perf_counter()
    import open3d as o3d

    def query(c):
        return scene.compute_distance(o3d.core.Tensor(c)).numpy()

    def closest(c):
        return scene.compute_closest_points(o3d.core.Tensor(c))["points"].numpy()

    esdf_m = _distances(query, local, surface, lambda g: _rasterise_mesh(v, f, g)[0], grid, bounds, config, stats,
                        closest=closest)
    del surface
    return _signed_result(esdf_m, free, grid, seed_source, stats, t, t_start)


def esdf_from_points(obstacle_points_m, config: EsdfConfig, *, seeds_m: np.ndarray | None = None,
                     grid: VoxelGrid | None = None, source: str | Path | None = None) -> EsdfResult:
    """ESDF of an obstacle point cloud (N, 3) metres (e.g. InternData-N1 ``pointcloud.ply``
    points of obstacle colour).

    The voxels holding a point are the obstacle; free space is flood-filled from the seeds as
    for meshes (a cloud sparser than about half a voxel has gaps that free space flows
    through). Distances are to the nearest obstacle point: exact (KD-tree) within
    ``config.exact_band_voxels`` of the obstacle voxels (``POINTS_DEFAULT_BAND_VOXELS`` when
    that is inf), and beyond it the edt distance to the nearest obstacle voxel centre, off by
    at most sqrt(3)/2 voxel (a point's distance to its voxel centre). Exact KD-tree queries
    far from clustered points cost ~10 us each (20 s for a 1.5 M-voxel InternData-N1 slice),
    and a cloud is no sharper than a voxel anyway.
    """
    t_start = time.perf_counter()
    stats: dict = {}
    p = _check_points(obstacle_points_m, source)
    bounds = np.stack([p.min(axis=0), p.max(axis=0)])
    if grid is None:
        grid = VoxelGrid.around(bounds, config.voxel_size_m, config.margin_m)
    _check_budget(grid, config, source)
    stats.update(n_voxels=grid.n_voxels, n_points=int(len(p)), shape=list(grid.shape))

    t = time.perf_counter()
    surface = _rasterise_points(p, grid)
    stats["n_surface_voxels"] = int(np.count_nonzero(surface))
    if stats["n_surface_voxels"] == 0:
        raise InputDataError(source, "no obstacle points lie inside the ESDF grid")
    stats["rasterise_s"] = time.perf_counter() - t

    free, seed_source = _free_space(surface, grid, seeds_m, bounds, config, source, stats, "point cloud")

    t = time.perf_counter()
    from scipy.spatial import cKDTree

    tree = cKDTree(p - np.asarray(grid.origin_m))  # queries come relative to the origin (float32)

    def query(c):
        return tree.query(c, k=1, workers=_N_THREADS)[0].astype(np.float32)

    band = config.exact_band_voxels if math.isfinite(config.exact_band_voxels) else POINTS_DEFAULT_BAND_VOXELS
    esdf_m = _distances(query, _local_grid(grid), surface, lambda g: _rasterise_points(p, g), grid, bounds,
                        dataclasses.replace(config, exact_band_voxels=band), stats)
    del surface
    return _signed_result(esdf_m, free, grid, seed_source, stats, t, t_start)


# --------------------------------------------------------------------------------------------
# Sampling


def sample_trilinear(esdf_m: np.ndarray, grid: VoxelGrid, points_m, outside_value: float) -> np.ndarray:
    """Trilinear interpolation of a grid field at (N, 3) metres -> (N,) float32.

    Defined inside the hull of the voxel centres; points outside it (or not finite) get
    ``outside_value``. Same values as ``scipy.ndimage.map_coordinates(order=1, mode="constant")``.
    """
    from sidp_data import _esdf_kernels as K

    field_ = np.ascontiguousarray(esdf_m, dtype=np.float32)
    if field_.shape != grid.shape:
        raise ValueError(f"esdf_m has shape {field_.shape}, the grid {grid.shape}")
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_m must have shape (N, 3), got {pts.shape}")
    out = np.empty(len(pts), dtype=np.float32)
    if len(pts) == 0:
        return out
    ox, oy, oz = (float(c) for c in grid.origin_m)
    # The tolerance keeps a point computed at the last centre (off by float rounding) inside.
    K.trilinear(field_, ox, oy, oz, 1.0 / grid.voxel_size_m, np.ascontiguousarray(pts), np.float32(outside_value),
                _HULL_TOL_VOXELS, out)
    return out
