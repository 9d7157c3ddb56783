"""``sidp-train eval``: the paper's one-shot benchmark over a store's start-goal pairs.

Per episode the policy plans once (no replanning) from the start observation toward the
point goal; the 24-waypoint path is checked in the world frame against the ESDF. Metrics
(FORMATS.md): SR (final waypoint within ``success_radius_m`` of the goal and no
collision), SPL (geodesic shortest distance from the store), CR, DTG (final Euclidean
distance), EA (area of the union of 16 sampled trajectories, each swept 0.2 m wide, mean
over episodes) and RSR = SR_perturbed / SR_clean x 100 under visual corruptions at
severities 1-5.

One-shot reach: 24 waypoints of at most 0.25 m each is 6 m, so episodes default to goals
with geodesic distance up to ``max_geodesic_m`` = 4.5 m (the expert horizon of the
synthetic data is 4.8 m); override for other data.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from sidp_train import metrics as M
from sidp_train.inference import PlanConfig, plan, sample_labels
from sidp_train.reward import RewardConfig, densify
from sidp_train.data import label_to_path
from sidp_train.world import World

CORRUPTIONS = ("gaussian_noise", "gaussian_blur", "brightness", "depth_dropout")


@dataclass(frozen=True)
class EvalConfig:
    store: str
    checkpoint: str
    scenes: tuple[str, ...] = ()
    method: str = "ddim"
    ddim_steps: int = 5
    max_episodes: int = 200
    max_geodesic_m: float = 4.5
    success_radius_m: float = 0.5
    ea_samples: int = 16
    ea_width_m: float = 0.2
    rsr: bool = True
    rsr_episodes: int = 50
    severities: tuple[int, ...] = (1, 2, 3, 4, 5)
    batch_size: int = 32
    seed: int = 0

    def __post_init__(self):
        PlanConfig(method=self.method, ddim_steps=self.ddim_steps)
        if not self.success_radius_m > 0:
            raise ValueError(f"success_radius_m must be > 0, got {self.success_radius_m}")
        if self.max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1, got {self.max_episodes}")
        for s in self.severities:
            if s not in (1, 2, 3, 4, 5):
                raise ValueError(f"severities must be in 1..5, got {s}")


def select_episodes(world: World, cfg: EvalConfig) -> list:
    eps = [s for s in world.scenarios if s.kind == "point" and s.geodesic_m <= cfg.max_geodesic_m]
    rng = np.random.default_rng(cfg.seed)
    if len(eps) > cfg.max_episodes:
        eps = [eps[i] for i in sorted(rng.choice(len(eps), cfg.max_episodes, replace=False))]
    return eps


def _corrupt(rgb: torch.Tensor, depth: torch.Tensor, kind: str, severity: int, rng) -> tuple[torch.Tensor, torch.Tensor]:
    if kind == "depth_dropout":
        d = M.corrupt_depth(depth.numpy(), "dropout", severity, rng)
        return rgb, torch.from_numpy(np.asarray(d, np.float32))
    u8 = (rgb.numpy().transpose(0, 1, 3, 4, 2) * 255).round().astype(np.uint8)
    c = M.corrupt_rgb(u8, kind, severity, rng)
    return torch.from_numpy(c.transpose(0, 1, 4, 2, 3).astype(np.float32) / 255.0), depth


class Evaluator:
    def __init__(self, model, world: World, cfg: EvalConfig, reward_cfg: RewardConfig = RewardConfig()):
        self.model = model.eval()
        self.world = world
        self.cfg = cfg
        self.rcfg = reward_cfg
        self.plan_cfg = PlanConfig(method=cfg.method, ddim_steps=cfg.ddim_steps)

    def _world_paths(self, scen, paths_start):
        pose = torch.tensor(np.stack([self.world.start_pose(s.scene_id, s.start_id) for s in scen]), dtype=torch.float32)
        return World.start_to_world(paths_start, pose), pose

    def _collided(self, scen, xy, pose) -> np.ndarray:
        dense = densify(xy[:, None], pose[:, :2], self.rcfg.densify_step_m)[:, 0]
        z = torch.full_like(dense[..., :1], self.rcfg.collision_height_m)
        d = self.world.esdf_fn([s.scene_id for s in scen])(torch.cat([dense, z], -1))
        return (~(d >= self.rcfg.robot_radius_m)).any(-1).numpy()

    def run_episodes(self, episodes, corruption: tuple[str, int] | None = None) -> dict:
        """Per-episode arrays: success, collided, final distance, path length, geodesic."""
        rng = np.random.default_rng(self.cfg.seed + 1)
        gen = torch.Generator().manual_seed(self.cfg.seed)
        out = {k: [] for k in ("success", "collided", "dtg", "path_m", "geodesic_m", "final_xy")}
        for b in range(0, len(episodes), self.cfg.batch_size):
            scen = episodes[b:b + self.cfg.batch_size]
            rgb, depth = self.world.batch_observations([(s.scene_id, s.start_id) for s in scen])
            if corruption is not None:
                rgb, depth = _corrupt(rgb, depth, corruption[0], corruption[1], rng)
            goal = torch.tensor([s.goal_base for s in scen], dtype=torch.float32)
            no_goal = torch.zeros(len(scen), dtype=torch.bool)
            paths = plan(self.model, rgb, depth, goal, no_goal, self.plan_cfg, generator=gen)
            xy, pose = self._world_paths(scen, paths[..., :2])
            collided = self._collided(scen, xy, pose)
            final = xy[:, -1].numpy()
            goal_xy = np.array([s.goal_world_xy for s in scen])
            seg = torch.cat([pose[:, None, :2], xy], 1)
            out["success"].append(M.success(final, goal_xy, collided, self.cfg.success_radius_m))
            out["collided"].append(collided)
            out["dtg"].append(np.linalg.norm(final - goal_xy, axis=1))
            out["path_m"].append(torch.linalg.norm(seg[:, 1:] - seg[:, :-1], dim=-1).sum(-1).numpy())
            out["geodesic_m"].append(np.array([s.geodesic_m for s in scen]))
            out["final_xy"].append(final)
        return {k: np.concatenate(v) for k, v in out.items()}

    def explored_area(self, episodes) -> float:
        gen = torch.Generator().manual_seed(self.cfg.seed + 2)
        areas = []
        for b in range(0, len(episodes), max(1, self.cfg.batch_size // 4)):
            scen = episodes[b:b + max(1, self.cfg.batch_size // 4)]
            rgb, depth = self.world.batch_observations([(s.scene_id, s.start_id) for s in scen])
            goal = torch.tensor([s.goal_base for s in scen], dtype=torch.float32)
            method = "ddim" if self.cfg.method == "ddim" else "ddpm"
            labels, _ = sample_labels(self.model, rgb, depth, goal, torch.zeros(len(scen), dtype=torch.bool),
                                      self.cfg.ea_samples, method, self.cfg.ddim_steps, gen)
            paths = label_to_path(labels)[..., :2].numpy()
            for p in paths:
                areas.append(M.explored_area(p, width_m=self.cfg.ea_width_m, start_xy=np.zeros(2)))
        return float(np.mean(areas)) if areas else float("nan")

    def run(self) -> dict:
        episodes = select_episodes(self.world, self.cfg)
        if not episodes:
            raise ValueError(f"no point goal within {self.cfg.max_geodesic_m} m in the chosen scenes")
        t0 = time.perf_counter()
        clean = self.run_episodes(episodes)
        res = {
            "episodes": len(episodes),
            "SR": float(clean["success"].mean()),
            "SPL": M.spl(clean["success"], clean["geodesic_m"], clean["path_m"]),
            "CR": M.collision_rate(clean["collided"]),
            "DTG": float(clean["dtg"].mean()),
            "EA": self.explored_area(episodes[: min(len(episodes), 32)]),
            "method": self.cfg.method, "ddim_steps": self.cfg.ddim_steps,
        }
        if self.cfg.rsr:
            sub = episodes[: self.cfg.rsr_episodes]
            sr_clean = float(clean["success"][: len(sub)].mean())
            for kind in CORRUPTIONS:
                for sev in self.cfg.severities:
                    sr_p = float(self.run_episodes(sub, (kind, sev))["success"].mean())
                    res[f"RSR/{kind}/{sev}"] = M.rsr(sr_p, sr_clean)
            vals = [v for k, v in res.items() if k.startswith("RSR/") and np.isfinite(v)]
            res["RSR"] = float(np.mean(vals)) if vals else float("nan")
        res["seconds"] = time.perf_counter() - t0
        return res


def write_results(res: dict, out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    j = out_dir / "eval.json"
    j.write_text(json.dumps(res, indent=2) + "\n")
    c = out_dir / "eval.csv"
    with open(c, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["metric", "value"])
        for k, v in res.items():
            w.writerow([k, v])
    return j, c


def evaluate(cfg: EvalConfig, store=None) -> dict:
    from sidp_data.store import Store
    from sidp_train.train import policy_from_checkpoint

    store = store or Store.open(cfg.store)
    model, _ = policy_from_checkpoint(cfg.checkpoint)
    world = World(store, list(cfg.scenes) or None)
    return Evaluator(model, world, cfg).run()


def config_dict(cfg: EvalConfig) -> dict:
    return asdict(cfg)
