"""The loop that owns a training run, written once for every trainer (BPTT, its
data-parallel ranks, the comparison's BPTT runs, PPO); each supplies only its iteration.

    with runfolder.prepare(out, resume, force), StopSignals() as signals:
        ...build the policy and optimiser, restore a resumed run...
        checkpoint = Checkpointer(path, write, cfg.checkpoint_every_s, resume, start)
        log = MetricsLog(out, start, resumed=bool(resume))
        with RunLoop(range(start, end), signals, checkpoint, log) as loop:
            for it in loop:
                metrics = one_iteration(it)
                loop.record({"iter": it, **metrics})
            loop.stop_if_signalled(lambda name, done: f"stopped by {name} ...")
            checkpoint.save(end)

- `StopSignals`: the first SIGINT/SIGTERM asks the loop to stop before its next
  iteration; a second one stops at once (`TrainingInterrupted` with `immediate`).
- `Checkpointer`: the checkpoint cadence (every `every_s` seconds) and which iteration
  the checkpoint on disk holds, for the messages of a run that fails.
- `MetricsLog`: metrics.jsonl (cut back to the resumed iteration) and TensorBoard events.
- `weights_divergence`, `state_divergence`: the divergence checks of a BPTT run.
- `RunLoop`: iterates, checks the stop signals before every iteration, writes a
  checkpoint when one is due after it, and gives a diverged or stopped run's error the
  word on what became of its checkpoint.
"""
from __future__ import annotations

import os
import signal
import threading
import time

import torch

from . import runfolder
from .tensorboard import log_hparams, scalar_tag

MAX_WEIGHT = 100.0
"""|w| above which a policy weight counts as diverged (trained weights stay below 1)."""
STATE_LIMITS = {"position": 1e4, "velocity": 500.0, "acceleration": 1e4}
"""|p| (m), |v| (m/s), |a| (m/s^2) above which the simulated state counts as diverged."""


class TrainingDiverged(RuntimeError):
    """A loss term, the gradient, the weights or the simulated state became NaN, inf or absurd."""


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM stopped the run (the message says what became of its checkpoint).
    `immediate`: a second signal stopped it at once, without a new checkpoint."""

    def __init__(self, message: str, signum: int, immediate: bool = False):
        super().__init__(message)
        self.signum = signum
        self.immediate = immediate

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


def state_divergence(traj) -> str | None:
    """Why the simulated state of a rollout (`policies.rollout.Trajectory`) has diverged
    (non-finite or beyond STATE_LIMITS), or None."""
    for name, x in (("position", traj.p), ("velocity", traj.v), ("acceleration", traj.a)):
        x = x.detach()
        if not bool(torch.isfinite(x).all()):
            return f"the simulated {name} is not finite"
        m = x.norm(dim=-1).max().item() if x.numel() else 0.0
        if m > STATE_LIMITS[name]:
            return f"the simulated {name} reached {m:.3g} (limit {STATE_LIMITS[name]:g})"
    return None


BLOW_UP_LOSS_FACTOR = 1000.0
"""A run whose loss climbs past this many times its first iteration's has blown up."""
BLOW_UP_MEAN_SPEED = 50.0
"""m/s: a batch whose mean speed is above this flies faster than any drone of this model
is asked to (the evaluation's fastest target is 13 m/s, the paper's real flights 20 m/s)."""


def blow_up(metrics: dict, first_loss: float | None) -> str | None:
    """Why an iteration's finite metrics say the run has blown up (its loss past
    BLOW_UP_LOSS_FACTOR times the run's first, or a mean speed past BLOW_UP_MEAN_SPEED),
    or None."""
    loss, speed = metrics.get("loss"), metrics.get("avg_speed")
    if first_loss is not None and loss is not None and first_loss > 0 and loss > BLOW_UP_LOSS_FACTOR * first_loss:
        return f"the loss reached {loss:.3g}, {loss / first_loss:.0f} times the run's first ({first_loss:.3g})"
    if speed is not None and speed > BLOW_UP_MEAN_SPEED:
        return f"the drones' mean speed reached {speed:.3g} m/s (no drone of this model flies past " \
               f"{BLOW_UP_MEAN_SPEED:g})"
    return None


def check_divergence(iteration: int, traj, policy, metrics: dict | None = None,
                     first_loss: float | None = None) -> None:
    """TrainingDiverged if the rollout's state or the policy's weights after the step
    have diverged (the loss and the gradient were checked before the step), or the
    iteration's `metrics` say the run has blown up against its `first_loss` (`blow_up`)."""
    why = state_divergence(traj) or weights_divergence(policy) or blow_up(metrics or {}, first_loss)
    if why:
        raise TrainingDiverged(f"iteration {iteration}: {why} (loss and gradient were finite)")


class StopSignals:
    """While training: the first SIGINT/SIGTERM asks the loop to stop after the current
    iteration (it then writes a checkpoint); a second one stops at once."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise TrainingInterrupted(f"stopped at once by a second {signal.Signals(signum).name}", signum,
                                      immediate=True)
        self.signum = signum

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False


class Checkpointer:
    """A run's checkpoint file: `write(iteration, extra)` writes it (`extra`: a dict for
    the checkpoint's `extra`, or None); `save_if_due` writes one when `every_s` seconds
    have passed since the last. `saved` is the iteration of the checkpoint in `path`
    that this run wrote or resumed from (None: none yet)."""

    def __init__(self, path: str, write, every_s: float, resume: str | None = None, start: int = 0):
        self.path, self.write, self.every_s = path, write, every_s
        self.saved = start if resume and os.path.exists(path) and os.path.samefile(resume, path) else None
        self.last_save = time.time()

    def save(self, iteration: int, extra: dict | None = None) -> None:
        self.write(iteration, extra)
        self.saved = iteration
        self.last_save = time.time()

    def save_if_due(self, iteration: int) -> None:
        if time.time() - self.last_save > self.every_s:
            self.save(iteration)

    def kept(self, before: bool = True) -> str:
        """What a run that fails now leaves: the checkpoint of which iteration, or none."""
        if self.saved is None:
            return (f"no checkpoint was written yet (one is written every {self.every_s:g} s), "
                    f"so none is kept")
        return f"the checkpoint of iteration {self.saved}{' (before it)' if before else ''} is kept in {self.path}"


class MetricsLog:
    """A run's metrics.jsonl in `folder` (one JSON line per iteration) and, with
    `tensorboard`, its events in `folder/tb` (every number but `iter`, at step `iter`).
    A resumed run's log is cut back to its first iteration `start` (TensorBoard drops
    the events from `start` on, so re-run iterations show once); a fresh run's is emptied."""

    def __init__(self, folder: str, start: int, resumed: bool, tensorboard: bool = True):
        self.path = os.path.join(folder, "metrics.jsonl")
        if resumed:
            runfolder.trim_metrics(self.path, start)
        elif os.path.exists(self.path):
            runfolder.atomic_write_text(self.path, "")
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(os.path.join(folder, "tb"), purge_step=start if resumed else None)

    def append(self, metrics: dict, kept) -> None:
        """Log one iteration; a failed write raises OutputWriteError naming `kept()`."""
        runfolder.append_metrics(self.path, metrics, kept)
        if self.writer is not None:
            for k, v in metrics.items():
                if k != "iter":
                    self.writer.add_scalar(scalar_tag(k), v, metrics["iter"])

    def hparams(self, config: dict, metrics: dict) -> None:
        """The run's hyperparameters with its final metrics (`policies.tensorboard.log_hparams`)."""
        if self.writer is not None:
            log_hparams(self.writer, config, metrics)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


class RunLoop:
    """The iterations of a run: `for it in loop` yields each iteration of `iterations`
    unless a stop signal came (`agree(signals)` asks every data-parallel rank); after
    each, the checkpoint is written when one is due. Inside `with`, a TrainingDiverged or
    NonFiniteStateError (prefixed by `prefix`) and a second signal's TrainingInterrupted
    are raised again saying which checkpoint is kept. Without a `checkpoint` or `log`
    (a data-parallel rank other than 0) nothing is written. `progress`: a progress bar
    over `total` iterations, showing `postfix(metrics)`."""

    def __init__(self, iterations: range, signals: StopSignals, checkpoint: Checkpointer | None = None,
                 log: MetricsLog | None = None, agree=None, progress: bool = False, total: int | None = None,
                 postfix=None, prefix: str = ""):
        self.iterations, self.signals, self.checkpoint, self.log = iterations, signals, checkpoint, log
        self.agree, self.postfix, self.prefix = agree, postfix, prefix
        self.progress, self.total = progress, total
        self.done = iterations.start   # iterations completed
        self.current: int | None = None
        self.bar = None

    def __enter__(self) -> RunLoop:
        if self.progress:
            from .progress import progress_bar
            self.bar = progress_bar(total=self.total, initial=self.iterations.start, dynamic_ncols=True)
        return self

    def __iter__(self):
        for it in self.iterations:
            if self.stop_signal() is not None:
                return
            self.current = it
            yield it
            self.done = it + 1
            if self.bar is not None:
                self.bar.update(1)
            if self.checkpoint is not None:
                self.checkpoint.save_if_due(self.done)

    def stop_signal(self) -> int | None:
        """The signal that stops the run (agreed over the ranks), or None."""
        return self.signals.signum if self.agree is None else self.agree(self.signals)

    def record(self, metrics: dict) -> None:
        """Log one iteration's metrics (with its `iter`) and show them on the progress bar."""
        if self.log is not None:
            self.log.append(metrics, self._kept)
        if self.bar is not None and self.postfix is not None:
            self.bar.set_postfix(**self.postfix(metrics))

    def stop_if_signalled(self, message, extra: dict | None = None) -> None:
        """If a signal stopped the loop: write the checkpoint of the iterations done (its
        `extra`) and raise TrainingInterrupted(`message(signal name, iterations done)`)."""
        signum = self.signals.signum
        if signum is None:
            return
        if self.checkpoint is not None:
            self.checkpoint.save(self.done, extra)
        raise TrainingInterrupted(message(signal.Signals(signum).name, self.done), signum)

    def _kept(self, before: bool = True) -> str:
        return self.checkpoint.kept(before) if self.checkpoint is not None else ""

    def __exit__(self, exc_type, exc, tb):
        from taichi_quad.env import NonFiniteStateError

        if self.bar is not None:
            self.bar.close()
        if self.log is not None:
            self.log.close()
        kept = lambda before=True: "; " + self._kept(before) if self.checkpoint is not None else ""
        if isinstance(exc, NonFiniteStateError):
            raise TrainingDiverged(f"{self.prefix}iteration {self.current}: {exc}{kept()}") from None
        if isinstance(exc, TrainingDiverged):
            raise TrainingDiverged(f"{self.prefix}{exc}{kept()}") from None
        if isinstance(exc, TrainingInterrupted) and exc.immediate and self.checkpoint is not None:
            raise TrainingInterrupted(f"{exc}{kept(before=False)}", exc.signum, immediate=True) from None
        return False
