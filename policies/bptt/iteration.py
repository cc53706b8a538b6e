"""One BPTT iteration and what it is made of, for the single-process trainer
(`policies.bptt.trainer`) and the data-parallel ranks (`policies.bptt.distributed`)
alike: the episodes an iteration draws (`draw_episodes`, `episode_env`), the rollout
(`fly`), the physics-driven loss and the AdamW step (`train_iteration`), and what a run
starts from (`initial_policy`, `warm_start`, `make_optimizer`).

Everything an iteration draws comes from a generator seeded by (seed, iteration), so a
resumed run continues bit for bit. A data-parallel rank passes its `Share`: it draws the
whole iteration as a single process does and keeps its rows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from taichi_quad import QuadEnv, random_scenes
from taichi_quad.detour import detour_target
from taichi_quad.eval_scenes import scene_family
from taichi_quad.swarm import draw_swarm
from taichi_quad.training_scenes import draw_max_speed

from ..checkpoint import is_ppo, load_checkpoint, load_weights
from ..config import SWAP_GATE_SMALLEST, TrainConfig
from ..evaluation.swarm import swap_task, swarm_forest_task
from ..network import CRNNPolicy, policy_for
from ..observation import state_dim
from ..rollout import Trajectory, replay_stem, rollout, yaw_drift_angles
from ..runloop import TrainingDiverged
from ..seeds import EXPLORATION_PUSH, POLICY_WEIGHTS, TRAINING_ITERATION, derived_generator
from ..shipped import resolve_checkpoint
from .losses import loss_terms


def iteration_generator(seed: int, iteration: int) -> torch.Generator:
    return derived_generator(TRAINING_ITERATION, seed, iteration)


def draw_episodes(cfg: TrainConfig, generator: torch.Generator, swarm=None, iteration: int = 0):
    """Random training scenes with start, goal, maximum speed and margin per env (with a
    `swarm` of groups of G: one scene per group, `taichi_quad.swarm.group_scenes`); in a
    share `extra_family_probability` of the iterations, evaluation scenes of `extra_family`
    (and of the others, a share `extra_family_2_probability`, of `extra_family_2`, and so
    on); `walls` scenes as wide as the wall curriculum allows at `iteration`; in a swarm
    run, the swap's and the swarm forest's scenes in their shares of the iterations."""
    gates = cfg.gate_probability > 0 and bool(torch.rand(1, generator=generator) < cfg.gate_probability)
    extra = next((family for family, probability in cfg.mixed_families()
                  if probability > 0 and bool(torch.rand(1, generator=generator) < probability)), "")
    swap = (swarm is not None and cfg.swap_probability > 0
            and bool(torch.rand(1, generator=generator) < cfg.swap_probability))
    # Of the iterations that do not fly the swap, the share that makes forests a share of all.
    forest = (swarm is not None and not swap and cfg.swarm_forest_probability > 0
              and bool(torch.rand(1, generator=generator) * (1 - cfg.swap_probability)
                       < cfg.swarm_forest_probability))
    if extra:
        width = cfg.wall_half_width(iteration) if extra == "walls" else None
        scene, start, goal, max_speed = scene_family(extra, cfg.batch_size, generator,
                                                     speed_multiplier=cfg.speed_multiplier, wall_half_width=width)
    elif swap:
        scene, start, goal, max_speed = swap_episodes(cfg, swarm.group_size, generator, iteration)
    elif forest:
        scene, start, goal, max_speed = swarm_forest_task(cfg.batch_size // swarm.group_size, generator, None,
                                                          group_size=swarm.group_size,
                                                          speed_multiplier=cfg.speed_multiplier)
    else:
        scene, start, goal, max_speed = (random_scenes if swarm is None else swarm.scenes)(
            cfg.batch_size, generator, speed_multiplier=cfg.speed_multiplier, gates=gates, **cfg.scene_options())
    margin = cfg.margin_min + (cfg.margin_max - cfg.margin_min) * torch.rand(
        cfg.batch_size, generator=generator, dtype=torch.float64)
    return scene, start.float(), goal.float(), max_speed.float(), margin.float()


def swap_episodes(cfg: TrainConfig, group_size: int, generator: torch.Generator, iteration: int):
    """B / G swap scenes (`policies.evaluation.swarm.swap_task` with groups of G), each
    with its gate side ~ U(1, s) m, s = `cfg.swap_gate_side(iteration)`, and one maximum
    speed per group drawn as in training; (scene, start, goal, max_speed) as `random_scenes`."""
    groups = cfg.batch_size // group_size
    largest = cfg.swap_gate_side(iteration)
    side = SWAP_GATE_SMALLEST + (largest - SWAP_GATE_SMALLEST) * torch.rand(groups, generator=generator,
                                                                            dtype=torch.float64)
    scene, start, goal, _ = swap_task(groups, generator, gate_side=side, group_size=group_size)
    max_speed = draw_max_speed(groups, generator, speed_multiplier=cfg.speed_multiplier)
    return scene, start, goal, max_speed.repeat_interleave(group_size)


def flight_metrics(traj: Trajectory, collision_radius: float) -> dict[str, float]:
    speed = traj.v.detach().norm(dim=-1)
    collided = (traj.distance.detach() < collision_radius).any(dim=0)
    return {"success": 1.0 - collided.double().mean().item(),
            "avg_speed": speed.mean().item(),
            "max_speed": speed.max().item()}


def initial_policy(cfg: TrainConfig, warm: dict | None = None) -> CRNNPolicy:
    """The policy a run starts from: random weights drawn from the run's seed (its
    `POLICY_WEIGHTS` stream, torch's global RNG untouched), or the `warm` weights of
    `warm_start` (a run that resumes loads its own checkpoint over either)."""
    policy = policy_for(cfg, derived_generator(POLICY_WEIGHTS, cfg.seed))
    if warm is not None:
        policy.load_state_dict(warm)
    return policy


def warm_start(cfg: TrainConfig) -> dict | None:
    """The weights of the checkpoint `cfg.init_from` names (a file or a shipped policy),
    checked against `cfg`'s architecture; None without one. Across the velocity input
    (`use_velocity`) the state projection is adapted: the odometry-free state is the
    first `state_dim(False)` inputs of the state with velocity, so an odometry-free run
    drops the velocity columns and a run with velocity gives them zero weight. ValueError
    names a missing, corrupt, PPO or otherwise mismatched checkpoint."""
    if not cfg.init_from:
        return None
    path = resolve_checkpoint(cfg.init_from)
    payload = load_checkpoint(path)
    if is_ppo(payload):
        raise ValueError(f"--init-from {cfg.init_from!r} is a PPO actor; a BPTT run starts only from a CRNN "
                         f"policy's checkpoint")
    weights = dict(payload["model"])
    projection = weights.get("state_proj.weight")
    without, with_velocity = state_dim(False), state_dim(True)
    if projection is not None and projection.dim() == 2:
        if projection.shape[1] == with_velocity and not cfg.use_velocity:
            weights["state_proj.weight"] = projection[:, :without].clone()
        elif projection.shape[1] == without and cfg.use_velocity:
            weights["state_proj.weight"] = torch.cat(
                [projection, projection.new_zeros(projection.shape[0], with_velocity - without)], dim=1)
    load_weights(policy_for(cfg), weights, path)
    return weights


def make_optimizer(cfg: TrainConfig, policy: CRNNPolicy):
    optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    final = cfg.lr_final_fraction

    def cosine(it):
        progress = min(it, cfg.iters) / max(cfg.iters, 1)
        return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * progress))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, cosine)
    return optimizer, scheduler


@dataclass
class Episodes:
    """The environments of one iteration, reset, and what the rollout needs of them."""
    env: QuadEnv
    max_speed: torch.Tensor     # [B]
    margin: torch.Tensor        # [B]
    yaw_drift: torch.Tensor | None  # [B] rad per step, or None
    generator: torch.Generator  # the rest of the iteration's draws (depth noise)
    push: torch.Tensor | None = None  # [T, B, 3] exploration pushes added to the command, or None


def episode_env(cfg: TrainConfig, iteration: int, env_type=QuadEnv, share=None) -> Episodes:
    """The environments of `iteration`, reset: scenes, dynamics and noise drawn from
    (seed, iteration). With a data-parallel `share` (`policies.bptt.distributed.Share`):
    the same draws, in the same order, of which this rank keeps its rows, whole swarm
    groups; its dynamics, time steps and depth noise come from seeds of its own (rank 0
    keeps the single process's)."""
    B = cfg.batch_size
    generator = iteration_generator(cfg.seed, iteration)
    swarm = draw_swarm(cfg.group_sizes, cfg.drone_radius_range, cfg.drone_height_ratio, generator,
                       cfg.swarm_gradient == "both")
    G = 1 if swarm is None else swarm.group_size
    lo, hi = (0, B) if share is None else share.claim(B, G, iteration)
    scene, start, goal, max_speed, margin = draw_episodes(cfg, generator, swarm, iteration)
    env_seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    drift = yaw_drift_angles(B, cfg.yaw_drift_deg_per_s, cfg.sim.dt, generator) if cfg.yaw_drift else None
    push = None
    if cfg.explore_push_std > 0:
        push = exploration_pushes(cfg, derived_generator(EXPLORATION_PUSH, cfg.seed, iteration))
    sim = cfg.sim
    if share is not None:
        generator, env_seed = share.own_draws(generator, env_seed)
        sim = sim.replace(batch_size=hi - lo)
        scene = scene_rows(scene, *((lo, hi) if scene.batch_size == B else (lo // G, hi // G)))
        start, goal = start[lo:hi].contiguous(), goal[lo:hi].contiguous()
        max_speed, margin = max_speed[lo:hi], margin[lo:hi]
        drift = None if drift is None else drift[lo:hi]
        push = None if push is None else push[:, lo:hi]
    env = env_type(sim, seed=env_seed)
    device = env.device  # drawn on the CPU (the same episodes on every device), moved once
    env.reset(start=start.to(device), goal=goal.to(device), scene=scene, swarm=swarm)
    drift = None if drift is None else drift.to(device)
    push = None if push is None else push.to(device, env.dtype)
    return Episodes(env, max_speed.to(device), margin.to(device), drift, generator, push)


# Exploration (ours): episode b is pushed by a_b ~ N(0, sigma^2 I_2) (horizontal, world
# frame) added to its command for the steps k0_b <= k < k0_b + n, k0_b ~ U{0, .., T - n}.
def exploration_pushes(cfg: TrainConfig, generator: torch.Generator) -> torch.Tensor:
    """[T, B, 3] the pushes of one iteration's episodes (`cfg.explore_push_std`,
    `cfg.explore_push_steps`; T the horizon)."""
    T, B = cfg.horizon, cfg.batch_size
    steps = min(cfg.explore_push_steps, T)
    push = torch.zeros(B, 3, dtype=torch.float64)
    push[:, :2] = cfg.explore_push_std * torch.randn(B, 2, generator=generator, dtype=torch.float64)
    first = torch.randint(0, T - steps + 1, (B,), generator=generator)
    k = torch.arange(T)[:, None]
    window = (k >= first[None]) & (k < first[None] + steps)                               # [T, B]
    return window[..., None] * push[None]


def scene_rows(scene, lo: int, hi: int):
    """Scenes lo .. hi - 1 of a scene batch (a batch of one is shared and kept whole)."""
    if scene.batch_size == 1:
        return scene
    return scene.map_rows(lambda x: x[lo:hi].contiguous())


def fly(cfg: TrainConfig, policy: CRNNPolicy, episodes: Episodes, batched_stem: bool = False) -> Trajectory:
    """Roll the episodes out for `cfg.horizon` steps with the config's sensing, sampling,
    command and velocity-loss target."""
    return rollout(policy, episodes.env, cfg.horizon, episodes.max_speed, episodes.margin, episodes.generator,
                   substeps=cfg.substeps, distance_sampling="chord" if cfg.obstacle_loss == "chord" else "velocity",
                   depth_timing=cfg.depth_timing, damped_command=cfg.damped_command,
                   yaw_drift=episodes.yaw_drift, batched_stem=batched_stem, loss_target=loss_target_for(cfg),
                   command_push=episodes.push)


def loss_target_for(cfg: TrainConfig):
    """The rollout's `loss_target` of `cfg.velocity_target`: None for "goal"; for
    "true-goal", goal - p_k of the true position; for "detour",
    `taichi_quad.detour.detour_target` in the env's current scene."""
    if cfg.velocity_target == "goal":
        return None
    if cfg.velocity_target == "true-goal":
        return lambda env, plain: (env.goal - env.p).detach()

    view_half_angle = math.atan(cfg.sim.camera_fov_x_half_tan) if cfg.detour_blind_side == "left" else None

    def detour(env, plain):
        if env.scene is None:
            return plain
        return detour_target(env.scene, env.p, env.goal, env.v, cfg.detour_lookahead, cfg.detour_clearance,
                             cfg.detour_commit_speed, plain=plain, around=cfg.detour_around,
                             view_half_angle=view_half_angle)
    return detour


def episode_losses(cfg: TrainConfig, policy: CRNNPolicy, iteration: int, batched_stem: bool = False):
    """The loss terms of `iteration`'s episodes flown by `policy`; returns (terms, trajectory)."""
    traj = fly(cfg, policy, episode_env(cfg, iteration), batched_stem)
    return loss_terms(cfg, traj), traj


def train_iteration(cfg: TrainConfig, policy: CRNNPolicy, optimizer, iteration: int,
                    share=None):
    """One iteration; returns (metrics dict, trajectory). Raises TrainingDiverged.
    With `share` (data-parallel, `policies.bptt.distributed`): this rank's share of the
    episodes, gradients all-reduced over the ranks, metrics of the whole batch."""
    # 1. The episodes of this iteration.
    episodes = episode_env(cfg, iteration, share=share)
    # 2. Roll out through the differentiable simulator.
    traj = fly(cfg, policy, episodes, cfg.batched_stem)
    # 3. The physics-driven loss.
    terms = loss_terms(cfg, traj)
    for name, value in terms.items():
        if not torch.isfinite(value):
            raise TrainingDiverged(f"iteration {iteration}: {name} is {value.item()}")
    # 4. Backpropagate through policy and physics; one AdamW step.
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    replay_stem(policy, traj)
    if share is not None:
        share.all_reduce_gradients(policy, cfg.batch_size)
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
    if share is not None:
        metrics = share.mean_metrics(metrics, cfg.batch_size)
    return metrics, traj
