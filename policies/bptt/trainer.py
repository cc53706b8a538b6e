"""`taichi-quad train`: the paper's training method, end to end on the CPU.

One iteration reads top to bottom in `train_iteration`:
  1. draw the episodes: fresh random scenes, start/goal, maximum speeds and margins,
     randomised dynamics (`episode_env`);
  2. roll out B environments for T steps through the differentiable simulator
     (`policies.rollout`: observation -> network -> action -> simulator step);
  3. the physics-driven loss (`policies.bptt.losses.loss_terms`);
  4. one backward pass through policy and physics (the gradient decay lives in the
     simulator's backward), the stem replay, one AdamW step.
The iteration and its pieces live in `policies.bptt.iteration` (shared with the
data-parallel ranks); everything it draws comes from a generator seeded by (seed,
iteration), so a resumed run continues bit for bit. `train` is the run around it, on
the loop every trainer shares (`policies.runloop`): run folder, stop signals, metrics,
TensorBoard, checkpoints, divergence checks, resume.
"""
from __future__ import annotations

import contextlib
import os
import time

from .. import runfolder
from ..checkpoint import load_checkpoint, restore_training_state, save_checkpoint
from ..config import TrainConfig
from ..device import use_device
from ..runloop import (  # noqa: F401 - TrainingDiverged, TrainingInterrupted: the trainer's errors, as callers name them
    Checkpointer,
    MetricsLog,
    RunLoop,
    StopSignals,
    TrainingDiverged,
    TrainingInterrupted,
    check_divergence,
    weights_divergence,
)
from . import distributed
from .iteration import (  # noqa: F401 - one iteration's pieces, also reached through this module
    Episodes,
    draw_episodes,
    episode_env,
    episode_losses,
    flight_metrics,
    fly,
    initial_policy,
    iteration_generator,
    loss_target_for,
    make_optimizer,
    train_iteration,
    warm_start,
)


def train(cfg: TrainConfig, out_dir: str, resume: str | None = None, progress: bool = True,
          stop_at: int | None = None, force: bool = False, preset: str | None = None,
          device: str = "cpu") -> dict:
    """Train and write metrics.jsonl, TensorBoard events and checkpoint.pt to `out_dir`
    (and config.json, recording `preset`, the package version and git commit).
    `stop_at` ends this run after that iteration (as if interrupted; the learning-rate
    schedule still spans `cfg.iters`), so that `resume` can continue it.

    The run folder's rules (`policies.runfolder`): it is locked while the run lasts; a
    folder that holds a run needs `resume` (its own checkpoint) or `force`. Raises
    RunFolderError or ValueError (bad folder, checkpoint or `stop_at`; nothing written),
    TrainingDiverged (loss, gradient, weights or simulated state; the last checkpoint
    from before is kept), TrainingInterrupted (SIGINT/SIGTERM; a final checkpoint is
    written) and OutputWriteError (full disk; the previous checkpoint is kept).

    `device` ("cpu" or "cuda", `policies.device`): where the simulator, the policy, its
    optimiser, the rollout and the loss live; the episodes are the same on either, and
    the checkpoint loads on any device."""
    cfg.validate()
    torch_device = use_device(device)
    share = distributed.setup(cfg, torch_device)  # None unless run as one of several ranks (torchrun)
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
    main = share is None or share.is_main  # data-parallel: rank 0 alone writes to out_dir
    with (runfolder.prepare(out_dir, resume, force) if main else contextlib.nullcontext()), \
            StopSignals() as signals:
        metrics = _train_locked(cfg, out_dir if main else None, payload, resume, start_iter, end_iter,
                                progress and main, signals, share, warm, preset, torch_device)
    distributed.finish(share)
    return metrics


def _train_locked(cfg, out_dir, payload, resume, start_iter, end_iter, progress, signals, share=None,
                  warm=None, preset=None, device=None) -> dict:
    """The iterations start_iter .. end_iter - 1 of `train` in the locked `out_dir`; with
    no `out_dir`, a data-parallel rank other than 0: the same iterations in step with
    rank 0, writing nothing."""
    from ..evaluation.figures import trajectory_figures

    policy = initial_policy(cfg, warm).to(device)
    optimizer, scheduler = make_optimizer(cfg, policy)
    if payload is not None:
        restore_training_state(payload, resume, policy, optimizer, scheduler)
        why = weights_divergence(policy)
        if why:
            raise ValueError(f"checkpoint {resume!r} cannot be resumed: {why} (a diverged run)")
    checkpoint, log = None, None
    if out_dir is not None:
        ckpt_path = os.path.join(out_dir, "checkpoint.pt")
        checkpoint = Checkpointer(
            ckpt_path, lambda it, extra: save_checkpoint(ckpt_path, cfg, policy, optimizer, scheduler,
                                                         iteration=it, extra=extra),
            cfg.checkpoint_every_s, resume, start_iter)
        log = MetricsLog(out_dir, start_iter, resumed=bool(resume))
        runfolder.write_config(out_dir, cfg.to_dict(), preset)
    show = lambda m: dict(loss=f"{m['loss']:.3f}", success=f"{m['success']:.2f}", speed=f"{m['avg_speed']:.2f}")
    metrics, traj, first_loss = {}, None, None
    t_start = time.time()
    with RunLoop(range(start_iter, end_iter), signals, checkpoint, log,
                 agree=None if share is None else share.agreed_signal, progress=progress, total=cfg.iters,
                 postfix=show, prefix="" if share is None or share.is_main else f"rank {share.rank}, ") as loop:
        for it in loop:
            t0 = time.time()
            metrics, traj = train_iteration(cfg, policy, optimizer, it, share)
            first_loss = metrics["loss"] if first_loss is None else first_loss
            check_divergence(it, traj, policy, metrics, first_loss)
            scheduler.step()
            metrics = {"iter": it, **metrics, "lr": scheduler.get_last_lr()[0], "wall_s": time.time() - t0}
            loop.record(metrics)
            if log is not None and cfg.figure_every and (it + 1) % cfg.figure_every == 0:
                for name, fig in trajectory_figures(traj).items():
                    log.writer.add_figure(name, fig, it)
        if checkpoint is None:
            loop.stop_if_signalled(lambda name, done: f"rank {share.rank} stopped with the run before iteration "
                                                      f"{done}; rank 0 writes the checkpoint")
            return metrics
        loop.stop_if_signalled(
            lambda name, done: f"stopped by {name} after iteration {done - 1}; the checkpoint of iteration {done} "
                               f"is in {ckpt_path} (continue with --resume {ckpt_path})" if done else
                               f"stopped by {name} before the first iteration; checkpoint of iteration 0 in "
                               f"{ckpt_path}",
            extra={"train_wall_s": time.time() - t_start, "interrupted": True})
        if traj is not None:
            for name, fig in trajectory_figures(traj).items():
                log.writer.add_figure(name, fig, end_iter)
        log.hparams(cfg.to_dict(), metrics)
        checkpoint.save(end_iter, extra={"train_wall_s": time.time() - t_start})
    return metrics
