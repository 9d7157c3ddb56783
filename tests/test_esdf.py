"""Tests of sidp_data.esdf against closed forms, Open3D's exact distance and known reachability.

Scenes are built here with trimesh.creation (2-4 m, 0.05 m voxels, < 0.5 M voxels each).
"""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree
from trimesh.transformations import rotation_matrix, translation_matrix

from sidp_data.errors import InputDataError
from sidp_data.esdf import (
    EDT_FAR_FIELD_ERROR_BOUND_VOXELS,
    SAMPLE_COVER_RADIUS_VOXELS,
    EsdfConfig,
    VoxelGrid,
    esdf_from_mesh,
    esdf_from_points,
    sample_trilinear,
    surface_samples,
)

H = 0.05
CFG = EsdfConfig(voxel_size_m=H)
EXACT_CFG = EsdfConfig(voxel_size_m=H, distance_method="exact")
# The contract: within half a voxel of the exact distance wherever |d| >= one voxel.
HALF_VOXEL_M = 0.5 * H
# Float32 distances: Open3D queried in world and in origin-relative coordinates (as
# esdf_from_mesh does) differs by up to ~3e-5 m at metre scale.
FLOAT32_SLACK_M = 1e-4
# Ray tests at voxel centres decide the sign to float32 precision; closer than this to the
# surface a centre may count on either side.
SIGN_EXCLUSION_M = 1e-4
# The brief asks the point ESDF to match the mesh ESDF "within about a voxel": beyond its exact
# band it is off by up to sqrt(3)/2 voxel (distance to the points' voxel centres), and the
# points (a sample within 0.01 m of every surface point) stand in for the surface within 0.01 m.
POINT_COVER_M = 0.01
POINTS_VS_MESH_TOL_M = math.sqrt(3) / 2 * H + POINT_COVER_M
# |grad ESDF| = 1 away from surfaces and medial axes; the median must be within 5 %.
GRAD_MEDIAN_TOL = 0.05
# The brief's memory budget, measured with tracemalloc on a 2.4 M-voxel grid.
MAX_BYTES_PER_VOXEL = 40


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def mesh_arrays(m: trimesh.Trimesh):
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def concat(parts):
    return mesh_arrays(trimesh.util.concatenate(parts))


def exact_unsigned(v, f, grid: VoxelGrid) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(grid.centers().reshape(-1, 3))).numpy().reshape(grid.shape)


def box_sdf(points, extents, T=np.eye(4)):
    """Signed distance (+ outside) to a box of ``extents`` centred at the origin of pose ``T``."""
    local = (np.asarray(points) - T[:3, 3]) @ T[:3, :3]
    q = np.abs(local) - np.asarray(extents) / 2
    outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0)
    return outside + inside


def in_convex(points, mesh: trimesh.Trimesh):
    """Strictly inside a convex mesh: behind every face plane (exact for the polygonal solid)."""
    n = np.asarray(mesh.face_normals)
    b = np.einsum("fi,fi->f", n, np.asarray(mesh.triangles)[:, 0])
    inside = np.ones(points.shape[:-1], dtype=bool)
    for k in range(len(n)):
        inside &= points @ n[k] < b[k]
    return inside


def room_parts(size, wall=0.1, ceiling=True):
    """Boxes for floor, walls (and ceiling) of a room whose air is [0, size]; (parts, solids)."""
    lx, ly, lz = size
    specs = [((lx / 2, ly / 2, -wall / 2), (lx + 2 * wall, ly + 2 * wall, wall))]
    if ceiling:
        specs.append(((lx / 2, ly / 2, lz + wall / 2), (lx + 2 * wall, ly + 2 * wall, wall)))
    specs += [
        ((lx / 2, -wall / 2, lz / 2), (lx + 2 * wall, wall, lz)),
        ((lx / 2, ly + wall / 2, lz / 2), (lx + 2 * wall, wall, lz)),
        ((-wall / 2, ly / 2, lz / 2), (wall, ly, lz)),
        ((lx + wall / 2, ly / 2, lz / 2), (wall, ly, lz)),
    ]
    parts = [trimesh.creation.box(e, translation_matrix(c)) for c, e in specs]
    return parts, [p.copy() for p in parts]


def occupied_truth(points, solids):
    """Inside any of the convex solid meshes."""
    occ = np.zeros(points.shape[:-1], dtype=bool)
    for m in solids:
        occ |= in_convex(points, m)
    return occ


def check_against_truth(res, v, f, truth_free):
    """Distances within half a voxel of Open3D's exact distance at d >= h, and signs right."""
    d = exact_unsigned(v, f, res.grid)
    far = d >= H
    err = np.abs(np.abs(res.esdf_m[far]) - d[far])
    assert err.max() <= HALF_VOXEL_M, f"max error {err.max() / H:.3f} voxels at d >= h"
    decided = d > SIGN_EXCLUSION_M
    leaked = decided & ~truth_free & res.free
    missed = decided & truth_free & ~res.free
    assert not missed.any(), f"{missed.sum()} voxels reachable from the seeds are marked occupied"
    assert not leaked.any(), f"{leaked.sum()} voxels inside obstacles or beyond walls are marked free"
    assert np.all(res.esdf_m[res.free] >= 0) and np.all(res.esdf_m[~res.free] <= 0)
    return d


# --------------------------------------------------------------------------------------------
# Grid and config


def test_grid_conventions():
    bounds = np.array([[-1.0, 0.0, 0.2], [1.03, 2.0, 1.0]])
    g = VoxelGrid.around(bounds, 0.1, margin_m=0.25)
    assert g.origin_m == pytest.approx((-1.25, -0.25, -0.05))
    lo, hi = g.bounds_m
    assert np.all(hi >= bounds[1] + 0.25 - 1e-9) and np.all(hi < bounds[1] + 0.25 + 0.1)
    c = g.centers()
    assert c.shape == g.shape + (3,) and c.dtype == np.float32
    ijk = np.array([[0, 0, 0], [3, 5, 2], [g.shape[0] - 1, g.shape[1] - 1, g.shape[2] - 1]])
    assert np.allclose(c[tuple(ijk.T)], np.asarray(g.origin_m) + 0.1 * ijk, atol=1e-6)
    assert np.allclose(g.world_to_index(c[tuple(ijk.T)]), ijk, atol=1e-4)
    assert g.n_voxels == int(np.prod(g.shape))
    exact = VoxelGrid.around(np.array([[0.0, 0, 0], [1.0, 1, 1]]), 0.1, margin_m=0.0)
    assert exact.shape == (11, 11, 11)


@pytest.mark.parametrize(
    "field, value",
    [("voxel_size_m", 0.0), ("voxel_size_m", float("nan")), ("margin_m", -1.0), ("max_voxels", 0),
     ("exact_band_voxels", -1.0), ("exact_band_voxels", float("nan")), ("closed_free_fraction", 1.5),
     ("distance_method", "fast")],
)
def test_config_validation_names_field_and_value(field, value):
    with pytest.raises(ValueError) as err:
        EsdfConfig(**{field: value})
    assert field in str(err.value) and repr(value) in str(err.value)


# --------------------------------------------------------------------------------------------
# Closed forms


def test_free_floating_rotated_box_matches_analytic_sdf():
    extents = (1.0, 0.7, 0.5)
    T = translation_matrix((0.013, -0.021, 0.007)) @ rotation_matrix(0.5, (1, 1, 0.3))
    v, f = mesh_arrays(trimesh.creation.box(extents, T))
    res = esdf_from_mesh(v, f, CFG)
    assert res.seed_source == "boundary"
    sdf = box_sdf(res.grid.centers().astype(np.float64), extents, T)
    far = np.abs(sdf) >= H
    err = np.abs(res.esdf_m[far] - sdf[far])
    assert err.max() <= HALF_VOXEL_M, f"{err.max() / H:.3f} voxels"
    assert (res.esdf_m[far] < 0).sum() == (sdf[far] < 0).sum() > 0


def test_far_from_origin_coordinates_keep_their_precision():
    # UTM-like coordinates: float32 has a 0.06 m ulp at 1e6 m; distances must not notice.
    offset = np.array([512_345.678, 4_101_234.567, 12.3])
    extents = (0.9, 0.6, 0.4)
    T = translation_matrix(offset) @ rotation_matrix(0.4, (0.2, 1, 0))
    v, f = mesh_arrays(trimesh.creation.box(extents, T))
    res = esdf_from_mesh(v, f, CFG)
    g = res.grid
    c = np.asarray(g.origin_m) + H * np.stack(np.meshgrid(*[np.arange(n) for n in g.shape], indexing="ij"), -1)
    sdf = box_sdf(c, extents, T)
    far = np.abs(sdf) >= H
    assert np.abs(res.esdf_m[far] - sdf[far]).max() <= HALF_VOXEL_M


def test_free_floating_sphere_matches_analytic_sdf():
    radius, centre = 0.6, np.array([0.011, 0.027, -0.013])
    m = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    m.apply_translation(centre)
    v, f = mesh_arrays(m)
    # The icosphere lies between its inscribed radius and the sphere: |p-c| - r is off by at most that gap.
    tri = v[f] - centre
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inradius = np.min(np.abs(np.einsum("fi,fi->f", normals, tri[:, 0])) / np.linalg.norm(normals, axis=1))
    facet_m = radius - inradius
    res = esdf_from_mesh(v, f, CFG)
    sdf = np.linalg.norm(res.grid.centers() - centre, axis=-1) - radius
    far = np.abs(sdf) >= H
    err = np.abs(res.esdf_m[far] - sdf[far])
    assert err.max() <= HALF_VOXEL_M + facet_m, f"{err.max() / H:.3f} voxels (facets {facet_m / H:.3f})"
    assert np.all(np.sign(res.esdf_m[far]) == np.sign(sdf[far]))


def test_box_in_closed_room_with_seed_matches_analytic_sdf():
    size = (3.0, 2.5, 2.0)
    parts, _ = room_parts(size)
    extents = (0.8, 0.6, 0.7)
    T = translation_matrix((1.2, 1.3, 0.35)) @ rotation_matrix(0.4, (0, 0, 1))
    v, f = concat(parts + [trimesh.creation.box(extents, T)])
    res = esdf_from_mesh(v, f, CFG, seeds_m=np.array([[2.5, 0.5, 1.5]]))
    assert res.seed_source == "given" and res.stats["seeds_used"] == 1
    c = res.grid.centers().astype(np.float64)
    air = np.all((c > 0) & (c < np.asarray(size)), axis=-1)
    to_walls = np.min(np.concatenate([c, np.asarray(size) - c], axis=-1), axis=-1)
    sdf = np.minimum(to_walls, box_sdf(c, extents, T))
    far = air & (np.abs(sdf) >= H)
    err = np.abs(res.esdf_m[far] - sdf[far])
    assert err.max() <= HALF_VOXEL_M, f"{err.max() / H:.3f} voxels"
    assert not res.free[~air].any() and np.all(res.esdf_m[~air] <= 0), "outside the closed room is unreachable"


# --------------------------------------------------------------------------------------------
# Meshes: exact distance and reachability


def test_watertight_room_with_seed():
    size = (3.0, 2.5, 2.0)
    parts, _ = room_parts(size)
    furniture = [
        trimesh.creation.box((0.9, 0.5, 0.75), translation_matrix((0.8, 1.8, 0.375)) @ rotation_matrix(0.3, (0, 0, 1))),
        trimesh.creation.cylinder(radius=0.25, height=1.1, sections=48, transform=translation_matrix((2.2, 0.9, 0.55))),
    ]
    v, f = concat(parts + furniture)
    res = esdf_from_mesh(v, f, CFG, seeds_m=np.array([[1.5, 0.4, 1.0]]))
    c = res.grid.centers().astype(np.float64)
    air = np.all((c > 0) & (c < np.asarray(size)), axis=-1)
    truth_free = air & ~occupied_truth(c, furniture)
    check_against_truth(res, v, f, truth_free)


def test_open_room_obstacles_without_bottoms_boundary_seed():
    size = (3.0, 2.5, 1.5)
    parts, solids = room_parts(size, ceiling=False)
    # A box and a cylinder standing on the floor with their bottom faces removed: open meshes,
    # whose inside the floor closes.
    box = trimesh.creation.box((0.7, 0.5, 0.8), translation_matrix((0.9, 1.2, 0.4)) @ rotation_matrix(0.5, (0, 0, 1)))
    cyl = trimesh.creation.cylinder(radius=0.3, height=1.0, sections=48, transform=translation_matrix((2.1, 1.0, 0.5)))
    cups = []
    for solid in (box, cyl):
        cup = solid.copy()
        cup.update_faces(cup.face_normals[:, 2] > -0.5)
        assert not cup.is_watertight
        cups.append(cup)
    v, f = concat(parts + cups)
    res = esdf_from_mesh(v, f, CFG)
    assert res.seed_source == "boundary"
    c = res.grid.centers().astype(np.float64)
    truth_free = ~occupied_truth(c, solids + [box, cyl])
    check_against_truth(res, v, f, truth_free)


def test_coincident_and_duplicated_faces_where_ray_parity_breaks():
    import open3d as o3d

    size = (3.0, 2.5, 1.5)
    parts, solids = room_parts(size, ceiling=False)
    # A cabinet with a top resting on it (one shared face), and a crate stored twice.
    cabinet = trimesh.creation.box((0.8, 0.5, 0.6), translation_matrix((0.8, 0.8, 0.3)))
    top = trimesh.creation.box((0.8, 0.5, 0.1), translation_matrix((0.8, 0.8, 0.65)))
    crate = trimesh.creation.box((0.6, 0.6, 0.6), translation_matrix((2.0, 1.6, 0.3)) @ rotation_matrix(0.6, (0, 0, 1)))
    boxes = [cabinet, top, crate, crate.copy()]
    v, f = concat(parts + boxes)
    res = esdf_from_mesh(v, f, CFG)
    c = res.grid.centers().astype(np.float64)
    truth_free = ~occupied_truth(c, solids + boxes)
    d = check_against_truth(res, v, f, truth_free)
    # The premise: Open3D's ray-parity sign is wrong in this scene (the crate counts twice).
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    parity = scene.compute_signed_distance(o3d.core.Tensor(c.reshape(-1, 3).astype(np.float32))).numpy()
    parity_wrong = ((parity.reshape(res.grid.shape) > 0) != truth_free) & (d >= H)
    assert parity_wrong.any(), "scene no longer breaks ray parity: the test lost its point"


@pytest.mark.parametrize("angle_rad", [0.0, math.radians(27)])
def test_thin_walls_stay_closed(angle_rad):
    size = (2.0, 1.6, 1.2)
    parts, _ = room_parts(size, wall=0.1)  # 0.1 m walls at 0.05 m voxels: two voxels thick
    R = rotation_matrix(angle_rad, (0, 0, 1)) @ rotation_matrix(angle_rad / 3, (1, 0, 0))
    T = translation_matrix((0.012, 0.031, 0.017)) @ R
    v, f = concat([p.apply_transform(T) for p in parts])
    seed = (T @ np.array([1.0, 0.8, 0.6, 1.0]))[:3]
    res = esdf_from_mesh(v, f, CFG, seeds_m=seed[None])
    c = res.grid.centers().astype(np.float64)
    local = (c - T[:3, 3]) @ T[:3, :3]
    air = np.all((local > 0) & (local < np.asarray(size)), axis=-1)
    assert not (res.free & ~air).any(), "free space leaked through a 0.1 m wall"
    d = exact_unsigned(v, f, res.grid)
    assert res.free[air & (d > SIGN_EXCLUSION_M)].all()


def test_closed_building_without_seed_raises():
    parts, _ = room_parts((3.0, 2.5, 2.0))
    parts.append(trimesh.creation.box((0.8, 0.6, 0.7), translation_matrix((1.0, 1.0, 0.35))))
    v, f = concat(parts)
    with pytest.raises(InputDataError) as err:
        esdf_from_mesh(v, f, CFG, source="house.obj")
    msg = str(err.value)
    assert "closed" in msg and "seed" in msg and "--seed-point" in msg and msg.startswith("house.obj: ")
    # With a seed inside, the same mesh works.
    res = esdf_from_mesh(v, f, CFG, seeds_m=np.array([[2.0, 2.0, 1.0]]))
    assert res.free.any()


def test_closed_point_cloud_without_seed_raises():
    parts, _ = room_parts((3.0, 2.5, 2.0))
    parts.append(trimesh.creation.box((0.8, 0.6, 0.7), translation_matrix((1.0, 1.0, 0.35))))
    v, f = concat(parts)
    pts = np.concatenate(list(surface_samples(v, f, row_spacing=0.015, along_spacing=0.03)))
    with pytest.raises(InputDataError, match="point cloud looks closed.*--seed-point"):
        esdf_from_points(pts, CFG, source="pointcloud.ply")


def test_memory_per_voxel_on_a_2_4_m_voxel_grid():
    parts, _ = room_parts((9.0, 9.0, 2.5), ceiling=False)
    parts.append(trimesh.creation.box((1.0, 0.8, 0.9), translation_matrix((3.0, 4.0, 0.45))))
    v, f = concat(parts)
    grid = VoxelGrid((-0.5, -0.5, -0.3), H, (200, 200, 60))
    assert grid.n_voxels == 2_400_000
    tracemalloc.start()
    try:
        res = esdf_from_mesh(v, f, CFG, grid=grid)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert res.esdf_m.dtype == np.float32 and res.free.dtype == bool
    assert peak / grid.n_voxels <= MAX_BYTES_PER_VOXEL, f"{peak / grid.n_voxels:.1f} bytes per voxel"


# --------------------------------------------------------------------------------------------
# Seeds, budget, bad input


def test_unusable_seeds_are_skipped_and_counted():
    v, f = mesh_arrays(trimesh.creation.box((1.0, 1.0, 1.0)))
    g = VoxelGrid.around(np.array([[-0.5] * 3, [0.5] * 3]), H, 0.5)
    on_surface = g.centers_of(np.rint(g.world_to_index([[0.5, 0.0, 0.0]])).astype(int))[0]
    seeds = np.array([[9.0, 9.0, 9.0], on_surface, [0.8, 0.8, 0.8], [np.nan, 0, 0]])
    res = esdf_from_mesh(v, f, CFG, seeds_m=seeds, grid=g)
    s = res.stats
    assert (s["seeds_given"], s["seeds_used"], s["seeds_skipped_outside"], s["seeds_skipped_surface"]) == (4, 1, 2, 1)
    with pytest.raises(InputDataError, match="none of the 2 seed points is usable"):
        esdf_from_mesh(v, f, CFG, seeds_m=seeds[:2], grid=g)


def test_voxel_budget():
    v, f = mesh_arrays(trimesh.creation.box((10.0, 10.0, 3.0)))
    with pytest.raises(InputDataError) as err:
        esdf_from_mesh(v, f, EsdfConfig(voxel_size_m=H, max_voxels=1_000_000), source="big.obj")
    assert "--voxel-size-m" in str(err.value) and "--bounds" in str(err.value)


def test_bad_mesh_and_points():
    v, f = mesh_arrays(trimesh.creation.box((1.0, 1.0, 1.0)))
    with pytest.raises(InputDataError, match="no faces"):
        esdf_from_mesh(v, np.zeros((0, 3), dtype=np.int64), CFG)
    with pytest.raises(InputDataError, match="no faces"):
        esdf_from_mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), CFG)
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputDataError, match="NaN"):
        esdf_from_mesh(bad, f, CFG, source="m.obj")
    with pytest.raises(InputDataError, match="face indices"):
        esdf_from_mesh(v, f + 100, CFG)
    with pytest.raises(InputDataError, match="no obstacle points"):
        esdf_from_points(np.zeros((0, 3)), CFG, source="pointcloud.ply")
    with pytest.raises(InputDataError, match="NaN"):
        esdf_from_points(np.array([[0.0, 0.0, np.nan]]), CFG)
    with pytest.raises(InputDataError) as err:
        esdf_from_points(np.zeros((0, 3)), CFG, source="pointcloud.ply")
    assert "\n" not in str(err.value) and str(err.value).startswith("pointcloud.ply: ")


# --------------------------------------------------------------------------------------------
# Points, band mode, sampling


def test_points_from_a_box_surface_match_the_mesh():
    extents = (1.0, 0.7, 0.5)
    T = translation_matrix((0.02, 0.01, -0.03)) @ rotation_matrix(0.3, (0, 0, 1))
    v, f = mesh_arrays(trimesh.creation.box(extents, T))
    # Row layout with cover sqrt(0.007^2 + 0.007^2) < POINT_COVER_M.
    pts = np.concatenate(list(surface_samples(v, f, row_spacing=0.007, along_spacing=0.014)))
    res_m = esdf_from_mesh(v, f, EXACT_CFG)
    res_p = esdf_from_points(pts, CFG, grid=res_m.grid, source="pointcloud.ply")
    assert res_p.seed_source == "boundary"
    d = exact_unsigned(v, f, res_m.grid)
    far = d >= H
    diff = np.abs(res_p.esdf_m[far] - res_m.esdf_m[far])
    assert diff.max() <= POINTS_VS_MESH_TOL_M, f"{diff.max() / H:.3f} voxels"
    assert np.array_equal(res_p.free[far], res_m.free[far])
    # Against the exact distance to the points: exact in the band, within sqrt(3)/2 voxel beyond.
    d_pts = cKDTree(pts).query(res_m.grid.centers().reshape(-1, 3))[0].reshape(res_m.grid.shape)
    err = np.abs(np.abs(res_p.esdf_m) - d_pts)
    assert err.max() <= math.sqrt(3) / 2 * H + FLOAT32_SLACK_M
    assert err[d_pts <= 2 * H].max() <= FLOAT32_SLACK_M  # well inside the default band


def test_band_mode_is_exact_in_the_band_and_bounded_beyond():
    parts, _ = room_parts((2.5, 2.0, 1.5), ceiling=False)
    parts.append(trimesh.creation.box((0.6, 0.5, 0.9), translation_matrix((1.0, 1.1, 0.45))
                                      @ rotation_matrix(0.7, (0, 0, 1))))
    v, f = concat(parts)
    band_voxels = 1.5
    cfg = EsdfConfig(voxel_size_m=H, exact_band_voxels=band_voxels)
    exact = esdf_from_mesh(v, f, EXACT_CFG)
    for grid in (exact.grid, VoxelGrid((0.5, 0.4, 0.2), H, (30, 28, 20))):  # whole scene; a crop of it
        ref = exact if grid is exact.grid else esdf_from_mesh(v, f, EXACT_CFG, grid=grid)
        # Exact mode on a crop still sees the walls beyond it.
        assert np.abs(np.abs(ref.esdf_m) - exact_unsigned(v, f, grid)).max() <= FLOAT32_SLACK_M
        res = esdf_from_mesh(v, f, cfg, grid=grid)
        assert np.array_equal(res.free, ref.free)
        err = np.abs(res.esdf_m - ref.esdf_m)
        assert err.max() <= EDT_FAR_FIELD_ERROR_BOUND_VOXELS * H + FLOAT32_SLACK_M
        near = np.abs(ref.esdf_m) <= 0.5 * H  # certainly within the band of the surface voxels
        assert err[near].max() <= FLOAT32_SLACK_M
        assert res.stats["n_exact_queries"] < grid.n_voxels


def test_surface_samples_cover_every_triangle_point():
    # Slivers, needles, obtuse and tiny triangles: every point must have a sample within the cover
    # radius, the premise of watertight surface voxels.
    r = rng(3)
    tris = [np.array([[0, 0, 0], [40, 0, 0], [20, 0.3, 0]]), np.array([[0, 0, 0], [30, 0, 0], [29.9, 0.05, 0.1]]),
            np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0.05]]), np.array([[0, 0, 0], [25, 1, 0], [3, 17, 5]])]
    tris += list(r.uniform(-8, 8, (20, 3, 3)))
    tri = np.stack(tris)
    faces = np.arange(3 * len(tri)).reshape(-1, 3)
    samples = np.concatenate(list(surface_samples(tri.reshape(-1, 3), faces)))
    tree = cKDTree(samples)
    w = r.dirichlet((1, 1, 1), size=(len(tri), 4000))
    probe = np.einsum("tnk,tkd->tnd", w, tri).reshape(-1, 3)
    along = r.uniform(0, 1, (len(tri), 500, 1))
    edges = np.concatenate([tri[:, i, None] + along * (tri[:, (i + 1) % 3] - tri[:, i])[:, None] for i in range(3)],
                           axis=1).reshape(-1, 3)
    dist, _ = tree.query(np.concatenate([probe, edges]))
    assert dist.max() <= SAMPLE_COVER_RADIUS_VOXELS + 1e-4


def test_compiled_rasteriser_marks_the_voxels_of_the_reference_samples():
    # The compiled rasteriser (float64) must mark the voxels that the reference sample layout
    # (surface_samples, float32) marks; they may differ only for samples within float32
    # rounding of a voxel face, which random vertices make vanishingly rare.
    from sidp_data.esdf import _mark_voxels, _rasterise_mesh

    r = rng(5)
    tris = r.uniform(0.2, 1.8, (300, 3, 3))
    tris[:40, 2] = tris[:40, 0] + r.uniform(-0.02, 0.02, (40, 3))  # slivers and needles
    tris[40:60] = tris[40:60, :1] + r.uniform(-0.01, 0.01, (20, 3, 3))  # sub-voxel triangles
    v = tris.reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    grid = VoxelGrid((0.013, -0.021, 0.007), 0.05, (38, 41, 37))  # cuts some triangles off
    mask, n = _rasterise_mesh(v, f, grid)
    ref = np.zeros(grid.shape, dtype=bool)
    n_ref = 0
    for pts in surface_samples(grid.world_to_index(v), f):
        n_ref += len(pts)
        _mark_voxels(ref, pts)
    assert n == n_ref
    assert np.count_nonzero(mask != ref) <= 1e-4 * np.count_nonzero(ref), np.count_nonzero(mask != ref)
    assert np.count_nonzero(ref) > 1000


def test_trilinear_linear_field_outside_and_map_coordinates():
    g = VoxelGrid((-0.3, 0.2, 0.1), 0.1, (12, 9, 7))
    c = g.centers().astype(np.float64)
    a = np.array([0.7, -1.3, 2.1])
    field_ = (c @ a + 0.4).astype(np.float32)
    r = rng(5)
    lo, hi = g.bounds_m
    inside = r.uniform(lo, hi, (20000, 3))
    inside = np.concatenate([inside, lo[None], hi[None], c[-1, -1, -1][None]])
    got = sample_trilinear(field_, g, inside, outside_value=-99.0)
    assert got.dtype == np.float32 and got.shape == (len(inside),)
    assert np.allclose(got, inside @ a + 0.4, atol=1e-4)
    outside = np.array([lo - 0.01, hi + [0, 0, 0.001], [np.nan, 0.5, 0.5], [1e30, 0, 0]])
    assert np.all(sample_trilinear(field_, g, outside, outside_value=-99.0) == -99.0)
    rough = r.normal(size=g.shape).astype(np.float32)
    interior = inside[:-3]  # map_coordinates has no tolerance for points rounded just past the last centre
    ref = ndimage.map_coordinates(rough, g.world_to_index(interior).T, order=1, mode="constant", cval=-99.0)
    assert np.allclose(sample_trilinear(rough, g, interior, -99.0), ref, atol=1e-5)
    big = r.uniform(lo - 0.1, hi + 0.1, (300_000, 3))  # several threads' chunks
    ref = ndimage.map_coordinates(rough, g.world_to_index(big).T, order=1, mode="constant", cval=-99.0)
    assert np.allclose(sample_trilinear(rough, g, big, -99.0), ref, atol=1e-5)


def test_gradient_norm_is_one_away_from_surfaces():
    parts, _ = room_parts((2.5, 2.0, 1.5), ceiling=False)
    parts.append(trimesh.creation.icosphere(subdivisions=3, radius=0.3).apply_translation((1.6, 1.0, 0.6)))
    v, f = concat(parts)
    res = esdf_from_mesh(v, f, CFG)
    gx, gy, gz = np.gradient(res.esdf_m.astype(np.float64), H)
    norm = np.sqrt(gx**2 + gy**2 + gz**2)
    away = ndimage.binary_erosion(np.abs(res.esdf_m) >= 2 * H, iterations=1)
    med = np.median(norm[away])
    assert abs(med - 1.0) <= GRAD_MEDIAN_TOL, med


# --------------------------------------------------------------------------------------------
# Certified distances (the default): within h/2 of Open3D's exact distance, one-sided checks


def _certified_vs_exact(v, f, grid, seeds=None):
    res = esdf_from_mesh(v, f, CFG, grid=grid, seeds_m=seeds)
    ex = esdf_from_mesh(v, f, EXACT_CFG, grid=grid, seeds_m=seeds)
    assert np.array_equal(res.free, ex.free)
    d = exact_unsigned(v, f, grid)
    far = d >= H
    err = np.abs(np.abs(res.esdf_m) - d)
    assert err[far].max() <= HALF_VOXEL_M + FLOAT32_SLACK_M, f"{err[far].max() / H:.3f} voxels"
    # Nearer than a voxel the contract is one voxel (surface voxels get sqrt(3)/4 h, within 0.433 h).
    assert err[~far].max() <= H + FLOAT32_SLACK_M, f"{err[~far].max() / H:.3f} voxels near the surface"
    assert res.stats["n_surface_certified"] > 0
    assert res.stats["n_exact_queries"] < grid.n_voxels
    return res, d


def test_certified_lattice_nodes_are_queried_once():
    import open3d as o3d

    from sidp_data.esdf import _CERT_LEVELS, _certified_distance, _open3d_scene

    v, f = mesh_arrays(trimesh.creation.box((0.5, 0.4, 0.3), rotation_matrix(0.4, (0, 0, 1))))
    grid = VoxelGrid((0.0, 0.0, 0.0), H, (40, 38, 30))
    scene = _open3d_scene(v + np.array([1.0, 0.95, 0.75]), f)
    asked = []

    def closest(c):
        asked.append(c.copy())
        return scene.compute_closest_points(o3d.core.Tensor(c))["points"].numpy()

    def query(c):
        return scene.compute_distance(o3d.core.Tensor(c)).numpy()

    stats = {}
    out = _certified_distance(closest, query, grid, stats)
    pts = np.concatenate(asked)
    assert len(asked) == 1 + len(_CERT_LEVELS)  # the cubic lattice, then one query per BCC level
    assert len(np.unique(pts, axis=0)) == len(pts) == stats["n_node_queries"]
    d = query(grid.centers().reshape(-1, 3)).reshape(grid.shape)
    err = np.abs(out - d)
    assert err[d >= H].max() <= HALF_VOXEL_M + FLOAT32_SLACK_M
    assert err.max() <= H + FLOAT32_SLACK_M


def test_certified_far_from_any_surface():
    # A small box in a big empty grid: most voxels > 20 voxels away, certified by the lattices.
    v, f = mesh_arrays(trimesh.creation.box((0.3, 0.2, 0.25), translation_matrix((0.01, 0.02, -0.01))))
    grid = VoxelGrid((-1.6, -1.55, -1.5), H, (64, 62, 60))
    res, d = _certified_vs_exact(v, f, grid)
    assert d.max() > 20 * H
    assert res.stats["n_exact_queries"] < 0.1 * grid.n_voxels


def test_certified_convex_box_corners():
    T = translation_matrix((0.013, -0.021, 0.007)) @ rotation_matrix(0.5, (1, 1, 0.3))
    v, f = mesh_arrays(trimesh.creation.box((0.8, 0.6, 0.5), T))
    grid = VoxelGrid((-0.9, -0.85, -0.8), H, (36, 34, 32))
    _certified_vs_exact(v, f, grid)


def test_certified_thin_oblique_wall():
    T = translation_matrix((0.0, 0.0, 0.6)) @ rotation_matrix(math.radians(27), (0, 0, 1)) @ rotation_matrix(
        math.radians(11), (1, 0, 0))
    v, f = mesh_arrays(trimesh.creation.box((1.2, 0.1, 1.0), T))  # a 0.1 m wall: two voxels thick
    grid = VoxelGrid.around(np.stack([v.min(0), v.max(0)]), H, 0.6)
    _certified_vs_exact(v, f, grid)


def _esdf_in_child(conn):
    v, f = mesh_arrays(trimesh.creation.box((0.4, 0.3, 0.2)))
    res = esdf_from_mesh(v, f, CFG)
    conn.send(float(np.abs(res.esdf_m).sum()))
    conn.close()


def test_compiled_kernels_survive_fork_and_threads():
    # A forked worker (multiprocessing's default on Linux) runs the kernels again after the
    # parent has; two threads may build ESDFs at once. Both must give the serial result.
    import multiprocessing as mp
    from concurrent.futures import ThreadPoolExecutor

    v, f = mesh_arrays(trimesh.creation.box((0.4, 0.3, 0.2)))
    ref = float(np.abs(esdf_from_mesh(v, f, CFG).esdf_m).sum())
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_esdf_in_child, args=(send,))
    proc.start()
    assert recv.poll(120), "the forked child did not answer"
    assert recv.recv() == pytest.approx(ref, rel=1e-6)
    proc.join(30)
    assert proc.exitcode == 0
    with ThreadPoolExecutor(max_workers=2) as ex:
        sums = list(ex.map(lambda _: float(np.abs(esdf_from_mesh(v, f, CFG).esdf_m).sum()), range(4)))
    assert sums == pytest.approx([ref] * 4, rel=1e-6)


@pytest.mark.parametrize("s", [2, 4, 6])
def test_bcc_tables_are_the_delaunay_tetrahedra(s):
    from sidp_data.esdf import _bcc_tables

    w, kind, di, e, E = _bcc_tables(s, H)
    hs = s // 2
    for t in range(s**3):
        o = np.array([t // (s * s), (t // s) % s, t % s])  # voxel offset in its cube (cube 0)
        assert np.all(w[t] >= 0) and abs(w[t].sum() - 1) < 1e-12
        # Node positions in voxels: centres (index m, cube m - 1) at (m - 1) s + s/2, corners at i s.
        pos = np.where(kind[t][:, None] == 0, (di[t] - 1) * s + hs, di[t] * s)
        assert np.allclose((w[t][:, None] * pos).sum(axis=0), o)  # barycentric: sum w v = x
        assert np.allclose(e[t], (o - pos) * H)
        assert abs(E[t] - np.sum(w[t] * np.sum(e[t] ** 2, axis=1))) < 1e-15
        used = pos[w[t] > 0]
        # The vertices lie in the cube or the next centre out, within the covering radius's reach.
        assert np.all(np.linalg.norm(used - o, axis=1) <= s * (1 + 1e-9))
        # A Delaunay tetrahedron of the BCC lattice: two centres s apart, an edge of the face
        # between them (two corners s apart), each corner sqrt(3) s / 2 from each centre.
        full = pos
        c, cp, e0, e1 = full
        assert np.isclose(np.linalg.norm(c - cp), s) and np.isclose(np.linalg.norm(e0 - e1), s)
        for a in (c, cp):
            for b in (e0, e1):
                assert np.isclose(np.linalg.norm(a - b), np.sqrt(3) * s / 2)



@pytest.mark.parametrize("s", [2, 4, 6])
def test_bcc_cube_node_ids_name_the_table_nodes(s):
    # The certify kernel reads a voxel's tetrahedron from its cube's 15 gathered nodes; each id
    # must name the node at the position the (kind, index) tables give.
    from sidp_data.esdf import _bcc_local_ids, _bcc_tables

    w, kind, di, _, _ = _bcc_tables(s, H)
    lid = _bcc_local_ids(s, H)
    hs = s // 2
    # Positions (voxels, cube 0) of the 15 gathered nodes, as ``_bcc_cube_nodes`` copies them.
    local = [np.array([c >> 2, (c >> 1) & 1, c & 1]) * s for c in range(8)] + [np.full(3, hs)]
    for a in range(3):
        for step in (1, -1):
            p = np.full(3, hs)
            p[a] += step * s
            local.append(p)
    local = np.array(local)
    for t in range(s**3):
        pos = np.where(kind[t][:, None] == 0, (di[t] - 1) * s + hs, di[t] * s)
        for v in range(4):
            if w[t, v] > 0:
                assert np.array_equal(local[lid[t, v]], pos[v]), (t, v)

def test_flood_fill_matches_scipy_label():
    from sidp_data import _esdf_kernels as K

    rng = np.random.default_rng(3)
    for shape, p in [((23, 17, 11), 0.3), ((40, 31, 9), 0.45), ((8, 9, 1), 0.2)]:
        surface = rng.random(shape) < p
        labels, _ = ndimage.label(~surface)
        seeds = rng.integers(0, surface.size, 5).astype(np.int64)
        ref = np.isin(labels, np.unique(labels.reshape(-1)[seeds][labels.reshape(-1)[seeds] > 0]))
        free = np.zeros(shape, dtype=bool)
        n = K.flood_free(surface, seeds, False, free)
        assert np.array_equal(free, ref) and n == ref.sum()
        edge = np.unique(np.concatenate([x.ravel() for x in (labels[0], labels[-1], labels[:, 0], labels[:, -1],
                                                             labels[:, :, 0], labels[:, :, -1])]))
        ref_b = np.isin(labels, edge[edge > 0])
        free = np.zeros(shape, dtype=bool)
        n = K.flood_free(surface, np.zeros(0, dtype=np.int64), True, free)
        assert np.array_equal(free, ref_b) and n == ref_b.sum()


def test_estimate_keeps_the_accuracy_contract():
    # For d in [lo, up]: the value is within h/2 of every d >= h and within h of every d < h;
    # NaN only where no value is.
    from sidp_data._esdf_kernels import _estimate

    h, slack = 1.0, 1e-9
    rng = np.random.default_rng(5)
    lo = rng.uniform(0, 3, 20000) * rng.integers(0, 2, 20000)  # half of them lo = 0
    up = lo + rng.uniform(0, 2.5, 20000)
    for a, b in zip(lo, up):
        est = _estimate(a, b, h, slack)
        d = np.linspace(a, b, 41)
        d = np.union1d(d, [h]) if a <= h <= b else d  # the tolerance steps at d = h
        tol = np.where(d >= h, h / 2, h)
        # Brute force: the feasible values form an interval [max(d - tol), min(d + tol)].
        feasible = np.max(d - tol) <= np.min(d + tol) - slack
        if math.isnan(est):
            assert not feasible, (a, b)
        else:
            assert np.all(np.abs(est - d) <= tol + 1e-12), (a, b, est)
        if b - a <= h - slack:
            assert est == 0.5 * (a + b)
