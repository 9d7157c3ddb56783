"""What training and evaluation read from a store: observations, scenarios, and the
batched ESDF / geodesic lookups the reward needs. The store is only read.

Glossary: B scenarios, N candidates, H = 24 waypoints, P points.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from sidp_data.errors import StoreError
from sidp_train.data import IMAGE_SIDE, clip_depth, label_to_path


@dataclass
class Scenario:
    """One start-goal pair: goal_id indexes the scene's geodesic fields."""

    scene_id: str
    start_id: int
    goal_id: int
    kind: str  # point | agnostic
    goal_base: tuple[float, float, float]  # goal in the start's base frame [x_m, y_m, yaw_rad]
    goal_world_xy: tuple[float, float]
    geodesic_m: float
    difficulty: str


class World:
    """Read-side view of a store for training: per-scene ESDF, geodesic fields, starts, goals."""

    def __init__(self, store, scenes: list[str] | None = None, *, need_goals: bool = True, cache_size: int = 1024):
        self.store = store
        self.scenes = list(scenes) if scenes else store.scenes
        for sid in self.scenes:
            if sid not in store.scenes:
                raise StoreError(store.root, f"no scene '{sid}' (has: {', '.join(store.scenes)})")
        self.esdf = {sid: store.esdf(sid) for sid in self.scenes}  # raises naming the scene if missing
        self.scenarios: list[Scenario] = []
        self.fields = {}
        self.start_poses = {}
        for sid in self.scenes:
            small = store.starts(sid).small()
            from sidp_data import layout

            self.start_poses[sid] = small[layout.START_BASE_POSE]
            if need_goals:
                self.fields[sid] = store.geodesic_fields(sid)  # raises naming the scene if missing
                for r in store.goals(sid).to_pylist():
                    self.scenarios.append(Scenario(sid, r["start_id"], r["goal_id"], r["kind"],
                                                   (r["goal_x_base_m"], r["goal_y_base_m"], r["goal_yaw_base_rad"]),
                                                   (r["goal_x_m"], r["goal_y_m"]), r["geodesic_m"], r["difficulty"]))
        self._obs_cache: OrderedDict = OrderedDict()
        self._cache_size = cache_size

    # -- observations ------------------------------------------------------------------
    def observation(self, scene_id: str, start_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(8, 3, S, S) float32 RGB in [0, 1] and (1, S, S) depth metres, NavDP's inputs."""
        key = (scene_id, int(start_id))
        if key in self._obs_cache:
            self._obs_cache.move_to_end(key)
            return self._obs_cache[key]
        obs = self.store.starts(scene_id)[int(start_id)]
        rgb, depth = obs.rgb_memory, clip_depth(obs.depth_m)
        if rgb.shape[1:3] != (IMAGE_SIDE, IMAGE_SIDE):
            from sidp_data.images import letterbox

            rgb, depth = letterbox(rgb, IMAGE_SIDE), letterbox(depth, IMAGE_SIDE, nearest=True)
        out = (np.ascontiguousarray(rgb.transpose(0, 3, 1, 2)), depth[None].astype(np.float32))
        self._obs_cache[key] = out
        if len(self._obs_cache) > self._cache_size:
            self._obs_cache.popitem(last=False)
        return out

    def batch_observations(self, keys: list[tuple[str, int]], device="cpu") -> tuple[Tensor, Tensor]:
        rgb, depth = zip(*(self.observation(s, i) for s, i in keys))
        rgb_t = torch.from_numpy(np.stack(rgb)).to(device).float() / 255.0
        return rgb_t, torch.from_numpy(np.stack(depth)).to(device)

    def start_pose(self, scene_id: str, start_id: int) -> np.ndarray:
        return self.start_poses[scene_id][int(start_id)]

    # -- frames ------------------------------------------------------------------------
    @staticmethod
    def start_to_world(path: Tensor, base_pose: Tensor) -> Tensor:
        """(B, ..., 2+) start-frame waypoints -> (B, ..., 2) world xy, with (B, 3) start poses."""
        shape = (-1,) + (1,) * (path.dim() - 2)
        c, s = torch.cos(base_pose[:, 2]).reshape(shape), torch.sin(base_pose[:, 2]).reshape(shape)
        x = base_pose[:, 0].reshape(shape) + c * path[..., 0] - s * path[..., 1]
        y = base_pose[:, 1].reshape(shape) + s * path[..., 0] + c * path[..., 1]
        return torch.stack([x, y], dim=-1)

    @staticmethod
    def labels_to_world(labels: Tensor, base_pose: Tensor) -> Tensor:
        """(B, N, H, 3) labels -> (B, N, H, 2) world xy of the waypoints, with (B, 3) start poses."""
        return World.start_to_world(label_to_path(labels), base_pose)

    # -- lookups for the reward ---------------------------------------------------------
    def esdf_fn(self, scene_ids: list[str]):
        """A function (B, ..., 3) world points -> (B, ...) ESDF, each row in its own scene."""
        groups = _groups(scene_ids)

        def fn(points: Tensor) -> Tensor:
            out = torch.empty(points.shape[:-1], dtype=torch.float32, device=points.device)
            for sid, rows in groups.items():
                out[rows] = self.esdf[sid].signed_distance_torch(points[rows])
            return out

        return fn

    def geodesic_fn(self, scene_ids: list[str], goal_ids: list[int]):
        """A function (B, P, 2) world points -> (B, P) geodesic distance to each row's goal."""
        groups = _groups(scene_ids)
        gids = torch.tensor(goal_ids)

        def fn(points: Tensor) -> Tensor:
            out = torch.empty(points.shape[:-1], dtype=torch.float32, device=points.device)
            for sid, rows in groups.items():
                out[rows] = self.fields[sid].distance_torch(gids[rows].to(points.device), points[rows])
            return out

        return fn


def _groups(scene_ids: list[str]) -> dict[str, torch.Tensor]:
    out: dict[str, list[int]] = {}
    for i, s in enumerate(scene_ids):
        out.setdefault(s, []).append(i)
    return {s: torch.tensor(v) for s, v in out.items()}
