"""Session fixtures: small InternData-N1 style datasets written by the project's own generator."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")

# Short paths keep the session fixture to a few seconds on 2 cores.
SMALL = dict(scenes=2, episodes_per_scene=2, path_length_m=(2.0, 3.5))


def rng(seed: int = 0) -> np.random.Generator:
    """The one seeded RNG helper tests use."""
    return np.random.default_rng(seed)


@pytest.fixture(scope="session")
def synth_v05(tmp_path_factory) -> Path:
    from sidp_data.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("synth_v05")
    synthesize(out, SynthConfig(seed=7, **SMALL))
    return out


@pytest.fixture(scope="session")
def synth_v01(tmp_path_factory) -> Path:
    from sidp_data.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("synth_v01")
    synthesize(out, SynthConfig(seed=7, layout="v0.1", write_meshes=("obj",), **SMALL))
    return out


@pytest.fixture(scope="session")
def store_v05(synth_v05, tmp_path_factory) -> Path:
    from sidp_data.ingest import ImportConfig, import_episodes

    store = tmp_path_factory.mktemp("stores") / "v05"
    import_episodes(synth_v05, store, ImportConfig(start_every=5))
    return store


def ground_truth(synth_root: Path, scene: str = "scene_0000"):
    import json

    gt_dir = synth_root / "ground_truth" / scene
    meta = json.loads((gt_dir / "scene.json").read_text())
    arrays = dict(np.load(gt_dir / "episodes.npz"))
    return meta, arrays


@pytest.fixture(scope="session")
def store_maps(store_v05, tmp_path_factory) -> Path:
    """The v0.5 store with ESDF, navigation maps and goals (a copy: other fixtures stay pristine)."""
    import shutil

    from sidp_data.goals import GoalConfig, sample_goals
    from sidp_data.maps import MapsConfig, build_esdf

    dst = tmp_path_factory.mktemp("stores_maps") / "maps"
    shutil.copytree(store_v05, dst)
    build_esdf(dst, MapsConfig(voxel_size_m=0.1))
    sample_goals(dst, GoalConfig(goals_per_start=6, agnostic_per_start=2, seed=0))
    return dst
