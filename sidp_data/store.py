"""The scene store: a folder of ``store.json``, Parquet tables and one Zarr v3 group per scene.

Writing is atomic at the level of a whole store: a builder writes into a sibling
``<store>.partial-<id>`` folder and renames it into place only when everything is
written, so a killed build never leaves something that opens as a store. Stages that
add arrays to a working store take the store's writer lock (``store_lock``) and refuse
a published store (``ensure_writable``). Publishing (``sidp_data.share.publish``)
writes ``manifest.parquet`` last; from then on the store is immutable.

Reading (``Store.open``) works on a local folder or on any fsspec URL (``s3://``,
``gs://``, ``http(s)://``, ``file://``). A remote store is read only when published:
its manifest names every file, so nothing needs a directory listing (HTTP has none),
and every file and chunk read remotely is checked against its manifest sha256.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import hashlib
import json
import os
import shutil
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sidp_data import layout
from sidp_data.errors import SidpError, StoreError

# Store-level names of the sharing layer (candidates for layout.py).
MANIFEST = "manifest.parquet"  # path, size_bytes, sha256 of every other file; written last at publish
PULL_STATE = ".pull-state.json"  # marks a `<dest>.partial` folder of an unfinished pull
# A lock whose holder cannot be identified (empty or garbled file: the writer died between
# creating and filling it) is taken as stale after this long.
UNREADABLE_LOCK_STALE_S = 30.0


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


def _parse_header(raw: bytes, where) -> dict:
    try:
        header = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StoreError(where, f"invalid JSON ({getattr(exc, 'msg', exc)})") from None
    if not isinstance(header, dict) or header.get("format") != layout.FORMAT_NAME:
        raise StoreError(where, f"not a {layout.FORMAT_NAME} header")
    check_format_version(header.get("format_version", ""), where)
    return header


# -- locations and remote errors ---------------------------------------------------------
def split_location(location) -> tuple[Path | None, str]:
    """``(local_path, url)``: a Path, a plain path string or a ``file://`` URL is local
    (``local_path`` set); anything else with ``://`` is remote (``local_path`` None)."""
    if isinstance(location, Path):
        return location, str(location)
    text = str(location)
    if text.startswith("file://"):
        return Path(text[len("file://"):]), text
    if "://" in text:
        return None, text.rstrip("/")
    return Path(text), text


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def translate_remote_error(exc: BaseException, where) -> SidpError | None:
    """One clear line for the ways a remote (or the local disk) fails; None for errors
    that are not about the location (programming errors keep their traceback)."""
    if isinstance(exc, SidpError):
        return exc
    names = {c.__name__ for c in type(exc).__mro__}
    msg = _first_line(exc)
    status = getattr(exc, "status", None)
    if isinstance(exc, OSError) and exc.filename and "://" not in str(exc.filename):
        return StoreError(exc.filename, exc.strerror or msg)  # the local disk (a full disk, a read-only folder)
    if names & {"NoCredentialsError", "PartialCredentialsError", "CredentialRetrievalError", "NoAuthTokenError",
                "DefaultCredentialsError"}:
        return StoreError(where, "needs credentials and none were found (set AWS_ACCESS_KEY_ID and "
                                 "AWS_SECRET_ACCESS_KEY, or AWS_PROFILE; --anon for a public bucket)")
    if isinstance(exc, PermissionError) or status in (401, 403):
        return StoreError(where, f"access denied ({msg}): check the credentials and their permissions on this path")
    if isinstance(exc, FileNotFoundError) or status == 404:
        return StoreError(where, f"not found ({msg})")
    if isinstance(exc, ImportError):
        return StoreError(where, f"this URL needs an optional package ({msg}); remote stores need the s3 extra "
                                 "of sidp (s3fs, aiohttp), gs:// also gcsfs")
    if names & {"EndpointConnectionError", "ClientConnectorError", "ConnectTimeoutError", "ServerDisconnectedError",
                "ClientOSError", "ConnectionError"} or isinstance(exc, ConnectionError):
        return StoreError(where, f"cannot connect ({msg})")
    if isinstance(exc, ValueError) and "Protocol not known" in msg:
        return StoreError(where, f"unknown URL protocol ({msg})")
    if names & {"ClientError", "BotoCoreError", "ClientResponseError"}:
        return StoreError(where, msg)
    if isinstance(exc, OSError):
        return StoreError(where, exc.strerror or msg)
    return None


@contextlib.contextmanager
def remote_errors(where):
    """Re-raise location failures (missing bucket, no credentials, refused connection,
    disk errors) as one-line ``StoreError``s naming ``where``."""
    try:
        yield
    except SidpError:
        raise
    except Exception as exc:
        err = translate_remote_error(exc, where)
        if err is None:
            raise
        raise err from None


def open_fs(url: str, storage_options: dict | None = None):
    """``(filesystem, path)`` of an fsspec URL, the path without a trailing slash."""
    import fsspec

    with remote_errors(url):
        fs, path = fsspec.core.url_to_fs(url, **(storage_options or {}))
    return fs, path.rstrip("/")


def _nothing_here(fs, fs_root: str) -> str:
    """Why a remote location holds no store: a missing bucket, or just nothing there."""
    protocols = fs.protocol if isinstance(fs.protocol, (tuple, list)) else (fs.protocol,)
    if set(protocols) & {"s3", "s3a", "gs", "gcs", "az", "abfs"}:
        bucket = fs_root.split("/", 1)[0]
        if not fs.exists(bucket):
            return f"bucket '{bucket}' does not exist"
    return f"no store here (no {layout.STORE_JSON})"


@functools.cache
def _verified_store_class():
    from zarr.abc.store import OffsetByteRequest, RangeByteRequest, SuffixByteRequest
    from zarr.storage import WrapperStore

    def _slice(data: bytes, byte_range):
        if isinstance(byte_range, RangeByteRequest):
            return data[byte_range.start:byte_range.end]
        if isinstance(byte_range, OffsetByteRequest):
            return data[byte_range.offset:]
        if isinstance(byte_range, SuffixByteRequest):
            return data[-byte_range.suffix:] if byte_range.suffix else b""
        raise ValueError(f"unexpected byte range {byte_range!r}")

    class ManifestVerifiedStore(WrapperStore):
        """A read-only view of one published scene group. Keys come from the manifest
        (no listing, so it works over plain HTTP; a key the manifest lacks is absent, which
        is what zarr expects of a chunk equal to the fill value), and every value read is
        checked against its manifest size and sha256 before zarr decodes it."""

        def __init__(self, store, expected: dict[str, tuple[int, str]], where: str):
            super().__init__(store)
            self._expected = expected
            self._where = where

        def _with_store(self, store):
            return type(self)(store, self._expected, self._where)

        async def get(self, key, prototype, byte_range=None):
            exp = self._expected.get(key)
            if exp is None:
                return None
            buf = await self._store.get(key, prototype)
            if buf is None:
                raise StoreError(f"{self._where}/{key}", "listed in the manifest but missing")
            data = buf.to_bytes()
            if len(data) != exp[0] or hashlib.sha256(data).hexdigest() != exp[1]:
                raise StoreError(f"{self._where}/{key}", "content differs from the manifest (changed after publishing)")
            return buf if byte_range is None else prototype.buffer.from_bytes(_slice(data, byte_range))

        async def get_partial_values(self, prototype, key_ranges):
            return [await self.get(key, prototype, rng) for key, rng in key_ranges]

        async def _get_many(self, requests):
            for key, prototype, rng in requests:
                yield key, await self.get(key, prototype, rng)

        async def exists(self, key):
            return key in self._expected

        async def getsize(self, key):
            if key not in self._expected:
                raise FileNotFoundError(key)
            return self._expected[key][0]

        async def list(self):
            for key in sorted(self._expected):
                yield key

        async def list_prefix(self, prefix):
            for key in sorted(self._expected):
                if key.startswith(prefix):
                    yield key

        async def list_dir(self, prefix):
            prefix = prefix.rstrip("/")
            head = f"{prefix}/" if prefix else ""
            seen = set()
            for key in sorted(self._expected):
                if key.startswith(head):
                    child = key[len(head):].split("/", 1)[0]
                    if child not in seen:
                        seen.add(child)
                        yield child

    return ManifestVerifiedStore


# -- reading -----------------------------------------------------------------------------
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
    """A scene store opened for reading. ``open_store(path_or_url)`` is the entry point.

    ``root`` is the store's folder (a ``Path``) for a local store and the URL (a ``str``)
    for a remote one; ``url`` is always the location as a string and ``is_remote`` tells
    which. A remote store must be published; with ``verify_reads`` (the default for remote
    stores) every file and chunk read is checked against the manifest's sha256.
    """

    def __init__(self, root, header: dict, *, url: str | None = None, fs=None, fs_root: str | None = None,
                 manifest=None, storage_options: dict | None = None, verify_reads: bool = False):
        self.root = root
        self.header = header
        self.url = url if url is not None else str(root)
        self.is_remote = not isinstance(root, Path)
        self.fs = fs
        self._fs_root = fs_root
        self.storage_options = dict(storage_options or {})
        self.verify_reads = verify_reads
        self._manifest = manifest  # share.Manifest, read lazily for a local store
        self._scene_cache: dict = {}
        self._pid = os.getpid()

    # A remote store's fsspec file system and zarr groups belong to one process (its event
    # loop): a forked DataLoader worker reopens them, and a pickled store travels without them.
    def _own_process(self) -> None:
        if self.is_remote and self._pid != os.getpid():
            self._reopen()

    def _reopen(self) -> None:
        self._pid = os.getpid()
        self._scene_cache.clear()
        self.fs, self._fs_root = open_fs(self.url, self.storage_options)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_scene_cache"] = {}
        if self.is_remote:
            state["fs"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self.is_remote:
            self._reopen()

    @classmethod
    def open(cls, path, mode: str = "r", *, storage_options: dict | None = None,
             verify_reads: bool | None = None) -> "Store":
        """Open a store folder or an fsspec URL read-only.

        ``storage_options`` go to fsspec (e.g. ``{"client_kwargs": {"endpoint_url": ...}}``
        for an S3-compatible server, ``{"anon": True}`` for a public bucket).
        ``verify_reads`` (default: on for remote stores, off for local ones) checks every
        file and chunk read against the manifest; on a local store it needs a published one.
        """
        if mode != "r":
            raise ValueError("stores are opened read-only; stages write through sidp_data.store.StoreBuilder")
        local, url = split_location(path)
        if local is None:
            return cls._open_remote(url, storage_options, verify_reads is not False)
        store = cls._open_local(local)
        if verify_reads:
            if store.manifest() is None:
                raise StoreError(local, f"verify_reads needs a published store (no {MANIFEST})")
            store.verify_reads = True
        return store

    @classmethod
    def _open_local(cls, root: Path) -> "Store":
        if not root.exists():
            raise StoreError(root, "no such store")
        header_path = root / layout.STORE_JSON
        if not header_path.is_file():
            if (root / PULL_STATE).is_file():
                raise StoreError(root, "an interrupted pull, not a store: run the same `sidp-data store pull` again to resume it")
            raise StoreError(root, f"not a scene store (no {layout.STORE_JSON})")
        return cls(root, _parse_header(header_path.read_bytes(), header_path))

    @classmethod
    def _open_remote(cls, url: str, storage_options: dict | None, verify_reads: bool) -> "Store":
        from sidp_data.share import parse_manifest

        fs, fs_root = open_fs(url, storage_options)
        with remote_errors(url):
            try:
                raw = fs.cat_file(f"{fs_root}/{MANIFEST}")
            except FileNotFoundError:
                if fs.exists(f"{fs_root}/{layout.STORE_JSON}"):
                    raise StoreError(url, f"not a published store (no {MANIFEST}): an unfinished or broken upload, or a "
                                          "store that was never published; remote stores are read only once published") from None
                raise StoreError(url, _nothing_here(fs, fs_root)) from None
        manifest = parse_manifest(raw, f"{url}/{MANIFEST}")
        store = cls(url, {}, url=url, fs=fs, fs_root=fs_root, manifest=manifest, storage_options=storage_options,
                    verify_reads=verify_reads)
        store.header = _parse_header(store.read_bytes(layout.STORE_JSON), f"{url}/{layout.STORE_JSON}")
        return store

    # -- files -----------------------------------------------------------------------------
    def where(self, rel: str):
        """The location of a store-relative path, for messages (a Path or a URL)."""
        return self.root / rel if not self.is_remote else f"{self.url}/{rel}"

    def manifest(self):
        """The store's manifest (``share.Manifest``), or None when the store is not published."""
        if self._manifest is None and not self.is_remote:
            p = self.root / MANIFEST
            if p.is_file():
                from sidp_data.share import parse_manifest

                self._manifest = parse_manifest(p.read_bytes(), p)
        return self._manifest

    @property
    def published(self) -> bool:
        return self.manifest() is not None

    def has_file(self, rel: str) -> bool:
        if self.is_remote:
            return rel in self._manifest.entries
        return (self.root / rel).is_file()

    def read_bytes(self, rel: str) -> bytes:
        """A whole file of the store, checked against the manifest when ``verify_reads``."""
        self._own_process()
        where = self.where(rel)
        if self.verify_reads and rel not in self.manifest().entries:
            raise StoreError(where, "not in the manifest (not part of the published store)")
        with remote_errors(where):
            data = self.fs.cat_file(f"{self._fs_root}/{rel}") if self.is_remote else (self.root / rel).read_bytes()
        if self.verify_reads:
            size, sha = self.manifest().entries[rel]
            if len(data) != size or hashlib.sha256(data).hexdigest() != sha:
                raise StoreError(where, "content differs from the manifest (changed after publishing)")
        return data

    @property
    def format_version(self) -> str:
        return self.header["format_version"]

    @property
    def scenes(self) -> list[str]:
        return list(self.header.get("scenes", []))

    def _table(self, name: str):
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.has_file(name):
            raise StoreError(self.where(name), "missing table")
        if not self.is_remote and not self.verify_reads:
            return pq.read_table(self.root / name)
        return pq.read_table(pa.BufferReader(self.read_bytes(name)))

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
        if not self.is_remote and not self.verify_reads:
            path = self.root / layout.SCENES_DIR / scene_id
            try:
                return zarr.open_consolidated(str(path), mode="r")
            except Exception:
                return zarr.open_group(str(path), mode="r")
        self._own_process()
        key = ("group", scene_id)
        if key not in self._scene_cache:
            self._scene_cache[key] = self._open_group(scene_id)
        return self._scene_cache[key]

    def _open_group(self, scene_id: str):
        import zarr
        from zarr.storage import FsspecStore, LocalStore

        rel = f"{layout.SCENES_DIR}/{scene_id}"
        where = self.where(rel)
        with remote_errors(where):
            if self.is_remote:
                inner = FsspecStore.from_url(f"{self.url}/{rel}", storage_options=self.storage_options, read_only=True)
            else:
                inner = LocalStore(self.root / rel, read_only=True)
            if self.verify_reads:
                head = rel + "/"
                expected = {p[len(head):]: e for p, e in self.manifest().entries.items() if p.startswith(head)}
                inner = _verified_store_class()(inner, expected, str(where))
            try:
                return zarr.open_consolidated(store=inner, mode="r", zarr_format=3)
            except (FileNotFoundError, KeyError, ValueError):
                if self.is_remote and not self.verify_reads:
                    raise StoreError(where, "no consolidated zarr metadata (needed to read without listing)") from None
                return zarr.open_group(store=inner, mode="r", zarr_format=3)

    def starts(self, scene_id: str) -> SceneStarts:
        self._own_process()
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
        from sidp_data.goals import goals_table_path

        self._check_scene(scene_id)
        rel = goals_table_path(Path(), scene_id).as_posix()
        if not self.has_file(rel):
            raise StoreError(self.root, f"scene '{scene_id}' has no goals; run `sidp-data sample-goals --store {self.root} --scene {scene_id}`")
        return self._table(rel)

    def geodesic_fields(self, scene_id: str):
        """All goal fields of a scene (``goals.GeodesicFields``), for batched lookup."""
        from sidp_data.goals import GEODESIC_CM, GeodesicFields

        self._own_process()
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
        raise StoreError(self.where(layout.SCENES_TABLE), f"no row for scene '{scene_id}'")

    def summary(self) -> dict:
        """Counts and sizes for ``sidp-data store info`` (sizes from the manifest when published)."""
        tab = self.scene_table().to_pylist()
        man = self.manifest()
        if man is not None:
            size, n_files = man.total_bytes + man.nbytes, len(man.entries) + 1
        else:
            files = [p for p in self.root.rglob("*") if p.is_file() and p.name != layout.LOCK_FILE]
            size, n_files = sum(p.stat().st_size for p in files), len(files)
        return {
            "path": str(self.root),
            "url": self.url,
            "format": f"{self.header['format']} {self.header['format_version']}",
            "format_version": self.header["format_version"],
            "tool_version": self.header.get("tool_version"),
            "created_utc": self.header.get("created_utc"),
            "scenes": tab,
            "n_starts": int(sum(r["n_starts"] for r in tab)),
            "size_bytes": size,
            "n_files": n_files,
            "published": man is not None,
            "manifest_sha256": man.sha256 if man is not None else None,
            "derived_from": self.header.get("derived_from"),
            "stages": self.header.get("stages", {}),
        }


# -- writing -----------------------------------------------------------------------------
def is_published(root) -> bool:
    """A store is published when it has a manifest; it is then immutable."""
    return (Path(root) / MANIFEST).is_file()


def ensure_writable(root) -> None:
    """Refuse to write into a published (immutable) or remote store. Acquires nothing:
    call it first thing in a stage (before hours of work), and again under ``store_lock``."""
    local, url = split_location(root)
    if local is None:
        raise StoreError(url, "remote stores are read-only; pull a copy, or build a new store and push it")
    if is_published(local):
        raise StoreError(local, "store is published (immutable): write a new store instead (stages add arrays only to an "
                                "unpublished working store; `sidp-data store publish STORE --to DEST` keeps one)")


def _lock_holder(raw: bytes) -> dict | None:
    try:
        holder = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return holder if isinstance(holder, dict) and "pid" in holder else None


def _lock_is_stale(holder: dict | None, path: Path) -> bool:
    """Stale: its holder ran on this host and that pid no longer runs, or it is unreadable
    and older than ``UNREADABLE_LOCK_STALE_S``. A lock from another host is never stale
    (we cannot see its processes): the message says how to remove it by hand."""
    if holder is None:
        try:
            return time.time() - path.stat().st_mtime > UNREADABLE_LOCK_STALE_S
        except FileNotFoundError:
            return True
    if holder.get("host") != socket.gethostname():
        return False
    try:
        os.kill(int(holder["pid"]), 0)
    except ProcessLookupError:
        return True
    except (PermissionError, ValueError, TypeError, OverflowError):
        return False
    return False


def _break_stale_lock(path: Path, raw: bytes) -> None:
    aside = path.with_name(f"{path.name}.stale-{uuid.uuid4().hex[:8]}")
    try:
        os.replace(path, aside)
    except FileNotFoundError:
        return  # another process broke it first; the retry decides who gets the lock
    if aside.read_bytes() != raw:
        # A fresh lock was taken between our read and the rename: give it back (link
        # fails if yet another one exists, which then holds the store just as well).
        with contextlib.suppress(FileExistsError):
            os.link(aside, path)
    aside.unlink(missing_ok=True)


@contextlib.contextmanager
def store_lock(root, *, stage: str = "", check_writable: bool = True):
    """Exclusive writer lock on a local store: ``<root>/.lock``, created with
    ``O_CREAT | O_EXCL`` and holding the writer's pid, host, start time and stage.

    A second writer gets a ``StoreError`` naming the holder. A stale lock (its process
    on this host is gone, e.g. killed) is broken once, automatically; a lock held from
    another host is not (delete the file by hand when you know that writer is gone).
    With ``check_writable`` (default) a published store is refused once the lock is held.
    O_EXCL is atomic on local file systems and on NFSv3+.
    """
    root = Path(root)
    path = root / layout.LOCK_FILE
    token = uuid.uuid4().hex
    info = {"pid": os.getpid(), "host": socket.gethostname(), "stage": stage, "token": token,
            "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    for attempt in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                raw = path.read_bytes()
            except FileNotFoundError:
                continue  # released meanwhile
            holder = _lock_holder(raw)
            if attempt == 0 and _lock_is_stale(holder, path):
                _break_stale_lock(path, raw)
                continue
            who = (f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('started_utc')}"
                   + (f" ({holder['stage']})" if holder.get("stage") else "")) if holder else "an unidentified writer"
            raise StoreError(root, f"locked by another writer: {who}; if that process is gone, delete {path}") from None
        except FileNotFoundError:
            raise StoreError(root, "no such store") from None
        with os.fdopen(fd, "w") as fh:
            json.dump(info, fh)
        break
    else:
        raise StoreError(root, f"could not take the writer lock {path} (contended); try again")
    try:
        if check_writable:
            ensure_writable(root)
        yield
    finally:
        # Only remove our own lock: the store may have been replaced (StoreBuilder overwrite).
        with contextlib.suppress(FileNotFoundError):
            holder = _lock_holder(path.read_bytes())
            if holder and holder.get("token") == token:
                path.unlink()


def update_header_stage(root: Path, stage: str, config: dict) -> None:
    """Record a stage's resolved config in store.json, atomically (write, then rename).
    Refuses a published store."""
    ensure_writable(root)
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
        if not self.target.exists():
            os.replace(self.partial, self.target)
            return self.target
        # Replacing a store (--overwrite; it may be a published one: a new build is a new
        # store, not a write into the old one) waits for no writer: the lock refuses while a
        # stage works on the old store. The lock file leaves with the old folder.
        with store_lock(self.target, stage="replace", check_writable=False):
            old = self.target.with_name(f"{self.target.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(self.target, old)
            os.replace(self.partial, self.target)
        shutil.rmtree(old, ignore_errors=True)
        return self.target
