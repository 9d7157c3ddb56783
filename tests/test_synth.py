"""The synthetic generator: scene properties, layout on disk, rendering against closed forms."""

import hashlib
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from sidp_data import interndata as idn
from sidp_data import synth
from sidp_data.frames import T_base_camera_from, T_world_base_from_pose

from conftest import SMALL, ground_truth

# PNG depth is quantised to 1e-4 m; float32 ray casting adds ~1e-6 m.
DEPTH_QUANT_M = 0.5e-4 + 1e-5


def test_scene_layout_looks_like_an_indoor_scene():
    cfg = synth.SynthConfig()
    for si in range(6):
        prims, (W, D) = synth.make_scene_layout(np.random.default_rng([3, si]), cfg)
        assert 8.0 <= max(W, D) <= 20.0
        names = [p.name for p in prims]
        assert any("lintel" in n for n in names), "rooms must be joined by doorways"
        assert sum(n.startswith("wall_int") and "seg" in n for n in names) >= 2
        floor = next(p for p in prims if p.role == "floor")
        assert floor.center_m[2] + floor.size_m[2] / 2 == pytest.approx(0.0)
        furniture = [p for p in prims if p.role == "furniture"]
        assert len(furniture) >= 3
        for p in furniture:
            assert p.center_m[2] - p.size_m[2] / 2 >= -1e-9, p.name
    kinds = set()
    for si in range(6):
        prims, _ = synth.make_scene_layout(np.random.default_rng([3, si]), cfg)
        kinds |= {p.kind for p in prims if p.role == "furniture"}
        kinds |= {"table" for p in prims if p.name.endswith("_top")}
    assert {"box", "cylinder", "table"} <= kinds


def test_tables_have_free_space_under_them():
    cfg = synth.SynthConfig()
    for si in range(10):
        prims, _ = synth.make_scene_layout(np.random.default_rng([5, si]), cfg)
        tops = [p for p in prims if p.name.endswith("_top")]
        if tops:
            top = tops[0]
            legs = [p for p in prims if p.name.startswith(top.name[:-4] + "_leg")]
            assert len(legs) == 4
            under = top.center_m[2] - top.size_m[2] / 2
            assert under > 0.6
            return
    pytest.fail("no table in 10 scenes")


def test_same_seed_same_files(tmp_path):
    cfg = synth.SynthConfig(seed=11, scenes=1, episodes_per_scene=1, path_length_m=(2.0, 2.5), write_meshes=("obj", "usda"))
    digests = []
    for run in ("a", "b"):
        synth.synthesize(tmp_path / run, cfg)
        files = sorted(p for p in (tmp_path / run).rglob("*") if p.is_file())
        digests.append({str(p.relative_to(tmp_path / run)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files})
    assert digests[0] == digests[1]
    other = synth.SynthConfig(seed=12, scenes=1, episodes_per_scene=1, path_length_m=(2.0, 2.5), write_meshes=())
    synth.synthesize(tmp_path / "c", other)
    pc = "interndata/synth_d435i/scene_0000/meta/pointcloud.ply"
    assert hashlib.sha256((tmp_path / "c" / pc).read_bytes()).hexdigest() != digests[0][pc]


def test_v05_tree(synth_v05):
    scene_dir = synth_v05 / "interndata" / "synth_d435i" / "scene_0000"
    info = json.loads((scene_dir / idn.INFO_JSON).read_text())
    stats = [json.loads(line) for line in (scene_dir / idn.EPISODES_STATS).read_text().splitlines()]
    parquets = sorted((scene_dir / idn.DATA_DIR).glob("episode_*.parquet"))
    assert len(parquets) == len(stats) == info["total_episodes"] == SMALL["episodes_per_scene"]
    rgb = sorted((scene_dir / idn.RGB_DIR).glob("*.jpg"))
    assert rgb[0].name == "episode_000000_000.jpg"
    tab = pq.read_table(parquets[1])
    assert set(tab.column_names) == set(idn.REQUIRED_COLUMNS)
    assert len(tab.column(idn.COL_INTRINSIC)[0]) == 9 and len(tab.column(idn.COL_ACTION)[0]) == 16
    # index is global within the scene (LeRobot): episode 1 continues after episode 0.
    first = pq.read_table(parquets[0])
    assert tab.column(idn.COL_INDEX)[0].as_py() == len(first)
    assert info["total_frames"] == len(rgb)
    import cv2

    img = cv2.imread(str(rgb[0]))
    assert img.shape == (idn.D435I_HEIGHT, idn.D435I_WIDTH, 3)
    d = cv2.imread(str(sorted((scene_dir / idn.DEPTH_DIR).glob("*.png"))[0]), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (idn.D435I_HEIGHT, idn.D435I_WIDTH)


def test_pointcloud_colour_coded_near_floor_slice(synth_v05):
    from sidp_data.meshio import read_colored_ply

    pts, cols = read_colored_ply(synth_v05 / "interndata/synth_d435i/scene_0000" / idn.POINTCLOUD_PLY)
    assert pts[:, 2].min() >= -0.1 - 1e-6 and pts[:, 2].max() <= 0.71 + 1e-6
    codes = {tuple(c) for c in np.unique(cols, axis=0)}
    assert codes == {idn.PC_OBSTACLE_RGB, idn.PC_FLOOR_RGB, idn.PC_PATH_RGB}
    obstacle = (cols == idn.PC_OBSTACLE_RGB).all(1)
    assert obstacle.sum() > 1000


def test_usd_is_centimetres_y_up(synth_v05):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(synth_v05 / "meshes/scene_0000/scene.usda"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y


def test_mesh_formats_agree(synth_v05):
    from sidp_data.meshio import load_mesh

    meshes = [load_mesh(synth_v05 / f"meshes/scene_0000/scene.{ext}") for ext in ("obj", "glb", "usda")]
    for m in meshes[1:]:
        np.testing.assert_allclose(m.bounds_m(), meshes[0].bounds_m(), atol=1e-5)
        assert len(m.faces) == len(meshes[0].faces)
    assert meshes[0].bounds_m()[0, 2] == pytest.approx(-synth.FLOOR_THICKNESS_M)


def test_expert_paths_are_collision_free_and_shortest(synth_v05):
    meta, gt = ground_truth(synth_v05)
    prims = [synth.Primitive(**p) for p in meta["primitives"]]
    cfg = synth.SynthConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items()})
    grid = synth.make_plan_grid(prims, meta["footprint_m"], cfg)
    for e, ep in enumerate(meta["episodes"]):
        pose = gt[f"base_pose_world_{e}"]
        # Clearance of every point against the analytic footprints, on a fine grid around the path.
        xs = pose[:, 0][:, None] + np.linspace(-0.25, 0.25, 11)[None]
        ys = pose[:, 1][:, None] + np.linspace(-0.25, 0.25, 11)[None]
        for i in range(len(pose)):
            occ = synth.footprint_mask(prims, xs[i], ys[i])
            X, Y = np.meshgrid(xs[i] - pose[i, 0], ys[i] - pose[i, 1], indexing="ij")
            assert not (occ & (X ** 2 + Y ** 2 <= cfg.robot_radius_m ** 2)).any(), f"episode {e} frame {i} collides"
        step = np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1)
        assert step.max() <= cfg.step_m + 1e-9
        # Shortest: at least the straight line and no longer than the 8-connected grid
        # geodesic it was pulled from (string pulling only shortens), within a cell.
        straight = np.linalg.norm(pose[-1, :2] - pose[0, :2])
        geo = _grid_geodesic(grid, pose[0, :2], pose[-1, :2])
        assert straight - 1e-6 <= ep["path_length_m"] <= geo + 2 * grid.cell_m


def _grid_geodesic(grid, a, b):
    from scipy.sparse.csgraph import dijkstra

    g = synth._grid_graph(grid.free, grid.cell_m)
    ny = grid.free.shape[1]
    ia, ib = grid.to_cell(a), grid.to_cell(b)
    d = dijkstra(g, indices=int(ia[0] * ny + ia[1]))
    return d[int(ib[0] * ny + ib[1])]


def test_camera_height_and_pitch_ranges(synth_v05):
    meta, gt = ground_truth(synth_v05)
    for e, ep in enumerate(meta["episodes"]):
        assert 0.26 <= ep["camera_height_m"] <= 1.47
        assert 0.0 <= np.rad2deg(ep["camera_pitch_rad"]) <= 30.0
        np.testing.assert_allclose(gt[f"T_world_camera_{e}"][:, 2, 3], ep["camera_height_m"])


def test_depth_render_matches_analytic_plane():
    """A camera facing a wall at a known distance: depth (z, not ray length) is
    exactly the distance on every pixel that sees the wall."""
    import trimesh

    from sidp_data.meshio import MeshPart

    wall = trimesh.creation.box(extents=[0.1, 20, 6], transform=trimesh.transformations.translation_matrix([4.05, 0, 1]))
    r = synth.Renderer([MeshPart("floor", wall.vertices, wall.faces)], idn.D435I_K, idn.D435I_WIDTH, idn.D435I_HEIGHT)
    T = T_world_base_from_pose(np.array([0.0, 0.0, 0.0])) @ T_base_camera_from(1.0, 0.0)
    _, depth = r.render(T)
    np.testing.assert_allclose(depth, 4.0, atol=1e-5)
    raw = synth.depth_to_png_u16(depth)
    assert (raw == 40000).all()
    # Pitched down 20 deg: the centre pixel's ray meets the wall 4 m ahead at height 1 - 4 tan(20).
    T = T_base_camera_from(1.0, np.deg2rad(20.0))
    _, depth = r.render(T)
    c = depth[int(idn.D435I_K[1, 2]), int(idn.D435I_K[0, 2])]
    assert c == pytest.approx(4.0 / np.cos(np.deg2rad(20.0)), abs=1e-4)


def test_no_hit_is_65535():
    raw = synth.depth_to_png_u16(np.array([[np.inf, 7.0, 1.0]], np.float32))
    assert raw.tolist() == [[65535, 65535, 10000]]
