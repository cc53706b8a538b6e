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

import math
import os
import signal
import threading
import time
from dataclasses import dataclass

import torch

from taichi_quad import QuadEnv, random_scenes
from taichi_quad.detour import detour_target
from taichi_quad.env import NonFiniteStateError
from taichi_quad.eval_scenes import scene_family
from taichi_quad.swarm import draw_swarm

from .. import runfolder
from ..checkpoint import is_ppo, load_checkpoint, load_weights, restore_training_state, save_checkpoint
from ..network import CRNNPolicy, policy_for
from ..observation import state_dim
from ..rollout import Trajectory, replay_stem, rollout, yaw_drift_angles
from ..shipped import resolve_checkpoint
from . import distributed
from .config import TrainConfig
from .losses import loss_terms


class TrainingDiverged(RuntimeError):
    """A loss term or the gradient became NaN or inf."""


def iteration_generator(seed: int, iteration: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + iteration)


def draw_episodes(cfg: TrainConfig, generator: torch.Generator, swarm=None):
    """Random training scenes with start, goal, maximum speed and margin per env (with a
    `swarm` of groups of G: one scene per group, `taichi_quad.swarm.group_scenes`); in a
    share `extra_family_probability` of the iterations, evaluation scenes of `extra_family`."""
    gates = cfg.gate_probability > 0 and bool(torch.rand(1, generator=generator) < cfg.gate_probability)
    extra = cfg.extra_family_probability > 0 and bool(
        torch.rand(1, generator=generator) < cfg.extra_family_probability)
    if extra:
        scene, start, goal, max_speed = scene_family(cfg.extra_family, cfg.batch_size, generator,
                                                     speed_multiplier=cfg.speed_multiplier)
    else:
        scene, start, goal, max_speed = (random_scenes if swarm is None else swarm.scenes)(
            cfg.batch_size, generator, speed_multiplier=cfg.speed_multiplier, gates=gates, **cfg.scene_options())
    margin = cfg.margin_min + (cfg.margin_max - cfg.margin_min) * torch.rand(
        cfg.batch_size, generator=generator, dtype=torch.float64)
    return scene, start.float(), goal.float(), max_speed.float(), margin.float()


def flight_metrics(traj: Trajectory, collision_radius: float) -> dict[str, float]:
    speed = traj.v.detach().norm(dim=-1)
    collided = (traj.distance.detach() < collision_radius).any(dim=0)
    return {"success": 1.0 - collided.double().mean().item(),
            "avg_speed": speed.mean().item(),
            "max_speed": speed.max().item()}


def initial_policy(cfg: TrainConfig, warm: dict | None = None) -> CRNNPolicy:
    """The policy a run starts from: seeded random weights, or the `warm` weights of
    `warm_start` (a run that resumes loads its own checkpoint over either)."""
    torch.manual_seed(cfg.seed)
    policy = policy_for(cfg)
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


def episode_env(cfg: TrainConfig, iteration: int, env_type=QuadEnv) -> Episodes:
    """The environments of `iteration`, reset: scenes, dynamics and noise drawn from
    (seed, iteration)."""
    generator = iteration_generator(cfg.seed, iteration)
    swarm = draw_swarm(cfg.group_sizes, cfg.drone_radius_range, cfg.drone_height_ratio, generator,
                       cfg.swarm_gradient == "both")
    scene, start, goal, max_speed, margin = draw_episodes(cfg, generator, swarm)
    env = env_type(cfg.sim, seed=int(torch.randint(0, 2**62, (1,), generator=generator)))
    env.reset(start=start, goal=goal, scene=scene, swarm=swarm)
    drift = (yaw_drift_angles(cfg.batch_size, cfg.yaw_drift_deg_per_s, cfg.sim.dt, generator)
             if cfg.yaw_drift else None)
    return Episodes(env, max_speed, margin, drift, generator)


def fly(cfg: TrainConfig, policy: CRNNPolicy, episodes: Episodes, batched_stem: bool = False) -> Trajectory:
    """Roll the episodes out for `cfg.horizon` steps with the config's sensing, sampling,
    command and velocity-loss target."""
    return rollout(policy, episodes.env, cfg.horizon, episodes.max_speed, episodes.margin, episodes.generator,
                   substeps=cfg.substeps, distance_sampling="chord" if cfg.obstacle_loss == "chord" else "velocity",
                   depth_timing=cfg.depth_timing, damped_command=cfg.damped_command,
                   yaw_drift=episodes.yaw_drift, batched_stem=batched_stem, loss_target=loss_target_for(cfg))


def loss_target_for(cfg: TrainConfig):
    """The rollout's `loss_target` of `cfg.velocity_target`: None for "goal"; for
    "detour", `taichi_quad.detour.detour_target` in the env's current scene."""
    if cfg.velocity_target == "goal":
        return None

    def detour(env, plain):
        if env.scene is None:
            return plain
        return detour_target(env.scene, env.p, env.goal, env.v, cfg.detour_lookahead, cfg.detour_clearance,
                             plain=plain)
    return detour


def episode_losses(cfg: TrainConfig, policy: CRNNPolicy, iteration: int, batched_stem: bool = False):
    """The loss terms of `iteration`'s episodes flown by `policy`; returns (terms, trajectory)."""
    traj = fly(cfg, policy, episode_env(cfg, iteration), batched_stem)
    return loss_terms(cfg, traj), traj


def train_iteration(cfg: TrainConfig, policy: CRNNPolicy, optimizer, iteration: int,
                    share: distributed.Share | None = None):
    """One iteration; returns (metrics dict, trajectory). Raises TrainingDiverged.
    With `share` (data-parallel, `policies.bptt.distributed`): this rank's share of the
    episodes, gradients all-reduced over the ranks, metrics of the whole batch."""
    # 1. The episodes of this iteration.
    episodes = episode_env(cfg, iteration) if share is None else share.episodes(cfg, iteration)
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


# -- the loop --------------------------------------------------------------------------------
MAX_WEIGHT = 100.0
"""|w| above which a policy weight counts as diverged (trained weights stay below 1)."""
STATE_LIMITS = {"position": 1e4, "velocity": 500.0, "acceleration": 1e4}
"""|p| (m), |v| (m/s), |a| (m/s^2) above which the simulated state counts as diverged."""


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM stopped the run; a final checkpoint was written (see message)."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


def weights_divergence(policy) -> str | None:
    """Why the policy's weights have diverged (non-finite or |w| > MAX_WEIGHT), or None."""
    worst, worst_name = 0.0, ""
    for name, w in policy.state_dict().items():
        if not w.is_floating_point():
            continue
        if not bool(torch.isfinite(w).all()):
            return f"weight {name} is not finite"
        m = w.abs().max().item() if w.numel() else 0.0
        if m > worst:
            worst, worst_name = m, name
    if worst > MAX_WEIGHT:
        return f"weight {worst_name} reached |w| = {worst:.3g} > {MAX_WEIGHT:g}"
    return None


def state_divergence(traj: Trajectory) -> str | None:
    """Why the simulated state of a rollout has diverged (non-finite or beyond
    STATE_LIMITS), or None."""
    for name, x in (("position", traj.p), ("velocity", traj.v), ("acceleration", traj.a)):
        x = x.detach()
        if not bool(torch.isfinite(x).all()):
            return f"the simulated {name} is not finite"
        m = x.norm(dim=-1).max().item() if x.numel() else 0.0
        if m > STATE_LIMITS[name]:
            return f"the simulated {name} reached {m:.3g} (limit {STATE_LIMITS[name]:g})"
    return None


class _StopSignals:
    """While training: the first SIGINT/SIGTERM asks the loop to stop after the current
    iteration (it then writes a checkpoint); a second one stops at once."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise TrainingInterrupted(f"stopped at once by a second {signal.Signals(signum).name}", signum)
        self.signum = signum

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False


def _kept_checkpoint(path: str, iteration: int | None, checkpoint_every_s: float) -> str:
    if iteration is None:
        return (f"no checkpoint was written yet (one is written every {checkpoint_every_s:g} s), "
                f"so none is kept")
    return f"the checkpoint of iteration {iteration} (before it) is kept in {path}"


def train(cfg: TrainConfig, out_dir: str, resume: str | None = None, progress: bool = True,
          stop_at: int | None = None, force: bool = False, preset: str | None = None) -> dict:
    """Train and write metrics.jsonl, TensorBoard events and checkpoint.pt to `out_dir`
    (and config.json, recording `preset`, the package version and git commit).
    `stop_at` ends this run after that iteration (as if interrupted; the learning-rate
    schedule still spans `cfg.iters`), so that `resume` can continue it.

    The run folder's rules (`policies.runfolder`): it is locked while the run lasts; a
    folder that holds a run needs `resume` (its own checkpoint) or `force`. Raises
    RunFolderError or ValueError (bad folder, checkpoint or `stop_at`; nothing written),
    TrainingDiverged (loss, gradient, weights or simulated state; the last checkpoint
    from before is kept), TrainingInterrupted (SIGINT/SIGTERM; a final checkpoint is
    written) and OutputWriteError (full disk; the previous checkpoint is kept)."""
    cfg.validate()
    share = distributed.setup(cfg)  # None unless run as one of several ranks (torchrun)
    start_iter, payload, warm = 0, None, None
    if resume:
        payload = distributed.load_shared(lambda: load_checkpoint(resume, for_resume=True), share)
        start_iter = payload["iteration"]
    elif cfg.init_from:
        warm = distributed.load_shared(lambda: warm_start(cfg), share)
    end_iter = cfg.iters if stop_at is None else stop_at
    if isinstance(stop_at, bool) or (stop_at is not None and not isinstance(stop_at, int)):
        raise ValueError(f"--stop-at must be an integer, got {stop_at!r}")
    if start_iter > cfg.iters:
        raise ValueError(f"the checkpoint is at iteration {start_iter}, past --iters {cfg.iters}; "
                         f"a resumed run never moves backwards (raise --iters)")
    if stop_at is not None and not start_iter <= stop_at <= cfg.iters:
        raise ValueError(f"--stop-at {stop_at} is outside the iteration range [{start_iter}, {cfg.iters}]"
                         + (f" (the checkpoint is at iteration {start_iter}; a resumed run never "
                            f"moves backwards)" if stop_at < start_iter else f" (--iters is {cfg.iters})"))
    if share is not None and not share.is_main:  # data-parallel: rank 0 alone writes to out_dir
        metrics = distributed.follow(share, cfg, payload, resume, start_iter, end_iter, warm)
    else:
        with runfolder.prepare(out_dir, resume, force), _StopSignals() as signals:
            metrics = _train_locked(cfg, out_dir, payload, resume, start_iter, end_iter, progress, signals, share,
                                    warm, preset)
    distributed.finish(share)
    return metrics


def _train_locked(cfg, out_dir, payload, resume, start_iter, end_iter, progress, signals, share=None,
                  warm=None, preset=None) -> dict:
    from torch.utils.tensorboard import SummaryWriter

    from ..evaluation.figures import trajectory_figures
    from ..progress import progress_bar
    from ..tensorboard import log_hparams, scalar_tag

    policy = initial_policy(cfg, warm)
    optimizer, scheduler = make_optimizer(cfg, policy)
    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    metrics_path = os.path.join(out_dir, "metrics.jsonl")
    saved_iter = None  # iteration of the checkpoint now in ckpt_path written by/for this run
    if payload is not None:
        restore_training_state(payload, resume, policy, optimizer, scheduler)
        why = weights_divergence(policy)
        if why:
            raise ValueError(f"checkpoint {resume!r} cannot be resumed: {why} (a diverged run)")
        if os.path.exists(ckpt_path) and os.path.samefile(resume, ckpt_path):
            saved_iter = start_iter
    if resume:
        runfolder.trim_metrics(metrics_path, start_iter)
    runfolder.write_config(out_dir, cfg.to_dict(), preset)

    def save(iteration: int, extra: dict | None = None) -> None:
        nonlocal saved_iter
        save_checkpoint(ckpt_path, cfg, policy, optimizer, scheduler, iteration=iteration, extra=extra)
        saved_iter = iteration

    # purge_step: TensorBoard drops the events of iterations >= start_iter that a killed
    # run had written past its checkpoint, so re-run iterations show once.
    writer = SummaryWriter(os.path.join(out_dir, "tb"), purge_step=start_iter if resume else None)
    bar = progress_bar(range(start_iter, end_iter), initial=start_iter, total=cfg.iters,
               disable=not progress, dynamic_ncols=True)
    last_save = time.time()
    metrics, traj = {}, None
    t_start = time.time()
    done = start_iter  # iterations completed
    try:
        for it in bar:
            if (signals.signum if share is None else share.agreed_signal(signals)) is not None:
                break
            t0 = time.time()
            try:
                metrics, traj = (train_iteration(cfg, policy, optimizer, it) if share is None
                                 else train_iteration(cfg, policy, optimizer, it, share))
                why = state_divergence(traj) or weights_divergence(policy)
                if why:
                    raise TrainingDiverged(f"iteration {it}: {why} (loss and gradient were finite)")
            except (NonFiniteStateError, TrainingDiverged) as exc:
                what = str(exc) if isinstance(exc, TrainingDiverged) else f"iteration {it}: {exc}"
                kept = _kept_checkpoint(ckpt_path, saved_iter, cfg.checkpoint_every_s)
                raise TrainingDiverged(f"{what}; {kept}") from None
            scheduler.step()
            metrics = {"iter": it, **metrics, "lr": scheduler.get_last_lr()[0], "wall_s": time.time() - t0}
            runfolder.append_metrics(metrics_path, metrics,
                                     lambda: _kept_checkpoint(ckpt_path, saved_iter, cfg.checkpoint_every_s))
            done = it + 1
            for k, v in metrics.items():
                if k != "iter":
                    writer.add_scalar(scalar_tag(k), v, it)
            bar.set_postfix(loss=f"{metrics['loss']:.3f}", success=f"{metrics['success']:.2f}",
                            speed=f"{metrics['avg_speed']:.2f}")
            if cfg.figure_every and (it + 1) % cfg.figure_every == 0:
                for name, fig in trajectory_figures(traj).items():
                    writer.add_figure(name, fig, it)
            if time.time() - last_save > cfg.checkpoint_every_s:
                save(it + 1)
                last_save = time.time()
        if signals.signum is not None:
            save(done, extra={"train_wall_s": time.time() - t_start, "interrupted": True})
            name = signal.Signals(signals.signum).name
            raise TrainingInterrupted(f"stopped by {name} after iteration {done - 1}; the checkpoint of "
                                      f"iteration {done} is in {ckpt_path} (continue with --resume {ckpt_path})"
                                      if done else f"stopped by {name} before the first iteration; "
                                      f"checkpoint of iteration 0 in {ckpt_path}", signals.signum)
        if traj is not None:
            for name, fig in trajectory_figures(traj).items():
                writer.add_figure(name, fig, end_iter)
        save(end_iter, extra={"train_wall_s": time.time() - t_start})
        log_hparams(writer, cfg.to_dict(), metrics)
    except TrainingInterrupted as exc:
        if "second" in str(exc):  # a second signal: no new checkpoint
            kept = _kept_checkpoint(ckpt_path, saved_iter, cfg.checkpoint_every_s).replace(" (before it)", "")
            raise TrainingInterrupted(f"{exc}; {kept}", exc.signum) from None
        raise
    finally:
        bar.close()
        writer.close()
    return metrics
