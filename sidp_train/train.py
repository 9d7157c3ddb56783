"""The training loop: NavDP-style imitation pre-training and SIDP fine-tuning.

SIDP step (the paper's Algorithm 1), per batch of B start-goal scenarios:

1. encode each start's RGB memory and depth once;
2. sample N candidates per scenario from the current policy (no gradient);
3. score them with the Table I reward (ESDF collision, step cost, geodesic progress,
   docking) in the world frame;
4. curriculum: keep a scenario only if R_max >= tau_max and R_range >= tau_range;
5. keep the top k, weight them by softmax(r / tau) (uniform for goal-agnostic scenarios,
   which also condition the policy on the no-goal embedding);
6. minimise the weighted epsilon loss over the kept candidates.

The store is only read; a run writes its own folder: config.json, metrics.jsonl,
TensorBoard events, checkpoints/step_XXXXXX.pt (load with ``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from sidp_data.errors import SidpError
from sidp_train.policy import NavPolicy, SmallNavPolicy, SmallPolicyConfig, build_policy, repeat_context
from sidp_train.reward import RewardConfig, compute_reward
from sidp_train.scheduler import DiffusionSchedule, ddim_timesteps
from sidp_train.selfimitation import (SelfImitationConfig, curriculum_admit, effective_sample_size,
                                      topk_softmax_weights, uniform_weights, weighted_epsilon_loss)
from sidp_train.world import World

CHECKPOINT_FORMAT = "sidp-checkpoint/1"


class TrainingError(SidpError):
    """Training cannot go on (NaN loss, incompatible checkpoint)."""


@dataclass(frozen=True)
class TrainConfig:
    """Options of ``sidp-train run`` (written to <out_dir>/config.json)."""

    store: str
    out_dir: str
    mode: str = "sidp"  # "sidp" (self-imitation fine-tuning) or "imitation" (NavDP-style pre-training)
    scenes: tuple[str, ...] = ()  # train scenes; () = all
    steps: int = 100
    batch_size: int = 8  # scenarios (sidp) or starts (imitation) per step
    lr: float = 1e-4  # NavDP: Adam 1e-4
    warmup_steps: int = 10
    seed: int = 0
    init_checkpoint: str | None = None  # start from these weights (e.g. an imitation run)
    resume: bool = True  # continue from the newest checkpoint in out_dir if there is one
    log_every: int = 1
    ckpt_every: int = 50
    candidate_sampler: str = "ddpm"  # how candidates are drawn: ddpm (10 steps, stochastic) or ddim
    candidate_ddim_steps: int = 5
    imitation_no_goal_share: float = 0.25  # imitation: share of samples trained with the no-goal embedding
    imitation_hindsight_share: float = 0.75  # imitation: share of samples whose goal is a random expert waypoint
    imitation_min_goal_waypoint: int = 4  # ... at least this many waypoints ahead (0.8-1 m at NavDP's speed)
    critic_weight: float = 0.1  # imitation: weight of the critic loss (NavDP's generate-then-filter)
    freeze_encoder: bool = False  # keep the observation encoder fixed (fine-tuning from few admitted scenarios)
    # SIDP: weight of an imitation (expert) loss added to every SIDP step; 0 = the paper's Algorithm 1.
    # Not in the paper. Self-imitation alone feeds the policy its own samples only; with the small
    # policy this contracts the sample distribution step after step (measured: in 50 steps at lr 1e-4
    # even uniform weights over all 16 own samples turn every path into the same straight-ahead one
    # and the goal is ignored). An expert term anchors the distribution, as in AWR/DAPG-style fine-tuning.
    sidp_imitation_weight: float = 0.0
    sidp_imitation_batch: int = 8  # starts per step for that expert term
    device: str = "cpu"
    policy: dict = field(default_factory=lambda: asdict(SmallPolicyConfig()))
    sidp: dict = field(default_factory=lambda: asdict(SelfImitationConfig()))
    reward: dict = field(default_factory=lambda: asdict(RewardConfig()))

    def __post_init__(self):
        if self.mode not in ("sidp", "imitation"):
            raise ValueError(f"mode must be 'sidp' or 'imitation', got {self.mode!r}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.candidate_sampler not in ("ddpm", "ddim"):
            raise ValueError(f"candidate_sampler must be 'ddpm' or 'ddim', got {self.candidate_sampler!r}")
        if self.ckpt_every < 1 or self.log_every < 1:
            raise ValueError("ckpt_every and log_every must be >= 1")
        if not (math.isfinite(self.sidp_imitation_weight) and self.sidp_imitation_weight >= 0):
            raise ValueError(f"sidp_imitation_weight must be a finite number >= 0, got {self.sidp_imitation_weight!r}")
        if self.sidp_imitation_batch < 1:
            raise ValueError(f"sidp_imitation_batch must be >= 1, got {self.sidp_imitation_batch}")
        # Validate the nested configs now (tau <= 0, k > N, ...), not at the first step.
        SelfImitationConfig(**self.sidp)
        RewardConfig(**self.reward)
        SmallPolicyConfig(**self.policy)

    @property
    def sidp_cfg(self) -> SelfImitationConfig:
        return SelfImitationConfig(**self.sidp)

    @property
    def reward_cfg(self) -> RewardConfig:
        return RewardConfig(**self.reward)


# -- checkpoints --------------------------------------------------------------------------
def _rng_state(np_rng: np.random.Generator) -> dict:
    return {"torch": torch.get_rng_state(), "numpy": json.dumps(np_rng.bit_generator.state), "python": json.dumps(random.getstate())}


def _set_rng_state(state: dict, np_rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    np_rng.bit_generator.state = json.loads(state["numpy"])
    py = json.loads(state["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))


def save_checkpoint(path: Path, model: NavPolicy, optimizer, lr_sched, step: int, np_rng, config: dict) -> None:
    """Everything a run needs to continue exactly; only tensors, numbers and strings, so
    ``torch.load(weights_only=True)`` reads it. Written to a temp file, then renamed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "arch": json.dumps(model.arch()),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "lr_schedule": lr_sched.state_dict(),
        "step": step,
        "rng": _rng_state(np_rng),
        "config": json.dumps(config),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise TrainingError(path, "checkpoint not found") from None
    except Exception as exc:  # unpickling refused or a corrupt file
        raise TrainingError(path, f"not a loadable checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise TrainingError(path, f"not a {CHECKPOINT_FORMAT} checkpoint")
    return ck


def load_weights_strict(model: NavPolicy, state: dict, path) -> None:
    """load_state_dict(strict=True), with the mismatching keys listed when it fails."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or shapes:
        parts = []
        for name, keys in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", shapes)):
            if keys:
                parts.append(f"{name}: {', '.join(keys[:8])}{' ...' if len(keys) > 8 else ''} ({len(keys)})")
        raise TrainingError(path, "checkpoint is from another architecture; " + "; ".join(parts))
    model.load_state_dict(state, strict=True)


def policy_from_checkpoint(path) -> tuple[NavPolicy, dict]:
    ck = load_checkpoint(Path(path))
    try:
        model = build_policy(json.loads(ck["arch"]))
    except (ValueError, TypeError) as exc:
        raise TrainingError(path, f"cannot build its policy: {exc}") from None
    load_weights_strict(model, ck["model"], path)
    return model, ck


def latest_checkpoint(out_dir: Path) -> Path | None:
    cks = sorted((out_dir / "checkpoints").glob("step_*.pt"))
    return cks[-1] if cks else None


# -- the loop -----------------------------------------------------------------------------
class Logger:
    """JSONL always; TensorBoard when the package is installed."""

    def __init__(self, out_dir: Path, enabled: bool):
        self.enabled = enabled
        self.path = out_dir / "metrics.jsonl"
        self.tb = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out_dir / "tensorboard"))
            except ImportError:
                self.tb = None

    def log(self, step: int, values: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as fh:
            fh.write(json.dumps({"step": step, **values}) + "\n")
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(k, v, step)

    def close(self):
        if self.tb is not None:
            self.tb.close()


def _lr_lambda(warmup: int, total: int):
    def f(step):
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress))) * 0.9 + 0.1

    return f


class Trainer:
    def __init__(self, cfg: TrainConfig, store=None, *, progress: bool = True):
        from sidp_data.store import Store

        self.cfg = cfg
        self.out = Path(cfg.out_dir)
        self.store = store or Store.open(cfg.store)
        self.world = World(self.store, list(cfg.scenes) or None, need_goals=cfg.mode == "sidp")
        self.schedule = DiffusionSchedule()
        self.device = torch.device(cfg.device)
        self.rank, self.world_size = _dist_info()
        self.progress = progress and self.rank == 0
        torch.manual_seed(cfg.seed + self.rank)
        random.seed(cfg.seed + self.rank)
        self.np_rng = np.random.default_rng([cfg.seed, self.rank])
        self.model = SmallNavPolicy(SmallPolicyConfig(**cfg.policy)).to(self.device)
        self.step = 0
        if cfg.init_checkpoint:
            model, _ = policy_from_checkpoint(cfg.init_checkpoint)
            load_weights_strict(self.model, model.state_dict(), cfg.init_checkpoint)
        if cfg.freeze_encoder:
            for p in self.model.encoder_parameters():
                p.requires_grad_(False)
        self.optimizer = torch.optim.Adam([p for p in self.model.parameters() if p.requires_grad], lr=cfg.lr)
        self.lr_sched = torch.optim.lr_scheduler.LambdaLR(self.optimizer, _lr_lambda(cfg.warmup_steps, cfg.steps))
        ck_path = latest_checkpoint(self.out) if cfg.resume else None
        if ck_path is not None:
            ck = load_checkpoint(ck_path)
            load_weights_strict(self.model, ck["model"], ck_path)
            self.optimizer.load_state_dict(ck["optimizer"])
            self.lr_sched.load_state_dict(ck["lr_schedule"])
            self.step = int(ck["step"])
            _set_rng_state(ck["rng"], self.np_rng)
        self.ddp_model = self.model
        if self.world_size > 1:
            # The critic head is unused in SIDP steps, the decoder's goal path in some batches.
            self.ddp_model = torch.nn.parallel.DistributedDataParallel(self.model, find_unused_parameters=True)
        if cfg.mode == "sidp" and not self.world.scenarios:
            raise TrainingError(cfg.store, "no goals in the chosen scenes: run `sidp-data sample-goals` first")
        self._points = [i for i, s in enumerate(self.world.scenarios) if s.kind == "point"]
        self._agnostic = [i for i, s in enumerate(self.world.scenarios) if s.kind == "agnostic"]
        self._starts = [(sid, i) for sid in self.world.scenes for i in range(len(self.store.starts(sid)))]

    # -- batches ---------------------------------------------------------------------------
    def _sidp_batch(self):
        B = self.cfg.batch_size
        share = self.cfg.sidp_cfg.agnostic_share if self._agnostic else 0.0
        n_ag = int(self.np_rng.binomial(B, share)) if share > 0 else 0
        idx = []
        if self._points:
            idx += list(self.np_rng.choice(self._points, size=B - n_ag, replace=len(self._points) < B - n_ag))
        if n_ag:
            idx += list(self.np_rng.choice(self._agnostic, size=n_ag, replace=len(self._agnostic) < n_ag))
        return [self.world.scenarios[i] for i in idx]

    def _policy_inputs(self, scen):
        rgb, depth = self.world.batch_observations([(s.scene_id, s.start_id) for s in scen], self.device)
        goal = torch.tensor([s.goal_base for s in scen], dtype=torch.float32, device=self.device)
        no_goal = torch.tensor([s.kind == "agnostic" for s in scen], device=self.device)
        return rgb, depth, goal, no_goal

    # -- one step ----------------------------------------------------------------------------
    def sidp_step(self, scen) -> dict:
        cfg, si = self.cfg, self.cfg.sidp_cfg
        B, N, K = len(scen), si.n_candidates, si.top_k
        rgb, depth, goal, no_goal = self._policy_inputs(scen)
        model = self.model
        with torch.no_grad():
            ctx = model.encode(rgb, depth)
            ctx_n = repeat_context(ctx, N)
            goal_n, ng_n = goal.repeat_interleave(N, 0), no_goal.repeat_interleave(N, 0)

            def eps_fn(x, t):
                return model.predict_noise(x, t, ctx_n, goal_n, ng_n)

            steps = list(range(9, -1, -1)) if cfg.candidate_sampler == "ddpm" else ddim_timesteps(cfg.candidate_ddim_steps)
            gen = torch.Generator(device="cpu").manual_seed(int(self.np_rng.integers(1 << 62)))
            x0 = self.schedule.sample(eps_fn, (B * N, model.horizon, model.action_dim), steps, method=cfg.candidate_sampler,
                                      generator=gen, device=self.device)
            x0 = x0.reshape(B, N, model.horizon, model.action_dim)
            pose = torch.tensor(np.stack([self.world.start_pose(s.scene_id, s.start_id) for s in scen]), dtype=torch.float32,
                                device=self.device)
            paths_xy = World.labels_to_world(x0, pose)
            goal_xy = torch.tensor([s.goal_world_xy for s in scen], dtype=torch.float32, device=self.device)
            d_init = torch.tensor([max(s.geodesic_m, 1e-3) for s in scen], dtype=torch.float32, device=self.device)
            ids = [s.scene_id for s in scen]
            t_r = time.perf_counter()
            rew = compute_reward(paths_xy, pose[:, :2], goal_xy, d_init, self.world.esdf_fn(ids),
                                 self.world.geodesic_fn(ids, [s.goal_id for s in scen]), cfg.reward_cfg)
            reward_s = time.perf_counter() - t_r
            R = rew["total"]
            admit = curriculum_admit(R, si.tau_max, si.tau_range)
            idx, w = topk_softmax_weights(R, K, si.tau)
            w = torch.where(no_goal[:, None], uniform_weights(B, K, dtype=w.dtype, device=w.device), w)
            ess = effective_sample_size(w)
            kept = torch.gather(x0, 1, idx[..., None, None].expand(B, K, model.horizon, model.action_dim))
        # The weighted denoising loss over the kept candidates (gradient from here on).
        x0k = kept.reshape(B * K, model.horizon, model.action_dim)
        noise = torch.randn_like(x0k)
        t = torch.randint(0, self.schedule.num_train_timesteps, (B * K,), device=self.device)
        x_t = self.schedule.add_noise(x0k, noise, t)
        eps, _ = self.ddp_model(rgb, depth, x_t, t, goal.repeat_interleave(K, 0), no_goal.repeat_interleave(K, 0), repeats=K)
        loss = weighted_epsilon_loss(eps.reshape(B, K, *eps.shape[1:]), noise.reshape(B, K, *noise.shape[1:]), w, admit)
        stats = {
            "loss": loss, "reward/total": R.mean().item(), "reward/max": R.max(1).values.mean().item(),
            "reward/collision": rew["collision"].mean().item(), "reward/step": rew["step"].mean().item(),
            "reward/progress": rew["progress"].mean().item(), "reward/dock": rew["dock"].mean().item(),
            "collided_share": rew["collided"].float().mean().item(),
            "ess": ess[admit].mean().item() if admit.any() else float("nan"),
            "admitted": int(admit.sum()), "rejected": int((~admit).sum()), "agnostic": int(no_goal.sum()),
            "reward_seconds": reward_s,
        }
        return stats

    def imitation_step(self, keys) -> dict:
        """NavDP-style: epsilon loss on the expert labels (goal = the expert path's end in the
        start frame, or no-goal), plus the critic regressed on perturbed expert paths."""
        from sidp_data import layout
        from sidp_train.data import label_to_path, path_to_label

        B = len(keys)
        rgb, depth = self.world.batch_observations(keys, self.device)
        small = [self.store.starts(s).small() for s, _ in keys]
        path = np.stack([sm[layout.START_EXPERT_PATH][i] for sm, (_, i) in zip(small, keys)]).astype(np.float32)
        valid = np.stack([sm[layout.START_EXPERT_VALID][i] for sm, (_, i) in zip(small, keys)])
        # Hindsight goals: a random waypoint of the expert path becomes the point goal and the
        # path stops there (zero deltas after it), so the policy learns to reach goals at any
        # distance within its horizon and to stop, not only to drive 24 waypoints ahead.
        last = np.maximum(valid.sum(1) - 1, 0)
        lo = np.minimum(self.cfg.imitation_min_goal_waypoint, last)
        j = np.where(self.np_rng.random(B) < self.cfg.imitation_hindsight_share,
                     (lo + self.np_rng.random(B) * (last - lo + 1)).astype(int).clip(0, last), last)
        keep = np.arange(path.shape[1])[None, :] <= j[:, None]
        path = np.where(keep[..., None], path, path[np.arange(B), j][:, None])
        label = torch.from_numpy(path_to_label(path)).to(self.device)
        goal = torch.from_numpy(path[np.arange(B), j]).to(self.device)
        no_goal = torch.from_numpy(self.np_rng.random(B) < self.cfg.imitation_no_goal_share).to(self.device)
        noise = torch.randn_like(label)
        t = torch.randint(0, self.schedule.num_train_timesteps, (B,), device=self.device)
        # Critic: NavDP scores paths by clearance; here the label is the ESDF collision share
        # and clearance gain of the expert path and of noisier copies of it.
        n_pert = 4
        pert = label[:, None] + torch.randn(B, n_pert, *label.shape[1:], device=self.device) * \
            torch.tensor([0.0, 0.5, 1.0, 2.0], device=self.device)[None, :, None, None]
        with torch.no_grad():
            pose = torch.tensor(np.stack([self.world.start_pose(s, i) for s, i in keys]), dtype=torch.float32, device=self.device)
            xy = World.labels_to_world(pert, pose)
            z = torch.full_like(xy[..., :1], self.cfg.reward_cfg.collision_height_m)
            d = self.world.esdf_fn([s for s, _ in keys])(torch.cat([xy, z], -1))
            r = self.cfg.reward_cfg.robot_radius_m
            target = -5.0 * (d < r).float().mean(-1) + 0.5 * (d[..., -1] - d[..., 0]).clamp(-2, 2)
        eps, score = self.ddp_model(rgb, depth, self.schedule.add_noise(label.clamp(-1, 1), noise, t), t, goal, no_goal,
                                    critic_paths=label_to_path(pert))
        loss_eps = ((eps - noise) ** 2).mean()
        loss_critic = ((score - target) ** 2).mean()
        loss = loss_eps + self.cfg.critic_weight * loss_critic
        return {"loss": loss, "loss/eps": loss_eps.item(), "loss/critic": loss_critic.item()}

    # -- run ------------------------------------------------------------------------------
    def run(self) -> dict:
        cfg = self.cfg
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(asdict(cfg), indent=2, default=str) + "\n")
        logger = Logger(self.out, enabled=self.rank == 0)
        last = {}
        bar = _progress(self.progress, cfg.steps, self.step)
        try:
            while self.step < cfg.steps:
                self.model.train()
                if cfg.mode == "sidp":
                    scen = self._sidp_batch()
                    stats = self.sidp_step(scen)
                    ids = [f"{s.scene_id}/start{s.start_id}/goal{s.goal_id}" for s in scen]
                    if cfg.sidp_imitation_weight > 0:
                        pick = self.np_rng.integers(0, len(self._starts), cfg.sidp_imitation_batch)
                        keys = [self._starts[i] for i in pick]
                        im = self.imitation_step(keys)
                        stats["loss/sidp"] = stats["loss"].item()
                        stats["loss/imitation"] = im["loss"].item()  # eps + critic_weight * critic
                        stats["loss"] = stats["loss"] + cfg.sidp_imitation_weight * im["loss"]
                        ids += [f"{s}/start{i}" for s, i in keys]
                else:
                    pick = self.np_rng.integers(0, len(self._starts), cfg.batch_size)
                    keys = [self._starts[i] for i in pick]
                    stats = self.imitation_step(keys)
                    ids = [f"{s}/start{i}" for s, i in keys]
                loss = stats.pop("loss")
                if not torch.isfinite(loss):
                    raise TrainingError(self.out, f"loss is {loss.item()} at step {self.step}; batch scenarios: {', '.join(ids)}")
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
                self.optimizer.step()
                self.lr_sched.step()
                self.step += 1
                last = {"loss": loss.item(), "lr": self.lr_sched.get_last_lr()[0], **stats}
                if self.step % cfg.log_every == 0:
                    logger.log(self.step, last)
                if self.rank == 0 and (self.step % cfg.ckpt_every == 0 or self.step == cfg.steps):
                    save_checkpoint(self.out / "checkpoints" / f"step_{self.step:06d}.pt", self.model, self.optimizer,
                                    self.lr_sched, self.step, self.np_rng, asdict(cfg))
                if bar:
                    bar[0].update(bar[1], completed=self.step, description=f"{cfg.mode} loss {last['loss']:.4f}")
        finally:
            logger.close()
            if bar:
                bar[0].stop()
        return last


def _dist_info() -> tuple[int, int]:
    """(rank, world size) under torchrun; initialises the process group once."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    if ws <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), ws


def _progress(enabled: bool, total: int, done: int):
    if not enabled:
        return None
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    p = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                 TimeElapsedColumn(), TimeRemainingColumn(), transient=True)
    p.start()
    return p, p.add_task("training", total=total, completed=done)


def train(cfg: TrainConfig, **kw) -> dict:
    return Trainer(cfg, **kw).run()


def with_overrides(cfg: TrainConfig, **kw) -> TrainConfig:
    return replace(cfg, **kw)
