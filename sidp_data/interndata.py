"""InternData-N1 layout: names, units and the readers for its two layouts.

Everything known of the layout is in ``../shared/docs/FORMATS.md``; what this module
relies on is repeated in data/README.md. Raw units are converted here, once:
depth ``uint16 / depth_scale -> depth_m``, poses OpenGL -> OpenCV camera axes.

v0.5 (current)::

    <root>/<group>/<scene>/
        data/chunk-000/episode_000000.parquet
        meta/info.json, meta/episodes_stats.jsonl, meta/pointcloud.ply
        videos/chunk-000/observation.images.rgb/episode_000000_000.jpg
        videos/chunk-000/observation.images.depth/episode_000000_000.png

v0.1 (legacy): one folder per trajectory, ``<scene>/<traj>/data/chunk-000/episode_000000.parquet``,
``data/chunk-000/path.ply`` and ``videos/chunk-000/observation.images.{rgb,depth}/%d.{jpg,png}``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sidp_data.errors import InputDataError

# -- names -----------------------------------------------------------------------------
COL_INTRINSIC = "observation.camera_intrinsic"  # 9 floats, row-major (3, 3)
COL_EXTRINSIC = "observation.camera_extrinsic"  # 16 floats, (4, 4) T_base_camera (inferred meaning)
COL_ACTION = "action"  # 16 floats, (4, 4) T_world_camera, OpenGL camera axes
COL_INDEX = "index"  # global frame index within the scene folder
REQUIRED_COLUMNS = (COL_INTRINSIC, COL_EXTRINSIC, COL_ACTION, COL_INDEX)

DATA_DIR = "data/chunk-000"
RGB_DIR = "videos/chunk-000/observation.images.rgb"
DEPTH_DIR = "videos/chunk-000/observation.images.depth"
INFO_JSON = "meta/info.json"
EPISODES_STATS = "meta/episodes_stats.jsonl"
POINTCLOUD_PLY = "meta/pointcloud.ply"
LEGACY_PATH_PLY = "data/chunk-000/path.ply"


def episode_parquet_name(episode_index: int) -> str:
    return f"episode_{episode_index:06d}.parquet"


def frame_file_name(episode_index: int, frame: int, suffix: str) -> str:
    return f"episode_{episode_index:06d}_{frame:03d}{suffix}"


# -- units -----------------------------------------------------------------------------
DEPTH_SCALE_PER_M = 10000.0  # uint16 value per metre (reported; the /1000 loader is a x10 trap)
DEPTH_NO_HIT = 65535
# A robot indoors sees a median depth of a few metres. A median of valid depth outside
# this window means the scale is wrong (x10 either way), not an odd scene.
DEPTH_MEDIAN_WINDOW_M = (0.35, 12.0)

# Colour codes of meta/pointcloud.ply (uint8 RGB).
PC_OBSTACLE_RGB = (0, 0, 128)  # verified
PC_FLOOR_RGB = (102, 102, 102)  # reported
PC_PATH_RGB = (125, 255, 122)  # reported

# d435i defaults (reported), used by the synthetic generator.
D435I_WIDTH, D435I_HEIGHT = 480, 270
D435I_K = np.array([[355.8, 0.0, 240.0], [0.0, 351.7, 135.0], [0.0, 0.0, 1.0]])


_NUM_RE = re.compile(r"(\d+)")


def natural_key(name: str):
    """Sort key that orders ``2.jpg`` before ``10.jpg``."""
    return [int(tok) if tok.isdigit() else tok for tok in _NUM_RE.split(name)]


@dataclass
class EpisodeSource:
    """One episode found on disk, not yet read.

    ``rgb_files``/``depth_files`` are the episode's frames in order; ``unpadded_names``
    says whether the names needed a natural sort (a lexicographic sort would scramble them).
    """

    layout: str  # "v0.5" or "v0.1"
    scene_dir: Path
    group: str
    scene: str
    episode_index: int
    parquet: Path
    rgb_files: list[Path]
    depth_files: list[Path]
    unpadded_names: bool = False
    frame_offset: int = 0  # first value of the index column (v0.5: global within scene)


@dataclass
class SceneSource:
    layout: str
    scene_dir: Path
    group: str
    scene: str
    episodes: list[EpisodeSource] = field(default_factory=list)
    pointcloud: Path | None = None
    path_plys: list[Path] = field(default_factory=list)

    @property
    def scene_id(self) -> str:
        return scene_id_for(self.group, self.scene)


def scene_id_for(group: str, scene: str) -> str:
    """Scene ids join group and scene with ``__`` so the same scene name under two
    camera groups (d435i, zed) stays two entries, and ids are safe folder names."""
    sid = f"{group}__{scene}" if group else scene
    return re.sub(r"[^A-Za-z0-9_.-]", "_", sid)


# -- discovery -------------------------------------------------------------------------
def _list_frames(folder: Path, suffix: str) -> tuple[list[Path], bool]:
    if not folder.is_dir():
        raise InputDataError(folder, "missing frame folder")
    files = [p for p in folder.iterdir() if p.suffix.lower() == suffix and p.is_file()]
    lexi = sorted(files, key=lambda p: p.name)
    nat = sorted(files, key=lambda p: natural_key(p.name))
    return nat, lexi != nat


def discover(source_dir: str | Path) -> list[SceneSource]:
    """Find every scene (v0.5) or trajectory folder (v0.1) under ``source_dir``.

    A folder with ``meta/info.json`` and ``data/chunk-000/*.parquet`` is a v0.5 scene;
    a folder with ``data/chunk-000/*.parquet`` and no ``meta/`` is a v0.1 trajectory,
    whose scene is its parent folder. Groups are the folder above the scene.
    """
    root = Path(source_dir)
    if not root.exists():
        raise InputDataError(root, "source folder does not exist")
    if not root.is_dir():
        raise InputDataError(root, "source is not a folder")
    scenes: dict[Path, SceneSource] = {}
    for data_dir in sorted(root.rglob("chunk-000")):
        if data_dir.parent.name != "data" or not data_dir.is_dir():
            continue
        folder = data_dir.parent.parent
        parquets = sorted(data_dir.glob("episode_*.parquet"), key=lambda p: natural_key(p.name))
        if not parquets:
            continue
        if (folder / "meta").is_dir():
            scene_dir, layout = folder, "v0.5"
        else:
            scene_dir, layout = folder.parent, "v0.1"
        # The group (e.g. hm3d_d435i) is the folder above the scene, wherever the user points.
        group = scene_dir.parent.name
        sc = scenes.setdefault(
            scene_dir, SceneSource(layout=layout, scene_dir=scene_dir, group=group, scene=scene_dir.name)
        )
        if sc.layout != layout:
            raise InputDataError(scene_dir, "mixes v0.5 episodes and v0.1 trajectory folders")
        if layout == "v0.5":
            sc.episodes.extend(_v05_episodes(folder, parquets, sc))
            pc = folder / POINTCLOUD_PLY
            sc.pointcloud = pc if pc.is_file() else None
        else:
            sc.episodes.extend(_v01_episodes(folder, parquets, sc))
            pp = folder / LEGACY_PATH_PLY
            if pp.is_file():
                sc.path_plys.append(pp)
    if not scenes:
        raise InputDataError(root, "no InternData-N1 episodes found (expected <group>/<scene>/data/chunk-000/episode_*.parquet)")
    out = sorted(scenes.values(), key=lambda s: s.scene_id)
    for sc in out:
        for i, ep in enumerate(sc.episodes):
            ep.episode_index = i if sc.layout == "v0.1" else ep.episode_index
    return out


def _read_index_column(parquet: Path) -> np.ndarray:
    import pyarrow.parquet as pq

    try:
        tab = pq.read_table(parquet, columns=[COL_INDEX])
    except Exception as exc:  # pyarrow raises several types for a bad file
        raise InputDataError(parquet, f"unreadable parquet ({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    return np.asarray(tab.column(COL_INDEX).to_numpy(zero_copy_only=False), dtype=np.int64)


def _v05_episodes(scene_dir: Path, parquets: list[Path], sc: SceneSource) -> list[EpisodeSource]:
    info = scene_dir / INFO_JSON
    if not info.is_file():
        raise InputDataError(info, "missing (every v0.5 scene has meta/info.json)")
    stats = scene_dir / EPISODES_STATS
    if stats.is_file():
        n_stats = sum(1 for line in stats.read_text().splitlines() if line.strip())
        if n_stats != len(parquets):
            raise InputDataError(stats, f"lists {n_stats} episodes but data/chunk-000 holds {len(parquets)} parquet files")
    rgb, rgb_unpadded = _list_frames(scene_dir / RGB_DIR, ".jpg")
    depth, depth_unpadded = _list_frames(scene_dir / DEPTH_DIR, ".png")
    if len(rgb) != len(depth):
        raise InputDataError(scene_dir / DEPTH_DIR, f"{len(depth)} depth frames but {len(rgb)} rgb frames")
    # Frames of an episode are the sorted file list sliced by its index range (as the
    # InternNav loader does); index is global within the scene folder.
    indices = [_read_index_column(p) for p in parquets]
    per_episode: dict[int, int] = {}
    for f in rgb:
        fm = re.match(r"episode_(\d+)_", f.name)
        if fm:
            per_episode[int(fm.group(1))] = per_episode.get(int(fm.group(1)), 0) + 1
    base = min((int(ix.min()) for ix in indices if ix.size), default=0)
    eps = []
    for k, (pq_path, ix) in enumerate(zip(parquets, indices)):
        if ix.size == 0:
            raise InputDataError(pq_path, "episode has no rows")
        lo, hi = int(ix.min()) - base, int(ix.max()) - base + 1
        if hi - lo != ix.size:
            raise InputDataError(pq_path, f"index column is not a contiguous range ({ix.size} rows span {hi - lo} frames)")
        m = re.match(r"episode_(\d+)", pq_path.stem)
        ep_idx = int(m.group(1)) if m else k
        named = per_episode.get(ep_idx)
        if named is not None and named != ix.size:
            raise InputDataError(
                pq_path, f"frame count does not match: {ix.size} rows but {named} rgb frames named episode_{ep_idx:06d}_*"
            )
        if hi > len(rgb):
            raise InputDataError(
                scene_dir / RGB_DIR,
                f"{pq_path.name} needs frames {lo}..{hi - 1} but only {len(rgb)} rgb frames exist",
            )
        ep_rgb, ep_depth = rgb[lo:hi], depth[lo:hi]
        for f in (ep_rgb[0], ep_rgb[-1], ep_depth[0], ep_depth[-1]):
            fm = re.match(r"episode_(\d+)_", f.name)
            if fm and int(fm.group(1)) != ep_idx:
                raise InputDataError(
                    f, f"frame belongs to episode {int(fm.group(1))}, but the index range of {pq_path.name} maps it to episode {ep_idx}: frame count does not match the parquet"
                )
        eps.append(
            EpisodeSource(
                layout="v0.5", scene_dir=scene_dir, group=sc.group, scene=sc.scene, episode_index=ep_idx,
                parquet=pq_path, rgb_files=ep_rgb, depth_files=ep_depth,
                unpadded_names=rgb_unpadded or depth_unpadded, frame_offset=lo,
            )
        )
    total = sum(ix.size for ix in indices)
    if total != len(rgb):
        raise InputDataError(scene_dir / RGB_DIR, f"frame count does not match: {len(rgb)} rgb frames but the episode parquets hold {total} rows")
    return eps


def _v01_episodes(traj_dir: Path, parquets: list[Path], sc: SceneSource) -> list[EpisodeSource]:
    if len(parquets) != 1:
        raise InputDataError(traj_dir / DATA_DIR, f"a v0.1 trajectory folder holds one parquet, found {len(parquets)}")
    rgb, rgb_unpadded = _list_frames(traj_dir / RGB_DIR, ".jpg")
    depth, depth_unpadded = _list_frames(traj_dir / DEPTH_DIR, ".png")
    return [
        EpisodeSource(
            layout="v0.1", scene_dir=sc.scene_dir, group=sc.group, scene=sc.scene, episode_index=-1,
            parquet=parquets[0], rgb_files=rgb, depth_files=depth,
            unpadded_names=rgb_unpadded or depth_unpadded,
        )
    ]


# -- reading ---------------------------------------------------------------------------
@dataclass
class EpisodeData:
    """One episode in internal units and frames.

    K: (3, 3) pixels. T_world_camera: (F, 4, 4) OpenCV axes. T_base_camera: (F, 4, 4)
    OpenCV axes. index: (F,) int64.
    """

    K: np.ndarray
    T_world_camera: np.ndarray
    T_base_camera: np.ndarray
    index: np.ndarray


def _matrix_column(tab, name: str, n: int, parquet: Path) -> np.ndarray:
    if name not in tab.column_names:
        raise InputDataError(parquet, f"missing column '{name}'")
    col = tab.column(name).combine_chunks()
    try:
        flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    except Exception:
        raise InputDataError(parquet, f"column '{name}' is not a list of numbers") from None
    if flat.size != n * len(tab):
        raise InputDataError(parquet, f"column '{name}' has {flat.size // max(len(tab), 1)} values per row, expected {n}")
    return flat.reshape(len(tab), n)


def read_episode_table(ep: EpisodeSource, *, extrinsic_axes: str = "opengl") -> EpisodeData:
    """Read and validate an episode's parquet: poses are rigid and finite, frame count matches."""
    import pyarrow.parquet as pq

    from sidp_data.frames import RIGID_TOLERANCE, opengl_to_opencv, rigid_errors

    try:
        tab = pq.read_table(ep.parquet)
    except Exception as exc:
        raise InputDataError(ep.parquet, f"unreadable parquet ({type(exc).__name__})") from None
    for name in REQUIRED_COLUMNS:
        if name not in tab.column_names:
            raise InputDataError(ep.parquet, f"missing column '{name}' (has: {', '.join(tab.column_names)})")
    n = len(tab)
    if n == 0:
        raise InputDataError(ep.parquet, "episode has no rows")
    if len(ep.rgb_files) != n or len(ep.depth_files) != n:
        raise InputDataError(
            ep.parquet, f"frame count does not match: {n} rows but {len(ep.rgb_files)} rgb and {len(ep.depth_files)} depth frames"
        )
    K = _matrix_column(tab, COL_INTRINSIC, 9, ep.parquet).reshape(n, 3, 3)[0]
    T_gl = _matrix_column(tab, COL_ACTION, 16, ep.parquet).reshape(n, 4, 4)
    T_ext = _matrix_column(tab, COL_EXTRINSIC, 16, ep.parquet).reshape(n, 4, 4)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputDataError(ep.parquet, f"invalid camera intrinsic {K.ravel().tolist()}")
    for name, T in ((COL_ACTION, T_gl), (COL_EXTRINSIC, T_ext)):
        err = rigid_errors(T)
        bad = np.flatnonzero(err > RIGID_TOLERANCE)
        if bad.size:
            what = "NaN/inf" if not np.isfinite(T[bad[0]]).all() else f"non-rigid (error {err[bad[0]]:.2g})"
            raise InputDataError(ep.parquet, f"'{name}' row {bad[0]} is {what} ({bad.size} bad rows)")
    T_world_camera = opengl_to_opencv(T_gl)
    if extrinsic_axes == "opengl":
        T_base_camera = opengl_to_opencv(T_ext)
    elif extrinsic_axes == "opencv":
        T_base_camera = T_ext
    else:
        raise ValueError(f"extrinsic_axes must be 'opengl' or 'opencv', got {extrinsic_axes!r}")
    index = np.asarray(tab.column(COL_INDEX).to_numpy(zero_copy_only=False), dtype=np.int64)
    return EpisodeData(K=K, T_world_camera=T_world_camera, T_base_camera=T_base_camera, index=index)


def read_rgb(path: Path) -> np.ndarray:
    """JPEG -> (H, W, 3) uint8 RGB."""
    import cv2

    if not path.is_file():
        raise InputDataError(path, "missing rgb frame")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputDataError(path, "corrupted or unreadable JPEG")
    return img[:, :, ::-1]


def read_depth_m(path: Path, depth_scale: float = DEPTH_SCALE_PER_M) -> np.ndarray:
    """uint16 PNG -> (H, W) float32 metres; no-hit (65535) and 0 -> 0.0 (invalid)."""
    import cv2

    if not path.is_file():
        raise InputDataError(path, "missing depth frame")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputDataError(path, "corrupted or unreadable PNG")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputDataError(path, f"depth must be single-channel uint16, got {raw.dtype} with shape {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    depth[(raw == DEPTH_NO_HIT) | (raw == 0)] = 0.0
    return depth


def check_depth_scale(depths_m: list[np.ndarray], path: Path, depth_scale: float) -> float:
    """Refuse depth whose median valid value says the scale is wrong; returns the median (m)."""
    vals = np.concatenate([d[d > 0].ravel() for d in depths_m]) if depths_m else np.zeros(0)
    if vals.size == 0:
        raise InputDataError(path, "no valid depth pixel in the checked frames")
    med = float(np.median(vals))
    lo, hi = DEPTH_MEDIAN_WINDOW_M
    if not lo <= med <= hi:
        # Indoor medians sit near 2.5 m; depth scales are powers of ten (1000: mm, 10000: InternData-N1).
        guess = 10.0 ** round(np.log10(depth_scale * med / 2.5))
        raise InputDataError(
            path,
            f"depth looks wrongly scaled: median valid depth {med:.3g} m after /{depth_scale:g} "
            f"(expected {lo}-{hi} m); is the scale {guess:.0f} per metre? set --depth-scale",
        )
    return med


def read_info(scene_dir: Path) -> dict:
    p = scene_dir / INFO_JSON
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        return {}
    except json.JSONDecodeError as exc:
        raise InputDataError(p, f"invalid JSON ({exc.msg} at line {exc.lineno})") from None
