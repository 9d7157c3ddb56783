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


def esdf_preview(store, scene_id: str, z_m: float = 0.5, px_per_m: float = 40.0) -> np.ndarray:
    """Top view of a scene: the ESDF slice at height ``z_m`` (blue inside obstacles, dark
    to bright with distance in free space), non-traversable cells greyed, islands outlined,
    and the start poses as arrows. Returns (H, W, 3) uint8 RGB, +x right, +y up."""
    import cv2

    vol = store.esdf(scene_id)
    nav = store.nav(scene_id)
    g = vol.grid
    k = int(np.clip(round((z_m - g.origin_m[2]) / g.voxel_size_m), 0, g.shape[2] - 1))
    sl = vol.esdf_m[:, :, k]
    free = np.clip(sl / 1.5, 0, 1)
    rgb = np.stack([free * 255, free * 230 + 25 * (sl > 0), 60 + free * 120], -1)
    rgb[sl <= 0] = (30, 60, 170)
    non_trav = ~nav.traversable & (sl > 0)
    rgb[non_trav] = rgb[non_trav] * 0.45 + 40
    edges = nav.island != np.roll(nav.island, 1, 0)
    edges |= nav.island != np.roll(nav.island, 1, 1)
    rgb[edges & nav.traversable] = (255, 210, 0)
    img = np.ascontiguousarray(np.transpose(rgb, (1, 0, 2))[::-1]).astype(np.uint8)  # rows = -y, cols = x
    scale = max(1, int(round(px_per_m * g.voxel_size_m)))
    img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    H = img.shape[0]

    def to_px(x, y):
        return (int(((x - g.origin_m[0]) / g.voxel_size_m + 0.5) * scale),
                int(H - ((y - g.origin_m[1]) / g.voxel_size_m + 0.5) * scale))

    for r in store.start_table(scene_id).to_pylist():
        p0 = to_px(r["base_x_m"], r["base_y_m"])
        p1 = to_px(r["base_x_m"] + 0.4 * np.cos(r["base_yaw_rad"]), r["base_y_m"] + 0.4 * np.sin(r["base_yaw_rad"]))
        cv2.arrowedLine(img, p0, p1, (255, 40, 40), 2, tipLength=0.4)
    cv2.putText(img, f"{scene_id}  ESDF at z = {z_m:.2f} m, {g.voxel_size_m} m voxels; grey: not traversable",
                (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_esdf_preview(store, scene_id: str, path, z_m: float = 0.5) -> Path:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), esdf_preview(store, scene_id, z_m)[:, :, ::-1])
    return path


DIFFICULTY_RGB = {"easy": (60, 200, 60), "medium": (240, 170, 0), "hard": (220, 40, 40), "agnostic": (70, 160, 255)}


def goals_preview(store, scene_id: str, px_per_m: float = 40.0, max_starts: int = 12) -> np.ndarray:
    """Top view: traversable cells (light), islands outlined, starts (white arrows),
    point goals coloured by difficulty, goal-agnostic goals (blue) with their fans."""
    import cv2

    nav = store.nav(scene_id)
    goals = store.goals(scene_id).to_pylist()
    starts = {r["start_id"]: r for r in store.start_table(scene_id).to_pylist()}
    t = nav.traversable
    rgb = np.where(t[..., None], np.array([200, 200, 190], np.uint8), np.array([45, 45, 55], np.uint8))
    img = np.ascontiguousarray(np.transpose(rgb, (1, 0, 2))[::-1])
    scale = max(1, int(round(px_per_m * nav.voxel_size_m)))
    img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    H = img.shape[0]

    def px(x, y):
        return (int(((x - nav.origin_xy_m[0]) / nav.voxel_size_m + 0.5) * scale),
                int(H - ((y - nav.origin_xy_m[1]) / nav.voxel_size_m + 0.5) * scale))

    shown = sorted(starts)[:max_starts]
    ppm = scale / nav.voxel_size_m
    for sid in shown:
        st = starts[sid]
        ag = [g for g in goals if g["start_id"] == sid and g["kind"] == "agnostic"]
        if ag:
            c = px(st["base_x_m"], st["base_y_m"])
            yaw_deg = -np.rad2deg(st["base_yaw_rad"])  # image y points down
            for r_m in (3.0, 5.0):
                cv2.ellipse(img, c, (int(r_m * ppm), int(r_m * ppm)), yaw_deg, -60, 60, DIFFICULTY_RGB["agnostic"], 1, cv2.LINE_AA)
    for g in goals:
        if g["start_id"] in shown:
            cv2.circle(img, px(g["goal_x_m"], g["goal_y_m"]), 4, DIFFICULTY_RGB.get(g["difficulty"], (255, 0, 255)), -1, cv2.LINE_AA)
    for sid in shown:
        st = starts[sid]
        p0 = px(st["base_x_m"], st["base_y_m"])
        p1 = px(st["base_x_m"] + 0.5 * np.cos(st["base_yaw_rad"]), st["base_y_m"] + 0.5 * np.sin(st["base_yaw_rad"]))
        cv2.arrowedLine(img, p0, p1, (255, 255, 255), 2, tipLength=0.4)
    y = 18
    for name, col in DIFFICULTY_RGB.items():
        n = sum(g["difficulty"] == name for g in goals)
        cv2.putText(img, f"{name}: {n}", (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1, cv2.LINE_AA)
        y += 18
    return img


def write_goals_preview(store, scene_id: str, path) -> Path:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), goals_preview(store, scene_id)[:, :, ::-1])
    return path
