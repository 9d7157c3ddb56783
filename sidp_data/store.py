"""The scene store: a folder of ``store.json``, Parquet tables and one Zarr v3 group per scene.

Writing is atomic at the level of a whole store: a builder writes into a sibling
``<store>.partial-<id>`` folder and renames it into place only when everything is
written, so a killed build never leaves something that opens as a store.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sidp_data import layout
from sidp_data.errors import StoreError


def config_sha256(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def file_sha256(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def _parse_version(v: str, where) -> tuple[int, int]:
    try:
        major, minor = (int(x) for x in str(v).split("."))
    except ValueError:
        raise StoreError(where, f"format_version {v!r} is not MAJOR.MINOR") from None
    return major, minor


def check_format_version(found: str, where) -> None:
    """Refuse a newer MAJOR; any MINOR of our MAJOR, older or newer, is read."""
    ours = _parse_version(layout.FORMAT_VERSION, where)
    theirs = _parse_version(found, where)
    if theirs[0] != ours[0]:
        newer = "newer" if theirs[0] > ours[0] else "older"
        raise StoreError(
            where,
            f"store format {found} is a {newer} major version than this sidp reads ({layout.FORMAT_VERSION}); "
            + ("upgrade sidp" if newer == "newer" else "rebuild the store"),
        )


@dataclass
class StartObservation:
    """One reusable start: what the policy sees and where the robot is.

    rgb_memory: (8, H, W, 3) uint8, oldest first, frames every 4 steps, the last is current;
    H = W = 224 letterboxed by default (see data/README.md), memory_frame_index: (8,) their episode frames.
    depth_m: (H, W) float32 metres, 0 = invalid. K: (3, 3) pixels of the stored image.
    T_world_camera, T_base_camera: (4, 4) OpenCV camera axes. base_pose_world: (3,) [x_m, y_m, yaw_rad].
    expert_path_base: (24, 3) [x_m, y_m, yaw_rad] in the start's base frame; expert_path_valid: (24,) bool.
    """

    scene_id: str
    start_id: int
    rgb_memory: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray
    T_base_camera: np.ndarray
    base_pose_world: np.ndarray
    expert_path_base: np.ndarray
    expert_path_valid: np.ndarray
    memory_frame_index: np.ndarray


class SceneStarts:
    """Random access to one scene's start observations (lazy: images are read per item)."""

    # Arrays of a few hundred bytes a start, read once per scene.
    _SMALL = (layout.START_MEMORY_FRAME, layout.START_K, layout.START_T_WORLD_CAMERA, layout.START_T_BASE_CAMERA,
              layout.START_BASE_POSE, layout.START_EXPERT_PATH, layout.START_EXPERT_VALID)

    def __init__(self, group, scene_id: str):
        self.scene_id = scene_id
        self._rgb = group[layout.START_RGB_MEMORY]
        self._depth = group[layout.START_DEPTH_M]
        self._small_arrays = {name: group[name] for name in self._SMALL}
        self._small = None

    def __len__(self) -> int:
        return int(self._rgb.shape[0])

    def small(self) -> dict[str, np.ndarray]:
        if self._small is None:
            self._small = {n: a[...] for n, a in self._small_arrays.items()}
        return self._small

    def __getitem__(self, i: int) -> StartObservation:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"start {i} out of range for scene {self.scene_id} with {n} starts")
        i = int(i) % n
        small = self.small()
        return StartObservation(
            scene_id=self.scene_id,
            start_id=i,
            rgb_memory=self._rgb[i],
            depth_m=self._depth[i],
            K=small[layout.START_K][i],
            T_world_camera=small[layout.START_T_WORLD_CAMERA][i],
            T_base_camera=small[layout.START_T_BASE_CAMERA][i],
            base_pose_world=small[layout.START_BASE_POSE][i],
            expert_path_base=small[layout.START_EXPERT_PATH][i],
            expert_path_valid=small[layout.START_EXPERT_VALID][i],
            memory_frame_index=small[layout.START_MEMORY_FRAME][i],
        )


class Store:
    """A scene store opened for reading. ``open_store(path)`` is the entry point."""

    def __init__(self, root: Path, header: dict):
        self.root = root
        self.header = header
        self._scene_cache: dict = {}

    @classmethod
    def open(cls, path, mode: str = "r") -> "Store":
        if mode != "r":
            raise ValueError("stores are opened read-only; stages write through sidp_data.store.StoreBuilder")
        root = Path(path)
        if not root.exists():
            raise StoreError(root, "no such store")
        header_path = root / layout.STORE_JSON
        if not header_path.is_file():
            raise StoreError(root, f"not a scene store (no {layout.STORE_JSON})")
        try:
            header = json.loads(header_path.read_text())
        except json.JSONDecodeError as exc:
            raise StoreError(header_path, f"invalid JSON ({exc.msg})") from None
        if not isinstance(header, dict) or header.get("format") != layout.FORMAT_NAME:
            raise StoreError(header_path, f"not a {layout.FORMAT_NAME} header")
        check_format_version(header.get("format_version", ""), header_path)
        return cls(root, header)

    @property
    def format_version(self) -> str:
        return self.header["format_version"]

    @property
    def scenes(self) -> list[str]:
        return list(self.header.get("scenes", []))

    def _table(self, name: str):
        import pyarrow.parquet as pq

        p = self.root / name
        if not p.is_file():
            raise StoreError(p, "missing table")
        return pq.read_table(p)

    def scene_table(self):
        """pyarrow.Table with one row per scene (schema: schemas/scenes.arrow.json)."""
        return self._table(layout.SCENES_TABLE)

    def start_table(self, scene_id: str | None = None):
        """pyarrow.Table with one row per start (schema: schemas/starts.arrow.json)."""
        import pyarrow.compute as pc

        tab = self._table(layout.STARTS_TABLE)
        if scene_id is not None:
            self._check_scene(scene_id)
            tab = tab.filter(pc.equal(tab["scene_id"], scene_id))
        return tab

    def _check_scene(self, scene_id: str) -> None:
        if scene_id not in self.scenes:
            raise StoreError(self.root, f"no scene '{scene_id}' (has: {', '.join(self.scenes) or 'none'})")

    def scene_group(self, scene_id: str):
        import zarr

        self._check_scene(scene_id)
        path = self.root / layout.SCENES_DIR / scene_id
        try:
            return zarr.open_consolidated(str(path), mode="r")
        except Exception:
            return zarr.open_group(str(path), mode="r")

    def starts(self, scene_id: str) -> SceneStarts:
        if scene_id not in self._scene_cache:
            self._scene_cache[scene_id] = SceneStarts(self.scene_group(scene_id), scene_id)
        return self._scene_cache[scene_id]

    def start(self, scene_id: str, start_id: int) -> StartObservation:
        return self.starts(scene_id)[start_id]

    def esdf(self, scene_id: str):
        """The scene's ESDF (``maps.EsdfVolume``): ``.signed_distance(points_world_m)``."""
        from sidp_data.maps import ESDF, EsdfVolume

        g = self.scene_group(scene_id)
        if ESDF not in g:
            raise StoreError(self.root, f"scene '{scene_id}' has no ESDF; run `sidp-data build-esdf --store {self.root} --scene {scene_id}`")
        return EsdfVolume(g[ESDF], dict(g[ESDF].attrs))

    def nav(self, scene_id: str):
        """The scene's navigation maps (``maps.NavMaps``: clearance_m, traversable, island)."""
        from sidp_data.maps import NAV_CLEARANCE, NavMaps

        g = self.scene_group(scene_id)
        try:
            g[NAV_CLEARANCE]
        except KeyError:
            raise StoreError(self.root, f"scene '{scene_id}' has no navigation maps; run `sidp-data build-esdf`") from None
        return NavMaps(g)

    def goals(self, scene_id: str):
        """pyarrow.Table of the scene's goals (schema: schemas/goals.arrow.json)."""
        import pyarrow.parquet as pq

        from sidp_data.goals import goals_table_path

        self._check_scene(scene_id)
        p = goals_table_path(self.root, scene_id)
        if not p.is_file():
            raise StoreError(self.root, f"scene '{scene_id}' has no goals; run `sidp-data sample-goals --store {self.root} --scene {scene_id}`")
        return pq.read_table(p)

    def geodesic_fields(self, scene_id: str):
        """All goal fields of a scene (``goals.GeodesicFields``), for batched lookup."""
        from sidp_data.goals import GEODESIC_CM, GeodesicFields

        key = ("geodesic", scene_id)
        if key not in self._scene_cache:
            g = self.scene_group(scene_id)
            try:
                arr = g[GEODESIC_CM]
            except KeyError:
                raise StoreError(self.root, f"scene '{scene_id}' has no geodesic fields; run `sidp-data sample-goals`") from None
            self._scene_cache[key] = GeodesicFields(arr, dict(arr.attrs))
        return self._scene_cache[key]

    def geodesic(self, scene_id: str, goal_id: int):
        """One goal's field (``goals.GeodesicField``): ``.distance(points_xy_m)``."""
        return self.geodesic_fields(scene_id).field(int(goal_id))

    def sources(self, scene_id: str) -> list[dict]:
        self._check_scene(scene_id)
        tab = self.scene_table()
        for row in tab.to_pylist():
            if row["scene_id"] == scene_id:
                return row["sources"]
        raise StoreError(self.root / layout.SCENES_TABLE, f"no row for scene '{scene_id}'")

    def summary(self) -> dict:
        """Counts and sizes for ``sidp-data store info``."""
        tab = self.scene_table().to_pylist()
        size = sum(p.stat().st_size for p in self.root.rglob("*") if p.is_file())
        return {
            "path": str(self.root),
            "format": f"{self.header['format']} {self.header['format_version']}",
            "tool_version": self.header.get("tool_version"),
            "created_utc": self.header.get("created_utc"),
            "scenes": tab,
            "n_starts": int(sum(r["n_starts"] for r in tab)),
            "size_bytes": size,
            "stages": self.header.get("stages", {}),
        }


# -- writing -----------------------------------------------------------------------------
def update_header_stage(root: Path, stage: str, config: dict) -> None:
    """Record a stage's resolved config in store.json, atomically (write, then rename)."""
    p = Path(root) / layout.STORE_JSON
    header = json.loads(p.read_text())
    header.setdefault("stages", {})[stage] = {"config": config, "config_sha256": config_sha256(config)}
    tmp = p.with_name(f".{p.name}.{uuid.uuid4().hex[:8]}")
    tmp.write_text(json.dumps(header, indent=2, default=str) + "\n")
    os.replace(tmp, p)


def zarr_codecs(kind: str):
    """Compressors chosen by measurement (benchmarks/bench_import.py): lz4 on one chunk
    per start reads 8 memory images in ~1 ms; zstd with byte shuffle for float fields."""
    from zarr.codecs import BloscCodec

    if kind == "image":
        return [BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle")]
    return [BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")]


class StoreBuilder:
    """Writes a new store into ``<target>.partial-<id>`` and publishes it by rename.

    Use as a context manager: on an exception the partial folder is removed and the
    target is untouched.
    """

    def __init__(self, target, *, overwrite: bool = False):
        self.target = Path(target)
        if self.target.exists():
            if not self.target.is_dir():
                raise StoreError(self.target, "exists and is not a folder")
            is_store = (self.target / layout.STORE_JSON).is_file()
            if is_store and not overwrite:
                raise StoreError(self.target, "already holds a store (use --overwrite to replace it)")
            if not is_store and any(self.target.iterdir()):
                raise StoreError(self.target, f"is a non-empty folder that is not a store (no {layout.STORE_JSON}); refusing to write into it")
        self.partial = self.target.with_name(f"{self.target.name}.partial-{uuid.uuid4().hex[:8]}")
        self.scenes: list[str] = []
        self.stages: dict[str, dict] = {}

    def __enter__(self) -> "StoreBuilder":
        self.partial.mkdir(parents=True)
        (self.partial / layout.SCENES_DIR).mkdir()
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.partial, ignore_errors=True)
        return False

    def scene_group(self, scene_id: str):
        import zarr

        if scene_id in self.scenes:
            raise StoreError(self.partial, f"scene '{scene_id}' written twice")
        self.scenes.append(scene_id)
        return zarr.open_group(str(self.partial / layout.SCENES_DIR / scene_id), mode="w", zarr_format=3)

    def write_table(self, name: str, rows: list[dict]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from sidp_data.schema import TABLE_SCHEMAS

        schema = TABLE_SCHEMAS[name]
        table = pa.Table.from_pylist(rows, schema=schema)
        pq.write_table(table, self.partial / name)

    def add_stage(self, name: str, config: dict) -> None:
        self.stages[name] = {"config": config, "config_sha256": config_sha256(config)}

    def publish(self) -> Path:
        import zarr

        from sidp_data import __version__

        for sid in self.scenes:
            zarr.consolidate_metadata(str(self.partial / layout.SCENES_DIR / sid))
        header = {
            "format": layout.FORMAT_NAME,
            "format_version": layout.FORMAT_VERSION,
            "tool_version": __version__,
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "scenes": self.scenes,
            "stages": self.stages,
        }
        # The header is written last: a folder without it never opens as a store.
        (self.partial / layout.STORE_JSON).write_text(json.dumps(header, indent=2, default=str) + "\n")
        old = None
        if self.target.exists():
            old = self.target.with_name(f"{self.target.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(self.target, old)
        os.replace(self.partial, self.target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.target
