"""Pictures for inference: sampled paths over the scene's ESDF slice."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plan_picture(store, scene_id: str, start_pose, samples_start: np.ndarray, chosen_start: np.ndarray, path,
                 goal_start=None, z_m: float = 0.5) -> Path:
    """Draw (n, H, 3) sampled paths (thin) and the chosen (H, 3) path (thick), start-frame
    waypoints, over the ESDF slice at ``z_m``; the start as an arrow, the goal as a star."""
    import cv2

    from sidp_data.preview import esdf_preview

    img = np.ascontiguousarray(esdf_preview(store, scene_id, z_m))
    g = store.esdf(scene_id).grid
    scale = max(1, int(round(40.0 * g.voxel_size_m)))
    H = img.shape[0]
    x0, y0, yaw = (float(v) for v in start_pose)
    c, s = np.cos(yaw), np.sin(yaw)

    def px(p):
        wx = x0 + c * p[..., 0] - s * p[..., 1]
        wy = y0 + s * p[..., 0] + c * p[..., 1]
        u = ((wx - g.origin_m[0]) / g.voxel_size_m + 0.5) * scale
        v = H - ((wy - g.origin_m[1]) / g.voxel_size_m + 0.5) * scale
        return np.stack([u, v], -1).astype(np.int32)

    for p in samples_start:
        pts = px(np.concatenate([np.zeros((1, 3)), p]))
        cv2.polylines(img, [pts], False, (255, 160, 255), 1, cv2.LINE_AA)
    pts = px(np.concatenate([np.zeros((1, 3)), chosen_start]))
    cv2.polylines(img, [pts], False, (255, 0, 160), 3, cv2.LINE_AA)
    if goal_start is not None:
        gp = px(np.array([goal_start[0], goal_start[1], 0.0]))
        cv2.drawMarker(img, tuple(int(v) for v in gp), (0, 255, 0), cv2.MARKER_STAR, 18, 2)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img[:, :, ::-1])
    return path
