"""Stage ``build-esdf``: ESDF volumes and navigation maps into a store, and their queries.

Per scene, written into ``scenes/<scene_id>/``:

    esdf                (X, Y, Z) float16 metres, + free / - occupied; attrs: grid, frame, sources, config
    nav/clearance_m     (X, Y) float16: min ESDF over the robot's height band
    nav/traversable     (X, Y) bool: clearance >= robot radius, over a supporting floor
    nav/island          (X, Y) int32: 8-connected components of traversable, 1.., 0 = not traversable

The nav grid shares the ESDF's x/y: cell (i, j) is centred at origin_m[:2] + voxel_size_m * (i, j).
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

ESDF = "esdf"
NAV = "nav"
NAV_CLEARANCE = "nav/clearance_m"
NAV_TRAVERSABLE = "nav/traversable"
NAV_ISLAND = "nav/island"

# Points outside the volume: beyond everything the map knows, so counted as an obstacle
# by a collision test "ESDF < robot radius". Override per query.
OUTSIDE_VALUE_M = -1.0


@dataclass(frozen=True)
class MapsConfig:
    """Options of ``sidp-data build-esdf``."""

    voxel_size_m: float = 0.05
    margin_m: float = 0.5  # free margin around the source's bounds
    max_voxels: int = 200_000_000  # refuse bigger volumes (suggests a coarser voxel or --bounds)
    bounds_m: tuple[float, float, float, float, float, float] | None = None  # xmin ymin zmin xmax ymax zmax
    robot_radius_m: float = 0.25
    # Height band for clearance. Its bottom must lie above the robot radius: min ESDF over
    # the band sees the floor at distance band_min_m, so clearance saturates there.
    band_min_m: float = 0.30
    band_max_m: float = 1.50
    floor_z_m: float = 0.0  # world floor height (InternData-N1: floor near z = 0)
    floor_search_m: float = 0.15  # a floor surface within this height of floor_z_m supports a cell
    seed_points_m: tuple[tuple[float, float, float], ...] = ()  # extra free seeds given by the user
    use_start_seeds: bool = True  # camera positions and expert paths of the store's starts are free seeds

    def __post_init__(self):
        if not self.voxel_size_m > 0:
            raise ValueError(f"voxel_size_m must be > 0, got {self.voxel_size_m}")
        if self.margin_m < 0:
            raise ValueError(f"margin_m must be >= 0, got {self.margin_m}")
        if self.max_voxels < 1:
            raise ValueError(f"max_voxels must be >= 1, got {self.max_voxels}")
        if not 0 < self.robot_radius_m < self.band_min_m:
            raise ValueError(f"robot_radius_m must be in (0, band_min_m={self.band_min_m}), got {self.robot_radius_m}")
        if not self.band_min_m < self.band_max_m:
            raise ValueError(f"band_min_m must be < band_max_m, got {self.band_min_m} >= {self.band_max_m}")
        if self.bounds_m is not None:
            b = np.asarray(self.bounds_m, float)
            if b.shape != (6,) or not (b[3:] > b[:3]).all():
                raise ValueError(f"bounds_m must be xmin,ymin,zmin,xmax,ymax,zmax with max > min, got {self.bounds_m}")


@dataclass
class SceneMaps:
    """What build_scene_maps computes for one scene (nothing written yet)."""

    scene_id: str
    esdf: object  # esdf.EsdfResult
    clearance_m: np.ndarray
    traversable: np.ndarray
    island: np.ndarray
    source: dict
    stats: dict = field(default_factory=dict)


def _grid_from_config(bounds_m: np.ndarray, cfg: MapsConfig):
    """Grid covering the bounds plus margin, with voxel centres on the world lattice
    (multiples of the voxel size): maps built from different sources of one scene (OBJ in
    metres, USD in centimetres) then share their grid exactly, not up to float rounding."""
    from sidp_data.esdf import VoxelGrid

    h = cfg.voxel_size_m
    if cfg.bounds_m is not None:
        b, margin = np.asarray(cfg.bounds_m, float).reshape(2, 3), 0.0
    else:
        b, margin = np.asarray(bounds_m, float), cfg.margin_m
    # Round to 1e-4 voxel first so float32 noise in the bounds (USD in cm) does not move a lattice point.
    lo = np.floor(np.round((b[0] - margin) / h, 4)) * h
    hi = np.ceil(np.round((b[1] + margin) / h, 4)) * h
    shape = tuple(int(v) for v in np.round((hi - lo) / h).astype(np.int64) + 1)
    return VoxelGrid(tuple(lo.tolist()), h, shape)


def check_budget(grid, cfg: MapsConfig, where) -> None:
    if grid.n_voxels > cfg.max_voxels:
        raise InputDataError(
            where,
            f"volume of {grid.shape[0]}x{grid.shape[1]}x{grid.shape[2]} = {grid.n_voxels:,} voxels at "
            f"{cfg.voxel_size_m} m exceeds --max-voxels {cfg.max_voxels:,}; use a coarser --voxel-size-m or --bounds",
        )


def start_seeds(store, scene_id: str) -> np.ndarray:
    """Free points known from the episodes: every start's camera centre, and its expert
    path lifted to the camera height (the robot drove there with the camera in free space)."""
    if not scene_id or store is None:
        return np.zeros((0, 3))
    starts = store.starts(scene_id)
    small = starts.small()
    T = small[layout.START_T_WORLD_CAMERA]
    cams = T[:, :3, 3]
    pose = small[layout.START_BASE_POSE]
    path = small[layout.START_EXPERT_PATH]
    valid = small[layout.START_EXPERT_VALID]
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    wx = pose[:, 0:1] + c * path[..., 0] - s * path[..., 1]
    wy = pose[:, 1:2] + s * path[..., 0] + c * path[..., 1]
    wz = np.broadcast_to(cams[:, 2:3], wx.shape)
    pts = np.stack([wx, wy, wz], -1)[valid]
    return np.concatenate([cams, pts])


def resolve_source(store, scene_id: str, mesh: Path | None, pointcloud: Path | None) -> dict:
    """The source to build from: the given file, else the scene's registered mesh, else its
    registered point cloud. Returns {kind, path}."""
    if mesh is not None and pointcloud is not None:
        raise ValueError("give --mesh or --pointcloud, not both")
    if mesh is not None:
        return {"kind": "mesh", "path": str(mesh)}
    if pointcloud is not None:
        return {"kind": "pointcloud", "path": str(pointcloud)}
    sources = store.sources(scene_id)
    # Prefer a mesh: the point cloud is a near-floor slice (FORMATS.md). Among meshes, USD
    # (the evaluation scenes' own format) first, then OBJ, then the rest.
    rank = {".usd": 0, ".usda": 0, ".usdc": 0, ".usdz": 0, ".obj": 1}
    meshes = sorted((s for s in sources if s["kind"] == "mesh"), key=lambda s: (rank.get(Path(s["path"]).suffix, 2), s["path"]))
    if meshes:
        return {"kind": "mesh", "path": meshes[0]["path"], "sha256": meshes[0]["sha256"]}
    pcs = [s for s in sources if s["kind"] == "pointcloud"]
    if pcs:
        return {"kind": "pointcloud", "path": pcs[0]["path"], "sha256": pcs[0]["sha256"]}
    raise StoreError(store.root, f"scene '{scene_id}' has no registered mesh or point cloud; give --mesh or --pointcloud")


def obstacle_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """InternData-N1 pointcloud.ply -> (obstacle points (N, 3), floor+path points (M, 3))."""
    from sidp_data import interndata as idn
    from sidp_data.meshio import read_colored_ply

    pts, cols = read_colored_ply(path)
    obstacle = (cols == np.array(idn.PC_OBSTACLE_RGB, np.uint8)).all(1)
    floor = (cols == np.array(idn.PC_FLOOR_RGB, np.uint8)).all(1) | (cols == np.array(idn.PC_PATH_RGB, np.uint8)).all(1)
    if not obstacle.any():
        raise InputDataError(
            path,
            f"no obstacle points (colour {idn.PC_OBSTACLE_RGB}) among {len(pts)} points: an ESDF from it would be "
            "empty (NavDP turned this into a constant reward); give a --mesh for this scene",
        )
    return pts[obstacle], pts[floor]


def nav_maps(esdf_m: np.ndarray, grid, cfg: MapsConfig, floor_points_m: np.ndarray | None = None):
    """ESDF -> (clearance_m (X, Y) float32, traversable (X, Y) bool, island (X, Y) int32)."""
    from scipy import ndimage

    z = grid.origin_m[2] + grid.voxel_size_m * np.arange(grid.shape[2])
    band = (z >= cfg.band_min_m) & (z <= cfg.band_max_m)
    if not band.any():
        raise InputDataError(None, f"the volume (z {z[0]:.2f}..{z[-1]:.2f} m) does not reach the height band "
                                   f"{cfg.band_min_m}-{cfg.band_max_m} m")
    clearance = esdf_m[:, :, band].min(axis=2).astype(np.float32)
    if floor_points_m is not None:
        # Point clouds: a cell is supported where floor or path points were recorded.
        ij = np.round((floor_points_m[:, :2] - np.asarray(grid.origin_m[:2])) / grid.voxel_size_m).astype(int)
        ok = (ij >= 0).all(1) & (ij[:, 0] < grid.shape[0]) & (ij[:, 1] < grid.shape[1])
        supported = np.zeros(grid.shape[:2], bool)
        supported[ij[ok, 0], ij[ok, 1]] = True
        supported = ndimage.binary_closing(supported, np.ones((5, 5)), iterations=1) | supported
    else:
        near = np.abs(z - cfg.floor_z_m) <= cfg.floor_search_m
        if not near.any():
            raise InputDataError(None, f"the volume does not reach the floor height {cfg.floor_z_m} m")
        # A surface (or solid) within floor_search_m of the floor height under the cell.
        supported = esdf_m[:, :, near].min(axis=2) <= grid.voxel_size_m
    traversable = (clearance >= cfg.robot_radius_m) & supported
    island, _ = ndimage.label(traversable, structure=np.ones((3, 3), bool))
    return clearance, traversable, island.astype(np.int32)


def build_scene_maps(store, scene_id: str, cfg: MapsConfig, *, mesh: Path | None = None, pointcloud: Path | None = None) -> SceneMaps:
    """Compute (not write) the ESDF and navigation maps of one scene."""
    from sidp_data import esdf as E
    from sidp_data.meshio import load_mesh
    from sidp_data.store import file_sha256

    t0 = time.perf_counter()
    src = resolve_source(store, scene_id, mesh, pointcloud)
    path = Path(src["path"])
    if not path.is_file():
        raise InputDataError(path, "source file is missing")
    src["sha256"] = file_sha256(path)
    seeds = [np.asarray(cfg.seed_points_m, float).reshape(-1, 3)]
    if cfg.use_start_seeds and store is not None:
        seeds.append(start_seeds(store, scene_id))
    seeds_m = np.concatenate(seeds)
    ecfg = E.EsdfConfig(voxel_size_m=cfg.voxel_size_m, margin_m=cfg.margin_m, max_voxels=cfg.max_voxels)
    floor_pts = None
    if src["kind"] == "mesh":
        m = load_mesh(path)
        grid = _grid_from_config(m.bounds_m(), cfg)
        check_budget(grid, cfg, path)
        res = E.esdf_from_mesh(m.vertices_m, m.faces, ecfg, seeds_m=seeds_m if len(seeds_m) else None, grid=grid, source=str(path))
        src["n_faces"] = int(len(m.faces))
    else:
        obst, floor_pts = obstacle_points(path)
        allpts = np.concatenate([obst, floor_pts])
        grid = _grid_from_config(np.stack([allpts.min(0), allpts.max(0)]), cfg)
        check_budget(grid, cfg, path)
        res = E.esdf_from_points(obst, ecfg, seeds_m=seeds_m if len(seeds_m) else None, grid=grid, source=str(path))
        src["n_obstacle_points"] = int(len(obst))
    try:
        clearance, trav, island = nav_maps(res.esdf_m, res.grid, cfg, floor_pts)
    except InputDataError as err:
        raise InputDataError(path, err.problem) from None
    stats = {**res.stats, "seconds": time.perf_counter() - t0, "n_seeds": int(len(seeds_m)),
             "seed_source": res.seed_source, "traversable_cells": int(trav.sum()), "islands": int(island.max())}
    if not trav.any():
        if res.seed_source == "boundary":
            raise InputDataError(path, f"no traversable cell in scene '{scene_id}': with no seed, free space is what the "
                                       "volume's outer boundary reaches, and this mesh looks closed (a building with a roof); "
                                       "give a free point inside with --seed-point x,y,z")
        raise InputDataError(path, f"no traversable cell for robot radius {cfg.robot_radius_m} m in scene '{scene_id}'")
    return SceneMaps(scene_id, res, clearance, trav, island, src, stats)


def write_scene_maps(store_root: Path, maps: SceneMaps, cfg: MapsConfig) -> None:
    """Write one scene's maps into its group: arrays go to a staging folder inside the
    group, then replace ``esdf`` and ``nav`` by rename, so a killed build leaves the old
    maps (or none) readable, never a half-written array."""
    import zarr

    from sidp_data.store import zarr_codecs

    scene_dir = Path(store_root) / layout.SCENES_DIR / maps.scene_id
    staging = scene_dir / f".staging-{uuid.uuid4().hex[:8]}"
    g = zarr.open_group(str(staging), mode="w", zarr_format=3)
    grid = maps.esdf.grid
    X, Y, Z = grid.shape
    attrs = {
        "voxel_size_m": float(grid.voxel_size_m),
        "origin_m": [float(v) for v in grid.origin_m],
        "origin_is": "centre of voxel (0, 0, 0)",
        "shape": [int(X), int(Y), int(Z)],
        "frame": "world, z-up, metres",
        "sign": "positive in free space, negative inside obstacles",
        "outside_value_m": OUTSIDE_VALUE_M,
        "seed_source": maps.esdf.seed_source,
        "source": maps.source,
        "config": json.loads(json.dumps(asdict(cfg))),
    }
    # Chunks of 64^3 voxels: a few hundred kB each, so remote reads of a region stay small.
    g.create_array(ESDF, data=maps.esdf.esdf_m.astype(np.float16), chunks=(min(X, 64), min(Y, 64), min(Z, 64)),
                   compressors=zarr_codecs("field"), attributes=attrs)
    nav_attrs = {"voxel_size_m": attrs["voxel_size_m"], "origin_xy_m": attrs["origin_m"][:2],
                 "robot_radius_m": cfg.robot_radius_m, "band_m": [cfg.band_min_m, cfg.band_max_m]}
    ch = (min(X, 256), min(Y, 256))
    g.create_array(NAV_CLEARANCE, data=maps.clearance_m.astype(np.float16), chunks=ch, compressors=zarr_codecs("field"),
                   attributes=nav_attrs)
    g.create_array(NAV_TRAVERSABLE, data=maps.traversable, chunks=ch, compressors=zarr_codecs("field"), attributes=nav_attrs)
    g.create_array(NAV_ISLAND, data=maps.island, chunks=ch, compressors=zarr_codecs("field"), attributes=nav_attrs)
    trash = []
    for name in (ESDF, NAV):
        dst = scene_dir / name
        if dst.exists():
            old = scene_dir / f".old-{name}-{uuid.uuid4().hex[:8]}"
            os.replace(dst, old)
            trash.append(old)
        os.replace(staging / name, dst)
    shutil.rmtree(staging, ignore_errors=True)
    for t in trash:
        shutil.rmtree(t, ignore_errors=True)
    zarr.consolidate_metadata(str(scene_dir))


class EsdfVolume:
    """Read access to a scene's ESDF: trilinear signed distance at world points."""

    def __init__(self, array, attrs: dict):
        from sidp_data.esdf import VoxelGrid

        self._array = array
        self.attrs = attrs
        self.grid = VoxelGrid(tuple(attrs["origin_m"]), float(attrs["voxel_size_m"]), tuple(attrs["shape"]))
        self._data = None
        self._torch = {}

    @property
    def esdf_m(self) -> np.ndarray:
        """(X, Y, Z) float32 metres (read on first use)."""
        if self._data is None:
            self._data = np.asarray(self._array[...], dtype=np.float32)
        return self._data

    def signed_distance(self, points_world_m, outside_value_m: float = OUTSIDE_VALUE_M) -> np.ndarray:
        """(N, 3) world points (metres) -> (N,) float32 signed distance, trilinear between
        voxel centres; points outside the volume get ``outside_value_m``."""
        from sidp_data.esdf import sample_trilinear

        pts = np.asarray(points_world_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_world_m must be (N, 3), got {pts.shape}")
        return sample_trilinear(self.esdf_m, self.grid, pts, outside_value_m)

    def signed_distance_torch(self, points_world_m, outside_value_m: float = OUTSIDE_VALUE_M):
        """(..., 3) torch tensor (any device) -> (...) signed distance, trilinear, differentiable
        in the points; outside the volume ``outside_value_m``."""
        import torch

        dev = points_world_m.device
        if dev not in self._torch:
            self._torch[dev] = torch.from_numpy(self.esdf_m).to(dev)[None, None]  # (1, 1, X, Y, Z)
        vol = self._torch[dev]
        shape = points_world_m.shape[:-1]
        p = points_world_m.reshape(-1, 3).to(vol.dtype)
        origin = torch.tensor(self.grid.origin_m, dtype=vol.dtype, device=dev)
        size = torch.tensor(self.grid.shape, dtype=vol.dtype, device=dev)
        idx = (p - origin) / self.grid.voxel_size_m  # continuous voxel index
        # grid_sample's last coordinate indexes the first spatial axis of the volume after
        # batch/channel: for a (X, Y, Z) volume the order is (z, y, x); align_corners=True
        # puts -1 and 1 on the centres of the first and last voxels.
        norm = 2.0 * idx / (size - 1).clamp(min=1) - 1.0
        g = norm.flip(-1).reshape(1, -1, 1, 1, 3)
        val = torch.nn.functional.grid_sample(vol, g, mode="bilinear", padding_mode="border", align_corners=True)
        val = val.reshape(-1)
        inside = ((idx >= 0) & (idx <= size - 1)).all(-1)
        return torch.where(inside, val, torch.full_like(val, outside_value_m)).reshape(shape)


class NavMaps:
    """A scene's navigation maps (numpy, read at once: a few MB)."""

    def __init__(self, group):
        self.clearance_m = np.asarray(group[NAV_CLEARANCE][...], np.float32)
        self.traversable = np.asarray(group[NAV_TRAVERSABLE][...], bool)
        self.island = np.asarray(group[NAV_ISLAND][...], np.int32)
        a = dict(group[NAV_CLEARANCE].attrs)
        self.voxel_size_m = float(a["voxel_size_m"])
        self.origin_xy_m = np.asarray(a["origin_xy_m"], float)
        self.robot_radius_m = float(a["robot_radius_m"])

    def to_cell(self, xy_m) -> np.ndarray:
        """(N, 2) world x, y -> (N, 2) int cell indices (nearest cell centre)."""
        return np.round((np.asarray(xy_m, float) - self.origin_xy_m) / self.voxel_size_m).astype(int)

    def cell_centres(self, ij) -> np.ndarray:
        return self.origin_xy_m + np.asarray(ij, float) * self.voxel_size_m


@dataclass
class BuildReport:
    scenes: list[str]
    stats: dict[str, dict]
    previews: list[Path]


def build_esdf(store_path, cfg: MapsConfig, *, scenes: list[str] | None = None, mesh: Path | None = None,
               pointcloud: Path | None = None, preview: Path | None = None) -> BuildReport:
    """Build ESDF and navigation maps for the chosen scenes (default all) of a store.

    Every scene is computed before anything is written, so bad input in any scene
    leaves the store unchanged; each scene's arrays are then replaced by rename, and
    ``store.json`` records the stage's config last.
    """
    from sidp_data.store import Store, store_lock, update_header_stage

    store = Store.open(store_path)
    with store_lock(store.root, stage="build-esdf"):
        ids = list(scenes) if scenes else store.scenes
        for sid in ids:
            store._check_scene(sid)
        if (mesh is not None or pointcloud is not None) and len(ids) != 1:
            raise ValueError("--mesh/--pointcloud apply to one scene: give exactly one --scene")
        built = [build_scene_maps(store, sid, cfg, mesh=mesh, pointcloud=pointcloud) for sid in ids]
        previews = []
        for m in built:
            write_scene_maps(store.root, m, cfg)
            if preview is not None:
                from sidp_data.preview import write_esdf_preview

                p = Path(preview) if len(built) == 1 else Path(preview).with_name(f"{Path(preview).stem}_{m.scene_id}.png")
                write_esdf_preview(Store.open(store.root), m.scene_id, p)
                previews.append(p)
        update_header_stage(store.root, "build-esdf", {**json.loads(json.dumps(asdict(cfg))), "scenes": ids,
                                                       "sources": {m.scene_id: m.source for m in built}})
        return BuildReport(ids, {m.scene_id: m.stats for m in built}, previews)
