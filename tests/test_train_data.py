"""NavDP-shaped samples: letterboxing, depth window, label encoding."""

import numpy as np
import torch

from sidp_data.images import letterbox, letterbox_K
from sidp_train.data import StartDataset, clip_depth, label_to_path, path_to_label


def test_letterbox_keeps_aspect_and_pads():
    img = np.full((270, 480, 3), 200, np.uint8)
    out = letterbox(img, 224)
    assert out.shape == (224, 224, 3)
    rows = np.flatnonzero(out[:, 112, 0] > 0)
    # 270/480 * 224 = 126 rows of image, centred.
    assert rows.size == 126 and rows[0] == 49
    stack = letterbox(np.stack([img] * 8), 224)
    assert stack.shape == (8, 224, 224, 3)
    d = letterbox(np.full((270, 480), 2.0, np.float32), 224, nearest=True)
    assert d.shape == (224, 224) and set(np.unique(d)) == {0.0, 2.0}


def test_depth_window():
    np.testing.assert_allclose(clip_depth(np.array([0.05, 0.1, 2.0, 5.0, 5.5])), [0, 0.1, 2.0, 5.0, 0], rtol=1e-6)


def test_label_round_trip():
    path = np.cumsum(np.random.default_rng(0).uniform(-0.25, 0.25, (24, 3)), axis=0)
    label = path_to_label(path)
    assert np.abs(label).max() <= 1.0 + 1e-9  # steps <= 0.25 -> labels in [-1, 1] (clip_sample range)
    np.testing.assert_allclose(label_to_path(label), path, atol=1e-12)
    np.testing.assert_allclose(label_to_path(torch.from_numpy(label)).numpy(), path, atol=1e-12)


def test_dataset_items(store_v05):
    import sidp_data

    ds = StartDataset(sidp_data.open_store(store_v05))
    item = ds[0]
    assert item["rgb"].shape == (8, 3, 224, 224) and item["rgb"].dtype == torch.float32
    assert 0.0 <= item["rgb"].min() and item["rgb"].max() <= 1.0
    assert item["depth"].shape == (1, 224, 224)
    assert item["label"].shape == (24, 3)
    # Synthetic experts move 0.05 m a frame: 0.2 m per waypoint -> label x 0.8.
    valid = item["label_valid"]
    steps = torch.linalg.norm(item["label"][valid, :2], dim=-1)
    assert torch.all(steps <= 0.8 + 1e-3)
