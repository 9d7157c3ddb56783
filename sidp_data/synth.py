"""Procedural indoor scenes written in the InternData-N1 layout, with ground truth.

Each scene is a rectangular floor plan, 8-20 m across, split into two to four rooms
by interior walls with doorways (lintels above them), a floor slab with its top at
z = 0, a ceiling, and furniture of varied shapes: boxes (cabinets, beds), cylinders
(bins, columns) and tables with legs (free space under the top). Expert trajectories
are shortest collision-free paths (any-angle: 8-connected Dijkstra on the
robot-inflated floor grid, then string pulling) between random free points; frames
are rendered by ray casting the mesh with Open3D at the d435i intrinsics.

Output::

    OUT/interndata/<group>/<scene>/...      the InternData-N1 v0.5 tree (or v0.1 with layout="v0.1")
    OUT/meshes/<scene>/scene.obj|.glb|.usda  OBJ: metres, z-up; GLB: Y-up (glTF); USD: centimetres, Y-up
    OUT/ground_truth/<scene>/scene.json      primitives (analytic shapes) and episode parameters
    OUT/ground_truth/<scene>/episodes.npz    per-frame base poses and camera poses (OpenCV axes)
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sidp_data import interndata as idn
from sidp_data.frames import T_base_camera_from, T_world_base_from_pose, opencv_to_opengl

FLOOR_THICKNESS_M = 0.05
WALL_THICKNESS_M = 0.12
DOOR_HEIGHT_M = 2.1


@dataclass(frozen=True)
class SynthConfig:
    """Options of ``sidp-data synth``."""

    scenes: int = 2
    episodes_per_scene: int = 3
    seed: int = 0
    layout: str = "v0.5"  # "v0.5" (current InternData-N1) or "v0.1" (legacy per-trajectory folders)
    group: str = "synth_d435i"
    size_m: tuple[float, float] = (8.0, 20.0)  # range of the larger side of the floor plan
    path_length_m: tuple[float, float] = (3.0, 7.0)  # geodesic length range of expert paths
    step_m: float = 0.05  # base motion per frame: 24 waypoints at stride 4 = 4.8 m horizon
    robot_radius_m: float = 0.25
    clearance_margin_m: float = 0.05  # extra distance kept from obstacles by expert paths
    camera_height_m: tuple[float, float] = (0.26, 1.47)
    camera_pitch_deg: tuple[float, float] = (0.0, 30.0)
    ceiling_height_m: float = 2.6
    grid_m: float = 0.05  # planning grid
    jpeg_quality: int = 90
    write_meshes: tuple[str, ...] = ("obj", "glb", "usda")

    def __post_init__(self):
        if self.scenes < 1:
            raise ValueError(f"scenes must be >= 1, got {self.scenes}")
        if self.episodes_per_scene < 1:
            raise ValueError(f"episodes_per_scene must be >= 1, got {self.episodes_per_scene}")
        if self.layout not in ("v0.5", "v0.1"):
            raise ValueError(f"layout must be 'v0.5' or 'v0.1', got {self.layout!r}")
        lo, hi = self.size_m
        if not 4.0 <= lo <= hi:
            raise ValueError(f"size_m must satisfy 4 <= lo <= hi, got {self.size_m}")
        if not 0 < self.path_length_m[0] < self.path_length_m[1]:
            raise ValueError(f"path_length_m must be an increasing positive range, got {self.path_length_m}")
        if not 0 < self.step_m <= 0.0625:
            # NavDP's clipped labels allow at most 0.25 m per stride-4 waypoint.
            raise ValueError(f"step_m must be in (0, 0.0625], got {self.step_m}")


@dataclass
class Primitive:
    """An analytic solid: ``box`` (size_m, yaw_rad) or ``cylinder`` (radius_m, height in size_m[2]).
    ``center_m`` is the centre of the solid."""

    name: str
    kind: str
    center_m: list[float]
    size_m: list[float]
    yaw_rad: float = 0.0
    radius_m: float = 0.0
    color_rgb: list[int] = field(default_factory=lambda: [200, 200, 200])
    role: str = "furniture"  # floor | ceiling | wall | furniture


# -- scene layout ------------------------------------------------------------------------
def _wall_with_doors(name, axis, pos, lo, hi, doors, height, color):
    """Wall along ``axis`` ('x' or 'y') at the other coordinate ``pos`` spanning [lo, hi],
    with door gaps (centre, width). Returns primitives: segments and lintels."""
    prims = []
    cuts = sorted(doors)
    edges = [lo]
    for c, w in cuts:
        edges += [c - w / 2, c + w / 2]
    edges.append(hi)
    t = WALL_THICKNESS_M

    def box(n, a0, a1, z0, z1):
        mid = (a0 + a1) / 2
        length = a1 - a0
        if axis == "x":
            center, size = [mid, pos, (z0 + z1) / 2], [length, t, z1 - z0]
        else:
            center, size = [pos, mid, (z0 + z1) / 2], [t, length, z1 - z0]
        return Primitive(n, "box", center, size, color_rgb=list(color), role="wall")

    for i in range(0, len(edges), 2):
        a0, a1 = edges[i], edges[i + 1]
        if a1 - a0 > 1e-3:
            prims.append(box(f"{name}_seg{i // 2}", a0, a1, 0.0, height))
    for j, (c, w) in enumerate(cuts):
        prims.append(box(f"{name}_lintel{j}", c - w / 2, c + w / 2, DOOR_HEIGHT_M, height))
    return prims


def make_scene_layout(rng: np.random.Generator, cfg: SynthConfig) -> tuple[list[Primitive], tuple[float, float]]:
    """Primitives of one scene and its footprint (W, D) in metres, floor plan [0, W] x [0, D]."""
    W = float(rng.uniform(*cfg.size_m))
    D = float(rng.uniform(max(5.0, 0.5 * W), max(5.0, min(W, 12.0))))
    H = cfg.ceiling_height_m
    wall_rgb = tuple(int(v) for v in rng.integers(170, 235, 3))
    prims: list[Primitive] = [
        Primitive("floor", "box", [W / 2, D / 2, -FLOOR_THICKNESS_M / 2], [W + 0.4, D + 0.4, FLOOR_THICKNESS_M],
                  color_rgb=[120, 110, 100], role="floor"),
        Primitive("ceiling", "box", [W / 2, D / 2, H + FLOOR_THICKNESS_M / 2], [W + 0.4, D + 0.4, FLOOR_THICKNESS_M],
                  color_rgb=[235, 235, 235], role="ceiling"),
    ]
    t = WALL_THICKNESS_M
    prims += _wall_with_doors("wall_south", "x", -t / 2, -t, W + t, [], H, wall_rgb)
    prims += _wall_with_doors("wall_north", "x", D + t / 2, -t, W + t, [], H, wall_rgb)
    prims += _wall_with_doors("wall_west", "y", -t / 2, 0.0, D, [], H, wall_rgb)
    prims += _wall_with_doors("wall_east", "y", W + t / 2, 0.0, D, [], H, wall_rgb)

    # Interior walls across x make 2-3 rooms; one room may be split again across y.
    n_split = 1 if W < 12 else 2
    xs = np.sort(rng.uniform(0.3, 0.7, n_split)) if n_split == 1 else np.array([rng.uniform(0.28, 0.4), rng.uniform(0.6, 0.72)])
    xs = xs * W
    rooms = []
    x_edges = [0.0, *xs.tolist(), W]
    for i, x in enumerate(xs):
        door_w = float(rng.uniform(0.95, 1.25))
        door_c = float(rng.uniform(0.8 + door_w / 2, D - 0.8 - door_w / 2))
        prims += _wall_with_doors(f"wall_int{i}", "y", float(x), 0.0, D, [(door_c, door_w)], H, wall_rgb)
    for i in range(len(x_edges) - 1):
        rooms.append([x_edges[i] + t / 2, 0.0, x_edges[i + 1] - t / 2, D])
    if rng.random() < 0.5 and D >= 7.0:
        r = int(rng.integers(len(rooms)))
        x0, y0, x1, y1 = rooms[r]
        ysplit = float(rng.uniform(0.4, 0.6) * D)
        door_w = float(rng.uniform(0.95, 1.25))
        if x1 - x0 > door_w + 1.0:
            door_c = float(rng.uniform(x0 + 0.5 + door_w / 2, x1 - 0.5 - door_w / 2))
            prims += _wall_with_doors("wall_int_y", "x", ysplit, x0, x1, [(door_c, door_w)], H, wall_rgb)
            rooms[r:r + 1] = [[x0, y0, x1, ysplit - t / 2], [x0, ysplit + t / 2, x1, y1]]

    # Furniture: keep 0.9 m clear around each doorway so rooms stay joined.
    door_zones = [(p.center_m[0], p.center_m[1]) for p in prims if "lintel" in p.name]
    placed: list[tuple[float, float, float]] = []  # (x, y, footprint radius)
    k = 0
    for (x0, y0, x1, y1) in rooms:
        area = (x1 - x0) * (y1 - y0)
        n_items = int(rng.integers(max(1, int(area / 10)), max(2, int(area / 5)) + 1))
        for _ in range(n_items):
            kind = rng.choice(["box", "cylinder", "table"], p=[0.45, 0.25, 0.3])
            for _try in range(20):
                if kind == "box":
                    sx, sy = rng.uniform(0.4, 1.8, 2)
                    sz = rng.uniform(0.4, 1.8)
                    rad = 0.5 * math.hypot(sx, sy)
                elif kind == "cylinder":
                    r_c = rng.uniform(0.15, 0.4)
                    sz = rng.uniform(0.5, 1.6)
                    rad = r_c
                else:
                    sx, sy = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0)
                    sz = rng.uniform(0.70, 0.78)
                    rad = 0.5 * math.hypot(sx, sy)
                cx = rng.uniform(x0 + rad + 0.05, x1 - rad - 0.05) if x1 - x0 > 2 * rad + 0.1 else None
                cy = rng.uniform(y0 + rad + 0.05, y1 - rad - 0.05) if y1 - y0 > 2 * rad + 0.1 else None
                if cx is None or cy is None:
                    continue
                if any(math.hypot(cx - dx, cy - dy) < rad + 0.9 for dx, dy in door_zones):
                    continue
                # Leave a corridor of a robot's width between items.
                if any(math.hypot(cx - px, cy - py) < rad + pr + 0.7 for px, py, pr in placed):
                    continue
                placed.append((cx, cy, rad))
                color = [int(v) for v in rng.integers(30, 230, 3)]
                yaw = float(rng.uniform(-math.pi, math.pi)) if kind != "cylinder" else 0.0
                if kind == "box":
                    prims.append(Primitive(f"box_{k:02d}", "box", [cx, cy, sz / 2], [sx, sy, sz], yaw, color_rgb=color))
                elif kind == "cylinder":
                    prims.append(Primitive(f"cylinder_{k:02d}", "cylinder", [cx, cy, sz / 2], [2 * r_c, 2 * r_c, sz],
                                           radius_m=float(r_c), color_rgb=color))
                else:
                    top_t, leg = 0.04, 0.05
                    prims.append(Primitive(f"table_{k:02d}_top", "box", [cx, cy, sz - top_t / 2], [sx, sy, top_t], yaw,
                                           color_rgb=color))
                    c, s = math.cos(yaw), math.sin(yaw)
                    for j, (u, v) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):
                        lx = u * (sx / 2 - leg)
                        ly = v * (sy / 2 - leg)
                        prims.append(Primitive(f"table_{k:02d}_leg{j}", "box",
                                               [cx + c * lx - s * ly, cy + s * lx + c * ly, (sz - top_t) / 2],
                                               [leg, leg, sz - top_t], yaw, color_rgb=color))
                k += 1
                break
    for p in prims:
        p.center_m = [float(v) for v in p.center_m]
        p.size_m = [float(v) for v in p.size_m]
    return prims, (W, D)


def primitive_meshes(prims: list[Primitive]):
    """Primitives -> list of ``meshio.MeshPart`` (z-up metres)."""
    import trimesh

    from sidp_data.meshio import MeshPart

    parts = []
    for p in prims:
        T = np.eye(4)
        c, s = math.cos(p.yaw_rad), math.sin(p.yaw_rad)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = p.center_m
        if p.kind == "box":
            m = trimesh.creation.box(extents=p.size_m, transform=T)
        else:
            m = trimesh.creation.cylinder(radius=p.radius_m, height=p.size_m[2], sections=32, transform=T)
        parts.append(MeshPart(p.name, np.asarray(m.vertices, float), np.asarray(m.faces, np.int64),
                              tuple(int(v) for v in p.color_rgb)))
    return parts


def footprint_mask(prims: list[Primitive], xs: np.ndarray, ys: np.ndarray, max_z_m: float = 2.0) -> np.ndarray:
    """(len(xs), len(ys)) bool: cells covered by any solid reaching below ``max_z_m``
    above the floor (floor and ceiling excluded). Tables count by their top: a robot
    with a camera at 0.26-1.47 m does not drive under them."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    occ = np.zeros(X.shape, bool)
    for p in prims:
        if p.role in ("floor", "ceiling"):
            continue
        if p.center_m[2] - p.size_m[2] / 2 > max_z_m:
            continue
        dx, dy = X - p.center_m[0], Y - p.center_m[1]
        if p.kind == "cylinder":
            occ |= dx * dx + dy * dy <= p.radius_m ** 2
        else:
            c, s = math.cos(p.yaw_rad), math.sin(p.yaw_rad)
            u = c * dx + s * dy
            v = -s * dx + c * dy
            occ |= (np.abs(u) <= p.size_m[0] / 2) & (np.abs(v) <= p.size_m[1] / 2)
    return occ


# -- planning ----------------------------------------------------------------------------
@dataclass
class PlanGrid:
    origin_m: np.ndarray  # (2,) centre of cell (0, 0)
    cell_m: float
    free: np.ndarray  # (X, Y) bool: robot centre may be here (obstacles inflated)
    clearance_m: np.ndarray  # (X, Y) float: distance to the nearest obstacle cell

    def to_cell(self, xy):
        return np.round((np.asarray(xy) - self.origin_m) / self.cell_m).astype(int)

    def to_world(self, ij):
        return self.origin_m + np.asarray(ij, float) * self.cell_m


def make_plan_grid(prims, footprint_wd, cfg: SynthConfig) -> PlanGrid:
    from scipy import ndimage

    W, D = footprint_wd
    h = cfg.grid_m
    xs = np.arange(-0.2, W + 0.2 + 1e-9, h)
    ys = np.arange(-0.2, D + 0.2 + 1e-9, h)
    occ = footprint_mask(prims, xs, ys)
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    clearance = ndimage.distance_transform_edt(~occ) * h
    free = clearance >= cfg.robot_radius_m + cfg.clearance_margin_m
    return PlanGrid(np.array([xs[0], ys[0]]), h, free, clearance)


def _grid_graph(free: np.ndarray, cell_m: float):
    """8-connected graph over free cells (no corner cutting), as a CSR matrix over flat ids."""
    from scipy.sparse import coo_matrix

    nx, ny = free.shape
    ids = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, w = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        i0, i1 = max(0, -di), nx - max(0, di)
        j0, j1 = max(0, -dj), ny - max(0, dj)

        def sl(a, oi, oj):
            return a[i0 + oi:i1 + oi, j0 + oj:j1 + oj]

        ok = sl(free, 0, 0) & sl(free, di, dj)
        if di and dj:
            ok &= sl(free, di, 0) & sl(free, 0, dj)
        rows.append(sl(ids, 0, 0)[ok])
        cols.append(sl(ids, di, dj)[ok])
        w.append(np.full(int(ok.sum()), cell_m * math.hypot(di, dj)))
    r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    g = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(nx * ny, nx * ny))
    return g.tocsr()


def _segment_free(grid: PlanGrid, a_xy, b_xy) -> bool:
    n = max(2, int(math.ceil(np.linalg.norm(np.subtract(b_xy, a_xy)) / (grid.cell_m * 0.5))) + 1)
    pts = np.linspace(a_xy, b_xy, n)
    ij = grid.to_cell(pts)
    return bool(grid.free[ij[:, 0], ij[:, 1]].all())


def string_pull(grid: PlanGrid, pts: np.ndarray) -> np.ndarray:
    """Shorten a grid path to an any-angle polyline: from each kept vertex, jump to the
    farthest later vertex in line of sight (binary search would miss non-monotone cases,
    so scan back from the end)."""
    out = [pts[0]]
    i = 0
    n = len(pts)
    while i < n - 1:
        j = n - 1
        while j > i + 1 and not _segment_free(grid, pts[i], pts[j]):
            j -= 1
        out.append(pts[j])
        i = j
    return np.asarray(out)


def resample_polyline(poly: np.ndarray, step_m: float) -> np.ndarray:
    """(K, 2) polyline -> (F, 2) points every ``step_m`` along it (last point included)."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.floor(s[-1] / step_m)) + 1)
    q = np.linspace(0.0, s[-1], n) if s[-1] < step_m else np.append(np.arange(0.0, s[-1], step_m), s[-1])
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], -1)


def headings(xy: np.ndarray, smooth_frames: int = 9) -> np.ndarray:
    """Yaw along a path: the direction of motion, smoothed on the unit circle so turns
    at polyline corners take a few frames, as a real base turns."""
    d = np.diff(xy, axis=0)
    d = np.vstack([d, d[-1:]])
    u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    k = np.ones(smooth_frames) / smooth_frames
    pad = smooth_frames // 2
    ux = np.convolve(np.pad(u[:, 0], pad, mode="edge"), k, mode="valid")
    uy = np.convolve(np.pad(u[:, 1], pad, mode="edge"), k, mode="valid")
    return np.arctan2(uy, ux)


def plan_episode(grid: PlanGrid, graph, rng: np.random.Generator, cfg: SynthConfig, component: np.ndarray):
    """A random start and goal in the main free component with geodesic length in
    ``cfg.path_length_m``; returns the resampled path (F, 3) [x, y, yaw] and its length."""
    from scipy.sparse.csgraph import dijkstra

    ny = grid.free.shape[1]
    cells = np.flatnonzero(component.ravel())
    for _ in range(50):
        s = int(rng.choice(cells))
        dist, pred = dijkstra(graph, indices=s, return_predecessors=True, limit=cfg.path_length_m[1] * 1.5)
        ok = np.flatnonzero((dist >= cfg.path_length_m[0]) & (dist <= cfg.path_length_m[1]))
        if ok.size == 0:
            continue
        g = int(rng.choice(ok))
        chain = [g]
        while chain[-1] != s:
            chain.append(int(pred[chain[-1]]))
        chain = np.array(chain[::-1])
        cell_xy = grid.to_world(np.stack([chain // ny, chain % ny], -1))
        poly = string_pull(grid, cell_xy)
        xy = resample_polyline(poly, cfg.step_m)
        return np.column_stack([xy, headings(xy)]), float(np.sum(np.linalg.norm(np.diff(poly, axis=0), axis=1)))
    raise RuntimeError("could not find a start/goal pair in the free space; enlarge the scene or shorten path_length_m")


# -- rendering ---------------------------------------------------------------------------
class Renderer:
    """Ray-cast RGB-D frames of a mesh with Open3D (pinhole, OpenCV camera axes,
    pixel (u, v) centred at integer coordinates as in OpenCV)."""

    def __init__(self, parts, K: np.ndarray, width: int, height: int):
        import open3d as o3d

        verts = np.concatenate([p.vertices_m for p in parts]).astype(np.float32)
        offs = np.cumsum([0] + [len(p.vertices_m) for p in parts[:-1]])
        faces = np.concatenate([p.faces + o for p, o in zip(parts, offs)]).astype(np.uint32)
        self.face_rgb = np.concatenate(
            [np.tile(np.asarray(p.color_rgb, np.float32), (len(p.faces), 1)) for p in parts]
        )
        self.is_floor = np.concatenate([np.full(len(p.faces), p.name == "floor") for p in parts])
        self.scene = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(verts)
        mesh.triangle.indices = o3d.core.Tensor(faces)
        self.scene.add_triangles(mesh)
        self.K, self.W, self.H = K, width, height
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        # Ray directions with unit z in the camera frame, so t_hit is the z-depth.
        self.dirs_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).astype(np.float32)
        self.inv_norm = (1.0 / np.linalg.norm(self.dirs_cam, axis=-1)).astype(np.float32)

    def render(self, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(4, 4) OpenCV-axes camera pose -> rgb (H, W, 3) uint8, depth (H, W) float32 m (inf: no hit)."""
        import open3d as o3d

        R = T_world_camera[:3, :3].astype(np.float32)
        t = T_world_camera[:3, 3].astype(np.float32)
        d = self.dirs_cam @ R.T
        rays = np.concatenate([np.broadcast_to(t, d.shape), d], -1)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        depth = ans["t_hit"].numpy()
        hit = np.isfinite(depth)
        pid = np.where(hit, ans["primitive_ids"].numpy(), 0).astype(np.int64)
        normal = ans["primitive_normals"].numpy()
        cos = np.abs(np.einsum("hwc,hwc->hw", normal, d)) * self.inv_norm
        shade = np.float32(0.35) + np.float32(0.65) * cos
        # A checker floor gives the RGB encoder texture to see motion by.
        dh = np.where(hit, depth, 0)
        px = t[0] + d[..., 0] * dh
        py = t[1] + d[..., 1] * dh
        checker = ((np.floor(px * 2.0) + np.floor(py * 2.0)) % 2) * 40.0 - 20.0
        base = self.face_rgb[pid] + (np.where(self.is_floor[pid] & hit, checker, 0.0)[..., None]).astype(np.float32)
        rgb = np.clip(base * shade[..., None], 0, 255).astype(np.uint8)
        rgb[~hit] = 0
        return rgb, np.where(hit, depth, np.inf).astype(np.float32)


def depth_to_png_u16(depth_m: np.ndarray) -> np.ndarray:
    raw = np.round(depth_m * idn.DEPTH_SCALE_PER_M)
    bad = ~np.isfinite(depth_m) | (raw >= idn.DEPTH_NO_HIT) | (depth_m <= 0)
    raw = np.where(bad, idn.DEPTH_NO_HIT, raw)
    return raw.astype(np.uint16)


# -- writing -----------------------------------------------------------------------------
def _list_stats(arr: np.ndarray) -> dict:
    return {"min": arr.min(0).tolist(), "max": arr.max(0).tolist(), "mean": arr.mean(0).tolist(),
            "std": arr.std(0).tolist(), "count": [int(len(arr))]}


def _write_parquet(path: Path, K: np.ndarray, T_base_cam_gl: np.ndarray, T_world_cam_gl: np.ndarray, index: np.ndarray):
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = len(index)

    def lists(a, width):
        return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1).astype(np.float32)), width)

    tab = pa.table({
        idn.COL_INTRINSIC: lists(np.tile(K.reshape(1, 9), (n, 1)), 9),
        idn.COL_EXTRINSIC: lists(T_base_cam_gl.reshape(n, 16), 16),
        idn.COL_ACTION: lists(T_world_cam_gl.reshape(n, 16), 16),
        idn.COL_INDEX: pa.array(index.astype(np.int64)),
    })
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(tab, path)


def _info_json(n_episodes: int, n_frames: int, fps: float, cfg: SynthConfig) -> dict:
    return {
        "codebase_version": "v2.1",
        "robot_type": cfg.group.split("_")[-1],
        "total_episodes": n_episodes,
        "total_frames": n_frames,
        "total_tasks": 1,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}_{frame_index:03d}",
        "features": {
            idn.COL_INTRINSIC: {"dtype": "float32", "shape": [9]},
            idn.COL_EXTRINSIC: {"dtype": "float32", "shape": [16]},
            idn.COL_ACTION: {"dtype": "float32", "shape": [16]},
            idn.COL_INDEX: {"dtype": "int64", "shape": [1]},
            "observation.images.rgb": {"dtype": "image", "shape": [idn.D435I_HEIGHT, idn.D435I_WIDTH, 3]},
            "observation.images.depth": {"dtype": "image", "shape": [idn.D435I_HEIGHT, idn.D435I_WIDTH, 1]},
        },
        "generator": "sidp-data synth",
    }


def sample_pointcloud(parts, paths_xy: list[np.ndarray], rng: np.random.Generator, spacing_m: float = 0.05):
    """Colour-coded near-floor slice like InternData-N1's meta/pointcloud.ply: surface
    points with z in [-0.1, 0.71] m; floor grey, obstacles (0, 0, 128), path points green."""
    import trimesh

    pts, cols = [], []
    for p in parts:
        if p.name == "ceiling":
            continue
        m = trimesh.Trimesh(p.vertices_m, p.faces, process=False)
        z0, z1 = m.bounds[0, 2], m.bounds[1, 2]
        if z0 > 0.71 or z1 < -0.1:
            continue
        # Clip the part to the slice before sampling so tall walls do not waste points.
        area = m.area * min(1.0, (min(z1, 0.71) - max(z0, -0.1) + 1e-3) / max(z1 - z0, 1e-3))
        n = int(area / spacing_m ** 2) + 1
        s, _ = trimesh.sample.sample_surface(m, int(n * max(1.0, (z1 - z0) / 0.81)), seed=int(rng.integers(1 << 31)))
        s = s[(s[:, 2] >= -0.1) & (s[:, 2] <= 0.71)]
        if p.name == "floor":
            s = s[s[:, 2] > -1e-3]  # the visible top only
            c = idn.PC_FLOOR_RGB
        else:
            c = idn.PC_OBSTACLE_RGB
        pts.append(s)
        cols.append(np.tile(np.array(c, np.uint8), (len(s), 1)))
    for xy in paths_xy:
        pts.append(np.column_stack([xy, np.zeros(len(xy))]))
        cols.append(np.tile(np.array(idn.PC_PATH_RGB, np.uint8), (len(xy), 1)))
    return np.concatenate(pts), np.concatenate(cols)


def synthesize(out_dir: str | Path, cfg: SynthConfig, progress=None) -> list[dict]:
    """Write ``cfg.scenes`` scenes under ``out_dir``; returns one summary dict per scene."""
    import cv2

    from sidp_data import meshio

    out = Path(out_dir)
    summaries = []
    K = idn.D435I_K
    for si in range(cfg.scenes):
        rng = np.random.default_rng([cfg.seed, si])
        scene = f"scene_{si:04d}"
        prims, wd = make_scene_layout(rng, cfg)
        parts = primitive_meshes(prims)
        grid = make_plan_grid(prims, wd, cfg)
        from scipy import ndimage

        lab, nlab = ndimage.label(grid.free, structure=np.ones((3, 3)))
        sizes = np.bincount(lab.ravel())[1:]
        component = lab == (1 + int(np.argmax(sizes)))
        graph = _grid_graph(component, grid.cell_m)
        renderer = Renderer(parts, K, idn.D435I_WIDTH, idn.D435I_HEIGHT)

        mesh_dir = out / "meshes" / scene
        mesh_dir.mkdir(parents=True, exist_ok=True)
        writers = {"obj": meshio.write_obj, "glb": meshio.write_glb, "usda": meshio.write_usd, "usdc": meshio.write_usd}
        for fmt in cfg.write_meshes:
            writers[fmt](mesh_dir / f"scene.{fmt}", parts)

        scene_dir = out / "interndata" / cfg.group / scene
        episodes = []
        global_index = 0
        paths_xy = []
        gt = {"base_pose_world": [], "T_world_camera": [], "T_base_camera": [], "index": []}
        for ei in range(cfg.episodes_per_scene):
            path, length = plan_episode(grid, graph, rng, cfg, component)
            paths_xy.append(path[:, :2])
            n = len(path)
            h = float(rng.uniform(*cfg.camera_height_m))
            pitch = float(np.deg2rad(rng.uniform(*cfg.camera_pitch_deg)))
            T_wb = T_world_base_from_pose(path)
            T_bc = T_base_camera_from(np.full(n, h), np.full(n, pitch))
            T_wc = T_wb @ T_bc
            index = np.arange(global_index, global_index + n) if cfg.layout == "v0.5" else np.arange(n)
            global_index += n if cfg.layout == "v0.5" else 0
            if cfg.layout == "v0.5":
                ep_root = scene_dir
                pq_path = ep_root / idn.DATA_DIR / idn.episode_parquet_name(ei)
                names = [idn.frame_file_name(ei, f, "") for f in range(n)]
            else:
                ep_root = scene_dir / f"traj_{ei:03d}"
                pq_path = ep_root / idn.DATA_DIR / idn.episode_parquet_name(0)
                names = [str(f) for f in range(n)]  # legacy %d names: unpadded
            _write_parquet(pq_path, K, opencv_to_opengl(T_bc), opencv_to_opengl(T_wc), index)
            rgb_dir, depth_dir = ep_root / idn.RGB_DIR, ep_root / idn.DEPTH_DIR
            rgb_dir.mkdir(parents=True, exist_ok=True)
            depth_dir.mkdir(parents=True, exist_ok=True)
            for f in range(n):
                rgb, depth = renderer.render(T_wc[f])
                cv2.imwrite(str(rgb_dir / f"{names[f]}.jpg"), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
                cv2.imwrite(str(depth_dir / f"{names[f]}.png"), depth_to_png_u16(depth))
            if cfg.layout == "v0.1":
                meshio.write_colored_ply(ep_root / idn.LEGACY_PATH_PLY, np.column_stack([path[:, :2], np.zeros(n)]),
                                         np.tile(np.array(idn.PC_PATH_RGB, np.uint8), (n, 1)))
            episodes.append({"episode_index": ei, "n_frames": n, "camera_height_m": h, "camera_pitch_rad": pitch,
                             "path_length_m": length})
            gt["base_pose_world"].append(path)
            gt["T_world_camera"].append(T_wc)
            gt["T_base_camera"].append(T_bc)
            gt["index"].append(index)
            if progress:
                progress(scene, ei)

        pc_pts, pc_cols = sample_pointcloud(parts, paths_xy, rng)
        if cfg.layout == "v0.5":
            (scene_dir / "meta").mkdir(parents=True, exist_ok=True)
            fps = 10.0
            (scene_dir / idn.INFO_JSON).write_text(json.dumps(_info_json(len(episodes), global_index, fps, cfg), indent=2))
            with open(scene_dir / idn.EPISODES_STATS, "w") as fh:
                for ei, ep in enumerate(episodes):
                    T = opencv_to_opengl(gt["T_world_camera"][ei]).reshape(-1, 16)
                    ix = gt["index"][ei][:, None].astype(float)
                    fh.write(json.dumps({"episode_index": ei, "stats": {idn.COL_ACTION: _list_stats(T), idn.COL_INDEX: _list_stats(ix)}}) + "\n")
            meshio.write_colored_ply(scene_dir / idn.POINTCLOUD_PLY, pc_pts, pc_cols)

        gt_dir = out / "ground_truth" / scene
        gt_dir.mkdir(parents=True, exist_ok=True)
        (gt_dir / "scene.json").write_text(json.dumps({
            "scene": scene, "group": cfg.group, "scene_id": idn.scene_id_for(cfg.group, scene), "layout": cfg.layout,
            "footprint_m": list(wd), "K": K.tolist(), "image_wh": [idn.D435I_WIDTH, idn.D435I_HEIGHT],
            "robot_radius_m": cfg.robot_radius_m, "primitives": [asdict(p) for p in prims], "episodes": episodes,
            "config": {k: v for k, v in asdict(cfg).items()},
        }, indent=1))
        np.savez_compressed(gt_dir / "episodes.npz", **{
            f"{k}_{i}": v for k, vs in gt.items() for i, v in enumerate(vs)
        })
        summaries.append({"scene": scene, "scene_id": idn.scene_id_for(cfg.group, scene), "footprint_m": wd,
                          "primitives": len(prims), "episodes": len(episodes),
                          "frames": int(sum(e["n_frames"] for e in episodes))})
    return summaries
