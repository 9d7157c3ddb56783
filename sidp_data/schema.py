"""The store's machine-readable contract: Arrow schemas of the Parquet tables and the
JSON Schema of ``store.json``.

The files in ``schemas/`` are generated from this module; regenerate them after a
schema change with ``python -m sidp_data.schema --write`` (a test fails while they
disagree). Each table carries its own ``schema_version`` in its Arrow metadata.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pyarrow as pa

from sidp_data import layout

SCHEMAS_DIR = Path(__file__).resolve().parent.parent / "schemas"


def _f(name: str, typ, doc: str, unit: str | None = None, frame: str | None = None, nullable: bool = False):
    meta = {"doc": doc}
    if unit:
        meta["unit"] = unit
    if frame:
        meta["frame"] = frame
    return pa.field(name, typ, nullable=nullable, metadata=meta)


def _schema(name: str, version: str, fields: list[pa.Field]) -> pa.Schema:
    return pa.schema(fields, metadata={"table": name, "schema_version": version})


SOURCE_STRUCT = pa.struct([
    pa.field("kind", pa.string(), nullable=False),  # pointcloud | mesh | path
    pa.field("path", pa.string(), nullable=False),
    pa.field("size_bytes", pa.int64(), nullable=False),
    pa.field("sha256", pa.string(), nullable=False),
])

SCENES_SCHEMA = _schema("scenes", "1.0", [
    _f("scene_id", pa.string(), "group__scene; the name of scenes/<scene_id>/"),
    _f("group", pa.string(), "InternData-N1 group folder, e.g. hm3d_d435i"),
    _f("scene", pa.string(), "scene folder name"),
    _f("layout", pa.string(), "source layout: v0.5 or v0.1"),
    _f("source_dir", pa.string(), "absolute path of the scene folder read"),
    _f("n_episodes", pa.int32(), "episodes imported"),
    _f("n_frames", pa.int64(), "frames in those episodes"),
    _f("n_starts", pa.int32(), "start observations written"),
    _f("image_width_px", pa.int32(), "stored RGB and depth width", unit="px"),
    _f("image_height_px", pa.int32(), "stored RGB and depth height", unit="px"),
    _f("native_width_px", pa.int32(), "width of the source frames", unit="px"),
    _f("native_height_px", pa.int32(), "height of the source frames", unit="px"),
    _f("depth_scale_per_m", pa.float64(), "raw depth units per metre used at import"),
    _f("depth_median_m", pa.float64(), "median valid depth of the checked frames", unit="m"),
    _f("unpadded_frame_names", pa.bool_(), "frame names needed a natural sort"),
    _f("sources", pa.list_(SOURCE_STRUCT), "point clouds and meshes registered for later stages"),
])

STARTS_SCHEMA = _schema("starts", "1.0", [
    _f("scene_id", pa.string(), "scene of the start"),
    _f("start_id", pa.int32(), "row of the scene's starts/* arrays"),
    _f("episode_index", pa.int32(), "episode within the scene"),
    _f("frame_index", pa.int32(), "frame within the episode"),
    _f("base_x_m", pa.float64(), "base position x", unit="m", frame="world"),
    _f("base_y_m", pa.float64(), "base position y", unit="m", frame="world"),
    _f("base_yaw_rad", pa.float64(), "base heading, +yaw = left turn", unit="rad", frame="world"),
    _f("camera_height_m", pa.float32(), "camera height above the floor", unit="m", frame="base"),
    _f("camera_pitch_down_rad", pa.float32(), "camera tilt below the horizon", unit="rad", frame="base"),
    _f("n_future_valid", pa.int16(), "expert waypoints inside the episode (of 24)"),
    _f("source_parquet", pa.string(), "episode parquet, relative to the scene's source_dir"),
])

GOALS_SCHEMA = _schema("goals", "1.0", [
    _f("scene_id", pa.string(), "scene of the goal"),
    _f("goal_id", pa.int32(), "row of the scene's geodesic/distance_cm"),
    _f("start_id", pa.int32(), "start the goal was sampled for"),
    _f("kind", pa.string(), "point (a goal to reach) or agnostic (exploration, policy sees the no-goal embedding)"),
    _f("goal_x_m", pa.float64(), "goal position x", unit="m", frame="world"),
    _f("goal_y_m", pa.float64(), "goal position y", unit="m", frame="world"),
    _f("goal_yaw_rad", pa.float64(), "arrival heading along the geodesic", unit="rad", frame="world"),
    _f("goal_x_base_m", pa.float64(), "goal x in the start's base frame (NavDP point goal)", unit="m", frame="start base"),
    _f("goal_y_base_m", pa.float64(), "goal y in the start's base frame", unit="m", frame="start base"),
    _f("goal_yaw_base_rad", pa.float64(), "arrival heading in the start's base frame", unit="rad", frame="start base"),
    _f("geodesic_m", pa.float64(), "fast-marching distance start -> goal over traversable cells", unit="m"),
    _f("euclidean_m", pa.float64(), "straight-line distance start -> goal", unit="m"),
    _f("ratio", pa.float64(), "geodesic / euclidean (detour ratio)"),
    _f("difficulty", pa.string(), "bin of the geodesic distance (promoted by detour ratio); 'agnostic' for agnostic goals"),
])

# Tables at the store's root; goals/<scene_id>.parquet follow GOALS_SCHEMA.
TABLE_SCHEMAS = {layout.SCENES_TABLE: SCENES_SCHEMA, layout.STARTS_TABLE: STARTS_SCHEMA}
ALL_TABLE_SCHEMAS = {**TABLE_SCHEMAS, "goals.parquet": GOALS_SCHEMA}

STORE_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "sidp-scene-store/store.json",
    "title": "sidp scene store header",
    "type": "object",
    "required": ["format", "format_version", "tool_version", "created_utc", "scenes", "stages"],
    "properties": {
        "format": {"const": layout.FORMAT_NAME},
        "format_version": {"type": "string", "pattern": r"^[0-9]+\.[0-9]+$"},
        "tool_version": {"type": "string"},
        "created_utc": {"type": "string"},
        "scenes": {"type": "array", "items": {"type": "string"}, "uniqueItems": True},
        "stages": {
            "type": "object",
            "description": "stage name -> the resolved config it ran with and that config's sha256",
            "additionalProperties": {
                "type": "object",
                "required": ["config", "config_sha256"],
                "properties": {"config": {"type": "object"}, "config_sha256": {"type": "string"}},
            },
        },
    },
}


def schema_to_json(schema: pa.Schema) -> dict:
    meta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    return {
        "table": meta.get("table"),
        "schema_version": meta.get("schema_version"),
        "fields": [
            {
                "name": f.name,
                "type": str(f.type),
                "nullable": f.nullable,
                **{k.decode(): v.decode() for k, v in (f.metadata or {}).items()},
            }
            for f in schema
        ],
    }


def expected_files() -> dict[str, dict]:
    out = {"store.schema.json": STORE_JSON_SCHEMA}
    for name, schema in ALL_TABLE_SCHEMAS.items():
        out[name.replace(".parquet", ".arrow.json")] = schema_to_json(schema)
    return out


def write_schema_files(folder: Path = SCHEMAS_DIR) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, content in expected_files().items():
        (folder / name).write_text(json.dumps(content, indent=2) + "\n")


def check_table(table: pa.Table, schema: pa.Schema, where: str) -> list[str]:
    """Problems of ``table`` against ``schema`` (missing/extra columns, wrong types)."""
    problems = []
    have = {f.name: f for f in table.schema}
    for f in schema:
        if f.name not in have:
            problems.append(f"{where}: missing column '{f.name}'")
        elif not have[f.name].type.equals(f.type):
            problems.append(f"{where}: column '{f.name}' is {have[f.name].type}, expected {f.type}")
    return problems


if __name__ == "__main__":
    if "--write" in sys.argv:
        write_schema_files()
        print(f"wrote {', '.join(expected_files())} to {SCHEMAS_DIR}")
    else:
        print(json.dumps(expected_files(), indent=2))
