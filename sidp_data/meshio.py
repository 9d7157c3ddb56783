"""Scene meshes and colour-coded point clouds in and out of the world frame.

Every reader converts once, where data enters, into the project's world frame:
z-up, right-handed, metres. Every writer takes world-frame data and converts
into what its format expects.

Frame conventions used below (``R_zup_yup`` maps Y-up points to Z-up points)::

    Y-up -> Z-up:  (x, y, z)_yup -> (x, -z, y)_zup     (+90 deg about x)
    Z-up -> Y-up:  (x, y, z)_zup -> (x, z, -y)_yup

Defaults per format (each overridable with ``up_axis`` / ``meters_per_unit``):

======================  =======  ===============  ==========================
format                  up axis  metres per unit  source
======================  =======  ===============  ==========================
.obj, .ply              Z        1.0              Matterport / Scene-N1 habit
.glb, .gltf             Y        1.0              glTF 2.0 spec
.usd .usda .usdc .usdz  stage    stage            ``upAxis`` / ``metersPerUnit``
======================  =======  ===============  ==========================

Glossary: V vertices, F triangles, N points.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sidp_data.errors import InputDataError

SUPPORTED_MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz")
_TRIMESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")
_USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
_GLTF_SUFFIXES = (".glb", ".gltf")

# Column-vector rotation: p_zup = R_ZUP_YUP @ p_yup. Row-vector code uses its transpose.
R_ZUP_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
R_YUP_ZUP = R_ZUP_YUP.T

# Library error messages can be pages long; the CLI prints one line.
_MAX_WRAPPED_MESSAGE_CHARS = 300


@dataclass(frozen=True)
class MeshPart:
    """One named part of a scene, for writers.

    Attributes:
        name: part name, e.g. ``"wall_03"``; writers sanitise it for their format.
        vertices_m: (V, 3) float64, world frame (z-up), metres.
        faces: (F, 3) int64 triangle indices into ``vertices_m``, counter-clockwise
            seen from outside (right-handed winding).
        color_rgb: uint8 RGB colour of the part.
    """

    name: str
    vertices_m: np.ndarray
    faces: np.ndarray
    color_rgb: tuple[int, int, int] = (200, 200, 200)


@dataclass(frozen=True)
class SceneMesh:
    """All mesh parts of one file merged into one triangle soup in the world frame.

    Attributes:
        vertices_m: (V, 3) float64, world frame (z-up), metres.
        faces: (F, 3) int64 triangle indices into ``vertices_m``, right-handed winding.
        source: the path that was read.
        n_parts: how many mesh prims (USD) or scene-graph mesh instances
            (OBJ/PLY/glTF) contributed faces.
    """

    vertices_m: np.ndarray
    faces: np.ndarray
    source: str
    n_parts: int

    def bounds_m(self) -> np.ndarray:
        """(2, 3) float64 ``[min_xyz, max_xyz]`` of the vertices, metres."""
        return np.stack([self.vertices_m.min(axis=0), self.vertices_m.max(axis=0)])


# --------------------------------------------------------------------------- helpers


def _one_line(exc: BaseException) -> str:
    """``ClassName: message`` squeezed to one short line."""
    text = " ".join(str(exc).split())
    if len(text) > _MAX_WRAPPED_MESSAGE_CHARS:
        text = text[: _MAX_WRAPPED_MESSAGE_CHARS - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _tf_error_line(exc: BaseException) -> str:
    """The first diagnostic of a pxr ``Tf.ErrorException``, without C++ locations."""
    # Each diagnostic reads "Error in '<function>' at line N in file F : '<message>'",
    # and a message may itself hold quotes and newlines (parser errors do).
    for chunk in re.split(r"Error in '", str(exc))[1:]:
        match = re.search(r" : '(.*)'\s*$", chunk, flags=re.DOTALL)
        if match:
            return _one_line(type(exc)(match.group(1)))
    return _one_line(exc)


def _parse_up_axis(up_axis: str | None) -> str | None:
    if up_axis is None:
        return None
    axis = str(up_axis).upper()
    if axis not in ("Y", "Z"):
        raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    return axis


def _check_meters_per_unit(meters_per_unit: float | None) -> float | None:
    if meters_per_unit is None:
        return None
    value = float(meters_per_unit)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"meters_per_unit must be a finite number > 0, got {meters_per_unit!r}")
    return value


def _to_world(vertices: np.ndarray, up_axis: str, meters_per_unit: float) -> np.ndarray:
    """(V, 3) points in file units / file up axis -> (V, 3) float64 z-up metres."""
    v = np.asarray(vertices, dtype=np.float64) * meters_per_unit
    if up_axis == "Y":
        v = v @ R_ZUP_YUP.T
    return v


def _from_world(vertices_m: np.ndarray, up_axis: str, meters_per_unit: float) -> np.ndarray:
    """Inverse of ``_to_world``: (V, 3) z-up metres -> file units in ``up_axis``."""
    v = np.asarray(vertices_m, dtype=np.float64)
    if up_axis == "Y":
        v = v @ R_YUP_ZUP.T
    return v / meters_per_unit


def _validate_part(path: Path, label: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Raise InputDataError for non-finite vertices or out-of-range indices of one part."""
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        bad = int(np.count_nonzero(~finite))
        first = int(np.flatnonzero(~finite)[0])
        raise InputDataError(
            path,
            f"{label}: {bad} of {len(vertices)} vertices are NaN or infinite "
            f"(first at vertex index {first})",
        )
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InputDataError(
            path,
            f"{label}: face indices span [{int(faces.min())}, {int(faces.max())}] "
            f"but there are only {len(vertices)} vertices",
        )


def _merge(path: Path, parts: list[tuple[np.ndarray, np.ndarray]]) -> SceneMesh:
    """Concatenate validated (vertices_m, faces) parts with index offsets."""
    parts = [(v, f) for v, f in parts if len(f)]
    if not parts:
        raise InputDataError(path, "no triangle faces (empty mesh)")
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    vertices = np.concatenate([v for v, _ in parts]).astype(np.float64, copy=False)
    faces = np.concatenate([f + o for (_, f), o in zip(parts, offsets)]).astype(np.int64, copy=False)
    return SceneMesh(vertices_m=vertices, faces=faces, source=str(path), n_parts=len(parts))


def _orient(faces: np.ndarray, flip: bool) -> np.ndarray:
    return faces[:, ::-1].copy() if flip else faces


# --------------------------------------------------------------------------- readers


def load_mesh(
    path: str | os.PathLike,
    *,
    up_axis: str | None = None,
    meters_per_unit: float | None = None,
) -> SceneMesh:
    """Read a scene mesh and merge all its parts into the world frame (z-up, metres).

    OBJ and PLY are taken as Z-up metres, glTF/GLB as Y-up metres (glTF spec).
    For USD the stage's ``upAxis`` and ``metersPerUnit`` are honoured; a stage
    without an authored ``metersPerUnit`` is in centimetres (0.01, the USD
    schema fallback) and one without ``upAxis`` is Y-up (the USD fallback).
    ``up_axis`` ("Y" or "Z") and ``meters_per_unit`` override these defaults
    and the USD stage metadata.

    Scene-graph transforms (glTF nodes, USD xformOps) are applied. USD meshes
    that are invisible, or of purpose ``guide`` or ``proxy``, are skipped;
    polygons are fan-triangulated, ``holeIndices`` faces dropped, and
    ``orientation = leftHanded`` (or a mirroring transform) flips the winding
    so that all output triangles are right-handed. USD subdivision surfaces
    are read as their control cage. Points are read at the default time code.

    Args:
        path: a file with one of ``SUPPORTED_MESH_SUFFIXES``.
        up_axis: override of the file's up axis, "Y" or "Z".
        meters_per_unit: override of the file's unit, metres per file unit (> 0).

    Returns:
        SceneMesh with vertices_m (V, 3) float64 metres z-up and faces (F, 3) int64.

    Raises:
        InputDataError: missing file, unsupported suffix, unreadable file, no
            faces, NaN/inf vertices, out-of-range indices, USD without meshes.
        ValueError: a bad ``up_axis`` / ``meters_per_unit`` argument.
    """
    path = Path(path)
    axis_override = _parse_up_axis(up_axis)
    mpu_override = _check_meters_per_unit(meters_per_unit)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_MESH_SUFFIXES:
        raise InputDataError(
            path,
            f"unsupported mesh suffix {path.suffix!r}; supported: {', '.join(SUPPORTED_MESH_SUFFIXES)}",
        )
    if not path.exists():
        raise InputDataError(path, "file not found")
    if not path.is_file():
        raise InputDataError(path, "not a regular file")
    if suffix in _USD_SUFFIXES:
        return _load_usd(path, axis_override, mpu_override)
    default_axis = "Y" if suffix in _GLTF_SUFFIXES else "Z"
    return _load_trimesh(
        path,
        axis_override or default_axis,
        1.0 if mpu_override is None else mpu_override,
    )


def _load_trimesh(path: Path, up_axis: str, meters_per_unit: float) -> SceneMesh:
    import trimesh

    try:
        # process=False: trimesh's processing silently drops NaN vertices and
        # merges vertices; bad input must surface as an error instead.
        scene = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:  # noqa: BLE001 - any loader failure is bad input here
        raise InputDataError(path, f"cannot read mesh ({_one_line(exc)})") from None

    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph[node]
        geometry = scene.geometry.get(geometry_name)
        # Point clouds and paths in the scene carry no surfaces to merge.
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        vertices = np.asarray(geometry.vertices, dtype=np.float64)
        faces = np.asarray(geometry.faces, dtype=np.int64)
        label = f"geometry {geometry_name!r}"
        _validate_part(path, label, vertices, faces)
        transform = np.asarray(transform, dtype=np.float64)
        vertices = vertices @ transform[:3, :3].T + transform[:3, 3]
        # A mirroring node transform turns counter-clockwise faces clockwise.
        faces = _orient(faces, np.linalg.det(transform[:3, :3]) < 0)
        parts.append((_to_world(vertices, up_axis, meters_per_unit), faces))
    return _merge(path, parts)


def _triangulate_polygons(
    counts: np.ndarray, indices: np.ndarray, hole_faces: np.ndarray | None = None
) -> np.ndarray:
    """Fan-triangulate polygons given as USD faceVertexCounts / faceVertexIndices.

    Args:
        counts: (P,) int, vertices per polygon, each >= 3.
        indices: (sum(counts),) int, point indices of all polygons, concatenated.
        hole_faces: optional (H,) int polygon indices to drop (USD ``holeIndices``).

    Returns:
        (sum(counts - 2), 3) int64 triangles, in polygon order; polygon
        ``[v0, v1, ..., vk]`` becomes ``(v0, v1, v2), (v0, v2, v3), ...``.
    """
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    n_tris = counts - 2
    if hole_faces is not None and len(hole_faces):
        n_tris = n_tris.copy()
        n_tris[hole_faces] = 0
    polygon_of_tri = np.repeat(np.arange(len(counts)), n_tris)
    # k = 1 .. count-2 within each polygon: the fan's k-th triangle is (0, k, k+1).
    first_tri = np.concatenate([[0], np.cumsum(n_tris)[:-1]])
    k = np.arange(len(polygon_of_tri)) - first_tri[polygon_of_tri] + 1
    base = starts[polygon_of_tri]
    corners = np.stack([base, base + k, base + k + 1], axis=1)
    return indices[corners]


def _load_usd(path: Path, axis_override: str | None, mpu_override: float | None) -> SceneMesh:
    from pxr import Tf, Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        raise InputDataError(path, f"cannot open USD stage ({_tf_error_line(exc)})") from None
    except Exception as exc:  # noqa: BLE001 - any open failure is bad input here
        raise InputDataError(path, f"cannot open USD stage ({_one_line(exc)})") from None
    if stage is None:
        raise InputDataError(path, "cannot open USD stage")

    stage_axis = str(UsdGeom.GetStageUpAxis(stage)).upper()
    up_axis = axis_override or stage_axis
    if up_axis not in ("Y", "Z"):
        raise InputDataError(path, f"stage upAxis is {stage_axis!r}; USD allows only Y or Z")
    # GetStageMetersPerUnit returns the schema fallback 0.01 (cm) when unauthored.
    meters_per_unit = mpu_override or float(UsdGeom.GetStageMetersPerUnit(stage))
    if not np.isfinite(meters_per_unit) or meters_per_unit <= 0:
        raise InputDataError(path, f"stage metersPerUnit is {meters_per_unit!r}; expected > 0")

    time = Usd.TimeCode.Default()
    skipped_purposes = (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy)
    n_mesh_prims = 0
    parts = []
    # Instance proxies: instanced scene props are meshes too.
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        n_mesh_prims += 1
        imageable = UsdGeom.Imageable(prim)
        if imageable.ComputeVisibility(time) == UsdGeom.Tokens.invisible:
            continue
        if imageable.ComputePurpose() in skipped_purposes:
            continue
        parts.append(_read_usd_mesh(path, UsdGeom.Mesh(prim), time, up_axis, meters_per_unit))
    if n_mesh_prims == 0:
        raise InputDataError(path, "USD stage has no UsdGeom.Mesh prims")
    if not parts:
        raise InputDataError(
            path, f"all {n_mesh_prims} UsdGeom.Mesh prims are invisible or guide/proxy purpose"
        )
    return _merge(path, parts)


def _read_usd_mesh(
    path: Path, mesh, time, up_axis: str, meters_per_unit: float
) -> tuple[np.ndarray, np.ndarray]:
    """One UsdGeom.Mesh -> ((V, 3) float64 z-up metres, (F, 3) int64 faces)."""
    from pxr import UsdGeom

    label = f"mesh prim {mesh.GetPath()}"
    points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    if points is None or counts is None or indices is None or len(counts) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    if counts.sum() != len(indices):
        raise InputDataError(
            path,
            f"{label}: faceVertexCounts sum to {int(counts.sum())} "
            f"but faceVertexIndices has {len(indices)} entries",
        )
    if (counts < 3).any():
        raise InputDataError(
            path,
            f"{label}: {int(np.count_nonzero(counts < 3))} polygons have fewer than 3 vertices",
        )
    holes = mesh.GetHoleIndicesAttr().Get(time)
    holes = np.asarray(holes, dtype=np.int64) if holes is not None else None
    if holes is not None and len(holes) and (holes.min() < 0 or holes.max() >= len(counts)):
        raise InputDataError(path, f"{label}: holeIndices out of range of {len(counts)} faces")
    faces = _triangulate_polygons(counts, indices, holes)
    _validate_part(path, label, points, faces)

    # Gf matrices act on row vectors: p_world = [p_local, 1] @ M.
    matrix = np.array(UsdGeom.Xformable(mesh.GetPrim()).ComputeLocalToWorldTransform(time))
    points = points @ matrix[:3, :3] + matrix[3, :3]
    left_handed = mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded
    mirrored = np.linalg.det(matrix[:3, :3]) < 0
    faces = _orient(faces, left_handed != mirrored)
    return _to_world(points, up_axis, meters_per_unit), faces


# --------------------------------------------------------------------------- writers


def _check_parts(parts: list[MeshPart]) -> None:
    if not parts:
        raise ValueError("parts is empty: nothing to write")
    for part in parts:
        v = np.asarray(part.vertices_m)
        f = np.asarray(part.faces)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(
                f"part {part.name!r}: vertices_m must be (V, 3) and faces (F, 3), "
                f"got {v.shape} and {f.shape}"
            )
        if not np.isfinite(v).all():
            raise ValueError(f"part {part.name!r}: vertices_m has NaN or inf")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"part {part.name!r}: face indices out of range of {len(v)} vertices")
        if len(part.color_rgb) != 3 or not all(0 <= int(c) <= 255 for c in part.color_rgb):
            raise ValueError(f"part {part.name!r}: color_rgb must be 3 ints in 0..255")


def _unique_names(names: list[str], clean) -> list[str]:
    """Sanitised, unique names: duplicates get a ``_<n>`` suffix."""
    used: set[str] = set()
    out = []
    for raw in names:
        base = clean(raw) or "part"
        name, n = base, 1
        while name in used:
            name, n = f"{base}_{n}", n + 1
        used.add(name)
        out.append(name)
    return out


def _format_rows(prefix: str, array: np.ndarray, fmt: str) -> str:
    """Rows of ``array`` as ``prefix v0 v1 v2`` lines, formatted in one C-level call."""
    if array.size == 0:
        return ""
    row = prefix + (" " + fmt) * array.shape[1] + "\n"
    return (row * len(array)) % tuple(array.ravel().tolist())


def write_obj(path: str | os.PathLike, parts: list[MeshPart]) -> None:
    """Write parts as one Wavefront OBJ in world frame (z-up, metres), plus an .mtl.

    Each part becomes an ``o``/``g`` group with its own material (``Kd`` =
    ``color_rgb / 255``) in ``<stem>.mtl`` next to the OBJ. Coordinates are
    written with 17 significant digits, so reading back is exact in float64.

    Args:
        path: output ``.obj`` path.
        parts: MeshPart list; vertices_m (V, 3) metres z-up, faces (F, 3).
    """
    _check_parts(parts)
    path = Path(path)
    mtl_path = path.with_suffix(".mtl")
    names = _unique_names([p.name for p in parts], lambda s: re.sub(r"\s+", "_", s.strip()))
    chunks = [f"# sidp_data.meshio: z-up, metres\nmtllib {mtl_path.name}\n"]
    mtl = ["# sidp_data.meshio part colours\n"]
    offset = 1  # OBJ indices are 1-based and global to the file
    for part, name in zip(parts, names):
        v = np.asarray(part.vertices_m, dtype=np.float64)
        f = np.asarray(part.faces, dtype=np.int64) + offset
        r, g, b = (int(c) / 255.0 for c in part.color_rgb)
        mtl.append(f"newmtl {name}_mat\nKd {r:.6f} {g:.6f} {b:.6f}\nKa 0 0 0\nd 1.0\nillum 1\n\n")
        chunks.append(f"o {name}\ng {name}\nusemtl {name}_mat\n")
        chunks.append(_format_rows("v", v, "%.17g"))
        chunks.append(_format_rows("f", f, "%d"))
        offset += len(v)
    path.write_text("".join(chunks))
    mtl_path.write_text("".join(mtl))


def write_glb(path: str | os.PathLike, parts: list[MeshPart]) -> None:
    """Write parts as a binary glTF (GLB): Y-up metres, one mesh node per part.

    World (x, y, z)_zup is written as (x, z, -y)_yup as the glTF spec requires.
    Each node carries a translation to its part's centroid and the mesh holds
    coordinates relative to it, so readers must apply node transforms.
    Colours become constant vertex colours (glTF has no face colours).

    Args:
        path: output ``.glb`` path.
        parts: MeshPart list; vertices_m (V, 3) metres z-up, faces (F, 3).
    """
    import trimesh

    _check_parts(parts)
    names = _unique_names([p.name for p in parts], lambda s: s.strip())
    scene = trimesh.Scene()
    for part, name in zip(parts, names):
        v_yup = _from_world(part.vertices_m, "Y", 1.0)
        centroid = v_yup.mean(axis=0) if len(v_yup) else np.zeros(3)
        mesh = trimesh.Trimesh(
            vertices=v_yup - centroid, faces=np.asarray(part.faces, dtype=np.int64), process=False
        )
        mesh.visual.face_colors = np.array([*part.color_rgb, 255], dtype=np.uint8)
        transform = np.eye(4)
        transform[:3, 3] = centroid
        scene.add_geometry(mesh, node_name=name, geom_name=name, transform=transform)
    Path(path).write_bytes(scene.export(file_type="glb"))


def write_usd(
    path: str | os.PathLike,
    parts: list[MeshPart],
    *,
    meters_per_unit: float = 0.01,
    up_axis: str = "Y",
) -> None:
    """Write parts as a USD stage: ``/World`` Xform with one UsdGeom.Mesh per part.

    The stage declares ``upAxis`` and ``metersPerUnit``; points are in stage
    units (metres / meters_per_unit) and in the stage's up axis. Each mesh's
    points are relative to the part centroid, with an ``xformOp:translate`` to
    the centroid, so readers must apply transforms. ``displayColor`` holds the
    part colour (constant), ``subdivisionScheme`` is ``none``.

    ``.usda`` writes text, ``.usdc`` and ``.usd`` write the binary crate
    format, ``.usdz`` packages a crate layer into a zip archive.

    Args:
        path: output path with a USD suffix.
        parts: MeshPart list; vertices_m (V, 3) metres z-up, faces (F, 3).
        meters_per_unit: stage unit in metres (0.01: centimetres, as in the
            evaluation scenes).
        up_axis: stage up axis, "Y" or "Z".
    """
    from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdUtils, Vt

    _check_parts(parts)
    axis = _parse_up_axis(up_axis)
    mpu = _check_meters_per_unit(meters_per_unit)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _USD_SUFFIXES:
        raise ValueError(f"write_usd needs one of {_USD_SUFFIXES}, got {path.name!r}")

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if axis == "Y" else UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, mpu)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())

    names = _unique_names([p.name for p in parts], Tf.MakeValidIdentifier)
    for part, name in zip(parts, names):
        points = _from_world(part.vertices_m, axis, mpu)
        centroid = points.mean(axis=0) if len(points) else np.zeros(3)
        local = (points - centroid).astype(np.float32)
        faces = np.asarray(part.faces, dtype=np.int32)
        mesh = UsdGeom.Mesh.Define(stage, f"/World/{name}")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.ravel())))
        # Scene geometry is a polygon soup, not a subdivision cage (USD's fallback).
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        if len(local):
            mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([local.min(0), local.max(0)])))
        r, g, b = (int(c) / 255.0 for c in part.color_rgb)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(r, g, b)]))
        mesh.AddTranslateOp().Set(Gf.Vec3d(*centroid.tolist()))

    layer = stage.GetRootLayer()
    if suffix == ".usdz":
        # usdz is an uncompressed zip of layers: package a crate layer from a temp dir.
        with tempfile.TemporaryDirectory() as tmp:
            crate = Path(tmp) / (path.stem + ".usdc")
            layer.Export(str(crate))
            if path.exists():
                path.unlink()
            if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(crate)), str(path)):
                raise OSError(f"{path}: UsdUtils.CreateNewUsdzPackage failed")
        return
    args = {"format": "usdc"} if suffix == ".usd" else {}
    if not layer.Export(str(path), args=args):
        raise OSError(f"{path}: Sdf.Layer.Export failed")


# --------------------------------------------------------------------------- point clouds

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_COLOR_NAMES = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
)


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list[tuple[str, str]]  # (name, numpy type code)
    has_list: bool


def _parse_ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int]:
    """-> (format, elements, byte offset of the body)."""
    if not data.startswith(b"ply"):
        raise InputDataError(path, "not a PLY file (missing 'ply' magic)")
    match = re.search(rb"end_header[ \t]*\r?\n", data[:65536])
    if match is None:
        raise InputDataError(path, "PLY header has no end_header line")
    header = data[: match.start()].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[_PlyElement] = []
    for line in header[1:]:
        tokens = line.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        try:
            if tokens[0] == "format":
                fmt = tokens[1]
            elif tokens[0] == "element":
                elements.append(_PlyElement(tokens[1], int(tokens[2]), [], False))
            elif tokens[0] == "property" and tokens[1] == "list":
                elements[-1].has_list = True
                elements[-1].properties.append((tokens[4], "list"))
            elif tokens[0] == "property":
                elements[-1].properties.append((tokens[2], _PLY_TYPES[tokens[1]]))
            else:
                raise ValueError(line)
        except (IndexError, KeyError, ValueError):
            raise InputDataError(path, f"bad PLY header line {line.strip()!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputDataError(path, f"unknown PLY format {fmt!r}")
    return fmt, elements, match.end()


def read_colored_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a colour-coded PLY point cloud (ascii, binary little or big endian).

    Only the ``vertex`` element is read; faces or other elements after it are
    ignored. Colours are the ``red green blue`` (or ``r g b`` /
    ``diffuse_*``) properties; integer colours must be 0..255, float colours
    are taken as 0..1 and rounded to uint8. Coordinates are returned as
    stored (InternData-N1 ``meta/pointcloud.ply`` is z-up metres). A cloud
    with zero points returns empty arrays.

    Returns:
        points: (N, 3) float64 metres.
        colors: (N, 3) uint8 RGB.

    Raises:
        InputDataError: missing/unreadable/truncated file, no vertex element,
            no x/y/z or colour properties, NaN/inf points, colours out of range.
    """
    path = Path(path)
    if not path.is_file():
        raise InputDataError(path, "file not found" if not path.exists() else "not a regular file")
    data = path.read_bytes()
    fmt, elements, body_start = _parse_ply_header(path, data)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise InputDataError(path, "PLY has no 'vertex' element")
    vertex = elements[names.index("vertex")]
    before = elements[: names.index("vertex")]
    prop_names = [p for p, _ in vertex.properties]
    if vertex.has_list:
        raise InputDataError(path, "PLY vertex element has list properties; unsupported")
    for axis in ("x", "y", "z"):
        if axis not in prop_names:
            raise InputDataError(path, f"PLY vertex element has no '{axis}' property")
    color_names = next((c for c in _PLY_COLOR_NAMES if all(n in prop_names for n in c)), None)
    if color_names is None:
        raise InputDataError(path, f"PLY vertices have no colour properties (found {prop_names})")

    n = vertex.count
    if fmt == "ascii":
        lines = data[body_start:].split(b"\n", sum(e.count for e in before) + n)
        rows = lines[sum(e.count for e in before) : sum(e.count for e in before) + n]
        try:
            table = np.array(b" ".join(rows).split(), dtype=np.float64)
            table = table.reshape(n, len(prop_names))
        except ValueError:
            raise InputDataError(
                path, f"ASCII PLY vertex rows do not hold {n} x {len(prop_names)} numbers"
            ) from None
        columns = {name: table[:, i] for i, name in enumerate(prop_names)}
        kinds = dict(vertex.properties)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        offset = body_start
        for element in before:
            if element.has_list:
                raise InputDataError(
                    path, f"binary PLY element {element.name!r} before 'vertex' has lists; unsupported"
                )
            offset += element.count * np.dtype([(p, order + t) for p, t in element.properties]).itemsize
        dtype = np.dtype([(p, order + t) for p, t in vertex.properties])
        needed = offset + n * dtype.itemsize
        if len(data) < needed:
            raise InputDataError(
                path, f"truncated PLY: {n} vertices need {needed} bytes, file has {len(data)}"
            )
        table = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
        columns = {name: table[name] for name in prop_names}
        kinds = dict(vertex.properties)

    points = np.stack([columns[a] for a in ("x", "y", "z")], axis=1).astype(np.float64)
    if not np.isfinite(points).all():
        raise InputDataError(path, f"{int((~np.isfinite(points).all(1)).sum())} points are NaN or inf")
    raw = np.stack([columns[c] for c in color_names], axis=1).astype(np.float64)
    if kinds[color_names[0]].startswith("f"):
        if raw.size and (not np.isfinite(raw).all() or raw.min() < 0 or raw.max() > 1):
            raise InputDataError(path, "float PLY colours must lie in [0, 1]")
        raw = np.rint(raw * 255.0)
    elif raw.size and (raw.min() < 0 or raw.max() > 255):
        raise InputDataError(path, f"PLY colours span [{raw.min():g}, {raw.max():g}], expected 0..255")
    return points, raw.astype(np.uint8)


def write_colored_ply(path: str | os.PathLike, points: np.ndarray, colors_rgb: np.ndarray) -> None:
    """Write a binary little-endian PLY point cloud: float32 x y z, uchar red green blue.

    Args:
        path: output ``.ply`` path.
        points: (N, 3) finite, metres (world frame).
        colors_rgb: (N, 3) integers in 0..255.
    """
    points = np.asarray(points)
    colors = np.asarray(colors_rgb)
    if points.ndim != 2 or points.shape[1] != 3 or colors.shape != points.shape:
        raise ValueError(
            f"points and colors_rgb must both be (N, 3), got {points.shape} and {colors.shape}"
        )
    if not np.isfinite(points).all():
        raise ValueError("points has NaN or inf")
    if colors.size and (
        not np.issubdtype(colors.dtype, np.integer) or colors.min() < 0 or colors.max() > 255
    ):
        raise ValueError("colors_rgb must be integers in 0..255")
    dtype = np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    table = np.empty(len(points), dtype=dtype)
    for i, name in enumerate(("x", "y", "z")):
        table[name] = points[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        table[name] = colors[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by sidp_data.meshio (metres)\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    Path(path).write_bytes(header.encode("ascii") + table.tobytes())
