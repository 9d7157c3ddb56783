"""sidp_data.meshio: every reader lands in z-up metres; every writer round-trips."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh

from sidp_data.errors import InputDataError
from sidp_data.meshio import (
    SUPPORTED_MESH_SUFFIXES,
    MeshPart,
    load_mesh,
    read_colored_ply,
    write_colored_ply,
    write_glb,
    write_obj,
    write_usd,
)

# float32 storage (glTF accessors, USD point3f) in centimetres over a ~6 m scene
# is good to ~1e-6 m; 1e-5 m leaves an order of magnitude of headroom.
ROUND_TRIP_TOL_M = 1e-5
# OBJ is written with 17 significant digits: float64 exact, up to parsing.
OBJ_TOL_M = 1e-9
# Hand-authored USD points are float32 in metres near 1..10 m.
USD_FLOAT32_TOL_M = 1e-5


def _part(name: str, mesh: trimesh.Trimesh, color=(200, 200, 200)) -> MeshPart:
    return MeshPart(name, np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), color)


@pytest.fixture(scope="module")
def scene_parts() -> list[MeshPart]:
    """Three boxes and a cylinder, z-up metres, not symmetric about any axis."""
    parts = []
    boxes_m = [
        ((0.0, 0.0, 0.5), (1.0, 2.0, 1.0)),
        ((3.0, 1.0, 1.0), (0.5, 0.5, 2.0)),
        ((-2.0, 4.0, 0.25), (2.0, 1.0, 0.5)),
    ]
    for i, (centre_m, extents_m) in enumerate(boxes_m):
        box = trimesh.creation.box(extents=extents_m)
        box.apply_translation(centre_m)
        parts.append(_part(f"box {i}", box, (255, 40 * i, 0)))
    cyl = trimesh.creation.cylinder(radius=0.3, height=1.5, sections=16)
    cyl.apply_translation((1.0, -2.0, 0.75))
    parts.append(_part("table_01", cyl, (0, 0, 128)))
    return parts


def _sorted_rows(v: np.ndarray) -> np.ndarray:
    """Rows sorted lexicographically after rounding, so float noise cannot reorder them."""
    key = np.round(v, 6)
    return v[np.lexsort(key.T[::-1])]


def _zup_to_yup(v: np.ndarray) -> np.ndarray:
    """(x, y, z)_zup -> (x, z, -y)_yup, written out independently of the module."""
    return np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1)


def _signed_volume_m3(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Sum of closed-part volumes; negative if the winding is inverted."""
    return float(trimesh.Trimesh(vertices, faces, process=False).volume)


def _write(fmt: str, path, parts):
    if fmt == "obj":
        write_obj(path, parts)
    elif fmt == "glb":
        write_glb(path, parts)
    else:
        write_usd(path, parts, meters_per_unit=0.01, up_axis="Y")


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("suffix", [".obj", ".glb", ".usda", ".usdc", ".usd", ".usdz"])
def test_multi_part_scene_round_trips_in_every_format(tmp_path, scene_parts, suffix):
    path = tmp_path / f"scene{suffix}"
    _write(suffix.lstrip("."), path, scene_parts)

    mesh = load_mesh(path)

    ref_v = np.concatenate([p.vertices_m for p in scene_parts])
    ref_f_count = sum(len(p.faces) for p in scene_parts)
    tol = OBJ_TOL_M if suffix == ".obj" else ROUND_TRIP_TOL_M
    assert mesh.vertices_m.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert mesh.n_parts == len(scene_parts)
    assert mesh.source == str(path)
    assert len(mesh.faces) == ref_f_count
    np.testing.assert_allclose(mesh.bounds_m(), [ref_v.min(0), ref_v.max(0)], atol=tol)
    np.testing.assert_allclose(_sorted_rows(mesh.vertices_m), _sorted_rows(ref_v), atol=tol)
    # Outward winding survives the axis change (a reflection would flip the sign).
    ref_volume = sum(_signed_volume_m3(p.vertices_m, p.faces) for p in scene_parts)
    assert _signed_volume_m3(mesh.vertices_m, mesh.faces) == pytest.approx(ref_volume, rel=1e-5)


def test_usdz_packaged_by_usdutils_reads(tmp_path, scene_parts):
    from pxr import Sdf, UsdUtils

    crate = tmp_path / "scene.usdc"
    write_usd(crate, scene_parts)
    package = tmp_path / "packaged.usdz"
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(crate)), str(package))

    np.testing.assert_allclose(load_mesh(package).bounds_m(), load_mesh(crate).bounds_m(), atol=1e-12)


def test_glb_file_is_y_up_metres_with_node_translations(tmp_path, scene_parts):
    """Read the GLB's JSON chunk directly: the file itself, not only our reader, is Y-up."""
    path = tmp_path / "scene.glb"
    write_glb(path, scene_parts)
    data = path.read_bytes()
    magic, _, _ = struct.unpack_from("<4sII", data, 0)
    json_len, json_type = struct.unpack_from("<I4s", data, 12)
    assert magic == b"glTF" and json_type == b"JSON"
    gltf = json.loads(data[20 : 20 + json_len])

    nodes = {n["name"]: n for n in gltf["nodes"] if "mesh" in n}
    assert len(nodes) == len(scene_parts)
    # box 1: z-up centroid (3, 1, 1) m -> Y-up (x, z, -y) = (3, 1, -1) m.
    node = nodes["box 1"]
    translation = node.get("translation") or np.asarray(node["matrix"]).reshape(4, 4).T[:3, 3]
    np.testing.assert_allclose(translation, [3.0, 1.0, -1.0], atol=1e-6)


def test_usd_file_declares_stage_units_and_up_axis(tmp_path, scene_parts):
    from pxr import Usd, UsdGeom

    path = tmp_path / "scene.usda"
    write_usd(path, scene_parts, meters_per_unit=0.01, up_axis="Y")
    assert path.read_text().startswith("#usda")
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    assert stage.GetDefaultPrim().GetPath() == "/World"
    prim = stage.GetPrimAtPath("/World/box_1")
    ops = UsdGeom.Xformable(prim).GetOrderedXformOps()
    # z-up centroid (3, 1, 1) m -> Y-up cm (300, 100, -100).
    assert [op.GetOpName() for op in ops] == ["xformOp:translate"]
    np.testing.assert_allclose(np.array(ops[0].Get()), [300.0, 100.0, -100.0], atol=1e-6)
    color = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor").Get()
    np.testing.assert_allclose(np.array(color)[0], np.array([255, 40, 0]) / 255.0, atol=1e-6)
    write_usd(tmp_path / "scene.usdc", scene_parts)
    assert (tmp_path / "scene.usdc").read_bytes()[:8] == b"PXR-USDC"


def test_obj_writes_one_group_and_material_per_part(tmp_path, scene_parts):
    path = tmp_path / "scene.obj"
    write_obj(path, scene_parts)
    text = path.read_text()
    assert text.count("\no ") == len(scene_parts)
    assert "o box_1\n" in text  # whitespace in names is not legal in OBJ group names
    assert "Kd 0.000000 0.000000 0.501961" in (tmp_path / "scene.mtl").read_text()


# ----------------------------------------------------------------------------- USD specifics


def _define_mesh(stage, prim_path, points, counts, indices):
    from pxr import UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray(list(counts)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(list(indices)))
    return mesh


def _new_stage(path, up_axis="Z", meters_per_unit=1.0):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up_axis == "Z" else UsdGeom.Tokens.y)
    if meters_per_unit is not None:
        UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    return stage


def test_usd_nested_xforms_match_hand_computed_transform(tmp_path):
    from pxr import Gf, UsdGeom

    path = tmp_path / "nested.usda"
    stage = _new_stage(path, "Z", 1.0)
    parent = UsdGeom.Xform.Define(stage, "/World")
    parent.AddTranslateOp().Set(Gf.Vec3d(1.0, 2.0, 3.0))
    parent.AddRotateZOp().Set(90.0)
    parent.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))
    child = UsdGeom.Xform.Define(stage, "/World/Child")
    child.AddTranslateOp().Set(Gf.Vec3d(0.5, 0.0, 0.0))
    local = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    _define_mesh(stage, "/World/Child/Tet", local, [3, 3, 3, 3], [0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3])
    stage.GetRootLayer().Save()

    mesh = load_mesh(path)

    # xformOpOrder [translate, rotateZ, scale] applies scale first; the child sits inside.
    p = local + [0.5, 0.0, 0.0]
    p = 2.0 * p
    p = np.stack([-p[:, 1], p[:, 0], p[:, 2]], axis=1)  # +90 deg about z
    expected = p + [1.0, 2.0, 3.0]
    np.testing.assert_allclose(mesh.vertices_m, expected, atol=USD_FLOAT32_TOL_M)
    np.testing.assert_array_equal(mesh.faces, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    assert mesh.n_parts == 1


def test_usd_quads_and_pentagon_triangulate_to_right_count_and_area(tmp_path):
    path = tmp_path / "polys.usda"
    stage = _new_stage(path, "Z", 1.0)
    # Two unit quads side by side, then a "house" pentagon of area 2 + 1 = 3 m^2.
    points = [
        (0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 1, 0), (1, 1, 0), (2, 1, 0),
        (10, 0, 0), (12, 0, 0), (12, 1, 0), (11, 2, 0), (10, 1, 0),
    ]  # fmt: skip
    _define_mesh(stage, "/Polys", points, [4, 4, 5], [0, 1, 4, 3, 1, 2, 5, 4, 6, 7, 8, 9, 10])
    stage.GetRootLayer().Save()

    mesh = load_mesh(path)

    tri = trimesh.Trimesh(mesh.vertices_m, mesh.faces, process=False)
    assert len(mesh.faces) == 2 * 2 + 3
    assert tri.area == pytest.approx(5.0, rel=1e-6)
    # Counter-clockwise polygons seen from +z give +z triangle normals.
    assert np.all(tri.face_normals[:, 2] > 0.99)


def test_usd_hole_faces_are_dropped(tmp_path):
    from pxr import UsdGeom, Vt

    path = tmp_path / "holes.usda"
    stage = _new_stage(path, "Z", 1.0)
    points = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 1, 0), (1, 1, 0), (2, 1, 0)]
    mesh = _define_mesh(stage, "/Quads", points, [4, 4], [0, 1, 4, 3, 1, 2, 5, 4])
    UsdGeom.Mesh(mesh).CreateHoleIndicesAttr(Vt.IntArray([1]))
    stage.GetRootLayer().Save()

    assert len(load_mesh(path).faces) == 2


def test_usd_left_handed_and_mirrored_meshes_come_back_right_handed(tmp_path):
    from pxr import Gf, UsdGeom

    path = tmp_path / "hands.usda"
    stage = _new_stage(path, "Z", 1.0)
    tri = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    # Left-handed orientation: clockwise-listed indices describe a +z facing triangle.
    left = _define_mesh(stage, "/Left", tri, [3], [0, 2, 1])
    left.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    # A mirror (scale z = -1) of a +z facing triangle faces -z in the world.
    mirrored = UsdGeom.Xform.Define(stage, "/Mirror")
    mirrored.AddScaleOp().Set(Gf.Vec3f(1.0, 1.0, -1.0))
    mirrored_tri = [(0, 0, 1), (1, 0, 1), (0, 1, 1)]
    _define_mesh(stage, "/Mirror/Tri", mirrored_tri, [3], [0, 1, 2])
    stage.GetRootLayer().Save()

    mesh = load_mesh(path)

    normals = trimesh.Trimesh(mesh.vertices_m, mesh.faces, process=False).face_normals
    np.testing.assert_allclose(normals, [[0, 0, 1], [0, 0, -1]], atol=1e-6)


def test_usd_invisible_and_guide_meshes_are_skipped(tmp_path):
    from pxr import UsdGeom

    path = tmp_path / "vis.usda"
    stage = _new_stage(path, "Z", 1.0)
    tri = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    _define_mesh(stage, "/Visible", tri, [3], [0, 1, 2])
    hidden_parent = UsdGeom.Xform.Define(stage, "/Hidden")
    hidden_parent.CreateVisibilityAttr(UsdGeom.Tokens.invisible)
    _define_mesh(stage, "/Hidden/Tri", np.array(tri) + 5, [3], [0, 1, 2])
    guide = _define_mesh(stage, "/Guide", np.array(tri) - 5, [3], [0, 1, 2])
    guide.CreatePurposeAttr(UsdGeom.Tokens.guide)
    stage.GetRootLayer().Save()

    mesh = load_mesh(path)

    assert mesh.n_parts == 1
    np.testing.assert_allclose(mesh.vertices_m, tri, atol=0)


def test_usd_without_metres_per_unit_is_centimetres(tmp_path):
    path = tmp_path / "cm.usda"
    stage = _new_stage(path, "Z", meters_per_unit=None)
    _define_mesh(stage, "/Tri", [(0, 0, 0), (100, 0, 0), (0, 200, 0)], [3], [0, 1, 2])
    stage.GetRootLayer().Save()
    assert "metersPerUnit" not in path.read_text()

    np.testing.assert_allclose(load_mesh(path).bounds_m(), [[0, 0, 0], [1.0, 2.0, 0]], atol=1e-9)


# ----------------------------------------------------------------------------- overrides


def test_up_axis_and_meters_per_unit_overrides(tmp_path, scene_parts):
    ref = load_mesh(_written(tmp_path, "ref.obj", scene_parts))
    # The same scene written as an OBJ in Y-up centimetres, as some exporters do.
    yup_cm = [MeshPart(p.name, _zup_to_yup(p.vertices_m) * 100.0, p.faces) for p in scene_parts]
    path = _written(tmp_path, "yup_cm.obj", yup_cm)

    raw = load_mesh(path)
    fixed = load_mesh(path, up_axis="y", meters_per_unit=0.01)

    assert not np.allclose(raw.bounds_m(), ref.bounds_m())
    np.testing.assert_allclose(fixed.vertices_m, ref.vertices_m, atol=1e-9)

    # USD: the overrides beat the stage metadata (here cm, Y-up).
    usd = tmp_path / "scene.usdc"
    write_usd(usd, scene_parts, meters_per_unit=0.01, up_axis="Y")
    as_metres_zup = load_mesh(usd, up_axis="Z", meters_per_unit=1.0)
    stage_units_yup = _zup_to_yup(ref.vertices_m) * 100.0
    # Tolerance in stage units (cm) here: 1e-3 cm = 1e-5 m.
    np.testing.assert_allclose(
        _sorted_rows(as_metres_zup.vertices_m), _sorted_rows(stage_units_yup), atol=1e-3
    )
    # glTF: declaring a Y-up file as Z-up leaves its axes alone.
    glb = tmp_path / "scene.glb"
    write_glb(glb, scene_parts)
    as_zup = load_mesh(glb, up_axis="Z")
    raw_yup = _zup_to_yup(ref.vertices_m)
    np.testing.assert_allclose(
        _sorted_rows(as_zup.vertices_m), _sorted_rows(raw_yup), atol=ROUND_TRIP_TOL_M
    )


def test_bad_override_arguments_are_value_errors(tmp_path, scene_parts):
    path = _written(tmp_path, "a.obj", scene_parts)
    with pytest.raises(ValueError, match="up_axis"):
        load_mesh(path, up_axis="X")
    with pytest.raises(ValueError, match="meters_per_unit"):
        load_mesh(path, meters_per_unit=0.0)


def _written(tmp_path, name, parts):
    path = tmp_path / name
    write_obj(path, parts)
    return path


# ----------------------------------------------------------------------------- bad input


def _assert_input_error(path, *fragments, **kwargs):
    with pytest.raises(InputDataError) as info:
        load_mesh(path, **kwargs)
    message = str(info.value)
    assert path.name in message
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_missing_file(tmp_path):
    _assert_input_error(tmp_path / "nope.obj", "not found")


def test_unsupported_suffix_lists_supported_ones(tmp_path):
    path = tmp_path / "scene.fbx"
    path.write_bytes(b"x")
    message = _assert_input_error(path, "unsupported")
    assert all(s in message for s in SUPPORTED_MESH_SUFFIXES)


@pytest.mark.parametrize(
    "name, text",
    [("no_faces.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"), ("empty.obj", "")],
)
def test_mesh_without_faces(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    _assert_input_error(path, "no triangle faces")


def test_nan_vertex(tmp_path):
    path = tmp_path / "nan.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    _assert_input_error(path, "NaN")


def test_out_of_range_index_obj(tmp_path):
    path = tmp_path / "oor.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n")
    _assert_input_error(path)


def test_out_of_range_index_ply_mesh(tmp_path):
    path = tmp_path / "oor.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n"
    )
    _assert_input_error(path)


def test_ply_triangle_mesh_reads(tmp_path):
    path = tmp_path / "tri.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.vertices_m, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2]])


def test_point_cloud_ply_is_not_a_mesh(tmp_path):
    path = tmp_path / "cloud.ply"
    write_colored_ply(path, np.random.default_rng(0).random((10, 3)), np.zeros((10, 3), np.uint8))
    _assert_input_error(path, "no triangle faces")


def test_garbage_glb(tmp_path):
    path = tmp_path / "garbage.glb"
    path.write_bytes(b"\x00\xffnot a gltf" * 50)
    _assert_input_error(path, "cannot read")


def test_garbage_usdc(tmp_path):
    path = tmp_path / "garbage.usdc"
    path.write_bytes(b"\x00\xffnot a crate" * 50)
    message = _assert_input_error(path, "cannot open USD stage")
    assert "pxrInternal" not in message  # no C++ locations leak into the one line


def test_usd_without_meshes(tmp_path):
    from pxr import UsdGeom

    path = tmp_path / "empty_stage.usda"
    stage = _new_stage(path)
    UsdGeom.Xform.Define(stage, "/World")
    UsdGeom.Cube.Define(stage, "/World/NotAMesh")
    stage.GetRootLayer().Save()
    _assert_input_error(path, "no UsdGeom.Mesh")


def test_usd_out_of_range_index_and_nan_point(tmp_path):
    path = tmp_path / "bad_index.usda"
    stage = _new_stage(path)
    _define_mesh(stage, "/Tri", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [3], [0, 1, 5])
    stage.GetRootLayer().Save()
    _assert_input_error(path, "/Tri", "face indices")

    path = tmp_path / "nan_point.usda"
    stage = _new_stage(path)
    _define_mesh(stage, "/Tri", [(0, 0, 0), (np.nan, 0, 0), (0, 1, 0)], [3], [0, 1, 2])
    stage.GetRootLayer().Save()
    _assert_input_error(path, "/Tri", "NaN")


def test_usd_inconsistent_topology(tmp_path):
    path = tmp_path / "bad_counts.usda"
    stage = _new_stage(path)
    _define_mesh(stage, "/Tri", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [3, 3], [0, 1, 2])
    stage.GetRootLayer().Save()
    _assert_input_error(path, "faceVertexCounts")


# ----------------------------------------------------------------------------- colored PLY


def test_colored_ply_binary_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    points = rng.uniform(-20.0, 20.0, size=(500, 3))
    colors = rng.integers(0, 256, size=(500, 3)).astype(np.uint8)
    colors[:3] = [(0, 0, 128), (102, 102, 102), (125, 255, 122)]  # InternData-N1 codes
    path = tmp_path / "pointcloud.ply"

    write_colored_ply(path, points, colors)
    got_points, got_colors = read_colored_ply(path)

    assert b"format binary_little_endian 1.0" in path.read_bytes()[:200]
    assert got_points.dtype == np.float64 and got_colors.dtype == np.uint8
    # float32 storage: relative 6e-8, i.e. < 2e-6 m at 20 m.
    np.testing.assert_allclose(got_points, points, atol=2e-6)
    np.testing.assert_array_equal(got_colors, colors)


def test_colored_ply_ascii_written_by_hand(tmp_path):
    path = tmp_path / "hand.ply"
    path.write_text(
        "ply\nformat ascii 1.0\ncomment hand written\n"
        "element vertex 3\nproperty double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0.5 -1.25 0.1 0 0 128\n2 3 -0.1 102 102 102\n-7.75 0 0.71 125 255 122\n3 0 1 2\n"
    )
    points, colors = read_colored_ply(path)
    np.testing.assert_array_equal(points, [[0.5, -1.25, 0.1], [2, 3, -0.1], [-7.75, 0, 0.71]])
    np.testing.assert_array_equal(colors, [[0, 0, 128], [102, 102, 102], [125, 255, 122]])


def test_colored_ply_big_endian_with_extra_properties_and_float_colours(tmp_path):
    names = [("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("nx", ">f4"), ("r", ">f4"), ("g", ">f4"), ("b", ">f4")]
    dtype = np.dtype(names)
    table = np.zeros(2, dtype)
    table["x"], table["y"], table["z"] = [1.0, 4.0], [2.0, 5.0], [3.0, 6.0]
    table["r"], table["g"], table["b"] = [0.0, 1.0], [0.0, 0.4], [128 / 255, 0.0]
    header = (
        "ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\nproperty double y\n"
        "property double z\nproperty float nx\nproperty float r\nproperty float g\nproperty float b\nend_header\n"
    )
    path = tmp_path / "be.ply"
    path.write_bytes(header.encode() + table.tobytes())

    points, colors = read_colored_ply(path)

    np.testing.assert_array_equal(points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(colors, [[0, 0, 128], [255, 102, 0]])


def test_colored_ply_bad_inputs(tmp_path):
    truncated = tmp_path / "truncated.ply"
    write_colored_ply(truncated, np.zeros((10, 3)), np.zeros((10, 3), np.uint8))
    truncated.write_bytes(truncated.read_bytes()[:-5])
    no_color = tmp_path / "no_color.ply"
    no_color.write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n"
    )
    not_ply = tmp_path / "not.ply"
    not_ply.write_bytes(b"\x00garbage")
    for path, fragment in [
        (truncated, "truncated"),
        (no_color, "colour"),
        (not_ply, "not a PLY"),
        (tmp_path / "missing.ply", "not found"),
    ]:
        with pytest.raises(InputDataError, match=fragment) as info:
            read_colored_ply(path)
        assert path.name in str(info.value)


def test_write_colored_ply_rejects_bad_arrays(tmp_path):
    with pytest.raises(ValueError):
        write_colored_ply(tmp_path / "a.ply", np.zeros((3, 2)), np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError):
        write_colored_ply(tmp_path / "a.ply", np.zeros((3, 3)), np.full((3, 3), 300))
