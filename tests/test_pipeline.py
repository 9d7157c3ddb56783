"""Pipelines: recipes, the per-scene task, the process pool and Ray executors, failures,
partial publishing and resuming after a kill (sidp_data.pipeline, `sidp-data run`)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

import sidp_data.cli_pipeline  # noqa: F401 - registers `run` on the sidp-data app
from sidp_data import open_store
from sidp_data.cli import app as data_app
from sidp_data.errors import SidpError
from sidp_data.pipeline import (
    CRASH_REASON,
    DONE_JSON,
    RAY_EXTRA_HINT,
    SceneResult,
    _run_local,
    ensure_synth,
    load_recipe,
    run_pipeline,
)
from sidp_data.synth import SynthConfig

REPO = Path(__file__).resolve().parent.parent
runner = CliRunner()

# Tiny on purpose (the file stays well under a minute on 2 cores): short expert paths, one
# episode per scene, a coarse voxel, few goals.
SYNTH = dict(scenes=2, episodes_per_scene=1, seed=3, path_length_m=(2.0, 3.5), write_meshes=("obj",))
SCENES = ["synth_d435i__scene_0000", "synth_d435i__scene_0001"]
STAGES = """
[import-episodes]
start_every = 8

[build-esdf]
voxel_size_m = 0.1

[sample-goals]
goals_per_start = 4
agnostic_per_start = 1
mix = { easy = 0.5, medium = 0.5, hard = 0.0 }
seed = 0
"""
RAY_TEST_TIMEOUT_S = 240  # a local Ray start is ~5 s here; the bound only catches a hang


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    """The synth stage's output, shared by the recipes below (their [synth] names it)."""
    out = tmp_path_factory.mktemp("pipeline") / "raw"
    assert ensure_synth(SynthConfig(**SYNTH), out) is True
    assert ensure_synth(SynthConfig(**SYNTH), out) is False  # the marker matches: not regenerated
    return out


def synth_recipe(folder: Path, raw: Path, name: str = "tiny", stages: str = STAGES) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{name}.toml"
    p.write_text(f"""
[pipeline]
name = "{name}"
store = "store"
work_dir = "work"

[synth]
scenes = {SYNTH['scenes']}
episodes_per_scene = {SYNTH['episodes_per_scene']}
seed = {SYNTH['seed']}
path_length_m = [2.0, 3.5]
write_meshes = ["obj"]
out_dir = "{raw}"
{stages}""")
    return p


def tree_sha256(root: Path, *parts: str) -> dict[str, str]:
    """sha256 of every file under root/part (a folder or a file), by relative path."""
    out = {}
    for part in parts:
        base = root / part
        files = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file())
        for f in files:
            out[f.relative_to(root).as_posix()] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


STORE_DATA = ("scenes", "goals", "scenes.parquet", "starts.parquet")


@pytest.fixture(scope="module")
def local_store(raw, tmp_path_factory) -> Path:
    """A clean run of the tiny recipe on the process pool, 2 workers."""
    rep = run_pipeline(load_recipe(synth_recipe(tmp_path_factory.mktemp("local"), raw)), workers=2)
    assert rep.built == SCENES and not rep.failed and rep.store is not None
    return rep.store


# -- recipes -----------------------------------------------------------------------------
def test_shipped_recipes_load():
    demo = load_recipe(REPO / "pipelines" / "demo")  # the .toml may be left out
    assert demo.stages == ["synth", "import-episodes", "build-esdf", "sample-goals", "publish"]
    assert (demo.synth.scenes, demo.synth.episodes_per_scene, demo.import_cfg.start_every) == (2, 3, 8)
    assert demo.store == (REPO / "demo_out" / "pipeline" / "store").resolve()  # relative to the recipe file
    n1 = load_recipe(REPO / "pipelines" / "interndata_n1.toml")
    assert n1.synth is None and n1.source_root == Path("/data/InternData-N1")
    assert n1.groups and n1.import_cfg.mesh_root and n1.maps.voxel_size_m == 0.05
    assert dict(n1.goals.mix) == {"easy": 0.4, "medium": 0.4, "hard": 0.2}
    assert n1.goals.bins_m[-1] == ("hard", 6.0, float("inf"))


@pytest.mark.parametrize("body, expected", [
    ("[build-esdf]\nvoxel_size = 0.1", "[build-esdf] voxel_size: unknown key (known: voxel_size_m"),
    ("[build-esdf]\nvoxel_size_m = 'fine'", "[build-esdf] voxel_size_m: must be a number, got 'fine'"),
    ("[build-esdf]\nvoxel_size_m = -0.1", "[build-esdf] voxel_size_m must be > 0, got -0.1"),
    ("[build-esdf]\n[sample-goals]\nmix = 'easy=1'", "[sample-goals] mix: must be a table"),
    ("[build-esdf]\n[sample-goals]\nmix = {easy = 0.5, extreme = 0.5}", "[sample-goals] mix names ['extreme'] are not bins"),
    ("[sample-goals]\nseed = 1", "[sample-goals]: needs a [build-esdf] section"),
    ("[import-episodes]\nroot = 'x'", "[import-episodes] root: not with [synth]"),
    ("[publish]\nallow_partial = 1", "[publish] allow_partial: must be true or false, got 1"),
    ("[pipeline_x]\na = 1", "[pipeline_x]: unknown section"),
    ("[synth]\neval = 'import os'", "[synth] eval: unknown key"),
])
def test_recipe_errors_name_file_section_and_key(tmp_path, body, expected):
    p = tmp_path / "bad.toml"
    p.write_text(f"[pipeline]\nstore = 's'\n[synth]\nscenes = 1\n{body.replace('[synth]', '')}\n")
    with pytest.raises(SidpError) as exc:
        load_recipe(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and expected in msg and "\n" not in msg, msg


def test_cli_prints_recipe_errors_as_one_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[pipeline]\nstore = 's'\n[synth]\n[build-esdf]\nvoxel_size = 0.1\n")
    res = runner.invoke(data_app, ["run", str(p)])
    assert res.exit_code == 1
    assert res.output.strip().startswith(f"error: {p}: [build-esdf] voxel_size: unknown key"), res.output


def test_recipe_needs_a_store_and_a_source(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text("[pipeline]\nname = 'x'\n[synth]\n")
    with pytest.raises(SidpError, match=r"\[pipeline\] store: missing"):
        load_recipe(p)
    p.write_text("[pipeline]\nstore = 's'\n[import-episodes]\nstart_every = 4\n")
    with pytest.raises(SidpError, match=r"\[import-episodes\] root: missing"):
        load_recipe(p)
    with pytest.raises(SidpError, match="no such recipe file"):
        load_recipe(tmp_path / "nope")


# -- executors ---------------------------------------------------------------------------
def test_local_run_publishes_a_verified_store(local_store):
    from sidp_data.share import verify

    store = open_store(local_store)
    assert store.scenes == SCENES and store.published
    assert verify(local_store).ok
    assert store.start_table().column("scene_id").to_pylist() == sorted(store.start_table().column("scene_id").to_pylist())
    for sid in SCENES:
        assert len(store.goals(sid)) > 0 and store.nav(sid).traversable.any()
    stages = store.header["stages"]
    assert list(stages) == ["synth", "import-episodes", "build-esdf", "sample-goals", "pipeline"]
    assert stages["pipeline"]["config"]["missing_scenes"] == []


@pytest.mark.timeout(RAY_TEST_TIMEOUT_S)
def test_ray_and_process_pool_give_byte_identical_stores(raw, local_store, tmp_path):
    ray = pytest.importorskip("ray", reason="the ray executor is tested where the 'ray' extra is installed")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # the executor uses this instance
    try:
        rep = run_pipeline(load_recipe(synth_recipe(tmp_path, raw)), executor="ray", workers=2)
    finally:
        ray.shutdown()
    assert rep.built == SCENES and rep.store is not None
    a, b = tree_sha256(local_store, *STORE_DATA), tree_sha256(rep.store, *STORE_DATA)
    assert len(a) > 50 and a == b  # every chunk, zarr.json, goal table and root table


def test_ray_missing_says_which_extra(monkeypatch, raw, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    recipe = load_recipe(synth_recipe(tmp_path, raw))
    with pytest.raises(SidpError) as exc:
        run_pipeline(recipe, executor="ray")
    assert str(exc.value) == RAY_EXTRA_HINT
    assert not recipe.work_dir.exists()  # refused before any work
    res = runner.invoke(data_app, ["run", str(recipe.path), "--executor", "ray"])
    assert res.exit_code == 1 and "pip install 'sidp[ray]'" in res.output


def crash_or_build(task) -> SceneResult:
    """Stands in for run_scene: one scene takes its worker process down with it."""
    if task.scene_id == "crash":
        os._exit(3)
    time.sleep(0.2)
    return SceneResult(task.scene_id, "built")


def test_a_worker_crash_fails_only_its_scene():
    got = []
    _run_local([SimpleNamespace(scene_id=s) for s in ("a", "crash", "b", "c")], 2, got.append, fn=crash_or_build)
    by = {r.scene_id: r for r in got}
    assert sorted(by) == ["a", "b", "c", "crash"]
    assert by["crash"].status == "failed" and by["crash"].reason == CRASH_REASON
    assert all(by[s].status == "built" for s in "abc")


# -- failures and partial publishing -----------------------------------------------------
def test_failing_scene_is_reported_and_the_rest_published_with_allow_partial(raw, tmp_path):
    src = tmp_path / "download"
    shutil.copytree(raw / "interndata", src / "interndata")
    shutil.copytree(raw / "meshes", src / "meshes")
    bad = next((src / "interndata" / "synth_d435i" / "scene_0001" / "data" / "chunk-000").glob("*.parquet"))
    bad.write_bytes(b"PAR1 this is not a parquet file")
    p = tmp_path / "n1.toml"
    # An import recipe over the download: root goes into the [import-episodes] section.
    stages = STAGES.replace("[import-episodes]", '[import-episodes]\nroot = "download"')
    p.write_text(f'[pipeline]\nname = "n1"\nstore = "store"\n{stages}')
    recipe = load_recipe(p)

    rep = run_pipeline(recipe, workers=2)
    assert rep.failed == [SCENES[1]] and rep.built == [SCENES[0]]
    assert rep.store is None and not recipe.store.exists()  # nothing published
    reason = rep.results[SCENES[1]].reason
    assert str(bad) in reason and "parquet" in reason and "\n" not in reason

    res = runner.invoke(data_app, ["run", str(p), "--workers", "2"])
    assert res.exit_code == 1, res.output
    assert "1 failed scenes" in res.output and SCENES[1] in res.output and "nothing published" in res.output
    assert "1 already built (skipped)" in res.output  # the good scene is kept between runs
    assert not recipe.store.exists()

    res = runner.invoke(data_app, ["run", str(p), "--workers", "2", "--allow-partial"])
    assert res.exit_code == 0, res.output
    assert "published without 1 failed scenes" in res.output and SCENES[1] in res.output
    store = open_store(recipe.store)
    assert store.scenes == [SCENES[0]] and store.published
    assert store.header["stages"]["pipeline"]["config"]["missing_scenes"] == [SCENES[1]]
    assert store.start_table().column("scene_id").unique().to_pylist() == [SCENES[0]]
    assert json.loads((recipe.work_dir / "run.json").read_text())["scenes"][1]["status"] == "failed"


# -- resuming ----------------------------------------------------------------------------
KILL_WAIT_S = 120


@pytest.mark.timeout(300)
def test_rerun_after_a_kill_resumes_and_skips_finished_scenes(raw, local_store, tmp_path):
    p = synth_recipe(tmp_path, raw)
    recipe = load_recipe(p)
    done = [recipe.work_dir / "scenes" / sid / DONE_JSON for sid in SCENES]
    # The CLI in its own process group, one worker: killed (driver and worker, SIGKILL)
    # as soon as the first scene is finished, before the second one or the merge.
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sidp_data.cli_pipeline; from sidp_data.cli import main; main()",
         "run", str(p), "--workers", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        t0 = time.monotonic()
        while not done[0].exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() - t0 < KILL_WAIT_S, "the first scene never finished"
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not recipe.store.exists() and not done[1].exists()
    mtime = done[0].stat().st_mtime_ns

    rep = run_pipeline(recipe, workers=1)  # the dead driver's lock is stale: broken, not waited on
    assert rep.skipped == [SCENES[0]] and rep.built == [SCENES[1]]
    assert done[0].stat().st_mtime_ns == mtime
    assert not list((recipe.work_dir / "scenes").glob("*.partial-*"))  # the killed scene's leftovers are gone
    assert tree_sha256(rep.store, *STORE_DATA) == tree_sha256(local_store, *STORE_DATA)

    # A scene whose marker is gone is rebuilt; its bytes are the same, so the store stays.
    done[1].unlink()
    rep = run_pipeline(recipe, workers=2)
    assert rep.built == [SCENES[1]] and rep.skipped == [SCENES[0]] and rep.up_to_date

    # A changed stage config changes every scene's hash: all rebuilt, the store replaced.
    p.write_text(p.read_text().replace("seed = 0", "seed = 1"))
    rep = run_pipeline(load_recipe(p), workers=2)
    assert rep.built == SCENES and not rep.up_to_date
    assert open_store(rep.store).header["stages"]["sample-goals"]["config"]["seed"] == 1


def test_store_not_built_by_the_recipe_is_not_replaced(raw, tmp_path):
    from sidp_data.ingest import ImportConfig, import_episodes

    p = synth_recipe(tmp_path, raw)
    import_episodes(raw, tmp_path / "store", ImportConfig(), scenes=[SCENES[0]])  # built by a command
    with pytest.raises(SidpError, match="not built by recipe 'tiny'.*--overwrite"):
        run_pipeline(load_recipe(p))
    assert open_store(tmp_path / "store").header["stages"].keys() == {"import-episodes"}


def test_run_help():
    res = runner.invoke(data_app, ["run", "--help"])
    assert res.exit_code == 0 and "--executor" in res.output and "--allow-partial" in res.output
