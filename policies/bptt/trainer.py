"""`taichi-quad train`: the paper's training method, end to end on the CPU.

One iteration reads top to bottom in `train_iteration`:
  1. draw the episodes: fresh random scenes, start/goal, maximum speeds and margins,
     randomised dynamics (`episode_env`);
  2. roll out B environments for T steps through the differentiable simulator
     (`policies.rollout`: observation -> network -> action -> simulator step);
  3. the physics-driven loss (`policies.bptt.losses.loss_terms`);
  4. one backward pass through policy and physics (the gradient decay lives in the
     simulator's backward), the stem replay, one AdamW step.
Everything an iteration draws comes from a generator seeded by (seed, iteration), so a
resumed run continues bit for bit. `train` is the loop around it: logging, TensorBoard,
checkpoints, resume.
"""
from __future__ import annotations

import json
import math
import os
import time

import torch

from taichi_quad import QuadEnv, random_scenes

from ..checkpoint import load_checkpoint, save_checkpoint
from ..network import CRNNPolicy, policy_for
from ..rollout import Trajectory, replay_stem, rollout
from .config import TrainConfig
from .losses import loss_terms


class TrainingDiverged(RuntimeError):
    """A loss term or the gradient became NaN or inf."""


def iteration_generator(seed: int, iteration: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + iteration)


def draw_episodes(cfg: TrainConfig, generator: torch.Generator):
    """Random training scenes with start, goal, maximum speed and margin per env."""
    gates = cfg.gate_probability > 0 and bool(torch.rand(1, generator=generator) < cfg.gate_probability)
    scene, start, goal, max_speed = random_scenes(
        cfg.batch_size, generator, speed_multiplier=cfg.speed_multiplier, gates=gates)
    margin = cfg.margin_min + (cfg.margin_max - cfg.margin_min) * torch.rand(
        cfg.batch_size, generator=generator, dtype=torch.float64)
    return scene, start.float(), goal.float(), max_speed.float(), margin.float()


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
    """The loss terms of `iteration`'s episodes flown by `policy`; returns (terms, trajectory)."""
    env, max_speed, margin, generator = episode_env(cfg, iteration)
    traj = rollout(policy, env, cfg.horizon, max_speed, margin, generator,
                   substeps=cfg.substeps, batched_stem=batched_stem)
    return loss_terms(cfg, traj), traj


def train_iteration(cfg: TrainConfig, policy: CRNNPolicy, optimizer, iteration: int):
    """One iteration; returns (metrics dict, trajectory). Raises TrainingDiverged."""
    # 1. The episodes of this iteration.
    env, max_speed, margin, generator = episode_env(cfg, iteration)
    # 2. Roll out through the differentiable simulator.
    traj = rollout(policy, env, cfg.horizon, max_speed, margin, generator,
                   substeps=cfg.substeps, batched_stem=cfg.batched_stem)
    # 3. The physics-driven loss.
    terms = loss_terms(cfg, traj)
    for name, value in terms.items():
        if not torch.isfinite(value):
            raise TrainingDiverged(f"iteration {iteration}: {name} is {value.item()}")
    # 4. Backpropagate through policy and physics; one AdamW step.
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


# -- the loop --------------------------------------------------------------------------------
def train(cfg: TrainConfig, out_dir: str, resume: str | None = None, progress: bool = True,
          stop_at: int | None = None) -> dict:
    """Train and write metrics.jsonl, TensorBoard events and checkpoint.pt to `out_dir`.
    `stop_at` ends this run after that iteration (as if interrupted; the learning-rate
    schedule still spans `cfg.iters`), so that `resume` can continue it."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    from ..evaluation.figures import trajectory_figures

    cfg.validate()
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(cfg.seed)
    policy = policy_for(cfg)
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
            save_checkpoint(ckpt_path, cfg, policy, optimizer, scheduler, iteration=it + 1)
            last_save = time.time()
    if traj is not None:
        for name, fig in trajectory_figures(traj).items():
            writer.add_figure(name, fig, end_iter)
    save_checkpoint(ckpt_path, cfg, policy, optimizer, scheduler, iteration=end_iter,
                    extra={"train_wall_s": time.time() - t_start})
    writer.close()
    return metrics
