"""Pipelines: one declarative recipe from raw episodes to a published store, run per scene
on a local process pool or on Ray.

A recipe (``pipelines/*.toml``) names the stages by their command names and gives each
its config; it never holds code (read with ``tomllib``, every key checked against the
stage's config dataclass)::

    [pipeline]          name, store, work_dir (paths relative to the recipe file)
    [synth]             SynthConfig fields, + out_dir            (or, for real data, no [synth] and
    [import-episodes]   ImportConfig fields, + root, groups, scenes   root = the InternData-N1 download)
    [build-esdf]        MapsConfig fields                        (optional: omit to stop after import)
    [sample-goals]      GoalConfig fields; mix = {easy = 0.4, ...}, bins_m = {easy = [1, 3], hard = [6, inf]}
    [publish]           allow_partial = false

How a run goes (``run_pipeline``):

1. ``synth`` (if given) writes the raw data once, in the driver, into ``out_dir`` (default
   ``work_dir/synth``); a marker with its config hash makes a re-run skip it. Synth scene k
   depends only on (seed, k), so a scene's raw data is the same however it is later built.
2. One task per scene (``run_scene``, a plain top-level function: the process pool and Ray
   run the same code). A task builds its scene as a one-scene store in
   ``work_dir/scenes/<scene_id>/`` (import with ``scenes=[scene_id]``, build-esdf,
   sample-goals), writes only there, and writes ``done.json`` with the scene's config hash
   last. A task whose ``done.json`` matches the hash is skipped: an interrupted run resumes.
3. The driver merges the scenes that succeeded, in scene-id order, into a new store next
   to the target: scene groups and ``goals/<scene_id>.parquet`` are hard-linked (copied
   across file systems), ``scenes.parquet`` and ``starts.parquet`` are concatenated,
   ``store.json`` records every stage's config; ``share.publish`` checks it and writes the
   manifest, and only then is it renamed into place. With failed scenes nothing is
   published unless ``allow_partial``; then ``store.json`` names the missing scenes.

Everything a scene's bytes depend on is in its task (the scene id, its source folder and
the stage configs), so the pool and Ray give byte-identical scene data.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
import tomllib
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from sidp_data.errors import SidpError, StoreError

DONE_JSON = "done.json"  # in work_dir/scenes/<scene_id>/, written last by a finished task
SYNTH_MARKER = ".sidp-synth.json"  # in the synth out_dir, written last by the synth stage
RUN_JSON = "run.json"  # in work_dir: the last run's per-scene outcome
SCENES_WORK = "scenes"  # work_dir/scenes/<scene_id>/: one-scene stores
RAY_EXTRA_HINT = "the ray executor needs the 'ray' extra: pip install 'sidp[ray]'"
EXECUTORS = ("local", "ray")

# Recipe sections, named as the CLI commands (and store.json stages) they configure.
SEC_PIPELINE, SEC_SYNTH, SEC_IMPORT, SEC_ESDF, SEC_GOALS, SEC_PUBLISH = (
    "pipeline", "synth", "import-episodes", "build-esdf", "sample-goals", "publish")
SECTIONS = (SEC_PIPELINE, SEC_SYNTH, SEC_IMPORT, SEC_ESDF, SEC_GOALS, SEC_PUBLISH)
# Keys of a section that are not fields of its stage's config dataclass.
PIPELINE_KEYS = {"name": str, "store": str, "work_dir": str}
PUBLISH_KEYS = {"allow_partial": bool}
SYNTH_EXTRA_KEYS = {"out_dir": str}
IMPORT_EXTRA_KEYS = {"root": str, "groups": list, "scenes": list}
PATH_FIELDS = {(SEC_IMPORT, "mesh_root")}  # config fields that are paths (relative to the recipe)


class RecipeError(SidpError):
    """A recipe that cannot run: ``<recipe>: [section] key: problem``."""


# -- recipes -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Recipe:
    """A loaded, validated recipe: every path absolute, every stage config built.

    ``synth`` None means the source is a download at ``source_root``; ``maps``/``goals``
    None mean the recipe stops before that stage."""

    path: Path
    name: str
    store: Path
    work_dir: Path
    source_root: Path
    import_cfg: object  # ingest.ImportConfig
    synth: object | None = None  # synth.SynthConfig
    maps: object | None = None  # maps.MapsConfig
    goals: object | None = None  # goals.GoalConfig
    groups: tuple[str, ...] = ()  # only scenes of these groups (empty: all)
    scenes: tuple[str, ...] = ()  # only these scene ids (empty: all)
    allow_partial: bool = False

    @property
    def stages(self) -> list[str]:
        names = [SEC_SYNTH] if self.synth is not None else []
        names.append(SEC_IMPORT)
        names += [s for s, c in ((SEC_ESDF, self.maps), (SEC_GOALS, self.goals)) if c is not None]
        return [*names, SEC_PUBLISH]

    def stage_configs(self) -> dict[str, dict]:
        """The resolved config of every stage, JSON-ready (what the config hash covers)."""
        cfgs = {}
        if self.synth is not None:
            cfgs[SEC_SYNTH] = _jsonable(asdict(self.synth))
        cfgs[SEC_IMPORT] = {**_jsonable(asdict(self.import_cfg)), "root": str(self.source_root),
                            "groups": list(self.groups), "scenes": list(self.scenes)}
        if self.maps is not None:
            cfgs[SEC_ESDF] = _jsonable(asdict(self.maps))
        if self.goals is not None:
            cfgs[SEC_GOALS] = _jsonable(asdict(self.goals))
        return cfgs

    def with_paths(self, *, store: Path | None = None, work_dir: Path | None = None) -> "Recipe":
        """The same recipe writing elsewhere (CLI ``--store`` / ``--work-dir``)."""
        new = dataclasses.replace(self, store=Path(store).resolve() if store else self.store)
        if work_dir:
            new = dataclasses.replace(new, work_dir=Path(work_dir).resolve())
            if self.synth is not None and self.source_root == self.work_dir / "synth":
                new = dataclasses.replace(new, source_root=new.work_dir / "synth")  # the default [synth] out_dir moves along
        return new


def _jsonable(d: dict) -> dict:
    # Tuples become lists and inf stays inf (json writes Infinity), as the stages record it.
    return json.loads(json.dumps(d))


def _type_name(default) -> str:
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string",
            tuple: "an array", list: "an array"}.get(type(default), type(default).__name__)


def _deep_tuple(v):
    return tuple(_deep_tuple(x) for x in v) if isinstance(v, list) else v


def _check_type(value, default, err: Callable[[str], RecipeError]):
    """Value as the config field wants it, judged by the field's default (TOML arrays ->
    tuples, integers accepted for floats). Fields defaulting to None take any TOML value;
    their dataclass checks them."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, (tuple, list)):
        ok = isinstance(value, list)
        value = _deep_tuple(value) if ok else value
    else:
        ok, value = True, _deep_tuple(value)
    if not ok:
        raise err(f"must be {_type_name(default)}, got {value!r}")
    return value


def _goal_tables(key: str, value, err):
    """GoalConfig's mix and bins_m are TOML tables: mix = {easy = 0.4, ...},
    bins_m = {easy = [1.0, 3.0], hard = [6.0, inf]} (TOML has inf)."""
    if not isinstance(value, dict):
        raise err("must be a table, e.g. {easy = 0.4, medium = 0.4, hard = 0.2}" if key == "mix"
                  else "must be a table, e.g. {easy = [1.0, 3.0], medium = [3.0, 6.0], hard = [6.0, inf]}")
    out = []
    for name, v in value.items():
        if key == "mix":
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise err(f"weight of '{name}' must be a number, got {v!r}")
            out.append((name, float(v)))
        else:
            if (not isinstance(v, list) or len(v) != 2
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)):
                raise err(f"bin '{name}' must be [lo_m, hi_m], got {v!r}")
            out.append((name, float(v[0]), float(v[1])))
    return tuple(out)


def _build_config(cls, section: str, table: dict, extra: dict[str, type], where: Path, base: Path):
    """``cls(**fields)`` from a recipe table; returns (config, extra values)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs, extras = {}, {}
    for key, value in table.items():
        def err(problem, key=key):
            return RecipeError(where, f"[{section}] {key}: {problem}")

        if key in extra:
            want = extra[key]
            if not isinstance(value, want) or (want is list and not all(isinstance(x, str) for x in value)):
                raise err(f"must be {'an array of strings' if want is list else _type_name(want())}, got {value!r}")
            extras[key] = value
            continue
        if key not in fields:
            known = ", ".join([*fields, *extra])
            raise err(f"unknown key (known: {known})")
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if cls.__name__ == "GoalConfig" and key in ("mix", "bins_m"):
            value = _goal_tables(key, value, err)
        else:
            value = _check_type(value, default, err)
        if (section, key) in PATH_FIELDS and value is not None:
            value = str(_resolve(base, value))
        kwargs[key] = value
    try:
        return cls(**kwargs), extras
    except (ValueError, TypeError) as exc:
        raise RecipeError(where, f"[{section}] {exc}") from None


def _resolve(base: Path, p: str) -> Path:
    q = Path(p).expanduser()
    return (q if q.is_absolute() else base / q).resolve()


def load_recipe(path) -> Recipe:
    """Read and validate a recipe. Any problem is one ``RecipeError`` line naming the file,
    the section and the key. ``path`` may omit ``.toml`` (``pipelines/demo``)."""
    from sidp_data.goals import GoalConfig
    from sidp_data.ingest import ImportConfig
    from sidp_data.maps import MapsConfig
    from sidp_data.synth import SynthConfig

    path = Path(path)
    if not path.is_file() and path.suffix != ".toml" and path.with_suffix(".toml").is_file():
        path = path.with_suffix(".toml")
    if not path.is_file():
        raise RecipeError(path, "no such recipe file")
    path = path.resolve()
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RecipeError(path, f"not valid TOML ({exc})") from None
    for sec, value in doc.items():
        if sec not in SECTIONS:
            raise RecipeError(path, f"[{sec}]: unknown section (known: {', '.join(SECTIONS)})")
        if not isinstance(value, dict):
            raise RecipeError(path, f"{sec}: must be a [section], got {value!r}")
    base = path.parent

    def plain(sec: str, keys: dict[str, type]) -> dict:
        table = doc.get(sec, {})
        for key, value in table.items():
            if key not in keys:
                raise RecipeError(path, f"[{sec}] {key}: unknown key (known: {', '.join(keys)})")
            if not isinstance(value, keys[key]):
                raise RecipeError(path, f"[{sec}] {key}: must be {_type_name(keys[key]())}, got {value!r}")
        return table

    pipe = plain(SEC_PIPELINE, PIPELINE_KEYS)
    publish = plain(SEC_PUBLISH, PUBLISH_KEYS)
    if "store" not in pipe:
        raise RecipeError(path, f"[{SEC_PIPELINE}] store: missing (the folder of the store to publish)")
    store = _resolve(base, pipe["store"])
    work_dir = _resolve(base, pipe["work_dir"]) if "work_dir" in pipe else store.with_name(f"{store.name}.work")

    synth = None
    synth_out = None
    if SEC_SYNTH in doc:
        synth, extras = _build_config(SynthConfig, SEC_SYNTH, doc[SEC_SYNTH], SYNTH_EXTRA_KEYS, path, base)
        synth_out = _resolve(base, extras["out_dir"]) if "out_dir" in extras else work_dir / "synth"
    imp, extras = _build_config(ImportConfig, SEC_IMPORT, doc.get(SEC_IMPORT, {}), IMPORT_EXTRA_KEYS, path, base)
    if synth is not None:
        if "root" in extras:
            raise RecipeError(path, f"[{SEC_IMPORT}] root: not with [{SEC_SYNTH}] (the synth output is the source)")
        root = synth_out
    elif "root" in extras:
        root = _resolve(base, extras["root"])
    else:
        raise RecipeError(path, f"[{SEC_IMPORT}] root: missing (the InternData-N1 download), or add a [{SEC_SYNTH}] section")
    maps = goals = None
    if SEC_ESDF in doc:
        maps, _ = _build_config(MapsConfig, SEC_ESDF, doc[SEC_ESDF], {}, path, base)
    if SEC_GOALS in doc:
        if maps is None:
            raise RecipeError(path, f"[{SEC_GOALS}]: needs a [{SEC_ESDF}] section (goals are sampled on its navigation maps)")
        goals, _ = _build_config(GoalConfig, SEC_GOALS, doc[SEC_GOALS], {}, path, base)
    return Recipe(path=path, name=pipe.get("name", path.stem), store=store, work_dir=work_dir, source_root=root,
                  import_cfg=imp, synth=synth, maps=maps, goals=goals, groups=tuple(extras.get("groups", ())),
                  scenes=tuple(extras.get("scenes", ())), allow_partial=bool(publish.get("allow_partial", False)))


# -- scenes ------------------------------------------------------------------------------
_NOT_SCENE_DIRS = {"data", "videos", "meta", "images"}


def _is_v05_scene(d: Path) -> bool:
    return (d / "meta").is_dir() and (d / "data" / "chunk-000").is_dir()


def _is_v01_scene(d: Path) -> bool:
    try:
        return any(c.is_dir() and (c / "data" / "chunk-000").is_dir() and not (c / "meta").is_dir() for c in d.iterdir())
    except OSError:
        return False


def list_scenes(root: Path, *, max_depth: int = 4) -> list[tuple[str, Path]]:
    """``(scene_id, scene_folder)`` of every scene under an InternData-N1 root (or a
    group folder, a scene folder, a ``synth`` output), sorted by id.

    Folders only: no parquet is read and no frame folder is listed, so listing thousands
    of scenes is cheap and a broken scene fails its own task, not the listing."""
    from sidp_data import interndata as idn

    root = Path(root)
    if not root.is_dir():
        raise SidpError(root, "source folder does not exist" if not root.exists() else "source is not a folder")
    if (root / "data" / "chunk-000").is_dir() or _is_v05_scene(root) or _is_v01_scene(root):
        # One scene (v0.5 or v0.1) or one v0.1 trajectory: the reader knows its id.
        return [(sc.scene_id, root) for sc in idn.discover(root)]
    found: dict[str, Path] = {}

    def walk(d: Path, depth: int):
        try:
            children = sorted(c for c in d.iterdir() if c.is_dir() and not c.name.startswith("."))
        except OSError:
            return
        for c in children:
            if c.name in _NOT_SCENE_DIRS:
                continue
            if _is_v05_scene(c) or _is_v01_scene(c):
                sid = idn.scene_id_for(c.parent.name, c.name)
                if sid in found:
                    raise SidpError(c, f"scene id '{sid}' also names {found[sid]}")
                found[sid] = c
            elif depth < max_depth:
                walk(c, depth + 1)

    walk(root, 1)
    if not found:
        raise SidpError(root, "no InternData-N1 scenes found (expected <group>/<scene>/data/chunk-000/episode_*.parquet)")
    return sorted(found.items())


# -- per-scene tasks ---------------------------------------------------------------------
@dataclass(frozen=True)
class SceneTask:
    """Everything one scene's build depends on; picklable (process pool, Ray)."""

    scene_id: str
    source_dir: str  # the scene's own folder: a task never lists the whole download
    out_dir: str  # work_dir/scenes/<scene_id>: the one-scene store this task writes
    import_cfg: object
    maps: object | None
    goals: object | None
    config_sha256: str  # of everything above and the tool version: done.json must match it to skip


@dataclass
class SceneResult:
    scene_id: str
    status: str  # built | skipped | failed
    reason: str = ""  # one line, for failed
    seconds: float = 0.0
    n_starts: int = 0
    n_goals: int = 0
    warnings: list[str] = field(default_factory=list)


def scene_config(scene_id: str, source_dir: Path, recipe: Recipe) -> dict:
    """What a scene's bytes depend on: its hash decides whether a finished scene is reused."""
    from sidp_data import __version__, layout

    cfg = recipe.stage_configs()
    cfg[SEC_IMPORT] = {k: v for k, v in cfg[SEC_IMPORT].items() if k not in ("root", "groups", "scenes")}
    return {"scene_id": scene_id, "source_dir": str(source_dir), "tool_version": __version__,
            "format_version": layout.FORMAT_VERSION, **cfg}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def _read_done(out_dir: Path) -> dict | None:
    try:
        return json.loads((out_dir / DONE_JSON).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def _clear_scene_dir(out: Path) -> None:
    """Remove what an earlier (killed or outdated) build of this scene left."""
    shutil.rmtree(out, ignore_errors=True)
    for p in out.parent.glob(f"{out.name}.partial-*"):  # StoreBuilder's staging sibling
        shutil.rmtree(p, ignore_errors=True)


def run_scene(task: SceneTask) -> SceneResult:
    """Build one scene into ``task.out_dir`` (import, then build-esdf, then sample-goals on
    that one-scene store), or skip it when its ``done.json`` holds the same config hash.

    Never raises for a bad scene: ``SidpError`` gives its one line, any other exception
    its type and first line. (``KeyboardInterrupt``/``SystemExit`` do propagate: a stopped
    run stops.)"""
    import warnings as _warnings

    from sidp_data.goals import sample_goals
    from sidp_data.ingest import import_episodes
    from sidp_data.maps import build_esdf

    _warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
    t0 = time.perf_counter()
    out = Path(task.out_dir)
    done = _read_done(out)
    if done is not None and done.get("config_sha256") == task.config_sha256:
        return SceneResult(task.scene_id, "skipped", seconds=time.perf_counter() - t0,
                           n_starts=int(done.get("n_starts", 0)), n_goals=int(done.get("n_goals", 0)))
    try:
        _clear_scene_dir(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        rep = import_episodes(task.source_dir, out, task.import_cfg, scenes=[task.scene_id])
        warns = list(rep.warnings)
        n_goals = 0
        if task.maps is not None:
            build_esdf(out, task.maps, scenes=[task.scene_id])
        if task.goals is not None:
            g = sample_goals(out, task.goals, scenes=[task.scene_id])
            warns += g.warnings
            n_goals = sum(len(sg.rows) for sg in g.scenes.values())
        seconds = time.perf_counter() - t0
        record = {"scene_id": task.scene_id, "config_sha256": task.config_sha256, "seconds": seconds,
                  "n_starts": rep.starts, "n_goals": n_goals, "warnings": warns}
        # Written last, atomically: its presence says the scene is complete.
        tmp = out / f".{DONE_JSON}.{uuid.uuid4().hex[:8]}"
        tmp.write_text(json.dumps(record, indent=1) + "\n")
        os.replace(tmp, out / DONE_JSON)
        return SceneResult(task.scene_id, "built", seconds=seconds, n_starts=rep.starts, n_goals=n_goals, warnings=warns)
    except SidpError as err:
        reason = str(err)
    except Exception as exc:  # noqa: BLE001 - a bad scene must not stop the others
        reason = _first_line(exc)
    return SceneResult(task.scene_id, "failed", reason=reason, seconds=time.perf_counter() - t0)


# -- executors ---------------------------------------------------------------------------
CRASH_REASON = "worker process died (killed, out of memory, or a crash in native code)"


def _run_local(tasks: list[SceneTask], workers: int, emit: Callable[[SceneResult], None], fn=None) -> None:
    """A spawn process pool (fork would copy zarr's and Open3D's threads). If a worker dies,
    the pool breaks for every scene in flight; the rest is then run one scene at a time until
    a scene kills its worker again (that scene is the one reported), then in parallel again."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    fn = fn or run_scene  # a top-level function (the spawned workers import it)
    ctx = multiprocessing.get_context("spawn")
    queue = list(tasks)
    isolate = False
    while queue:
        pool = ProcessPoolExecutor(max_workers=1 if isolate else max(1, min(workers, len(queue))), mp_context=ctx)
        clean = False
        try:
            if isolate:
                while queue:
                    task = queue[0]
                    try:
                        res = pool.submit(fn, task).result()
                    except BrokenProcessPool:
                        queue.pop(0)
                        emit(SceneResult(task.scene_id, "failed", reason=CRASH_REASON))
                        isolate = False  # found it: the rest runs in parallel again, in a new pool
                        break
                    queue.pop(0)
                    emit(res)
            else:
                futs = {pool.submit(fn, t): t for t in queue}
                for fut in as_completed(futs):
                    try:
                        res = fut.result()
                    except BrokenProcessPool:
                        isolate = True
                        continue
                    queue.remove(futs[fut])
                    emit(res)
            clean = True
        finally:
            pool.shutdown(wait=clean, cancel_futures=True)


def _ray_module():
    try:
        import ray
    except ImportError:
        raise SidpError(None, RAY_EXTRA_HINT) from None
    return ray


def _run_ray(tasks: list[SceneTask], workers: int, address: str | None, emit: Callable[[SceneResult], None]) -> None:
    """One Ray task per scene, the same ``run_scene``. Without ``address`` a local Ray
    instance with ``workers`` CPUs is started (and stopped); ``address`` ("auto",
    "ray://head:10001") joins a cluster, whose nodes must see the source and work_dir
    at the same paths (a shared file system) and have sidp installed."""
    ray = _ray_module()
    started = False
    if not ray.is_initialized():
        opts = dict(include_dashboard=False, log_to_driver=False)
        if address:
            ray.init(address=address, **opts)
        else:
            ray.init(num_cpus=workers, **opts)
        started = True
    # Retries cover a lost node or worker (a task is idempotent: it clears its folder first);
    # a scene that fails in Python returns its reason and is not retried.
    remote = ray.remote(num_cpus=1, max_retries=2)(run_scene)
    pending = {}
    try:
        pending = {remote.remote(t): t for t in tasks}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                task = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - RayTaskError, WorkerCrashedError, ...
                    res = SceneResult(task.scene_id, "failed", reason=f"ray: {_first_line(exc)}")
                emit(res)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


# -- synth stage -------------------------------------------------------------------------
def ensure_synth(cfg, out_dir: Path, progress: Callable[[str], None] | None = None) -> bool:
    """Write the synth data into ``out_dir`` unless it already holds this config's output
    (marker with the config hash). Built in a ``.partial`` sibling, renamed into place.
    Returns True when it generated."""
    from sidp_data.store import config_sha256
    from sidp_data.synth import synthesize

    out_dir = Path(out_dir)
    want = config_sha256(_jsonable(asdict(cfg)))
    marker = out_dir / SYNTH_MARKER
    if marker.is_file():
        try:
            if json.loads(marker.read_text()).get("config_sha256") == want:
                return False
        except (json.JSONDecodeError, UnicodeDecodeError):
            pass
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise SidpError(out_dir, f"is a non-empty folder the synth stage did not write (no {SYNTH_MARKER}); "
                                 "choose another [synth] out_dir or delete it")
    partial = out_dir.with_name(f"{out_dir.name}.partial-{uuid.uuid4().hex[:8]}")
    for p in out_dir.parent.glob(f"{out_dir.name}.partial-*"):
        shutil.rmtree(p, ignore_errors=True)  # a killed earlier synth
    try:
        synthesize(partial, cfg, progress=(lambda s, e: progress(f"synth: rendering {s} episode {e}")) if progress else None)
        (partial / SYNTH_MARKER).write_text(json.dumps({"config_sha256": want, "config": _jsonable(asdict(cfg))}) + "\n")
        if out_dir.exists():
            shutil.rmtree(out_dir)  # our own output of another config
        os.replace(partial, out_dir)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return True


# -- merge and publish -------------------------------------------------------------------
def _link_or_copy(src: str, dst: str) -> None:
    # Chunks are hard-linked (no second copy of thousands of scenes); metadata is copied,
    # since the store builder rewrites it. Every writer in sidp replaces files by rename,
    # so nothing written later into the work folder reaches the published store.
    if os.path.basename(src) != "zarr.json":
        try:
            os.link(src, dst)
            return
        except OSError:
            pass
    shutil.copy2(src, dst)


def _pipeline_stage(recipe: Recipe, hashes: dict[str, str], missing: list[str]) -> dict:
    from sidp_data.store import config_sha256

    return {"name": recipe.name, "recipe": str(recipe.path), "stages": recipe.stages,
            "scenes_sha256": config_sha256({"scenes": hashes, "missing": missing}), "missing_scenes": missing}


def _existing_store(store: Path) -> dict | None:
    """The header of the store at ``store`` (None if there is none)."""
    from sidp_data import layout

    p = store / layout.STORE_JSON
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def check_target(recipe: Recipe, overwrite: bool) -> None:
    """Fail before any work if the store folder holds something this recipe may not replace:
    a store another recipe (or a command) built, or a folder that is not a store."""
    header = _existing_store(recipe.store)
    if recipe.store.exists() and not recipe.store.is_dir():
        raise StoreError(recipe.store, "exists and is not a folder")
    if header is None:
        if recipe.store.is_dir() and any(recipe.store.iterdir()):
            raise StoreError(recipe.store, "is a non-empty folder that is not a store; refusing to write into it")
        return
    pipe = header.get("stages", {}).get("pipeline", {}).get("config", {})
    if not overwrite and pipe.get("name") != recipe.name:
        raise StoreError(recipe.store, f"already holds a store not built by recipe '{recipe.name}' "
                                       "(use --overwrite to replace it, or another [pipeline] store)")


def merge_scenes(recipe: Recipe, scene_ids: list[str], hashes: dict[str, str], missing: list[str]) -> Path:
    """Merge the finished one-scene stores (in scene-id order) into a new store, publish it
    (``share.publish``: checked against the schemas, manifest written last, files read-only)
    and only then rename it to ``recipe.store``: readers never see an unpublished store
    there. A store already there (this recipe's earlier output) is replaced, not written into."""
    import pyarrow.parquet as pq

    from sidp_data import layout
    from sidp_data.goals import GOALS_DIR
    from sidp_data.share import publish
    from sidp_data.store import StoreBuilder, store_lock

    work = recipe.work_dir / SCENES_WORK
    recipe.store.parent.mkdir(parents=True, exist_ok=True)
    for p in recipe.store.parent.glob(f"{recipe.store.name}.merge-*"):
        shutil.rmtree(p, ignore_errors=True)  # a merge killed earlier (the work-folder lock rules out a live one)
    staging = recipe.store.with_name(f"{recipe.store.name}.merge-{uuid.uuid4().hex[:8]}")
    scene_rows, start_rows = [], []
    esdf_sources = {}
    try:
        with StoreBuilder(staging) as builder:
            for sid in scene_ids:
                src = work / sid
                shutil.copytree(src / layout.SCENES_DIR / sid, builder.partial / layout.SCENES_DIR / sid,
                                copy_function=_link_or_copy)
                builder.scenes.append(sid)  # the group is already written: no scene_group() (it opens it "w")
                goals = src / GOALS_DIR / f"{sid}.parquet"
                if goals.is_file():
                    (builder.partial / GOALS_DIR).mkdir(exist_ok=True)
                    _link_or_copy(str(goals), str(builder.partial / GOALS_DIR / f"{sid}.parquet"))
                scene_rows += pq.read_table(src / layout.SCENES_TABLE).to_pylist()
                start_rows += pq.read_table(src / layout.STARTS_TABLE).to_pylist()
                header = json.loads((src / layout.STORE_JSON).read_text())
                esdf_cfg = header.get("stages", {}).get(SEC_ESDF, {}).get("config", {})
                if sid in esdf_cfg.get("sources", {}):
                    esdf_sources[sid] = esdf_cfg["sources"][sid]
            builder.write_table(layout.SCENES_TABLE, scene_rows)
            builder.write_table(layout.STARTS_TABLE, start_rows)
            cfgs = recipe.stage_configs()
            if SEC_SYNTH in cfgs:
                builder.add_stage(SEC_SYNTH, cfgs[SEC_SYNTH])
            builder.add_stage(SEC_IMPORT, {**cfgs[SEC_IMPORT], "source_dir": str(recipe.source_root)})
            if SEC_ESDF in cfgs:
                builder.add_stage(SEC_ESDF, {**cfgs[SEC_ESDF], "scenes": scene_ids, "sources": esdf_sources})
            if SEC_GOALS in cfgs:
                builder.add_stage(SEC_GOALS, {**cfgs[SEC_GOALS], "scenes": scene_ids})
            builder.add_stage("pipeline", _pipeline_stage(recipe, hashes, missing))
            builder.publish()
        publish(staging)
        target = recipe.store
        if target.exists():
            old = target.with_name(f"{target.name}.old-{uuid.uuid4().hex[:8]}")
            with store_lock(target, stage="replace", check_writable=False):
                os.replace(target, old)
                os.replace(staging, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return recipe.store


# -- the run -----------------------------------------------------------------------------
@dataclass
class RunReport:
    recipe: Recipe
    executor: str
    workers: int
    results: dict[str, SceneResult]  # by scene id, in scene-id order
    store: Path | None  # the published store, None when nothing was published
    missing: list[str]  # scenes that failed (absent from the store when published partially)
    up_to_date: bool = False  # the store already held exactly these scenes: nothing rewritten
    timings_s: dict[str, float] = field(default_factory=dict)  # synth, scenes, merge, total

    def by_status(self, status: str) -> list[str]:
        return [sid for sid, r in self.results.items() if r.status == status]

    @property
    def built(self) -> list[str]:
        return self.by_status("built")

    @property
    def skipped(self) -> list[str]:
        return self.by_status("skipped")

    @property
    def failed(self) -> list[str]:
        return self.by_status("failed")

    @property
    def ok(self) -> bool:
        return self.store is not None or self.up_to_date


def resolve_source(recipe: Recipe) -> Recipe:
    """The recipe with the import's mesh root made explicit: tasks read one scene folder
    each, so import's own default (SOURCE/meshes, the layout `synth` writes) is resolved
    here, once, against the source root."""
    imp = recipe.import_cfg
    if imp.mesh_root is None and (recipe.source_root / "meshes").is_dir():
        return dataclasses.replace(recipe, import_cfg=dataclasses.replace(imp, mesh_root=str(recipe.source_root / "meshes")))
    return recipe


def plan_tasks(recipe: Recipe) -> list[SceneTask]:
    """One task per scene of the source (filtered by the recipe's groups and scenes)."""
    from sidp_data.store import config_sha256

    found = list_scenes(recipe.source_root)
    if recipe.groups:
        groups = set(recipe.groups)
        found = [(sid, d) for sid, d in found if d.parent.name in groups]
        if not found:
            raise RecipeError(recipe.path, f"[{SEC_IMPORT}] groups: no scene of {', '.join(recipe.groups)} "
                                           f"under {recipe.source_root}")
    if recipe.scenes:
        have = dict(found)
        unknown = [s for s in recipe.scenes if s not in have]
        if unknown:
            raise RecipeError(recipe.path, f"[{SEC_IMPORT}] scenes: no scene {', '.join(unknown)} under {recipe.source_root}")
        found = [(s, have[s]) for s in sorted(set(recipe.scenes))]
    work = recipe.work_dir / SCENES_WORK
    return [SceneTask(sid, str(d.resolve()), str(work / sid), recipe.import_cfg, recipe.maps, recipe.goals,
                      config_sha256(scene_config(sid, d.resolve(), recipe)))
            for sid, d in found]


def run_pipeline(recipe: Recipe, *, executor: str = "local", workers: int | None = None, address: str | None = None,
                 allow_partial: bool | None = None, overwrite: bool = False,
                 on_start: Callable[[int], None] | None = None, on_result: Callable[[SceneResult], None] | None = None,
                 on_status: Callable[[str], None] | None = None) -> RunReport:
    """Run a recipe: synth (if any), one task per scene, merge, publish.

    ``on_start(n_scenes)``, ``on_result(SceneResult)`` (as each scene ends) and
    ``on_status(text)`` drive a progress display. The store is published when every scene
    succeeded, or with ``allow_partial`` (default: the recipe's ``[publish]``) when some
    failed; otherwise the report has ``store=None`` and the failures."""
    from sidp_data.store import store_lock

    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "ray":
        _ray_module()  # fail on a missing extra before any work
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    allow_partial = recipe.allow_partial if allow_partial is None else allow_partial
    status = on_status or (lambda _t: None)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    check_target(recipe, overwrite)
    recipe.work_dir.mkdir(parents=True, exist_ok=True)
    # One driver per work folder: a second run of the same recipe waits for no one, it stops.
    with store_lock(recipe.work_dir, stage=f"pipeline {recipe.name}", check_writable=False):
        if recipe.synth is not None:
            status("synth: generating the raw data")
            t = time.perf_counter()
            ensure_synth(recipe.synth, recipe.source_root, progress=status)
            timings["synth"] = time.perf_counter() - t
        status("listing scenes")
        recipe = resolve_source(recipe)
        tasks = plan_tasks(recipe)
        results: dict[str, SceneResult] = {}

        def emit(res: SceneResult):
            results[res.scene_id] = res
            if on_result:
                on_result(res)

        if on_start:
            on_start(len(tasks))
        t = time.perf_counter()
        try:
            if executor == "local":
                _run_local(tasks, workers, emit)
            else:
                _run_ray(tasks, workers, address, emit)
        finally:
            timings["scenes"] = time.perf_counter() - t
            _write_run_json(recipe, executor, workers, tasks, results)
        results = {t.scene_id: results[t.scene_id] for t in tasks}
        missing = [sid for sid, r in results.items() if r.status == "failed"]
        ok_ids = [sid for sid, r in results.items() if r.status != "failed"]
        report = RunReport(recipe, executor, workers, results, None, missing, timings_s=timings)
        if missing and not allow_partial:
            timings["total"] = time.perf_counter() - t0
            return report
        if not ok_ids:
            timings["total"] = time.perf_counter() - t0
            return report  # every scene failed: nothing to publish, even partially
        hashes = {t.scene_id: t.config_sha256 for t in tasks if t.scene_id in ok_ids}
        header = _existing_store(recipe.store)
        pipe = (header or {}).get("stages", {}).get("pipeline", {}).get("config", {})
        if pipe.get("scenes_sha256") == _pipeline_stage(recipe, hashes, missing)["scenes_sha256"] and not overwrite:
            report.store, report.up_to_date = recipe.store, True
        else:
            status("merging scenes into the store")
            t = time.perf_counter()
            report.store = merge_scenes(recipe, ok_ids, hashes, missing)
            timings["merge"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0
        return report


def _write_run_json(recipe: Recipe, executor: str, workers: int, tasks: list[SceneTask],
                    results: dict[str, SceneResult]) -> None:
    """work_dir/run.json: every scene's outcome of the last run (also after an interrupt)."""
    rows = []
    for t in tasks:
        r = results.get(t.scene_id)
        rows.append(asdict(r) if r else {"scene_id": t.scene_id, "status": "not run"})
    p = recipe.work_dir / RUN_JSON
    tmp = p.with_name(f".{p.name}.{uuid.uuid4().hex[:8]}")
    tmp.write_text(json.dumps({"recipe": str(recipe.path), "executor": executor, "workers": workers, "scenes": rows},
                              indent=1) + "\n")
    os.replace(tmp, p)
