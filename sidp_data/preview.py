"""Pictures of a store's contents, for a look at a glance."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def depth_colormap(depth_m: np.ndarray, max_m: float = 5.0) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB (turbo), invalid (0) black."""
    import cv2

    v = np.clip(depth_m / max_m, 0, 1)
    bgr = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[depth_m <= 0] = 0
    return bgr[:, :, ::-1]


def start_sheet(obs) -> np.ndarray:
    """One start: its 8 memory frames (oldest first) in two rows, then the depth, RGB uint8."""
    import cv2

    frames = list(obs.rgb_memory)
    h, w = frames[0].shape[:2]
    row1 = np.hstack(frames[:4])
    row2 = np.hstack(frames[4:])
    depth = depth_colormap(obs.depth_m)
    pad = np.zeros((h, w * 4 - w, 3), np.uint8)
    sheet = np.vstack([row1, row2, np.hstack([depth, pad])])
    x, y, yaw = obs.base_pose_world
    cv2.putText(sheet, f"{obs.scene_id} start {obs.start_id}  base ({x:.2f}, {y:.2f}) m, yaw {np.rad2deg(yaw):.0f} deg",
                (w + 10, 2 * h + 30), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return sheet


def write_previews(store, out_dir, scenes=None) -> list[Path]:
    import cv2

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for sid in scenes or store.scenes:
        starts = store.starts(sid)
        obs = starts[min(len(starts) - 1, 3)]
        p = out_dir / f"{sid}_start.png"
        cv2.imwrite(str(p), start_sheet(obs)[:, :, ::-1])
        written.append(p)
    return written
