"""Publishing and sharing scene stores: the manifest, ``publish``, ``verify``, ``push``, ``pull``.

- **Publish** (local, under the store's writer lock): remove what killed stages left
  behind, check the store against its schemas, hash every file, write
  ``manifest.parquet`` (path, size_bytes, sha256) last by atomic rename, and mark the
  files read-only. A store with a manifest is *published* and immutable.
- **Verify**: every manifest entry is read and hashed (local folder or any fsspec URL);
  files added after publishing, and schema problems, are reported too, each by path.
- **Push** (a published local store to an fsspec URL): every file is re-hashed as it
  is uploaded; ``store.json`` and then the manifest go last, so a broken upload never
  looks like a store (remote readers require the manifest).
- **Pull** (an fsspec URL or a folder to a local folder): into ``<dest>.partial``,
  hashing each file as it streams in; files already there with the right hash are kept
  (an interrupted pull resumes); ``store.json`` and the manifest are written last and
  the folder is renamed into place. ``scenes=[...]`` pulls a valid smaller store:
  those scenes' files, root tables filtered to them, a new header and manifest.

Manifest paths are relative POSIX paths; an absolute path, a ``..``, a backslash or a
duplicate makes the whole manifest invalid before anything is read or written.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import re
import shutil
import stat
import sys
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import pyarrow as pa

from sidp_data import layout
from sidp_data.errors import StoreError
from sidp_data.store import (
    MANIFEST,
    PULL_STATE,
    Store,
    _nothing_here,
    is_published,
    open_fs,
    remote_errors,
    split_location,
    store_lock,
)

MANIFEST_SCHEMA = pa.schema(
    [
        pa.field("path", pa.string(), nullable=False,
                 metadata={"doc": "file path relative to the store root, POSIX separators, no '..'"}),
        pa.field("size_bytes", pa.int64(), nullable=False, metadata={"doc": "file size", "unit": "bytes"}),
        pa.field("sha256", pa.string(), nullable=False, metadata={"doc": "lower-case hex sha256 of the file's bytes"}),
    ],
    metadata={"table": "manifest", "schema_version": "1.0"},
)

GOALS_DIR = "goals"  # = sidp_data.goals.GOALS_DIR (kept here so pull needs no numeric modules)
PART_SUFFIX = ".sidp-part"  # a file being pulled; never a valid store file name
MISSING = "missing (listed in the manifest)"
STREAM_CHUNK = 4 << 20  # read/write granularity of streamed files
WHOLE_FILE_MAX = 16 << 20  # files up to this size move in one request (cat_file / pipe_file)
REMOTE_WORKERS = 16  # concurrent transfers: object stores are latency-bound per request
_ROOT_RESERVED = {MANIFEST, layout.LOCK_FILE, PULL_STATE}
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
# What a killed stage leaves: maps/goals staging and replaced folders, header/table temp files.
_LEFTOVER_RE = re.compile(r"^\.(staging|old)-|^\..+\.[0-9a-f]{8}$|^\.lock\.stale-|" + re.escape(PART_SUFFIX) + "$")


# -- manifest ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Manifest:
    """A parsed manifest: ``entries`` maps path -> (size_bytes, sha256)."""

    entries: dict[str, tuple[int, str]]
    sha256: str  # of the manifest file itself: names the publication
    nbytes: int  # size of the manifest file

    @property
    def total_bytes(self) -> int:
        return sum(size for size, _ in self.entries.values())


def manifest_path_problem(path) -> str | None:
    """Why ``path`` may not appear in a manifest (None when it may)."""
    if not isinstance(path, str) or not path:
        return "empty path"
    if "\x00" in path or "\\" in path:
        return "contains a NUL or a backslash"
    if path.startswith("/") or PurePosixPath(path).is_absolute() or re.match(r"^[A-Za-z]:", path):
        return "absolute path"
    parts = path.split("/")
    if any(p in ("", ".", "..") for p in parts):
        return "contains '..', '.' or an empty component"
    if path in _ROOT_RESERVED:
        return "a reserved name"
    return None


def parse_manifest(raw: bytes, where) -> Manifest:
    """Read and validate a manifest. Refuses it whole (one line naming the first bad entry)
    when a column is wrong, a path is unsafe or repeated, or a file is also a folder."""
    import pyarrow.parquet as pq

    from sidp_data.schema import check_table

    try:
        table = pq.read_table(pa.BufferReader(raw))
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise StoreError(where, f"unreadable manifest ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    problems = check_table(table, MANIFEST_SCHEMA, "manifest")
    if problems:
        raise StoreError(where, problems[0].removeprefix("manifest: "))
    paths = table["path"].to_pylist()
    sizes = table["size_bytes"].to_pylist()
    shas = table["sha256"].to_pylist()
    entries: dict[str, tuple[int, str]] = {}
    for p, size, sha in zip(paths, sizes, shas):
        why = manifest_path_problem(p)
        if why is not None:
            raise StoreError(where, f"unsafe entry {p!r} ({why}); refusing the whole manifest")
        if p in entries:
            raise StoreError(where, f"entry {p!r} appears twice")
        if size is None or size < 0 or not isinstance(sha, str) or not _SHA_RE.match(sha):
            raise StoreError(where, f"entry {p!r} has no valid size and lower-case hex sha256")
        entries[p] = (int(size), sha)
    for p in entries:
        parent = p.rsplit("/", 1)[0] if "/" in p else None
        while parent:
            if parent in entries:
                raise StoreError(where, f"entry {parent!r} is a file and also the folder of {p!r}")
            parent = parent.rsplit("/", 1)[0] if "/" in parent else None
    if layout.STORE_JSON not in entries:
        raise StoreError(where, f"the manifest does not list {layout.STORE_JSON}")
    return Manifest(entries, hashlib.sha256(raw).hexdigest(), len(raw))


def manifest_bytes(entries: dict[str, tuple[int, str]]) -> bytes:
    """The Parquet bytes of a manifest, rows sorted by path."""
    import pyarrow.parquet as pq

    paths = sorted(entries)
    table = pa.table({"path": paths, "size_bytes": [entries[p][0] for p in paths],
                      "sha256": [entries[p][1] for p in paths]}, schema=MANIFEST_SCHEMA)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def _write_atomic(path: Path, data: bytes) -> None:
    """Write, fsync, rename: the file appears whole or not at all, even after a crash."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_manifest(root: Path, entries: dict[str, tuple[int, str]]) -> Manifest:
    raw = manifest_bytes(entries)
    _write_atomic(Path(root) / MANIFEST, raw)
    return Manifest(dict(entries), hashlib.sha256(raw).hexdigest(), len(raw))


def manifest_schema_json() -> dict:
    from sidp_data.schema import schema_to_json

    return schema_to_json(MANIFEST_SCHEMA)


def write_manifest_schema_file(folder: Path | None = None) -> Path:
    """Write ``schemas/manifest.arrow.json`` (a test fails while it is stale)."""
    from sidp_data.schema import SCHEMAS_DIR

    out = Path(folder or SCHEMAS_DIR) / "manifest.arrow.json"
    out.write_text(json.dumps(manifest_schema_json(), indent=2) + "\n")
    return out


# -- reports -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Problem:
    path: str
    problem: str

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


class VerifyError(StoreError):
    """A store failed its checks; ``problems`` holds every ``Problem`` found."""

    def __init__(self, where, problems: list[Problem], what: str):
        self.problems = list(problems)
        first = f"; first: {self.problems[0]}" if self.problems else ""
        super().__init__(where, f"{what}: {len(self.problems)} problem(s){first}")


@dataclass
class VerifyReport:
    location: str
    problems: list[Problem]
    n_files: int
    n_bytes: int
    seconds: float
    manifest_sha256: str | None = None

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def mb_per_s(self) -> float:
        return self.n_bytes / 1e6 / max(self.seconds, 1e-9)


@dataclass
class PublishReport:
    root: Path
    already: bool
    n_files: int = 0
    n_bytes: int = 0
    manifest_sha256: str = ""
    removed_leftovers: list[str] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class TransferReport:
    source: str
    dest: str
    n_files: int  # files in the result
    n_bytes: int  # bytes in the result
    n_transferred: int  # files moved this run
    bytes_transferred: int
    n_skipped: int  # files already in place with the right hash (a resumed pull)
    seconds: float
    manifest_sha256: str
    scenes: list[str]

    @property
    def mb_per_s(self) -> float:
        return self.bytes_transferred / 1e6 / max(self.seconds, 1e-9)


# -- locations ---------------------------------------------------------------------------
def _is_http(fs) -> bool:
    protocols = fs.protocol if isinstance(fs.protocol, (tuple, list)) else (fs.protocol,)
    return bool(set(protocols) & {"http", "https"})


class _Location:
    """Where a store's files are read from: a local folder or an fsspec URL."""

    def __init__(self, location, storage_options: dict | None = None):
        self.local, self.url = split_location(location)
        self.fs = self.root = None
        if self.local is None:
            self.fs, self.root = open_fs(self.url, storage_options)

    def where(self, rel: str):
        return self.local / rel if self.local is not None else f"{self.url}/{rel}"

    def read(self, rel: str) -> bytes:
        with remote_errors(self.where(rel)):
            return (self.local / rel).read_bytes() if self.local is not None else self.fs.cat_file(f"{self.root}/{rel}")

    def chunks(self, rel: str, size: int):
        """The file's bytes in pieces (one piece up to WHOLE_FILE_MAX); FileNotFoundError if absent."""
        if self.local is not None:
            with open(self.local / rel, "rb") as fh:
                while chunk := fh.read(STREAM_CHUNK):
                    yield chunk
            return
        path = f"{self.root}/{rel}"
        if size <= WHOLE_FILE_MAX:
            yield self.fs.cat_file(path)
            return
        # block_size=0 streams an HTTP body without Range requests (http.server has none).
        with self.fs.open(path, "rb", block_size=0 if _is_http(self.fs) else STREAM_CHUNK) as fh:
            while chunk := fh.read(STREAM_CHUNK):
                yield chunk

    def manifest(self) -> Manifest | None:
        with remote_errors(self.where(MANIFEST)):
            try:
                raw = (self.local / MANIFEST).read_bytes() if self.local is not None \
                    else self.fs.cat_file(f"{self.root}/{MANIFEST}")
            except FileNotFoundError:
                return None
        return parse_manifest(raw, self.where(MANIFEST))

    def missing_reason(self) -> str:
        if self.local is not None:
            if not self.local.exists():
                return "no such store"
            if (self.local / layout.STORE_JSON).is_file():
                return f"not published (no {MANIFEST}): run `sidp-data store publish {self.local}` first"
            return f"not a scene store (no {layout.STORE_JSON})"
        with remote_errors(self.url):
            if self.fs.exists(f"{self.root}/{layout.STORE_JSON}"):
                return (f"not a published store (no {MANIFEST}): an unfinished or broken upload, or a store "
                        "that was never published")
            return _nothing_here(self.fs, self.root)

    def list_files(self) -> list[str] | None:
        """Every file under the location (relative), or None where listing is unreliable (HTTP)."""
        if self.local is not None:
            return local_files(self.local)
        if _is_http(self.fs):
            return None
        with remote_errors(self.url):
            self.fs.invalidate_cache(self.root)
            found = self.fs.find(self.root)
        head = self.root + "/"
        return sorted(p[len(head):] for p in found if p.startswith(head))


def local_files(root: Path) -> list[str]:
    """The files of a local store (relative POSIX paths), without the manifest, the lock
    and pull state. A symbolic link is refused: a published store holds only files."""
    root = Path(root)
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        for name in dirnames + filenames:
            if (d / name).is_symlink():
                raise StoreError(d / name, "a symbolic link inside the store; stores hold plain files only")
        for name in filenames:
            rel = (d / name).relative_to(root).as_posix()
            if rel not in _ROOT_RESERVED:
                out.append(rel)
    return sorted(out)


def _leftovers(root: Path) -> list[Path]:
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        for name in list(dirnames) + filenames:
            if _LEFTOVER_RE.search(name):
                found.append(Path(dirpath) / name)
        dirnames[:] = [n for n in dirnames if not _LEFTOVER_RE.search(n)]
    return found


def _make_read_only(root: Path, rels) -> None:
    """Files lose their write bits (folders keep theirs, so the store can still be deleted)."""
    for rel in rels:
        p = root / rel
        mode = p.stat().st_mode
        os.chmod(p, stat.S_IMODE(mode) & ~0o222)


def _default_workers(remote: bool) -> int:
    return REMOTE_WORKERS if remote else max(2, min(8, os.cpu_count() or 2))


def _check_stream(chunks, size: int, sha: str, sink=None) -> str | None:
    h = hashlib.sha256()
    n = 0
    for chunk in chunks:
        h.update(chunk)
        n += len(chunk)
        if sink is not None:
            sink(chunk)
    if n != size:
        return f"size is {n} bytes, the manifest says {size} (changed after publishing)"
    if h.hexdigest() != sha:
        return "sha256 differs from the manifest (changed after publishing)"
    return None


def _parallel(fn, items, workers: int, progress=None, total_bytes: int = 0):
    """Run ``fn(item) -> (n_bytes, result)`` over items on a thread pool (hashlib and
    network I/O release the GIL); ``progress(done, total, done_bytes, total_bytes)``."""
    results = []
    done_bytes = 0
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for i, (n, res) in enumerate(pool.map(fn, items), 1):
            done_bytes += n
            results.append(res)
            if progress is not None:
                progress(i, len(items), done_bytes, total_bytes)
    return results


# -- schema and consistency checks ---------------------------------------------------------
def check_contents(store: Store, *, scenes: list[str] | None = None, files: set[str] | None = None) -> list[Problem]:
    """Problems of a store against its contract: ``store.json`` against its JSON Schema,
    root tables and goal tables against their Arrow schemas, scene ids agreeing between
    header, tables and folders, each scene group complete (start arrays of one length,
    matching the tables), consolidated metadata listing every array (remote readers
    depend on it), goals and geodesic fields agreeing. ``files``: the store's files
    (relative), from its manifest or a listing."""
    import jsonschema

    from sidp_data.schema import STORE_JSON_SCHEMA, TABLE_SCHEMAS, check_table

    problems: list[Problem] = []

    def add(path, problem):
        problems.append(Problem(str(path), problem))

    try:
        jsonschema.validate(store.header, STORE_JSON_SCHEMA)
    except jsonschema.ValidationError as exc:
        add(layout.STORE_JSON, f"does not follow schemas/store.schema.json: {exc.message}")
    header_scenes = store.scenes
    tables = {}
    for name, schema in TABLE_SCHEMAS.items():
        try:
            tables[name] = store._table(name)
        except Exception as exc:  # a StoreError, or pyarrow's error for a damaged file
            add(name, f"unreadable table ({_one_line(exc)})")
            continue
        problems += [Problem(name, m.removeprefix(f"{name}: ")) for m in check_table(tables[name], schema, name)]
    scene_rows = {}
    if layout.SCENES_TABLE in tables and "scene_id" in tables[layout.SCENES_TABLE].column_names:
        scene_rows = {r["scene_id"]: r for r in tables[layout.SCENES_TABLE].to_pylist()}
        only_table = sorted(set(scene_rows) - set(header_scenes))
        only_header = sorted(set(header_scenes) - set(scene_rows))
        if only_table or only_header:
            add(layout.SCENES_TABLE, f"scene ids differ from {layout.STORE_JSON}: only in the table {only_table}, "
                                     f"only in the header {only_header}")
    if files is not None:
        dirs = {p.split("/")[1] for p in files if p.startswith(f"{layout.SCENES_DIR}/") and p.count("/") >= 2}
        for sid in sorted(dirs - set(header_scenes)):
            add(f"{layout.SCENES_DIR}/{sid}", f"a scene folder that {layout.STORE_JSON} does not list")
        for p in sorted(files):
            if p.startswith(f"{GOALS_DIR}/") and p.removeprefix(f"{GOALS_DIR}/").removesuffix(".parquet") not in header_scenes:
                add(p, f"a goal table of a scene that {layout.STORE_JSON} does not list")
    starts = tables.get(layout.STARTS_TABLE)
    if starts is not None and "scene_id" not in starts.column_names:
        starts = None
    for sid in scenes if scenes is not None else header_scenes:
        if sid not in header_scenes:
            add(layout.STORE_JSON, f"no scene '{sid}'")
            continue
        _check_scene(store, sid, scene_rows.get(sid), starts, files, add)
    return problems


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _check_scene(store: Store, sid: str, row: dict | None, starts, files: set[str] | None, add) -> None:
    import pyarrow.compute as pc

    from sidp_data.goals import GEODESIC_CM
    from sidp_data.schema import GOALS_SCHEMA, check_table

    rel = f"{layout.SCENES_DIR}/{sid}"
    try:
        g = store.scene_group(sid)
    except Exception as exc:
        add(rel, f"cannot open the scene's zarr group ({_one_line(exc)})")
        return
    cm = g.metadata.consolidated_metadata
    if cm is None:
        add(f"{rel}/zarr.json", "no consolidated metadata (readers over HTTP need it)")
    elif files is not None:
        on_disk = {p[len(rel) + 1:-len("/zarr.json")] for p in files
                   if p.startswith(rel + "/") and p.endswith("/zarr.json") and p != f"{rel}/zarr.json"}
        listed = set(cm.flattened_metadata)
        if on_disk - listed:
            add(f"{rel}/zarr.json", f"consolidated metadata misses {sorted(on_disk - listed)} (re-consolidate)")
        if listed - on_disk:
            add(f"{rel}/zarr.json", f"consolidated metadata lists {sorted(listed - on_disk)}, which have no zarr.json")
    lengths = {}
    for name in layout.START_ARRAYS:
        try:
            lengths[name] = int(g[name].shape[0])
        except KeyError:
            add(f"{rel}/{name}", "missing array")
    # Every starts/* array has one row per start (depth_m: one image per start).
    n = lengths.get(layout.START_DEPTH_M)
    for name, k in lengths.items():
        if n is not None and name.startswith("starts/") and k != n:
            add(f"{rel}/{name}", f"{k} rows, {layout.START_DEPTH_M} has {n}")
    if n is not None and row is not None and row.get("n_starts") != n:
        add(layout.SCENES_TABLE, f"scene '{sid}': n_starts is {row.get('n_starts')}, the group has {n} starts")
    if n is not None and starts is not None:
        ids = sorted(starts.filter(pc.equal(starts["scene_id"], sid))["start_id"].to_pylist())
        if ids != list(range(n)):
            add(layout.STARTS_TABLE, f"scene '{sid}': start_id rows are not 0..{n - 1} ({len(ids)} rows)")
    goals_rel = f"{GOALS_DIR}/{sid}.parquet"
    has_goals = store.has_file(goals_rel) if files is None else goals_rel in files
    try:
        n_fields = int(g[GEODESIC_CM].shape[0])
    except KeyError:
        n_fields = None
    if has_goals:
        try:
            goals = store._table(goals_rel)
        except Exception as exc:
            add(goals_rel, f"unreadable table ({_one_line(exc)})")
            return
        msgs = check_table(goals, GOALS_SCHEMA, goals_rel)
        for m in msgs:
            add(goals_rel, m.removeprefix(f"{goals_rel}: "))
        if not msgs:
            if set(goals["scene_id"].to_pylist()) - {sid}:
                add(goals_rel, f"rows of another scene than '{sid}'")
            gids = goals["goal_id"].to_pylist()
            if n_fields is None:
                add(goals_rel, f"goals without geodesic fields ({rel}/{GEODESIC_CM} is missing)")
            elif gids and (min(gids) < 0 or max(gids) >= n_fields):
                add(goals_rel, f"goal_id outside the {n_fields} geodesic fields")
    elif n_fields is not None:
        add(f"{rel}/{GEODESIC_CM}", f"geodesic fields without a goal table ({goals_rel})")


# -- publish -----------------------------------------------------------------------------
def publish(root, *, to=None, overwrite: bool = False, workers: int | None = None, progress=None) -> PublishReport:
    """Publish a local working store: in place, or (``to``) as a published copy at
    ``to`` while ``root`` stays a writable working store.

    Under the store's writer lock: remove leftovers of killed stages, check the store
    (``check_contents``; any problem refuses with ``VerifyError``), hash every file,
    write the manifest last (write, fsync, rename) and clear the files' write bits.
    Publishing a published store does nothing (``already=True``).
    """
    local, url = split_location(root)
    if local is None:
        raise StoreError(url, "publish works on a local store: publish it, then `sidp-data store push` it")
    if to is not None:
        return _publish_copy(local, Path(to), overwrite=overwrite, workers=workers, progress=progress)
    t0 = time.perf_counter()
    with store_lock(local, stage="publish", check_writable=False):
        if is_published(local):
            man = Store.open(local).manifest()
            return PublishReport(local, True, len(man.entries), man.total_bytes, man.sha256)
        removed = []
        for p in _leftovers(local):
            removed.append(p.relative_to(local).as_posix())
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        store = Store.open(local)
        files = local_files(local)
        problems = check_contents(store, files=set(files))
        if problems:
            raise VerifyError(local, problems, "cannot publish")
        sizes = {rel: (local / rel).stat().st_size for rel in files}

        def hash_one(rel):
            from sidp_data.store import file_sha256

            return sizes[rel], (rel, file_sha256(local / rel, STREAM_CHUNK))

        pairs = _parallel(hash_one, files, workers or _default_workers(False), progress, sum(sizes.values()))
        entries = {rel: (sizes[rel], sha) for rel, sha in pairs}
        man = write_manifest(local, entries)
        _make_read_only(local, [*files, MANIFEST])
    return PublishReport(local, False, len(entries), man.total_bytes, man.sha256, removed, time.perf_counter() - t0)


def _publish_copy(src: Path, dest: Path, *, overwrite: bool, workers, progress) -> PublishReport:
    _check_dest(dest, overwrite)
    partial = dest.with_name(f"{dest.name}.partial-{uuid.uuid4().hex[:8]}")
    try:
        # The source's lock keeps stages out while it is copied.
        with store_lock(src, stage="publish --to", check_writable=False):
            if not (src / layout.STORE_JSON).is_file():
                Store.open(src)  # raises the usual message
            shutil.copytree(src, partial, ignore=shutil.ignore_patterns(layout.LOCK_FILE), symlinks=True)
        rep = publish(partial, workers=workers, progress=progress)
        _replace_into(partial, dest)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    rep.root = dest
    return rep


def _check_dest(dest: Path, overwrite: bool) -> None:
    if dest.exists():
        if not dest.is_dir():
            raise StoreError(dest, "exists and is not a folder")
        if (dest / layout.STORE_JSON).is_file():
            if not overwrite:
                raise StoreError(dest, "already holds a store (use --overwrite to replace it)")
        elif any(dest.iterdir()):
            raise StoreError(dest, f"is a non-empty folder that is not a store (no {layout.STORE_JSON}); refusing to write into it")


def _replace_into(partial: Path, dest: Path) -> None:
    if dest.exists():
        old = dest.with_name(f"{dest.name}.old-{uuid.uuid4().hex[:8]}")
        is_store = (dest / layout.STORE_JSON).is_file()
        with store_lock(dest, stage="replace", check_writable=False) if is_store else contextlib.nullcontext():
            os.replace(dest, old)
            os.replace(partial, dest)
        shutil.rmtree(old, ignore_errors=True)
    else:
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(partial, dest)


# -- verify ------------------------------------------------------------------------------
def _scene_of(rel: str) -> str | None:
    """The scene a store file belongs to, or None for root-level files."""
    parts = rel.split("/")
    if parts[0] == layout.SCENES_DIR and len(parts) > 2:
        return parts[1]
    if parts[0] == GOALS_DIR and len(parts) == 2 and parts[1].endswith(".parquet"):
        return parts[1][: -len(".parquet")]
    return None


def _select(rels, scenes: list[str] | None) -> list[str]:
    if scenes is None:
        return sorted(rels)
    keep = set(scenes)
    return sorted(r for r in rels if _scene_of(r) is None or _scene_of(r) in keep)


def verify(location, *, scenes: list[str] | None = None, storage_options: dict | None = None,
           workers: int | None = None, progress=None) -> VerifyReport:
    """Check a store (folder or fsspec URL) against its manifest and its schemas.

    Every manifest entry (of ``scenes`` and the root files, when given) is read and
    hashed; missing files, size or sha256 mismatches, files the manifest does not list
    (where the location can be listed: not over HTTP) and ``check_contents`` problems
    are returned as ``Problem``s, each naming its path. Raises only when there is no
    store to check.
    """
    t0 = time.perf_counter()
    loc = _Location(location, storage_options)
    man = loc.manifest()
    problems: list[Problem] = []
    if man is None:
        reason = loc.missing_reason()
        if loc.local is None or not (loc.local / layout.STORE_JSON).is_file():
            raise StoreError(loc.url, reason)
        problems.append(Problem(MANIFEST, reason))
    if scenes is not None:
        try:
            known = Store.open(location, storage_options=storage_options, verify_reads=False).scenes
        except StoreError:
            known = None
        for sid in scenes:
            if known is not None and sid not in known:
                raise StoreError(loc.url, f"no scene '{sid}' (has: {', '.join(known) or 'none'})")
    entries = man.entries if man is not None else {}
    selected = _select(entries, scenes)

    def check_one(rel):
        size, sha = entries[rel]
        try:
            with remote_errors(loc.where(rel)):
                try:
                    why = _check_stream(loc.chunks(rel, size), size, sha)
                except FileNotFoundError:
                    why = MISSING
        except StoreError as exc:
            why = exc.problem
        return size, (Problem(rel, why) if why else None)

    workers = workers or _default_workers(loc.local is None)
    found = _parallel(check_one, selected, workers, progress, sum(entries[r][0] for r in selected))
    problems += [p for p in found if p is not None]
    listing = loc.list_files()
    if man is not None and listing is not None:
        for rel in _select(set(listing) - set(entries) - {MANIFEST, layout.LOCK_FILE, PULL_STATE}, scenes):
            problems.append(Problem(rel, "not in the manifest (added after publishing)"))
    try:
        store = Store.open(location, storage_options=storage_options, verify_reads=False)
        files = set(entries) if man is not None else set(listing or [])
        content = check_contents(store, scenes=scenes, files=files)
    except StoreError as exc:
        content = [Problem(exc.path or loc.url, exc.problem)]
    # A file already named (missing, changed) is not named again for what follows from it.
    named = {p.path for p in problems} | {str(loc.where(p.path)) for p in problems}
    problems += [p for p in content if p.path not in named]
    n_bytes = sum(entries[r][0] for r in selected)
    return VerifyReport(loc.url, problems, len(selected), n_bytes, time.perf_counter() - t0,
                        man.sha256 if man is not None else None)


# -- pull --------------------------------------------------------------------------------
def _open_source(location, storage_options, expect_manifest_sha256=None) -> tuple[_Location, Manifest, dict]:
    """The source's location, manifest and header (read through the manifest), after the
    format-version check: nothing large is read from a store we would refuse."""
    from sidp_data.store import _parse_header

    loc = _Location(location, storage_options)
    man = loc.manifest()
    if man is None:
        raise StoreError(loc.url, loc.missing_reason())
    if expect_manifest_sha256 and man.sha256 != expect_manifest_sha256.lower():
        raise StoreError(loc.where(MANIFEST), f"manifest sha256 is {man.sha256}, expected {expect_manifest_sha256}")
    raw = loc.read(layout.STORE_JSON)
    why = _check_stream([raw], *man.entries[layout.STORE_JSON])
    if why:
        raise StoreError(loc.where(layout.STORE_JSON), why)
    return loc, man, _parse_header(raw, loc.where(layout.STORE_JSON))


def _fetch_file(loc: _Location, rel: str, size: int, sha: str, dest_root: Path):
    """Bring one file into ``dest_root`` verified: kept if already there with the right
    hash (resume), else streamed into ``<name>.sidp-part`` while hashed, and renamed."""
    from sidp_data.store import file_sha256

    final = dest_root / rel
    if final.is_file() and final.stat().st_size == size and file_sha256(final, STREAM_CHUNK) == sha:
        return "skipped", 0, None
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(final.name + PART_SUFFIX)
    try:
        with remote_errors(loc.where(rel)):
            with open(tmp, "wb") as out:
                try:
                    why = _check_stream(loc.chunks(rel, size), size, sha, out.write)
                except FileNotFoundError:
                    why = MISSING
    except StoreError as exc:
        why = exc.problem
    if why:
        tmp.unlink(missing_ok=True)
        return "failed", 0, Problem(str(loc.where(rel)), why)
    os.replace(tmp, final)
    return "fetched", size, None


def _rewrite_for_scenes(partial: Path, header: dict, keep: list[str], source: str, man: Manifest,
                        selected: list[str]) -> dict[str, bytes]:
    """Root files of a partial pull: each root Parquet table with a ``scene_id`` column
    filtered to ``keep``, and the header listing only those scenes (with ``derived_from``)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    out = {}
    for rel in selected:
        if "/" in rel or not rel.endswith(".parquet"):
            continue
        table = pq.read_table(partial / rel)
        if "scene_id" not in table.column_names:
            continue
        table = table.filter(pc.is_in(table["scene_id"], value_set=pa.array(keep, pa.string())))
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        out[rel] = sink.getvalue().to_pybytes()
    new = dict(header)
    new["scenes"] = [s for s in header.get("scenes", []) if s in set(keep)]
    new["derived_from"] = {"url": source, "manifest_sha256": man.sha256, "scenes": new["scenes"],
                           "pulled_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    out[layout.STORE_JSON] = (json.dumps(new, indent=2, default=str) + "\n").encode()
    return out


def pull(location, dest, *, scenes: list[str] | None = None, storage_options: dict | None = None,
         overwrite: bool = False, workers: int | None = None, progress=None,
         expect_manifest_sha256: str | None = None) -> TransferReport:
    """Copy a published store (fsspec URL or folder) to the local folder ``dest``.

    Works in ``<dest>.partial``: each file streams in and is hashed as it lands; a file
    already there with its manifest hash is kept, so running the same pull again after
    an interruption resumes it. A file that differs from the manifest stops the pull
    (``VerifyError`` naming it) before anything opens as a store. ``store.json`` and the
    manifest are written last, then the folder is renamed to ``dest``.
    ``scenes``: only those scenes, as a valid smaller store (see ``_rewrite_for_scenes``).
    ``expect_manifest_sha256``: refuse unless the manifest is exactly this publication.
    """
    t0 = time.perf_counter()
    dest = Path(dest)
    loc, man, header = _open_source(location, storage_options, expect_manifest_sha256)
    if scenes is not None:
        scenes = list(dict.fromkeys(scenes))
        unknown = [s for s in scenes if s not in header.get("scenes", [])]
        if unknown:
            raise StoreError(loc.url, f"no scene {', '.join(repr(s) for s in unknown)} (has: {', '.join(header.get('scenes', []))})")
    _check_dest(dest, overwrite)
    partial = dest.with_name(f"{dest.name}.partial")
    if partial.exists() and not partial.is_dir():
        raise StoreError(partial, "exists and is not a folder")
    partial.mkdir(parents=True, exist_ok=True)
    with store_lock(partial, stage="pull", check_writable=False):
        # Until the end the folder holds no store.json: it never opens as a store, and
        # this file says what it is (Store.open names it an interrupted pull).
        (partial / layout.STORE_JSON).unlink(missing_ok=True)
        (partial / MANIFEST).unlink(missing_ok=True)
        _write_atomic(partial / PULL_STATE, json.dumps({
            "source": loc.url, "manifest_sha256": man.sha256, "scenes": scenes, "pid": os.getpid(),
            "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}).encode())
        selected = _select(man.entries, scenes)
        body = [r for r in selected if r != layout.STORE_JSON]
        total = sum(man.entries[r][0] for r in body)
        def fetch(rel):
            res = _fetch_file(loc, rel, *man.entries[rel], partial)
            return res[1], res

        results = _parallel(fetch, body, workers or _default_workers(loc.local is None), progress, total)
        problems = [res[2] for res in results if res[2] is not None]
        if problems:
            raise VerifyError(loc.url, problems, f"pull stopped ({partial} kept: run the pull again to resume)")
        entries = {r: man.entries[r] for r in selected}
        if scenes is not None:
            rewritten = _rewrite_for_scenes(partial, header, scenes, loc.url, man, selected)
        else:
            rewritten = {layout.STORE_JSON: loc.read(layout.STORE_JSON)}
            if _check_stream([rewritten[layout.STORE_JSON]], *man.entries[layout.STORE_JSON]):
                raise StoreError(loc.where(layout.STORE_JSON), "sha256 differs from the manifest (changed after publishing)")
        for rel, data in sorted(rewritten.items(), key=lambda kv: kv[0] == layout.STORE_JSON):
            _write_atomic(partial / rel, data)  # store.json last of the store's files
            entries[rel] = (len(data), hashlib.sha256(data).hexdigest())
        # Anything else in the folder (an earlier pull of other scenes, stray part files) goes.
        for rel in set(local_files(partial)) - set(entries):
            (partial / rel).unlink()
        _remove_empty_dirs(partial)
        if scenes is None:
            raw = loc.read(MANIFEST)
            if hashlib.sha256(raw).hexdigest() != man.sha256:
                raise StoreError(loc.where(MANIFEST), "the manifest changed during the pull (republished?): pull again")
            _write_atomic(partial / MANIFEST, raw)  # byte-identical: the same publication
            new_sha = man.sha256
        else:
            new_sha = write_manifest(partial, entries).sha256
        _make_read_only(partial, [*entries, MANIFEST])
        (partial / PULL_STATE).unlink()
        (partial / layout.LOCK_FILE).unlink(missing_ok=True)  # ours: leave no lock in the store
        _replace_into(partial, dest)
    n_fetched = sum(1 for r in results if r[0] == "fetched")
    return TransferReport(loc.url, str(dest), len(entries), sum(e[0] for e in entries.values()), n_fetched,
                          sum(r[1] for r in results), sum(1 for r in results if r[0] == "skipped"),
                          time.perf_counter() - t0, new_sha, scenes if scenes is not None else list(header.get("scenes", [])))


def _remove_empty_dirs(root: Path) -> None:
    for dirpath, dirnames, filenames in os.walk(root, topdown=False):
        d = Path(dirpath)
        if d != root and not any(d.iterdir()):
            d.rmdir()


# -- push --------------------------------------------------------------------------------
def push(store, url, *, overwrite: bool = False, storage_options: dict | None = None, workers: int | None = None,
         progress=None) -> TransferReport:
    """Upload a published local store to an fsspec URL (s3://, gs://, file://, a folder).

    The store's schemas are checked first; every file is hashed as it is read for the
    upload and a mismatch stops the push before the header and manifest are written, so
    the remote never holds a store that opens. The manifest goes last. A URL that
    already holds a store is refused unless ``overwrite``: then its manifest is removed
    first (readers stop seeing a store), files the new store lacks are deleted, and the
    new header and manifest go last. A local destination is written like a pull.
    """
    t0 = time.perf_counter()
    local, _ = split_location(store)
    if local is None:
        raise StoreError(str(store), "push uploads a local store; pull it first")
    src = Store.open(local)
    man = src.manifest()
    if man is None:
        raise StoreError(local, f"not published (no {MANIFEST}): run `sidp-data store publish {local}` first")
    problems = check_contents(src, files=set(man.entries))
    if problems:
        raise VerifyError(local, problems, "refusing to push")
    dest_local, dest_url = split_location(url)
    if dest_local is not None:
        return pull(local, dest_local, overwrite=overwrite, workers=workers, progress=progress)
    fs, root = open_fs(dest_url, storage_options)
    if _is_http(fs):
        raise StoreError(dest_url, "http(s):// is read-only here; push to s3://, gs:// or a folder, and serve that")
    with remote_errors(dest_url):
        protocols = fs.protocol if isinstance(fs.protocol, (tuple, list)) else (fs.protocol,)
        if set(protocols) & {"s3", "s3a", "gs", "gcs"}:
            bucket = root.split("/", 1)[0]
            if not fs.exists(bucket):
                raise StoreError(dest_url, f"bucket '{bucket}' does not exist")
        fs.invalidate_cache(root)
        existing = {p[len(root) + 1:] for p in fs.find(root)}
        holds = bool({MANIFEST, layout.STORE_JSON} & existing)
        if holds and not overwrite:
            raise StoreError(dest_url, "already holds a store (use --overwrite to replace it)")
        if existing and not overwrite:
            raise StoreError(dest_url, f"holds {len(existing)} files but no store (an interrupted push?); "
                                       "use --overwrite to replace them")
        # Header and manifest go first: from here until the new manifest lands, the URL
        # holds no store, never a mix of two that opens.
        for name in (MANIFEST, layout.STORE_JSON):
            if name in existing:
                fs.rm_file(f"{root}/{name}")
        if not (set(protocols) & {"s3", "s3a", "gs", "gcs"}):
            fs.makedirs(root, exist_ok=True)

    def upload(rel):
        size, sha = man.entries[rel]
        target = f"{root}/{rel}"
        with remote_errors(f"{dest_url}/{rel}"):
            if size <= WHOLE_FILE_MAX:
                data = (local / rel).read_bytes()
                why = _check_stream([data], size, sha)
                if not why:
                    fs.pipe_file(target, data)
            else:
                with fs.open(target, "wb", block_size=max(STREAM_CHUNK, 8 << 20)) as out:
                    why = _check_stream(_local_chunks(local / rel), size, sha, out.write)
                if why:
                    fs.rm_file(target)
        return size, (Problem(str(local / rel), why) if why else None)

    body = sorted(r for r in man.entries if r != layout.STORE_JSON)
    results = _parallel(upload, body, workers or REMOTE_WORKERS, progress, sum(man.entries[r][0] for r in body))
    problems = [p for p in results if p is not None]
    if problems:
        raise VerifyError(local, problems, f"push stopped before the manifest ({dest_url} holds no store)")
    with remote_errors(dest_url):
        stale = sorted(existing - set(man.entries) - {MANIFEST})
        if stale:
            fs.rm([f"{root}/{r}" for r in stale])
        _, problem = upload(layout.STORE_JSON)
        if problem is not None:
            raise VerifyError(local, [problem], f"push stopped before the manifest ({dest_url} holds no store)")
        fs.pipe_file(f"{root}/{MANIFEST}", (local / MANIFEST).read_bytes())
        fs.invalidate_cache(root)
    return TransferReport(str(local), dest_url, len(man.entries), man.total_bytes, len(man.entries), man.total_bytes, 0,
                          time.perf_counter() - t0, man.sha256, src.scenes)


def _local_chunks(path: Path):
    with open(path, "rb") as fh:
        while chunk := fh.read(STREAM_CHUNK):
            yield chunk


if __name__ == "__main__":
    if "--write-schema" in sys.argv:
        print(f"wrote {write_manifest_schema_file()}")
    else:
        print(json.dumps(manifest_schema_json(), indent=2))
