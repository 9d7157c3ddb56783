"""Stage ``import-episodes``: InternData-N1 episodes -> reusable start observations in a store."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sidp_data import interndata as idn
from sidp_data import layout
from sidp_data.errors import InputDataError
from sidp_data.frames import base_pose_from_camera, to_base_frame
from sidp_data.images import letterbox, letterbox_K
from sidp_data.store import StoreBuilder, file_sha256, zarr_codecs

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz")


@dataclass(frozen=True)
class ImportConfig:
    """Options of ``sidp-data import-episodes``."""

    start_every: int = 0  # 0: the first frame of each episode is its start; k > 0: every k-th frame
    depth_scale_per_m: float = idn.DEPTH_SCALE_PER_M  # raw depth units per metre (InternData-N1: 10000)
    check_depth_scale: bool = True  # refuse depth whose median says the scale is wrong
    extrinsic_axes: str = "opengl"  # camera axes of observation.camera_extrinsic (inferred: as action)
    mesh_root: str | None = None  # folder with <scene>/<mesh files> or <scene>.<ext>
    min_future_waypoints: int = 1  # skip starts with fewer valid expert waypoints
    image_side_px: int = layout.IMAGE_SIDE  # letterbox images to this square (NavDP: 224); 0 keeps native size

    def __post_init__(self):
        if self.start_every < 0:
            raise ValueError(f"start_every must be >= 0, got {self.start_every}")
        if not self.depth_scale_per_m > 0:
            raise ValueError(f"depth_scale_per_m must be > 0, got {self.depth_scale_per_m}")
        if self.extrinsic_axes not in ("opengl", "opencv"):
            raise ValueError(f"extrinsic_axes must be 'opengl' or 'opencv', got {self.extrinsic_axes!r}")
        if self.image_side_px < 0 or 0 < self.image_side_px < 32:
            raise ValueError(f"image_side_px must be 0 (native) or >= 32, got {self.image_side_px}")
        if not 0 <= self.min_future_waypoints <= layout.FUTURE_WAYPOINTS:
            raise ValueError(f"min_future_waypoints must be in [0, {layout.FUTURE_WAYPOINTS}], got {self.min_future_waypoints}")


@dataclass
class ImportReport:
    scenes: int
    episodes: int
    frames: int
    starts: int
    seconds: float
    warnings: list[str]

    @property
    def frames_per_s(self) -> float:
        return self.frames / max(self.seconds, 1e-9)


def start_frames(n_frames: int, every: int) -> np.ndarray:
    return np.array([0]) if every == 0 else np.arange(0, n_frames, every)


def memory_indices(t: np.ndarray) -> np.ndarray:
    """(S,) current frames -> (S, 8) memory frames every 4 steps, oldest first; before
    the episode's start the earliest frame (0) is repeated."""
    offs = layout.MEMORY_STRIDE * np.arange(-(layout.MEMORY_FRAMES - 1), 1)
    return np.maximum(t[:, None] + offs[None, :], 0)


def expert_future(base_pose: np.ndarray, t: np.ndarray):
    """(F, 3) world base poses, (S,) start frames -> (S, 24, 3) waypoints in each start's
    base frame at frames t+4 .. t+96, and (S, 24) validity (False past the end, where
    the last pose is repeated)."""
    n = len(base_pose)
    fut = t[:, None] + layout.FUTURE_STRIDE * np.arange(1, layout.FUTURE_WAYPOINTS + 1)[None, :]
    valid = fut < n
    pts = base_pose[np.minimum(fut, n - 1)]
    return to_base_frame(pts, base_pose[t]).astype(np.float32), valid


def _check_frame_headers(files: list[Path], magic: bytes, what: str) -> None:
    for f in files:
        try:
            with open(f, "rb") as fh:
                head = fh.read(len(magic))
        except FileNotFoundError:
            raise InputDataError(f, f"missing {what} frame") from None
        if head != magic:
            raise InputDataError(f, f"corrupted {what} frame (not a {what.upper()} file)")


def find_meshes(mesh_root: Path | None, scene: str) -> list[Path]:
    if mesh_root is None or not mesh_root.is_dir():
        return []
    found = []
    d = mesh_root / scene
    if d.is_dir():
        found += sorted(p for p in d.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    found += sorted(p for p in mesh_root.glob(f"{scene}.*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    return found


def _source(kind: str, path: Path) -> dict:
    path = path.resolve()
    return {"kind": kind, "path": str(path), "size_bytes": path.stat().st_size, "sha256": file_sha256(path)}


def import_episodes(source_dir, store_dir, cfg: ImportConfig, *, overwrite: bool = False, progress=None,
                    scenes: list[str] | None = None) -> ImportReport:
    """Read every scene under ``source_dir`` (or only the scene ids in ``scenes``) and write a
    new store at ``store_dir``.

    All inputs are discovered and their tables validated before the first pixel is
    decoded; the store appears only when everything is written (StoreBuilder).
    """
    t0 = time.perf_counter()
    source = Path(source_dir)
    found = idn.discover(source)
    if scenes:
        missing = sorted(set(scenes) - {sc.scene_id for sc in found})
        if missing:
            raise InputDataError(source, f"no scene {', '.join(missing)} here (found: {', '.join(sc.scene_id for sc in found)})")
    scenes = [sc for sc in found if not scenes or sc.scene_id in scenes]
    mesh_root = Path(cfg.mesh_root) if cfg.mesh_root else None
    if mesh_root is None and (source / "meshes").is_dir():
        mesh_root = source / "meshes"  # the layout `sidp-data synth` writes
    if mesh_root is not None and not mesh_root.is_dir():
        raise InputDataError(mesh_root, "mesh root is not a folder")
    warnings: list[str] = []

    # Validate all tables first: a bad parquet fails the run before any work.
    tables = {}
    for sc in scenes:
        for ep in sc.episodes:
            tables[ep.parquet] = idn.read_episode_table(ep, extrinsic_axes=cfg.extrinsic_axes)
            _check_frame_headers(ep.rgb_files, b"\xff\xd8\xff", "jpeg")
            _check_frame_headers(ep.depth_files, b"\x89PNG", "png")
        if any(ep.unpadded_names for ep in sc.episodes):
            warnings.append(f"{sc.scene_dir}: unpadded frame names, ordered by natural sort (2 before 10)")

    n_frames = n_starts = n_eps = 0
    scene_rows, start_rows = [], []
    with StoreBuilder(store_dir, overwrite=overwrite) as builder:
        for sc in scenes:
            per_ep = []
            for ep in sc.episodes:
                data = tables[ep.parquet]
                n = len(data.index)
                t = start_frames(n, cfg.start_every)
                base_pose = base_pose_from_camera(data.T_world_camera)
                fut, valid = expert_future(base_pose, t)
                keep = valid.sum(1) >= cfg.min_future_waypoints
                if not keep.any():
                    warnings.append(f"{ep.parquet}: no start with {cfg.min_future_waypoints}+ future waypoints; skipped")
                    continue
                per_ep.append((ep, data, t[keep], base_pose, fut[keep], valid[keep]))
            if not per_ep:
                warnings.append(f"{sc.scene_dir}: no usable episode; scene skipped")
                continue
            S = sum(len(p[2]) for p in per_ep)
            first = idn.read_rgb(per_ep[0][0].rgb_files[0])
            H, W = first.shape[:2]
            Ho, Wo = (cfg.image_side_px, cfg.image_side_px) if cfg.image_side_px else (H, W)
            g = builder.scene_group(sc.scene_id)
            # One chunk per start: a training sample is one read (measured ~10x faster than
            # 8 one-frame chunks); overlapping memories cost disk, reported by the benchmark.
            a_rgb = g.create_array(layout.START_RGB_MEMORY, shape=(S, layout.MEMORY_FRAMES, Ho, Wo, 3), dtype="uint8",
                                   chunks=(1, layout.MEMORY_FRAMES, Ho, Wo, 3), compressors=zarr_codecs("image"), fill_value=0)
            a_depth = g.create_array(layout.START_DEPTH_M, shape=(S, Ho, Wo), dtype="float32", chunks=(1, Ho, Wo),
                                     compressors=zarr_codecs("field"), fill_value=0)
            small = {
                layout.START_MEMORY_FRAME: np.zeros((S, layout.MEMORY_FRAMES), np.int32),
                layout.START_K: np.zeros((S, 3, 3), np.float32),
                layout.START_T_WORLD_CAMERA: np.zeros((S, 4, 4), np.float64),
                layout.START_T_BASE_CAMERA: np.zeros((S, 4, 4), np.float64),
                layout.START_BASE_POSE: np.zeros((S, 3), np.float64),
                layout.START_EXPERT_PATH: np.zeros((S, layout.FUTURE_WAYPOINTS, 3), np.float32),
                layout.START_EXPERT_VALID: np.zeros((S, layout.FUTURE_WAYPOINTS), bool),
            }

            def fit(img, nearest=False):
                return letterbox(img, cfg.image_side_px, nearest=nearest) if cfg.image_side_px else img

            s0 = 0
            medians = []
            for ep, data, t, base_pose, fut, valid in per_ep:
                k = len(t)
                mem = memory_indices(t)
                cache: dict[int, np.ndarray] = {}
                for fi in np.unique(mem):
                    img = idn.read_rgb(ep.rgb_files[fi])
                    if img.shape != (H, W, 3):
                        raise InputDataError(ep.rgb_files[fi], f"image is {img.shape[1]}x{img.shape[0]}, the scene's first frame is {W}x{H}")
                    cache[int(fi)] = fit(img)
                depths = []
                for j, fi in enumerate(t):
                    d = idn.read_depth_m(ep.depth_files[fi], cfg.depth_scale_per_m)
                    if d.shape != (H, W):
                        raise InputDataError(ep.depth_files[fi], f"depth is {d.shape[1]}x{d.shape[0]}, rgb is {W}x{H}")
                    depths.append(d)
                    a_rgb[s0 + j] = np.stack([cache[int(f)] for f in mem[j]])
                    a_depth[s0 + j] = fit(d, nearest=True)
                if cfg.check_depth_scale:
                    extra = np.unique(np.linspace(0, len(ep.depth_files) - 1, 3).astype(int))
                    checked = depths[:8] + [idn.read_depth_m(ep.depth_files[i], cfg.depth_scale_per_m) for i in extra]
                    medians.append(idn.check_depth_scale(checked, ep.depth_files[int(t[0])], cfg.depth_scale_per_m))
                sl = slice(s0, s0 + k)
                small[layout.START_MEMORY_FRAME][sl] = mem
                small[layout.START_K][sl] = letterbox_K(data.K, H, W, cfg.image_side_px) if cfg.image_side_px else data.K
                small[layout.START_T_WORLD_CAMERA][sl] = data.T_world_camera[t]
                small[layout.START_T_BASE_CAMERA][sl] = data.T_base_camera[t]
                small[layout.START_BASE_POSE][sl] = base_pose[t]
                small[layout.START_EXPERT_PATH][sl] = fut
                small[layout.START_EXPERT_VALID][sl] = valid
                cam_h = data.T_world_camera[t, 2, 3]
                fwd_z = data.T_world_camera[t, 2, 2]
                for j in range(k):
                    start_rows.append({
                        "scene_id": sc.scene_id, "start_id": s0 + j, "episode_index": ep.episode_index,
                        "frame_index": int(t[j]), "base_x_m": float(base_pose[t[j], 0]),
                        "base_y_m": float(base_pose[t[j], 1]), "base_yaw_rad": float(base_pose[t[j], 2]),
                        "camera_height_m": float(cam_h[j]),
                        "camera_pitch_down_rad": float(-np.arcsin(np.clip(fwd_z[j], -1, 1))),
                        "n_future_valid": int(valid[j].sum()),
                        "source_parquet": str(ep.parquet.relative_to(sc.scene_dir)),
                    })
                s0 += k
                n_frames += len(data.index)
                n_eps += 1
                if progress:
                    progress(sc.scene_id, ep.episode_index, len(data.index))
            for name, value in small.items():
                g.create_array(name, data=value, chunks=value.shape, compressors=zarr_codecs("field"))
            g.attrs.update({"scene_id": sc.scene_id, "image_wh_px": [Wo, Ho], "native_image_wh_px": [W, H]})
            sources = []
            if sc.pointcloud is not None:
                sources.append(_source("pointcloud", sc.pointcloud))
            sources += [_source("path", p) for p in sc.path_plys]
            sources += [_source("mesh", p) for p in find_meshes(mesh_root, sc.scene)]
            scene_rows.append({
                "scene_id": sc.scene_id, "group": sc.group, "scene": sc.scene, "layout": sc.layout,
                "source_dir": str(sc.scene_dir.resolve()), "n_episodes": len(per_ep),
                "n_frames": int(sum(len(p[1].index) for p in per_ep)), "n_starts": S,
                "image_width_px": Wo, "image_height_px": Ho, "native_width_px": W, "native_height_px": H, "depth_scale_per_m": cfg.depth_scale_per_m,
                "depth_median_m": float(np.median(medians)) if medians else float("nan"),
                "unpadded_frame_names": any(ep.unpadded_names for ep in sc.episodes), "sources": sources,
            })
            n_starts += S
        if not scene_rows:
            raise InputDataError(source, "no usable episode in any scene")
        builder.write_table(layout.SCENES_TABLE, scene_rows)
        builder.write_table(layout.STARTS_TABLE, start_rows)
        builder.add_stage("import-episodes", {**asdict(cfg), "source_dir": str(source.resolve())})
        builder.publish()
    return ImportReport(len(scene_rows), n_eps, n_frames, n_starts, time.perf_counter() - t0, warnings)
