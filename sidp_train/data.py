"""Training samples from a scene store, shaped as NavDP's inputs.

Glossary: M = 8 memory frames, H = 24 waypoints, S = 224 image side.
"""

from __future__ import annotations

import numpy as np
import torch

from sidp_data.images import letterbox

# NavDP's input geometry and depth window (FORMATS.md).
IMAGE_SIDE = 224
DEPTH_MIN_M, DEPTH_MAX_M = 0.1, 5.0
LABEL_SCALE = 4.0  # labels are per-waypoint deltas x 4.0; decode with cumsum(out / 4.0)


def clip_depth(depth_m: np.ndarray) -> np.ndarray:
    """NavDP's depth window: values outside [0.1, 5.0] m become 0 (invalid)."""
    return np.where((depth_m >= DEPTH_MIN_M) & (depth_m <= DEPTH_MAX_M), depth_m, 0.0).astype(np.float32)


def path_to_label(path_base: np.ndarray) -> np.ndarray:
    """(..., H, 3) waypoints in the start frame -> (..., H, 3) per-waypoint deltas x 4.0."""
    prev = np.concatenate([np.zeros_like(path_base[..., :1, :]), path_base[..., :-1, :]], axis=-2)
    return (path_base - prev) * LABEL_SCALE


def label_to_path(label: np.ndarray | torch.Tensor):
    """Inverse of ``path_to_label``: cumsum(label / 4.0) along the waypoint axis."""
    if isinstance(label, torch.Tensor):
        return torch.cumsum(label / LABEL_SCALE, dim=-2)
    return np.cumsum(np.asarray(label) / LABEL_SCALE, axis=-2)


class StartDataset(torch.utils.data.Dataset):
    """Every start of the chosen scenes as a dict of tensors:

    rgb: (M, 3, S, S) float32 in [0, 1]; depth: (1, S, S) float32 metres (0 invalid);
    label: (H, 3) float32 deltas x 4.0; label_valid: (H,) bool; scene_id, start_id.
    """

    def __init__(self, store, scenes: list[str] | None = None):
        self.store = store
        self.index = [(sid, i) for sid in (scenes or store.scenes) for i in range(len(store.starts(sid)))]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int) -> dict:
        sid, i = self.index[k]
        obs = self.store.starts(sid)[i]
        rgb, depth = obs.rgb_memory, clip_depth(obs.depth_m)
        if rgb.shape[1:3] != (IMAGE_SIDE, IMAGE_SIDE):  # a store imported at native size
            rgb = letterbox(rgb, IMAGE_SIDE)
            depth = letterbox(depth, IMAGE_SIDE, nearest=True)
        rgb = rgb.astype(np.float32) / 255.0
        return {
            "rgb": torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous(),
            "depth": torch.from_numpy(depth)[None],
            "label": torch.from_numpy(path_to_label(obs.expert_path_base).astype(np.float32)),
            "label_valid": torch.from_numpy(obs.expert_path_valid.astype(bool)),
            "scene_id": sid,
            "start_id": i,
        }
