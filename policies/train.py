"""`taichi-quad train`: the paper's training method, end to end on the CPU.

One iteration, top to bottom (see `train_iteration`):
  1. fresh random scenes, start/goal, maximum speeds and margins; randomised dynamics;
  2. a rollout of B environments for T steps through the differentiable simulator;
  3. the physics-driven loss (policies/losses.py), one backward pass through policy
     and physics (gradient decay inside the simulator's backward kernel), one AdamW step.
Everything an iteration draws comes from a generator seeded by (seed, iteration), so a
resumed run continues bit for bit.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field

import torch

from taichi_quad import QuadEnv, SimConfig

from . import losses as L
from .network import CRNNPolicy
from .rollout import Trajectory, replay_stem, rollout

CHECKPOINT_FORMAT = "taichi-quad-policy-v1"


@dataclass
class TrainConfig:
    """Training hyperparameters (paper Table S1 for the `paper` preset)."""
    iters: int = 50_000
    batch_size: int = 64
    horizon: int = 150
    """N, time steps per rollout."""
    lr: float = 1e-3
    lr_final_fraction: float = 0.01
    """Cosine decay of the learning rate to this fraction of `lr` (published code: 1%)."""
    weight_decay: float = 0.01
    grad_clip: float = 0.0
    """Clip the gradient norm to this value; 0 = off (paper)."""
    seed: int = 0
    speed_multiplier: float = 1.0
    """The episode's maximum speed is drawn in [0.75, 3.25] x this (m/s)."""
    gate_probability: float = 0.0
    """Probability that an iteration's scenes each get a gate wall (`random_scenes(gates=True)`:
    a wall across the corridor with a square opening); 0 = the published default."""
    margin_min: float = 0.1
    margin_max: float = 0.3
    """r_q, the drone's radius/margin in the avoidance loss, drawn from U(min, max)."""
    collision_radius: float = 0.15
    """An environment counts as collided when its centre comes closer than this."""
    substeps: int = 10
    """Distance samples per step along the flown segment."""
    use_velocity: bool = True
    """False: the odometry-free variant (no velocity input; velocity-estimate loss)."""
    first_stride: int = 2
    approach_speed_min: float = 0.0
    """Lower clamp of v_c (paper 0; published code 1)."""
    split_obstacle_loss: bool = False
    """Use the published code's split avoidance term (weights obstacle_split_weights)."""
    obstacle_split_weights: tuple = (1.0, 1.0)
    loss_velocity: float = 1.0
    loss_obstacle: float = 2.0
    loss_acceleration: float = 0.01
    loss_jerk: float = 0.001
    loss_velocity_estimate: float = 0.0
    """lambda for the velocity-estimate MSE; the odometry-free variant uses 2."""
    batched_stem: bool = True
    """Replay the CNN stem on the T*B stored inputs, in chunks, in the backward pass
    (same gradients as per-step autograd, less memory)."""
    checkpoint_every_s: float = 120.0
    figure_every: int = 0
    """Write TensorBoard figures every this many iterations (0 = only at the end)."""
    sim: SimConfig = field(default_factory=SimConfig)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["sim"] = self.sim.to_dict()
        d["obstacle_split_weights"] = list(self.obstacle_split_weights)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown TrainConfig fields: {sorted(unknown)}")
        d["sim"] = SimConfig.from_dict(d.get("sim", {}))
        if "obstacle_split_weights" in d:
            d["obstacle_split_weights"] = tuple(d["obstacle_split_weights"])
        return cls(**d)

    def validate(self) -> None:
        def bad(name, why):
            return ValueError(f"TrainConfig.{name} = {getattr(self, name)!r}: {why}")
        for name in ("iters", "batch_size", "horizon", "substeps"):
            if getattr(self, name) < 1:
                raise bad(name, "must be >= 1")
        if self.horizon < 2:
            raise bad("horizon", "must be >= 2 (the jerk term needs two steps)")
        if self.lr <= 0:
            raise bad("lr", "must be > 0")
        if not 0 < self.margin_min <= self.margin_max:
            raise bad("margin_min", "need 0 < margin_min <= margin_max")
        self.sim.validate()


def preset(name: str) -> TrainConfig:
    """`paper`: Table S1. `quick`: a CPU-sized run that learns visibly in minutes.
    `odometry-free`: the paper's variant without velocity input, its velocity-estimate
    head trained by MSE (weight 2, as in the code). `bptt`: the paper's ablation without
    gradient decay (alpha = 0). `tiny`: seconds, for tests."""
    if name == "paper":
        return TrainConfig()
    if name == "odometry-free":
        return TrainConfig(use_velocity=False, loss_velocity_estimate=2.0)
    if name == "bptt":
        return TrainConfig(sim=SimConfig(decay_alpha=0.0))
    if name == "quick":
        return TrainConfig(iters=300, batch_size=32, horizon=90, lr=2e-3,
                           sim=SimConfig(batch_size=32))
    if name == "tiny":  # for tests: seconds
        return TrainConfig(iters=4, batch_size=4, horizon=12, substeps=2,
                           sim=SimConfig(batch_size=4, depth_width=64, depth_height=48))
    raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}")


PRESETS = ("paper", "quick", "odometry-free", "bptt", "tiny")


class TrainingDiverged(RuntimeError):
    """A loss term or the gradient became NaN or inf."""


def iteration_generator(seed: int, iteration: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + iteration)


def draw_episodes(cfg: TrainConfig, generator: torch.Generator):
    """Random training scenes with start, goal, maximum speed and margin per env."""
    from taichi_quad import random_scenes
    gates = cfg.gate_probability > 0 and bool(torch.rand(1, generator=generator) < cfg.gate_probability)
    scene, start, goal, max_speed = random_scenes(
        cfg.batch_size, generator, speed_multiplier=cfg.speed_multiplier, gates=gates)
    margin = cfg.margin_min + (cfg.margin_max - cfg.margin_min) * torch.rand(
        cfg.batch_size, generator=generator, dtype=torch.float64)
    return scene, start.float(), goal.float(), max_speed.float(), margin.float()


def compute_losses(cfg: TrainConfig, traj: Trajectory) -> dict[str, torch.Tensor]:
    """Every loss term (mean over environments) and the weighted total under 'loss'."""
    dt = cfg.sim.dt
    v_set = L.target_velocity(traj.p, traj.goal, traj.max_speed)
    clearance = traj.distance - traj.margin[None, :]
    split = cfg.obstacle_split_weights if cfg.split_obstacle_loss else None
    terms = {
        "loss_velocity": L.velocity_loss(traj.v, v_set, dt).mean(),
        "loss_obstacle": L.obstacle_loss(clearance, traj.approach_speed, cfg.approach_speed_min, split).mean(),
        "loss_acceleration": L.acceleration_loss(traj.a).mean(),
        "loss_jerk": L.jerk_loss(traj.a, dt).mean(),
        "loss_velocity_estimate": L.velocity_estimate_loss(traj.v_estimate, traj.v).mean(),
    }
    weights = {"loss_velocity": cfg.loss_velocity, "loss_obstacle": cfg.loss_obstacle,
               "loss_acceleration": cfg.loss_acceleration, "loss_jerk": cfg.loss_jerk,
               "loss_velocity_estimate": cfg.loss_velocity_estimate}
    terms["loss"] = sum(weights[k] * terms[k] for k in weights)
    return terms


def flight_metrics(traj: Trajectory, collision_radius: float) -> dict[str, float]:
    speed = traj.v.detach().norm(dim=-1)
    collided = (traj.distance.detach() < collision_radius).any(dim=0)
    return {"success": 1.0 - collided.double().mean().item(),
            "avg_speed": speed.mean().item(),
            "max_speed": speed.max().item()}


def make_optimizer(cfg: TrainConfig, policy: CRNNPolicy):
    optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    final = cfg.lr_final_fraction

    def cosine(it):
        progress = min(it, cfg.iters) / max(cfg.iters, 1)
        return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * progress))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, cosine)
    return optimizer, scheduler


def episode_env(cfg: TrainConfig, iteration: int, env_type=QuadEnv):
    """The environments of `iteration`, reset (scenes, dynamics and noise drawn from
    (seed, iteration)); returns (env, max_speed, margin, generator for the rollout)."""
    generator = iteration_generator(cfg.seed, iteration)
    scene, start, goal, max_speed, margin = draw_episodes(cfg, generator)
    env = env_type(cfg.sim, seed=int(torch.randint(0, 2**62, (1,), generator=generator)))
    env.reset(start=start, goal=goal, scene=scene)
    return env, max_speed, margin, generator


def episode_losses(cfg: TrainConfig, policy: CRNNPolicy, iteration: int, batched_stem: bool = False):
    """Roll out the episodes of `iteration`; returns (loss terms, trajectory)."""
    env, max_speed, margin, generator = episode_env(cfg, iteration)
    traj = rollout(policy, env, cfg.horizon, max_speed, margin, generator,
                   substeps=cfg.substeps, batched_stem=batched_stem)
    return compute_losses(cfg, traj), traj


def train_iteration(cfg: TrainConfig, policy: CRNNPolicy, optimizer, iteration: int):
    """One iteration; returns (metrics dict, trajectory). Raises TrainingDiverged."""
    terms, traj = episode_losses(cfg, policy, iteration, batched_stem=cfg.batched_stem)
    for name, value in terms.items():
        if not torch.isfinite(value):
            raise TrainingDiverged(f"iteration {iteration}: {name} is {value.item()}")
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    replay_stem(policy, traj)
    grad_norm = torch.nn.utils.clip_grad_norm_(
        policy.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else float("inf"))
    if not torch.isfinite(grad_norm):
        finite = ", ".join(f"{k}={v.item():.4g}" for k, v in terms.items())
        raise TrainingDiverged(f"iteration {iteration}: gradient norm is {grad_norm.item()} "
                               f"(loss terms were finite: {finite})")
    optimizer.step()
    metrics = {k: v.item() for k, v in terms.items()}
    metrics.update(flight_metrics(traj, cfg.collision_radius))
    metrics["grad_norm"] = grad_norm.item()
    return metrics, traj


# -- checkpoints --------------------------------------------------------------------------
def save_checkpoint(path: str, cfg: TrainConfig, policy, optimizer, scheduler, iteration: int,
                    extra: dict | None = None) -> None:
    """Write atomically: a temporary file in the same folder, then os.replace."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": json.dumps(cfg.to_dict()),
        "iteration": iteration,
        "model": policy.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else {},
        "scheduler": scheduler.state_dict() if scheduler is not None else {},
        "torch_rng": torch.get_rng_state(),
        "extra": json.dumps(extra or {}),
    }
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    """Load a checkpoint written by `save_checkpoint` (weights_only=True); a missing,
    corrupt or foreign file raises ValueError naming the path."""
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path!r} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(f"checkpoint {path!r} is corrupt or not a torch file: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path!r} is not a taichi-quad policy checkpoint "
                         f"(expected format {CHECKPOINT_FORMAT!r})")
    payload["config"] = TrainConfig.from_dict(json.loads(payload["config"]))
    payload["extra"] = json.loads(payload.get("extra", "{}"))
    return payload


def load_policy(path: str) -> tuple[CRNNPolicy, TrainConfig]:
    payload = load_checkpoint(path)
    cfg = payload["config"]
    policy = CRNNPolicy(use_velocity=cfg.use_velocity, first_stride=cfg.first_stride)
    try:
        policy.load_state_dict(payload["model"])
    except RuntimeError as exc:
        raise ValueError(f"checkpoint {path!r} does not match the policy architecture: {exc}") from None
    policy.eval()
    return policy, cfg


# -- the loop --------------------------------------------------------------------------------
def train(cfg: TrainConfig, out_dir: str, resume: str | None = None, progress: bool = True,
          stop_at: int | None = None) -> dict:
    """Train and write metrics.jsonl, TensorBoard events and checkpoint.pt to `out_dir`.
    `stop_at` ends this run after that iteration (as if interrupted; the learning-rate
    schedule still spans `cfg.iters`), so that `resume` can continue it."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    from .plots import trajectory_figures

    cfg.validate()
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(cfg.seed)
    policy = CRNNPolicy(use_velocity=cfg.use_velocity, first_stride=cfg.first_stride)
    optimizer, scheduler = make_optimizer(cfg, policy)
    start_iter = 0
    if resume:
        payload = load_checkpoint(resume)
        policy.load_state_dict(payload["model"])
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
        torch.set_rng_state(payload["torch_rng"])
        start_iter = payload["iteration"]
    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    metrics_path = os.path.join(out_dir, "metrics.jsonl")
    if resume and os.path.exists(metrics_path):  # drop lines past the resumed iteration
        with open(metrics_path) as f:
            kept = [line for line in f if line.strip() and json.loads(line)["iter"] < start_iter]
        with open(metrics_path, "w") as f:
            f.writelines(kept)
    elif not resume and os.path.exists(metrics_path):
        os.remove(metrics_path)
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(cfg.to_dict(), f, indent=2)
    writer = SummaryWriter(os.path.join(out_dir, "tb"))
    end_iter = cfg.iters if stop_at is None else min(stop_at, cfg.iters)
    bar = tqdm(range(start_iter, end_iter), initial=start_iter, total=cfg.iters,
               disable=not progress, dynamic_ncols=True)
    last_save = time.time()
    metrics, traj = {}, None
    t_start = time.time()
    for it in bar:
        t0 = time.time()
        try:
            metrics, traj = train_iteration(cfg, policy, optimizer, it)
        except TrainingDiverged:
            writer.close()
            raise
        scheduler.step()
        metrics = {"iter": it, **metrics, "lr": scheduler.get_last_lr()[0], "wall_s": time.time() - t0}
        with open(metrics_path, "a") as f:
            f.write(json.dumps(metrics) + "\n")
        for k, v in metrics.items():
            if k != "iter":
                writer.add_scalar(k, v, it)
        bar.set_postfix(loss=f"{metrics['loss']:.3f}", success=f"{metrics['success']:.2f}",
                        speed=f"{metrics['avg_speed']:.2f}")
        if cfg.figure_every and (it + 1) % cfg.figure_every == 0:
            for name, fig in trajectory_figures(traj).items():
                writer.add_figure(name, fig, it)
        if time.time() - last_save > cfg.checkpoint_every_s:
            save_checkpoint(ckpt_path, cfg, policy, optimizer, scheduler, it + 1)
            last_save = time.time()
    if traj is not None:
        for name, fig in trajectory_figures(traj).items():
            writer.add_figure(name, fig, end_iter)
    save_checkpoint(ckpt_path, cfg, policy, optimizer, scheduler, end_iter,
                    extra={"train_wall_s": time.time() - t_start})
    writer.close()
    return metrics
