"""Sharing stores: publish, verify, push, pull, remote open, against real parts.

S3 is moto's server (the S3 API over HTTP on loopback, as s3fs's own tests use), started
here; HTTP is ``http.server`` serving a published folder; file:// is the local disk.
Faults: a file changed or missing after publishing, unsafe manifest paths, a pull killed
and resumed, a build killed while replacing a published store, a remote that does not
exist or needs credentials, a second writer.
"""

from __future__ import annotations

import functools
import hashlib
import http.server
import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import sidp_data
import sidp_data.cli_store  # noqa: F401  (registers the `store` commands)
from sidp_data import layout, share
from sidp_data.cli import app as data_app
from sidp_data.errors import StoreError
from sidp_data.store import MANIFEST, PULL_STATE, Store, ensure_writable, store_lock, update_header_stage

runner = CliRunner()
BUCKET = "sidp-test"
DUMMY_AWS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}


# -- fixtures ----------------------------------------------------------------------------
@pytest.fixture(scope="session")
def published(store_maps, tmp_path_factory) -> Path:
    """A published copy of the store with maps and goals (the session fixtures stay writable)."""
    dst = tmp_path_factory.mktemp("published") / "store"
    shutil.copytree(store_maps, dst)
    share.publish(dst)
    return dst


@pytest.fixture(scope="session")
def one_scene(published, tmp_path_factory) -> dict[str, Path]:
    """Per scene, a published one-scene store (a local partial pull): half the bytes to push."""
    root = tmp_path_factory.mktemp("one_scene")
    for sid in sidp_data.open_store(published).scenes:
        share.pull(published, root / sid, scenes=[sid])
    return {sid: root / sid for sid in sidp_data.open_store(published).scenes}


@pytest.fixture(scope="session")
def s3():
    """moto's S3 server on a free loopback port, with dummy credentials, and one bucket."""
    moto_server = pytest.importorskip("moto.server")
    s3fs = pytest.importorskip("s3fs")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    with pytest.MonkeyPatch.context() as mp:
        for k, v in DUMMY_AWS.items():
            mp.setenv(k, v)
        server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        server.start()
        host, port = server.get_host_and_port()
        endpoint = f"http://{host}:{port}"
        opts = {"client_kwargs": {"endpoint_url": endpoint}}
        s3fs.S3FileSystem(**opts).mkdir(BUCKET)
        yield {"endpoint": endpoint, "opts": opts, "fs": s3fs.S3FileSystem(**opts)}
        server.stop()


@pytest.fixture(scope="session")
def pushed(published, s3) -> str:
    url = f"s3://{BUCKET}/stores/published"
    share.push(published, url, storage_options=s3["opts"])
    return url


class _Handler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass

    def do_GET(self):
        if self.path.startswith("/private/"):
            self.send_error(403, "Forbidden")
            return
        super().do_GET()

    do_HEAD = do_GET


@pytest.fixture(scope="session")
def http_url(published):
    """http.server (no directory listings used, no Range support) serving the published store's parent."""
    handler = functools.partial(_Handler, directory=str(published.parent))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_port}"
    server.shutdown()


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    for p in dst.rglob("*"):
        if p.is_file():
            os.chmod(p, 0o644)
    return dst


def _chunk(root: Path, sid: str) -> str:
    """A chunk file of the scene's rgb memory (relative path)."""
    return next(p for p in sorted((root / "scenes" / sid / "starts" / "rgb_memory" / "c").rglob("*"))
                if p.is_file()).relative_to(root).as_posix()


def _same_start(a, b):
    np.testing.assert_array_equal(a.rgb_memory, b.rgb_memory)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.T_world_camera, b.T_world_camera)


def _assert_reads_like(remote: Store, local: Store):
    for sid in local.scenes:
        _same_start(remote.start(sid, 1), local.start(sid, 1))
        pts = np.array([[0.5, 0.5, 0.5], [1.0, 2.0, 0.3]])
        np.testing.assert_array_equal(remote.esdf(sid).signed_distance(pts), local.esdf(sid).signed_distance(pts))
        assert remote.goals(sid).equals(local.goals(sid))
        g0 = local.goals(sid).to_pylist()[0]
        xy = [[g0["goal_x_m"], g0["goal_y_m"]]]
        assert remote.geodesic(sid, 0).distance(xy) == local.geodesic(sid, 0).distance(xy)
    assert remote.start_table().equals(local.start_table())


# -- publish, immutability, lock ---------------------------------------------------------
def test_manifest_schema_file_is_current():
    """schemas/manifest.arrow.json is generated: `python -m sidp_data.share --write-schema`."""
    from sidp_data.schema import SCHEMAS_DIR

    assert json.loads((SCHEMAS_DIR / "manifest.arrow.json").read_text()) == share.manifest_schema_json()


def test_publish_writes_a_complete_manifest_and_makes_the_store_immutable(published):
    table = pq.read_table(published / MANIFEST)
    assert table.schema.metadata[b"table"] == b"manifest"
    rows = {r["path"]: r for r in table.to_pylist()}
    files = {p.relative_to(published).as_posix() for p in published.rglob("*") if p.is_file()} - {MANIFEST}
    assert set(rows) == files and layout.STORE_JSON in rows
    for rel in (layout.STORE_JSON, layout.SCENES_TABLE, _chunk(published, sidp_data.open_store(published).scenes[0])):
        data = (published / rel).read_bytes()
        assert rows[rel]["size_bytes"] == len(data) and rows[rel]["sha256"] == hashlib.sha256(data).hexdigest()
    assert not (published / layout.LOCK_FILE).exists()
    assert all(not p.stat().st_mode & 0o222 for p in published.rglob("*") if p.is_file())
    assert sidp_data.open_store(published).published
    with pytest.raises(StoreError, match=r"store is published \(immutable\)"):
        ensure_writable(published)
    with pytest.raises(StoreError, match="published"):
        update_header_stage(published, "build-esdf", {})
    with pytest.raises(StoreError, match="published"):
        with store_lock(published):
            pass
    assert share.publish(published).already
    assert share.verify(published).ok


def test_publish_to_keeps_the_working_store_writable(store_v05, tmp_path):
    work = _copy(store_v05, tmp_path / "work")
    rep = share.publish(work, to=tmp_path / "release")
    assert not rep.already and (tmp_path / "release" / MANIFEST).is_file()
    assert not (work / MANIFEST).exists()
    ensure_writable(work)
    assert share.verify(tmp_path / "release").ok
    assert not list(tmp_path.glob("release.partial-*"))
    with pytest.raises(StoreError, match="already holds a store"):
        share.publish(work, to=tmp_path / "release")


def test_publish_refuses_a_store_that_breaks_its_schema(store_v05, tmp_path):
    work = _copy(store_v05, tmp_path / "work")
    tab = pq.read_table(work / layout.SCENES_TABLE).drop_columns(["n_starts"])
    pq.write_table(tab, work / layout.SCENES_TABLE)
    with pytest.raises(share.VerifyError) as err:
        share.publish(work)
    assert any(p.path == layout.SCENES_TABLE and "n_starts" in p.problem for p in err.value.problems)
    assert not (work / MANIFEST).exists() and not (work / layout.LOCK_FILE).exists()


def test_publish_removes_what_killed_stages_left(store_v05, tmp_path):
    work = _copy(store_v05, tmp_path / "work")
    sid = sidp_data.open_store(work).scenes[0]
    staging = work / "scenes" / sid / ".staging-0123abcd" / "esdf"
    staging.mkdir(parents=True)
    (staging / "zarr.json").write_text("{}")
    (work / ".store.json.89abcdef").write_text("{}")
    rep = share.publish(work)
    assert sorted(rep.removed_leftovers) == [".store.json.89abcdef", f"scenes/{sid}/.staging-0123abcd"]
    assert share.verify(work).ok


def test_a_second_writer_gets_a_clear_error(store_v05, tmp_path):
    work = _copy(store_v05, tmp_path / "work")
    with store_lock(work, stage="build-esdf"):
        held = json.loads((work / layout.LOCK_FILE).read_text())
        assert held["pid"] == os.getpid() and held["host"] == socket.gethostname() and held["stage"] == "build-esdf"
        with pytest.raises(StoreError, match=rf"locked by another writer: pid {os.getpid()} .*\(build-esdf\)"):
            share.publish(work)
        with pytest.raises(StoreError, match="locked"):
            with store_lock(work):
                pass
    assert not (work / layout.LOCK_FILE).exists()
    assert not (work / MANIFEST).exists()


def test_stale_lock_is_broken_but_a_foreign_host_lock_is_not(store_v05, tmp_path):
    work = _copy(store_v05, tmp_path / "work")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock = work / layout.LOCK_FILE
    lock.write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "started_utc": "x"}))
    with store_lock(work):  # the writer that held it is gone
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    lock.write_text(json.dumps({"pid": 1, "host": "another-machine", "started_utc": "2026-01-01T00:00:00+00:00"}))
    with pytest.raises(StoreError, match=f"another-machine.*delete {lock}"):
        with store_lock(work):
            pass


def test_stages_refuse_a_published_store(published, tmp_path):
    from sidp_data.maps import MapsConfig, build_esdf

    dst = _copy(published, tmp_path / "copy")
    share.publish(dst)  # already published: nothing to do
    with pytest.raises(StoreError, match="published"):
        build_esdf(dst, MapsConfig(voxel_size_m=0.2))
    assert share.verify(dst).ok


def test_build_killed_while_replacing_a_published_store(published, synth_v05, tmp_path):
    """import-episodes --overwrite over a published store, SIGKILLed mid-write: the
    published store still verifies, and what the build left does not open as a store."""
    target = _copy(published, tmp_path / "store")
    code = textwrap.dedent(f"""
        import os, signal
        from sidp_data.ingest import ImportConfig, import_episodes
        calls = []
        def progress(*a):
            calls.append(a)
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGKILL)
        import_episodes({str(synth_v05)!r}, {str(target)!r}, ImportConfig(start_every=5), overwrite=True, progress=progress)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    assert share.verify(target).ok
    leftovers = list(tmp_path.glob("store.partial-*"))
    assert leftovers, "the killed build should have been mid-write"
    for p in leftovers:
        with pytest.raises(StoreError, match="not a scene store"):
            sidp_data.open_store(p)


# -- info and verify ---------------------------------------------------------------------
def test_store_info_cli(published, pushed, s3):
    res = runner.invoke(data_app, ["store", "info", str(published)])
    assert res.exit_code == 0, res.output
    man_sha = hashlib.sha256((published / MANIFEST).read_bytes()).hexdigest()
    assert f"published: manifest sha256 {man_sha}" in res.output
    assert "2 scenes" in res.output and "stage build-esdf" in res.output and "stage sample-goals" in res.output
    assert "esdf, nav, geodesic, goals" in res.output
    res = runner.invoke(data_app, ["store", "info", pushed, "--endpoint-url", s3["endpoint"]])
    assert res.exit_code == 0, res.output
    assert man_sha in res.output and "2 scenes" in res.output


def test_verify_names_changed_missing_and_added_files(published, tmp_path):
    work = _copy(published, tmp_path / "work")
    sids = sidp_data.open_store(work).scenes
    changed, missing = _chunk(work, sids[0]), f"goals/{sids[1]}.parquet"
    data = bytearray((work / changed).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (work / changed).write_bytes(bytes(data))
    (work / missing).unlink()
    (work / "scenes" / sids[0] / "extra.bin").write_bytes(b"x")
    rep = share.verify(work)
    by_path = {p.path: p.problem for p in rep.problems}
    assert "changed after publishing" in by_path[changed]
    assert "missing" in by_path[missing]
    assert "added after publishing" in by_path[f"scenes/{sids[0]}/extra.bin"]
    # One scene: only its files (and the root files) are checked.
    only = share.verify(work, scenes=[sids[1]])
    assert {p.path for p in only.problems} == {missing}
    # Reading a local published store with verify_reads checks each chunk as well.
    checked = Store.open(work, verify_reads=True)
    checked.start(sids[0], 1)
    with pytest.raises(StoreError, match="changed after publishing"):
        checked.start(sids[0], 0)
    res = runner.invoke(data_app, ["store", "verify", str(work)])
    assert res.exit_code == 1
    assert changed in res.output and missing in res.output and "3 problem(s)" in res.output
    res = runner.invoke(data_app, ["store", "verify", str(published), "--scene", sids[0]])
    assert res.exit_code == 0 and "ok:" in res.output, res.output
    res = runner.invoke(data_app, ["store", "verify", str(published), "--scene", "nope"])
    assert res.exit_code == 1 and "no scene 'nope'" in res.output


# -- S3: push, pull, partial pull, remote open -------------------------------------------
def test_push_then_pull_over_s3_round_trips_the_publication(published, pushed, s3, tmp_path):
    assert share.verify(pushed, storage_options=s3["opts"]).ok
    rep = share.pull(pushed, tmp_path / "copy", storage_options=s3["opts"])
    assert rep.n_skipped == 0 and rep.n_transferred == rep.n_files - 1  # store.json comes last, outside the count
    assert (tmp_path / "copy" / MANIFEST).read_bytes() == (published / MANIFEST).read_bytes()
    assert share.verify(tmp_path / "copy").ok
    assert not (tmp_path / "copy.partial").exists()
    _assert_reads_like(sidp_data.open_store(tmp_path / "copy"), sidp_data.open_store(published))


def test_push_refuses_an_occupied_url_unless_overwrite(published, pushed, one_scene, s3, store_v05):
    with pytest.raises(StoreError, match=r"already holds a store \(use --overwrite"):
        share.push(published, pushed, storage_options=s3["opts"])
    with pytest.raises(StoreError, match="not published"):
        share.push(store_v05, f"s3://{BUCKET}/stores/unpublished", storage_options=s3["opts"])
    # Overwrite a store of one scene with a store of another: the old scene's files go.
    (a, store_a), (b, store_b) = sorted(one_scene.items())
    url = f"s3://{BUCKET}/stores/overwrite"
    share.push(store_a, url, storage_options=s3["opts"])
    share.push(store_b, url, overwrite=True, storage_options=s3["opts"])
    rep = share.verify(url, storage_options=s3["opts"])
    assert rep.ok, rep.problems
    assert rep.manifest_sha256 == hashlib.sha256((store_b / MANIFEST).read_bytes()).hexdigest()
    assert Store.open(url, storage_options=s3["opts"]).scenes == [b]
    assert not s3["fs"].exists(f"{BUCKET}/stores/overwrite/scenes/{a}")


def test_an_interrupted_push_never_looks_like_a_store(one_scene, s3, tmp_path):
    sid, src = sorted(one_scene.items())[0]
    url = f"s3://{BUCKET}/stores/interrupted"

    class Interrupted(Exception):
        pass

    def progress(done, total, done_bytes, total_bytes):
        if done == total // 2:
            raise Interrupted

    with pytest.raises(Interrupted):
        share.push(src, url, storage_options=s3["opts"], progress=progress)
    assert s3["fs"].find(f"{BUCKET}/stores/interrupted") and not s3["fs"].exists(f"{BUCKET}/stores/interrupted/{MANIFEST}")
    with pytest.raises(StoreError, match="no store here"):
        Store.open(url, storage_options=s3["opts"])
    with pytest.raises(StoreError, match="no store here"):
        share.pull(url, tmp_path / "x", storage_options=s3["opts"])
    with pytest.raises(StoreError, match=r"holds \d+ files but no store \(an interrupted push\?\)"):
        share.push(src, url, storage_options=s3["opts"])
    share.push(src, url, overwrite=True, storage_options=s3["opts"])
    assert share.verify(url, storage_options=s3["opts"]).ok


def test_partial_pull_is_a_valid_smaller_store(published, pushed, s3, tmp_path):
    full = sidp_data.open_store(published)
    sid = full.scenes[1]
    rep = share.pull(pushed, tmp_path / "one", scenes=[sid], storage_options=s3["opts"])
    one = sidp_data.open_store(tmp_path / "one")
    assert one.scenes == [sid] and rep.scenes == [sid]
    assert one.scene_table()["scene_id"].to_pylist() == [sid]
    assert set(one.start_table()["scene_id"].to_pylist()) == {sid}
    assert one.start_table().equals(full.start_table(sid))
    assert one.header["derived_from"]["manifest_sha256"] == hashlib.sha256((published / MANIFEST).read_bytes()).hexdigest()
    assert not (tmp_path / "one" / "scenes" / full.scenes[0]).exists()
    assert not (tmp_path / "one" / "goals" / f"{full.scenes[0]}.parquet").exists()
    check = share.verify(tmp_path / "one")
    assert check.ok, check.problems
    _same_start(one.start(sid, 2), full.start(sid, 2))
    assert one.goals(sid).equals(full.goals(sid))
    with pytest.raises(StoreError, match="no scene 'nope'"):
        share.pull(pushed, tmp_path / "bad", scenes=["nope"], storage_options=s3["opts"])
    assert not (tmp_path / "bad.partial").exists()


def test_open_store_reads_s3_directly(published, pushed, s3, monkeypatch):
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3["endpoint"])  # what the CLI and botocore read
    remote = sidp_data.open_store(pushed)
    assert remote.is_remote and remote.root == pushed and remote.published and remote.verify_reads
    local = sidp_data.open_store(published)
    assert remote.scenes == local.scenes
    _assert_reads_like(remote, local)
    assert remote.summary()["size_bytes"] == local.summary()["size_bytes"]


def test_a_file_changed_after_publishing_is_named_by_reads_verify_and_pull(one_scene, s3, tmp_path):
    sid, src = sorted(one_scene.items())[0]
    url = f"s3://{BUCKET}/stores/tampered"
    share.push(src, url, storage_options=s3["opts"])
    rel = _chunk(src, sid)  # rgb memory of start 0
    fs, root = s3["fs"], f"{BUCKET}/stores/tampered"
    data = bytearray(fs.cat_file(f"{root}/{rel}"))
    data[100] ^= 0xFF
    fs.pipe_file(f"{root}/{rel}", bytes(data))
    remote = Store.open(url, storage_options=s3["opts"])
    remote.start(sid, 1)  # other chunks read fine
    with pytest.raises(StoreError, match=f"{rel}.*changed after publishing"):
        remote.start(sid, 0)
    rep = share.verify(url, storage_options=s3["opts"])
    assert [p.path for p in rep.problems] == [rel]
    with pytest.raises(share.VerifyError) as err:
        share.pull(url, tmp_path / "copy", storage_options=s3["opts"])
    assert [p.path for p in err.value.problems] == [f"{url}/{rel}"]
    assert not (tmp_path / "copy").exists()
    with pytest.raises(StoreError, match="interrupted pull"):
        sidp_data.open_store(tmp_path / "copy.partial")
    res = runner.invoke(data_app, ["store", "pull", url, str(tmp_path / "copy2"), "--endpoint-url", s3["endpoint"]])
    assert res.exit_code == 1 and rel in res.output


def test_a_file_missing_after_publishing_is_named(one_scene, published, s3, tmp_path):
    sid, src = sorted(one_scene.items())[1]
    url = f"s3://{BUCKET}/stores/missing"
    share.push(src, url, storage_options=s3["opts"])
    rel = f"goals/{sid}.parquet"
    s3["fs"].rm_file(f"{BUCKET}/stores/missing/{rel}")
    assert "missing" in {p.path: p.problem for p in share.verify(url, storage_options=s3["opts"]).problems}[rel]
    with pytest.raises(share.VerifyError, match=rel):
        share.pull(url, tmp_path / "copy", storage_options=s3["opts"])
    assert not (tmp_path / "copy").exists()
    # A pull of another scene does not need that file.
    work = _copy(published, tmp_path / "work")
    (work / rel).unlink()
    other = next(s for s in one_scene if s != sid)
    assert share.verify(share.pull(work, tmp_path / "other", scenes=[other]).dest).ok


def test_pull_killed_midway_resumes_and_never_looks_valid(pushed, s3, tmp_path):
    dest = tmp_path / "copy"
    code = textwrap.dedent(f"""
        import os, signal
        from sidp_data import share
        def progress(done, total, done_bytes, total_bytes):
            if done >= total // 3:
                os.kill(os.getpid(), signal.SIGKILL)
        share.pull({pushed!r}, {str(dest)!r}, storage_options={s3['opts']!r}, progress=progress)
    """)
    env = {**os.environ, **DUMMY_AWS}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == -9, proc.stderr
    assert not dest.exists()
    partial = tmp_path / "copy.partial"
    assert (partial / PULL_STATE).is_file() and not (partial / layout.STORE_JSON).exists()
    with pytest.raises(StoreError, match="interrupted pull"):
        sidp_data.open_store(partial)
    rep = share.pull(pushed, dest, storage_options=s3["opts"])
    assert rep.n_skipped > 0 and rep.n_transferred > 0
    assert share.verify(dest).ok
    assert not partial.exists() and not list(dest.rglob(f"*{share.PART_SUFFIX}"))


# -- file:// and HTTP --------------------------------------------------------------------
def test_file_urls_push_pull_and_open(published, tmp_path):
    url = f"file://{tmp_path}/shared/store"
    rep = share.push(published, url)
    assert rep.n_files == len(share.parse_manifest((published / MANIFEST).read_bytes(), "m").entries)
    assert share.verify(url).ok
    _assert_reads_like(sidp_data.open_store(url), sidp_data.open_store(published))
    sid = sidp_data.open_store(url).scenes[0]
    res = runner.invoke(data_app, ["store", "pull", url, str(tmp_path / "one"), "--scene", sid])
    assert res.exit_code == 0, res.output
    assert share.verify(tmp_path / "one").ok and sidp_data.open_store(tmp_path / "one").scenes == [sid]
    with pytest.raises(StoreError, match="already holds a store"):
        share.push(published, url)


def test_http_is_read_only_and_reads_without_listing(published, http_url, tmp_path):
    url = f"{http_url}/{published.name}"
    remote = sidp_data.open_store(url)
    assert remote.is_remote
    _assert_reads_like(remote, sidp_data.open_store(published))
    rep = share.verify(url)
    assert rep.ok, rep.problems
    sid = remote.scenes[0]
    pulled = share.pull(url, tmp_path / "one", scenes=[sid])
    assert share.verify(pulled.dest).ok
    with pytest.raises(StoreError, match="read-only"):
        share.push(published, f"{http_url}/upload")


_FORKED: Store | None = None


def _depth_sum_in_child(sid: str) -> float:
    return float(_FORKED.start(sid, 0).depth_m.sum())


def test_a_remote_store_survives_fork_and_pickle(published, http_url):
    """DataLoader workers fork (or unpickle) the store: each process reopens its own connections."""
    import multiprocessing
    import pickle

    global _FORKED
    store = sidp_data.open_store(f"{http_url}/{published.name}")
    sid = store.scenes[0]
    want = float(store.start(sid, 0).depth_m.sum())  # the parent's event loop is in use
    _FORKED = store
    try:
        with multiprocessing.get_context("fork").Pool(1) as pool:
            assert pool.apply(_depth_sum_in_child, (sid,)) == want
    finally:
        _FORKED = None
    assert float(pickle.loads(pickle.dumps(store)).start(sid, 0).depth_m.sum()) == want


# -- bad input ---------------------------------------------------------------------------
def _with_manifest(published: Path, dst: Path, extra_rows: dict) -> Path:
    work = _copy(published, dst)
    entries = share.parse_manifest((work / MANIFEST).read_bytes(), "m").entries
    entries.update(extra_rows)
    rows = sorted(entries)
    table = pa.table({"path": rows, "size_bytes": [entries[r][0] for r in rows], "sha256": [entries[r][1] for r in rows]},
                     schema=share.MANIFEST_SCHEMA)
    pq.write_table(table, work / MANIFEST)
    return work


@pytest.mark.parametrize("evil", ["../escaped.bin", "/tmp/sidp-absolute.bin", "scenes/../../escaped.bin", "a\\..\\b"])
def test_unsafe_manifest_paths_are_refused_before_anything_is_written(published, tmp_path, evil):
    src = _with_manifest(published, tmp_path / "src", {evil: (3, hashlib.sha256(b"bad").hexdigest())})
    dest = tmp_path / "deep" / "dest"
    with pytest.raises(StoreError, match="unsafe entry"):
        share.pull(src, dest)
    assert not (tmp_path / "deep").exists()
    assert not (tmp_path / "escaped.bin").exists() and not Path("/tmp/sidp-absolute.bin").exists()
    with pytest.raises(StoreError, match="unsafe entry"):
        share.verify(src)
    with pytest.raises(StoreError, match="unsafe entry"):
        sidp_data.open_store(src).manifest()


def test_newer_major_is_refused_before_download_and_newer_minor_is_read(published, tmp_path):
    major = int(layout.FORMAT_VERSION.split(".")[0])
    for version, ok in ((f"{major + 1}.0", False), (f"{major}.9", True)):
        src = _copy(published, tmp_path / f"v{version}")
        header = json.loads((src / layout.STORE_JSON).read_text())
        header["format_version"] = version
        raw = json.dumps(header).encode()
        (src / layout.STORE_JSON).write_bytes(raw)
        src = _with_manifest(src, tmp_path / f"m{version}", {layout.STORE_JSON: (len(raw), hashlib.sha256(raw).hexdigest())})
        dest = tmp_path / f"dest{version}"
        if ok:
            assert sidp_data.open_store(share.pull(src, dest).dest).format_version == version
        else:
            with pytest.raises(StoreError, match=rf"{major + 1}\.0.*{layout.FORMAT_VERSION}"):
                share.pull(src, dest)
            assert not dest.exists() and not (tmp_path / f"dest{version}.partial").exists()


def test_remote_that_does_not_exist(published, s3, tmp_path):
    with pytest.raises(StoreError, match="bucket 'no-such-bucket' does not exist"):
        share.pull("s3://no-such-bucket/store", tmp_path / "x", storage_options=s3["opts"])
    with pytest.raises(StoreError, match="no store here"):
        Store.open(f"s3://{BUCKET}/nothing/here", storage_options=s3["opts"])
    with pytest.raises(StoreError, match="bucket 'no-such-bucket' does not exist"):
        Store.open("s3://no-such-bucket/store", storage_options=s3["opts"])
    with pytest.raises(StoreError, match="bucket 'no-such-bucket' does not exist"):
        share.push(published, "s3://no-such-bucket/store", storage_options=s3["opts"])
    res = runner.invoke(data_app, ["store", "info", "s3://no-such-bucket/x", "--endpoint-url", s3["endpoint"]])
    assert res.exit_code == 1 and res.output.strip().count("\n") == 0 and "does not exist" in res.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.partial").exists()


def test_remote_that_needs_credentials_is_one_line(pushed, s3, http_url, tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    env.update(AWS_SHARED_CREDENTIALS_FILE=str(tmp_path / "none"), AWS_CONFIG_FILE=str(tmp_path / "none"),
               AWS_EC2_METADATA_DISABLED="true", AWS_ENDPOINT_URL=s3["endpoint"])
    cli = "import sidp_data.cli_store, sidp_data.cli as c; c.main()"
    proc = subprocess.run([sys.executable, "-c", cli, "store", "pull", pushed, str(tmp_path / "x")],
                          capture_output=True, text=True, env=env, timeout=120,
                          cwd=Path(__file__).resolve().parent.parent)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs credentials" in lines[0] and pushed in lines[0], proc.stderr
    assert not (tmp_path / "x.partial").exists()
    with pytest.raises(StoreError, match=r"access denied .*403"):
        sidp_data.open_store(f"{http_url}/private/store")


def test_cli_push_pull_over_s3(one_scene, s3, tmp_path):
    sid, src = sorted(one_scene.items())[0]
    url = f"s3://{BUCKET}/stores/cli"
    res = runner.invoke(data_app, ["store", "push", str(src), url, "--endpoint-url", s3["endpoint"]])
    assert res.exit_code == 0, res.output
    assert "pushed" in res.output and "MB/s" in res.output
    res = runner.invoke(data_app, ["store", "pull", url, str(tmp_path / "one"), "--scene", sid,
                                   "--endpoint-url", s3["endpoint"]])
    assert res.exit_code == 0, res.output
    assert "pulled 1 scenes" in res.output
    res = runner.invoke(data_app, ["store", "verify", url, "--endpoint-url", s3["endpoint"]])
    assert res.exit_code == 0 and "ok:" in res.output, res.output
    res = runner.invoke(data_app, ["store", "publish", str(src)])
    assert res.exit_code == 0 and "already published" in res.output


@pytest.mark.parametrize("cmd", ["info", "publish", "verify", "push", "pull"])
def test_store_commands_have_help(cmd):
    res = runner.invoke(data_app, ["store", cmd, "--help"])
    assert res.exit_code == 0 and "Usage" in res.output, res.output
