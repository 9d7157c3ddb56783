"""import-episodes against the generator's ground truth, and every bad input."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import sidp_data
from sidp_data import interndata as idn
from sidp_data import layout
from sidp_data.errors import InputDataError, StoreError
from sidp_data.frames import to_base_frame
from sidp_data.images import letterbox, letterbox_K
from sidp_data.ingest import ImportConfig, import_episodes, memory_indices

from conftest import ground_truth

# Depth PNGs hold 1e-4 m steps.
DEPTH_QUANT_M = 0.5e-4 + 1e-6
# Poses go through float32 parquet columns.
POSE_ATOL = 1e-5


def test_store_lists_scenes_and_reads_starts(store_v05):
    store = sidp_data.open_store(store_v05)
    assert store.scenes == ["synth_d435i__scene_0000", "synth_d435i__scene_0001"]
    assert store.format_version == layout.FORMAT_VERSION
    starts = store.starts(store.scenes[0])
    obs = starts[1]
    assert obs.rgb_memory.shape == (8, 224, 224, 3) and obs.rgb_memory.dtype == np.uint8
    assert obs.depth_m.shape == (224, 224) and obs.depth_m.dtype == np.float32
    assert obs.expert_path_base.shape == (24, 3)
    with pytest.raises(IndexError):
        starts[len(starts)]
    with pytest.raises(StoreError, match="no scene"):
        store.starts("nope")


def test_import_matches_ground_truth(store_v05, synth_v05):
    store = sidp_data.open_store(store_v05)
    meta, gt = ground_truth(synth_v05, "scene_0000")
    sid = meta["scene_id"]
    tab = store.start_table(sid).to_pylist()
    starts = store.starts(sid)
    assert len(tab) == len(starts) > 0
    scene_dir = synth_v05 / "interndata/synth_d435i/scene_0000"
    rgb_files = sorted((scene_dir / idn.RGB_DIR).glob("*.jpg"))
    offsets = np.cumsum([0] + [len(gt[f"index_{e}"]) for e in range(len(meta["episodes"]))])
    for row in tab:
        e, f = row["episode_index"], row["frame_index"]
        assert f % 5 == 0
        obs = starts[row["start_id"]]
        np.testing.assert_allclose(obs.T_world_camera, gt[f"T_world_camera_{e}"][f], atol=POSE_ATOL)
        np.testing.assert_allclose(obs.T_base_camera, gt[f"T_base_camera_{e}"][f], atol=POSE_ATOL)
        np.testing.assert_allclose(obs.K, letterbox_K(np.array(meta["K"]), 270, 480, 224), atol=1e-4)
        pose = gt[f"base_pose_world_{e}"]
        np.testing.assert_allclose(obs.base_pose_world[:2], pose[f, :2], atol=POSE_ATOL)
        assert abs(np.angle(np.exp(1j * (obs.base_pose_world[2] - pose[f, 2])))) < 1e-4
        # Expert future: frames f+4 .. f+96 of the ground-truth path in the start's base frame.
        fut = np.arange(f + 4, f + 97, 4)
        valid = fut < len(pose)
        np.testing.assert_array_equal(obs.expert_path_valid, valid)
        want = to_base_frame(pose[np.minimum(fut, len(pose) - 1)], pose[f])
        np.testing.assert_allclose(obs.expert_path_base[:, :2], want[:, :2], atol=1e-4)
        assert row["n_future_valid"] == valid.sum()
        assert row["camera_height_m"] == pytest.approx(meta["episodes"][e]["camera_height_m"], abs=1e-5)
        assert row["camera_pitch_down_rad"] == pytest.approx(meta["episodes"][e]["camera_pitch_rad"], abs=1e-4)
        # RGB memory: every 4th frame back from f, the episode's first frame repeated before its start.
        mem = np.maximum(np.arange(f - 28, f + 1, 4), 0)
        np.testing.assert_array_equal(obs.memory_frame_index, mem)
        for j in (0, 7):
            want_rgb = letterbox(idn.read_rgb(rgb_files[offsets[e] + mem[j]]), 224)
            np.testing.assert_array_equal(obs.rgb_memory[j], want_rgb)


def test_depth_in_metres_matches_a_fresh_render(store_v05, synth_v05, tmp_path):
    """Depth read from the store equals the mesh ray-cast from the ground-truth pose: at
    native size exactly (to the PNG's 1e-4 m), and letterboxed against a render with the
    stored (letterboxed) K, which checks the intrinsics conversion too."""
    from sidp_data import synth

    meta, gt = ground_truth(synth_v05, "scene_0001")
    parts = synth.primitive_meshes([synth.Primitive(**p) for p in meta["primitives"]])
    import_episodes(synth_v05, tmp_path / "native", ImportConfig(image_side_px=0))
    native = sidp_data.open_store(tmp_path / "native").starts(meta["scene_id"])[0]
    _, depth = synth.Renderer(parts, np.array(meta["K"]), *meta["image_wh"]).render(gt["T_world_camera_0"][0])
    valid = np.isfinite(depth) & (depth < 6.5)
    assert valid.mean() > 0.5
    np.testing.assert_allclose(native.depth_m[valid], depth[valid], atol=DEPTH_QUANT_M)
    assert (native.depth_m[~valid] == 0).all()
    assert native.rgb_memory.shape == (8, 270, 480, 3)

    boxed = sidp_data.open_store(store_v05).starts(meta["scene_id"])[0]
    _, d224 = synth.Renderer(parts, boxed.K.astype(np.float64), 224, 224).render(gt["T_world_camera_0"][0])
    both = (boxed.depth_m > 0) & np.isfinite(d224) & (d224 < 6.5)
    assert both.mean() > 0.3
    # Nearest resampling picks a source pixel within half an output pixel: depth edges differ,
    # smooth surfaces agree to millimetres.
    assert np.median(np.abs(boxed.depth_m[both] - d224[both])) < 5e-3


def test_memory_padding_repeats_earliest_frame():
    np.testing.assert_array_equal(memory_indices(np.array([0, 9, 40]))[:, :],
                                  [[0] * 8, [0, 0, 0, 0, 0, 1, 5, 9], [12, 16, 20, 24, 28, 32, 36, 40]])


def test_v01_layout_gives_the_same_starts(synth_v01, synth_v05, tmp_path):
    """The legacy layout (unpadded %d names, one folder per trajectory) of the same seed
    imports to the same start observations as v0.5; unpadded names are naturally sorted."""
    a = import_episodes(synth_v01, tmp_path / "a", ImportConfig(start_every=7))
    assert any("unpadded frame names" in w for w in a.warnings)
    import_episodes(synth_v05, tmp_path / "b", ImportConfig(start_every=7))
    sa, sb = sidp_data.open_store(tmp_path / "a"), sidp_data.open_store(tmp_path / "b")
    assert sa.scenes == sb.scenes
    rows = sa.scene_table().to_pylist()
    assert rows[0]["layout"] == "v0.1" and rows[0]["unpadded_frame_names"]
    assert {s["kind"] for s in rows[0]["sources"]} == {"path", "mesh"}
    for sid in sa.scenes:
        A, B = sa.starts(sid), sb.starts(sid)
        assert len(A) == len(B)
        for i in (0, len(A) - 1):
            np.testing.assert_array_equal(A[i].rgb_memory, B[i].rgb_memory)
            np.testing.assert_array_equal(A[i].depth_m, B[i].depth_m)
            np.testing.assert_allclose(A[i].T_world_camera, B[i].T_world_camera)


def test_sources_registered(store_v05):
    store = sidp_data.open_store(store_v05)
    src = store.sources(store.scenes[0])
    kinds = sorted(s["kind"] for s in src)
    assert kinds == ["mesh", "mesh", "mesh", "pointcloud"]
    assert all(len(s["sha256"]) == 64 and s["size_bytes"] > 0 for s in src)


def test_tables_follow_schemas(store_v05):
    from sidp_data.schema import TABLE_SCHEMAS, check_table

    for name, schema in TABLE_SCHEMAS.items():
        tab = pq.read_table(store_v05 / name)
        assert check_table(tab, schema, name) == []
        assert tab.schema.metadata[b"schema_version"] == schema.metadata[b"schema_version"]
        unit = {f.name: (f.metadata or {}).get(b"unit") for f in tab.schema}
        if name == layout.STARTS_TABLE:
            assert unit["base_x_m"] == b"m"


# -- bad input ---------------------------------------------------------------------------
@pytest.fixture()
def scene_copy(synth_v05, tmp_path):
    """A private copy of the v0.5 sample to damage."""
    root = tmp_path / "src"
    shutil.copytree(synth_v05 / "interndata", root)
    return root, root / "synth_d435i" / "scene_0000"


def _fails(source, tmp_path, match, cfg=ImportConfig()):
    target = tmp_path / "store"
    with pytest.raises(InputDataError, match=match) as err:
        import_episodes(source, target, cfg)
    assert not target.exists(), "a failed import must not leave a store"
    assert not list(tmp_path.glob("store.partial-*")), "a failed import must not leave partial folders"
    assert "\n" not in str(err.value)
    return str(err.value)


def test_missing_image(scene_copy, tmp_path):
    root, scene = scene_copy
    victim = sorted((scene / idn.RGB_DIR).glob("*.jpg"))[-1]
    victim.unlink()
    msg = _fails(root, tmp_path, "frame")
    assert "scene_0000" in msg


def test_missing_parquet(scene_copy, tmp_path):
    root, scene = scene_copy
    sorted((scene / idn.DATA_DIR).glob("*.parquet"))[-1].unlink()
    msg = _fails(root, tmp_path, "episodes_stats|lists")
    assert "episodes_stats.jsonl" in msg


def test_frame_count_mismatch(scene_copy, tmp_path):
    root, scene = scene_copy
    # Drop one row from the first episode's parquet: its frames no longer line up.
    p = sorted((scene / idn.DATA_DIR).glob("*.parquet"))[0]
    tab = pq.read_table(p)
    pq.write_table(tab.slice(0, len(tab) - 1), p)
    msg = _fails(root, tmp_path, "frame count does not match|episode")
    assert "episode_00000" in msg


def test_corrupted_jpeg(scene_copy, tmp_path):
    root, scene = scene_copy
    victim = sorted((scene / idn.RGB_DIR).glob("*.jpg"))[0]
    data = victim.read_bytes()
    victim.write_bytes(data[:3] + bytes(np.random.default_rng(0).integers(0, 255, 200, dtype=np.uint8)))
    msg = _fails(root, tmp_path, "corrupted")
    assert victim.name in msg


def test_garbage_png(scene_copy, tmp_path):
    root, scene = scene_copy
    victim = sorted((scene / idn.DEPTH_DIR).glob("*.png"))[0]
    victim.write_bytes(b"not a png at all")
    msg = _fails(root, tmp_path, "corrupted")
    assert victim.name in msg


def test_depth_in_millimetres_is_refused(scene_copy, tmp_path):
    import cv2

    root, _ = scene_copy
    for p in sorted(root.rglob("observation.images.depth/*.png")):
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.float64)
        mm = np.where(raw == idn.DEPTH_NO_HIT, 0, np.round(raw / 10.0))  # metres x 1000
        cv2.imwrite(str(p), mm.astype(np.uint16))
    msg = _fails(root, tmp_path, "wrongly scaled")
    assert "--depth-scale" in msg and "scale 1000 per metre" in msg
    # The same data with the right scale imports.
    rep = import_episodes(root, tmp_path / "ok", ImportConfig(depth_scale_per_m=1000.0))
    assert rep.starts > 0


def test_depth_scale_trap_x10_is_refused(synth_v05, tmp_path):
    # The /1000 loader on 1e-4 m data reads every depth 10x too far.
    _fails(synth_v05, tmp_path, "wrongly scaled", ImportConfig(depth_scale_per_m=1000.0))


@pytest.mark.parametrize("damage", ["nan", "non-rigid"])
def test_bad_pose(scene_copy, tmp_path, damage):
    root, scene = scene_copy
    p = sorted((scene / idn.DATA_DIR).glob("*.parquet"))[1]
    tab = pq.read_table(p)
    action = np.array(tab.column(idn.COL_ACTION).to_pylist(), dtype=np.float32)
    if damage == "nan":
        action[3, 3] = np.nan
    else:
        action[3, 0] *= 1.2  # scale the rotation's first column
    col = pa.FixedSizeListArray.from_arrays(pa.array(action.ravel()), 16)
    pq.write_table(tab.set_column(tab.column_names.index(idn.COL_ACTION), idn.COL_ACTION, col), p)
    msg = _fails(root, tmp_path, "NaN|non-rigid")
    assert "row 3" in msg and p.name in msg


def test_empty_source(tmp_path):
    (tmp_path / "empty").mkdir()
    _fails(tmp_path / "empty", tmp_path, "no InternData-N1 episodes")
    _fails(tmp_path / "missing", tmp_path, "does not exist")


def test_target_that_is_not_a_store(store_v05, synth_v05, tmp_path):
    folder = tmp_path / "notastore"
    folder.mkdir()
    (folder / "precious.txt").write_text("keep me")
    with pytest.raises(StoreError, match="not a store"):
        import_episodes(synth_v05, folder, ImportConfig())
    assert (folder / "precious.txt").read_text() == "keep me"
    with pytest.raises(StoreError, match="not a scene store"):
        sidp_data.open_store(folder)
    with pytest.raises(StoreError, match="already holds a store"):
        import_episodes(synth_v05, store_v05, ImportConfig())


def test_cli_bad_input_is_one_line_without_traceback(scene_copy, tmp_path):
    root, scene = scene_copy
    sorted((scene / idn.RGB_DIR).glob("*.jpg"))[0].write_bytes(b"\xff\xd8\xffjunk")
    proc = subprocess.run([sys.executable, "-m", "sidp_data.cli", "import-episodes", str(root), "--store", str(tmp_path / "s")],
                          capture_output=True, text=True)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "episode_000000_000.jpg" in lines[0] and "corrupted" in lines[0]
    assert not (tmp_path / "s").exists()
    proc = subprocess.run([sys.executable, "-m", "sidp_data.cli", "store", "info", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 1 and "not a scene store" in proc.stderr and "Traceback" not in proc.stderr
