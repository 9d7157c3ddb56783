"""build-esdf through the store: sources, nav maps against the generator's analytic
footprints, query API, preview, bad input leaving the store unchanged."""

import hashlib
import json
import shutil

import numpy as np
import pytest
import torch

import sidp_data
from sidp_data import synth
from sidp_data.errors import InputDataError, StoreError
from sidp_data.maps import OUTSIDE_VALUE_M, MapsConfig, build_esdf

from conftest import ground_truth


def tree_digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_maps_in_store(store_maps, synth_v05):
    store = sidp_data.open_store(store_maps)
    meta, gt = ground_truth(synth_v05, "scene_0000")
    sid = meta["scene_id"]
    vol = store.esdf(sid)
    assert vol.attrs["voxel_size_m"] == 0.1 and vol.attrs["source"]["kind"] == "mesh"
    assert vol.attrs["source"]["path"].endswith(".usda")  # the registered USD (cm, Y-up) is preferred
    # Camera centres are free, at least ~their distance to the floor/walls minus a voxel.
    cams = gt["T_world_camera_0"][:, :3, 3]
    d = vol.signed_distance(cams)
    assert (d > 0).all()
    # Points inside a furniture box are occupied.
    prims = [synth.Primitive(**p) for p in meta["primitives"]]
    boxes = [p for p in prims if p.role == "furniture" and p.kind == "box" and min(p.size_m) > 0.35]
    inside = np.array([p.center_m for p in boxes])
    assert (vol.signed_distance(inside) < 0).all()
    # Outside the volume: the documented value, no index error.
    far = np.array([[1e4, 0, 0], [np.nan, 0, 0]])
    assert (vol.signed_distance(far) == OUTSIDE_VALUE_M).all()
    # torch path agrees with numpy.
    pts = np.concatenate([cams, inside])
    t = vol.signed_distance_torch(torch.from_numpy(pts).float()).numpy()
    np.testing.assert_allclose(t, vol.signed_distance(pts), atol=2e-3)


def test_nav_maps_match_analytic_footprints(store_maps, synth_v05):
    store = sidp_data.open_store(store_maps)
    meta, gt = ground_truth(synth_v05, "scene_0000")
    nav = store.nav(meta["scene_id"])
    prims = [synth.Primitive(**p) for p in meta["primitives"]]
    X, Y = nav.traversable.shape
    xs = nav.origin_xy_m[0] + nav.voxel_size_m * np.arange(X)
    ys = nav.origin_xy_m[1] + nav.voxel_size_m * np.arange(Y)
    occ = synth.footprint_mask([p for p in prims if p.center_m[2] - p.size_m[2] / 2 < 1.5], xs, ys)
    from scipy import ndimage

    dist = ndimage.distance_transform_edt(~occ) * nav.voxel_size_m
    inside_plan = (xs[:, None] > 0) & (xs[:, None] < meta["footprint_m"][0]) & (ys[None] > 0) & (ys[None] < meta["footprint_m"][1])
    # Well clear of every footprint (radius + a voxel + the grid EDT's own error): traversable.
    clear = inside_plan & (dist >= nav.robot_radius_m + 2.5 * nav.voxel_size_m)
    assert nav.traversable[clear].mean() > 0.99
    # On or near a footprint: never traversable.
    blocked = dist <= nav.robot_radius_m - 1.5 * nav.voxel_size_m
    assert not nav.traversable[blocked].any()
    # Every expert path of the scene lies on one island.
    for e in range(len(meta["episodes"])):
        ij = nav.to_cell(gt[f"base_pose_world_{e}"][:, :2])
        labels = nav.island[ij[:, 0], ij[:, 1]]
        assert (labels > 0).mean() > 0.95 and len(set(labels[labels > 0])) == 1


def test_obj_and_usd_give_the_same_esdf(store_v05, synth_v05, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(store_v05, dst)
    sid = sidp_data.open_store(dst).scenes[0]
    vols = {}
    for ext in ("obj", "usda"):
        build_esdf(dst, MapsConfig(voxel_size_m=0.1), scenes=[sid], mesh=synth_v05 / f"meshes/scene_0000/scene.{ext}")
        vols[ext] = sidp_data.open_store(dst).esdf(sid)
    a, b = vols["obj"], vols["usda"]
    assert a.grid == b.grid
    # The USD goes through cm -> m and Y-up -> Z-up: float32 rounding only.
    assert np.abs(a.esdf_m - b.esdf_m).max() <= 2e-3


def test_pointcloud_source(store_v05, synth_v05, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(store_v05, dst)
    sid = sidp_data.open_store(dst).scenes[0]
    pc = synth_v05 / "interndata/synth_d435i/scene_0000/meta/pointcloud.ply"
    # The cloud is a near-floor slice: band within its height.
    rep = build_esdf(dst, MapsConfig(voxel_size_m=0.1, band_min_m=0.3, band_max_m=0.6), scenes=[sid], pointcloud=pc)
    assert rep.stats[sid]["traversable_cells"] > 100
    assert sidp_data.open_store(dst).esdf(sid).attrs["source"]["kind"] == "pointcloud"


def test_preview(store_v05, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(store_v05, dst)
    sid = sidp_data.open_store(dst).scenes[1]
    rep = build_esdf(dst, MapsConfig(voxel_size_m=0.1), scenes=[sid], preview=tmp_path / "p.png")
    import cv2

    img = cv2.imread(str(rep.previews[0]))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100


def test_missing_maps_named(store_v05):
    store = sidp_data.open_store(store_v05)
    with pytest.raises(StoreError, match="no ESDF"):
        store.esdf(store.scenes[0])
    with pytest.raises(StoreError, match="no navigation maps"):
        store.nav(store.scenes[0])


@pytest.mark.parametrize("case", ["empty_obj", "nan_vertex", "unsupported", "usd_no_mesh", "budget", "no_obstacles", "closed_no_seed"])
def test_bad_input_leaves_store_unchanged(store_v05, synth_v05, tmp_path, case):
    dst = tmp_path / "s"
    shutil.copytree(store_v05, dst)
    before = tree_digest(dst)
    sid = sidp_data.open_store(dst).scenes[0]
    kw, cfg = {}, MapsConfig(voxel_size_m=0.1)
    if case == "empty_obj":
        p = tmp_path / "empty.obj"
        p.write_text("# nothing\n")
        kw["mesh"], match = p, "no .*faces|empty"
    elif case == "nan_vertex":
        p = tmp_path / "nan.obj"
        p.write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
        kw["mesh"], match = p, "NaN|nan|finite"
    elif case == "unsupported":
        p = tmp_path / "scene.stl2"
        p.write_text("solid")
        kw["mesh"], match = p, "unsupported"
    elif case == "usd_no_mesh":
        p = tmp_path / "empty.usda"
        p.write_text('#usda 1.0\n(\n    metersPerUnit = 0.01\n    upAxis = "Y"\n)\ndef Xform "World"\n{\n}\n')
        kw["mesh"], match = p, "no UsdGeom.Mesh prims"
    elif case == "budget":
        cfg, match = MapsConfig(voxel_size_m=0.1, max_voxels=1000), "--max-voxels.*coarser --voxel-size-m or --bounds"
    elif case == "no_obstacles":
        from sidp_data.meshio import read_colored_ply, write_colored_ply

        pts, cols = read_colored_ply(synth_v05 / "interndata/synth_d435i/scene_0000/meta/pointcloud.ply")
        keep = ~(cols == np.array([0, 0, 128], np.uint8)).all(1)
        p = tmp_path / "pointcloud.ply"
        write_colored_ply(p, pts[keep], cols[keep])
        kw["pointcloud"], match = p, "no obstacle points"
    else:
        cfg, match = MapsConfig(voxel_size_m=0.1, use_start_seeds=False), "seed"
    with pytest.raises(InputDataError, match=match) as err:
        build_esdf(dst, cfg, scenes=[sid], **kw)
    assert "\n" not in str(err.value)
    assert tree_digest(dst) == before


def test_header_records_stage(store_maps):
    header = json.loads((store_maps / "store.json").read_text())
    assert header["stages"]["build-esdf"]["config"]["voxel_size_m"] == 0.1
    assert "sample-goals" in header["stages"]


def test_user_seed_point_makes_a_closed_building_work(store_v05, synth_v05, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(store_v05, dst)
    store = sidp_data.open_store(dst)
    sid = store.scenes[0]
    r = store.start_table(sid).to_pylist()[0]
    cfg = MapsConfig(voxel_size_m=0.1, use_start_seeds=False, seed_points_m=((r["base_x_m"], r["base_y_m"], 1.0),))
    rep = build_esdf(dst, cfg, scenes=[sid])
    assert rep.stats[sid]["seed_source"] == "given" and rep.stats[sid]["traversable_cells"] > 1000


def test_cli_build_esdf_and_sample_goals(store_v05, tmp_path):
    from typer.testing import CliRunner

    from sidp_data.cli import app

    dst = tmp_path / "s"
    shutil.copytree(store_v05, dst)
    runner = CliRunner()
    res = runner.invoke(app, ["build-esdf", "--store", str(dst), "--voxel-size-m", "0.1", "--preview", str(tmp_path / "e.png")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["sample-goals", "--store", str(dst), "--goals-per-start", "4", "--preview-dir", str(tmp_path / "g")])
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "g").glob("*_goals.png"))) == 2
    res = runner.invoke(app, ["build-esdf", "--store", str(dst), "--band-m", "0.2,1.5"])
    assert res.exit_code == 2 and "robot_radius_m" in res.output
