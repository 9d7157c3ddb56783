"""Store contract: header, format versions, schema files, atomic building."""

import json
import shutil

import jsonschema
import pytest

import sidp_data
from sidp_data import layout, schema
from sidp_data.errors import StoreError
from sidp_data.store import StoreBuilder


def test_schema_files_are_current():
    """schemas/ is generated from sidp_data/schema.py: run `python -m sidp_data.schema --write` after a change."""
    for name, content in schema.expected_files().items():
        on_disk = json.loads((schema.SCHEMAS_DIR / name).read_text())
        assert on_disk == json.loads(json.dumps(content)), f"schemas/{name} is stale"


def test_header_follows_json_schema(store_v05):
    header = json.loads((store_v05 / layout.STORE_JSON).read_text())
    jsonschema.validate(header, schema.STORE_JSON_SCHEMA)
    assert header["stages"]["import-episodes"]["config"]["start_every"] == 5


def _copy_with_version(store_v05, tmp_path, version):
    dst = tmp_path / f"v{version}"
    shutil.copytree(store_v05, dst)
    header = json.loads((dst / layout.STORE_JSON).read_text())
    header["format_version"] = version
    (dst / layout.STORE_JSON).write_text(json.dumps(header))
    return dst


def test_newer_major_is_refused_naming_both_versions(store_v05, tmp_path):
    major = int(layout.FORMAT_VERSION.split(".")[0])
    dst = _copy_with_version(store_v05, tmp_path, f"{major + 1}.0")
    with pytest.raises(StoreError) as err:
        sidp_data.open_store(dst)
    assert f"{major + 1}.0" in str(err.value) and layout.FORMAT_VERSION in str(err.value)


def test_other_minor_is_read(store_v05, tmp_path):
    major = int(layout.FORMAT_VERSION.split(".")[0])
    for minor in (0, 7):
        s = sidp_data.open_store(_copy_with_version(store_v05, tmp_path, f"{major}.{minor}"))
        assert len(s.starts(s.scenes[0])) > 0


def test_garbage_header(tmp_path):
    (tmp_path / layout.STORE_JSON).write_text("{not json")
    with pytest.raises(StoreError, match="invalid JSON"):
        sidp_data.open_store(tmp_path)
    (tmp_path / layout.STORE_JSON).write_text(json.dumps({"format": "other"}))
    with pytest.raises(StoreError, match="not a sidp-scene-store"):
        sidp_data.open_store(tmp_path)


def test_failed_build_leaves_nothing(tmp_path):
    target = tmp_path / "s"
    with pytest.raises(RuntimeError):
        with StoreBuilder(target) as b:
            b.scene_group("a").create_array("x", shape=(3,), dtype="f4")
            raise RuntimeError("killed mid-write")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_only_when_finished(store_v05, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(store_v05, dst)
    before = (dst / layout.STORE_JSON).read_text()
    with pytest.raises(RuntimeError):
        with StoreBuilder(dst, overwrite=True):
            raise RuntimeError("boom")
    assert (dst / layout.STORE_JSON).read_text() == before
    sidp_data.open_store(dst)


def test_open_store_is_read_only(store_v05):
    with pytest.raises(ValueError, match="read-only"):
        sidp_data.open_store(store_v05, mode="w")
