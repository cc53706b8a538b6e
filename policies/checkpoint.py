"""Policy checkpoints: one file format that every side (trainers, evaluator, CLI)
reads and writes through this module.

A checkpoint is a dict saved by `torch.save` and read with `weights_only=True` (no
pickled code runs on load): `format`, `config` (the TrainConfig as JSON), `iteration`,
`model`, `optimizer`, `scheduler` (state dicts; empty for a bare policy), `torch_rng`,
`extra` (JSON) and `trainer_state` (what a trainer other than BPTT needs to resume, e.g.
PPO's critic and optimiser; empty otherwise). Writes are atomic: a temporary file in the
same folder, then `os.replace`; a failed write (full disk) removes the temporary and
keeps the old file.
"""
from __future__ import annotations

import io
import json
import os

import torch

from .config import TrainConfig
from .network import CRNNPolicy, policy_for
from .runfolder import OutputWriteError, write_error_message
from .shipped import checkpoint_path

CHECKPOINT_FORMAT = "taichi-quad-policy-v1"


def save_checkpoint(path: str, cfg: TrainConfig, policy, optimizer=None, scheduler=None, iteration: int = 0,
                    extra: dict | None = None, trainer_state: dict | None = None) -> None:
    """Write a checkpoint atomically. If the write fails (a full disk, an I/O error) the
    temporary file is removed, the previous checkpoint at `path` stays as it was, and
    `OutputWriteError` (an OSError) says which file and why."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": json.dumps(cfg.to_dict()),
        "iteration": iteration,
        "model": on_cpu(policy.state_dict()),
        "optimizer": on_cpu(optimizer.state_dict()) if optimizer is not None else {},
        "scheduler": scheduler.state_dict() if scheduler is not None else {},
        "torch_rng": torch.get_rng_state(),
        "extra": json.dumps(extra or {}),
        "trainer_state": on_cpu(trainer_state or {}),
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        _write_file(tmp, buffer.getbuffer())
        os.replace(tmp, path)
    except OSError as exc:
        _remove(tmp)
        kept = ("the previous checkpoint is kept" if os.path.exists(path)
                else "no checkpoint was written")
        raise OutputWriteError(exc.errno, write_error_message(path, exc, kept)) from None
    except BaseException:
        _remove(tmp)
        raise


def on_cpu(tree):
    """A state dict (nested dicts, lists, tuples) with every tensor copied to the CPU:
    a checkpoint written on a GPU loads on any machine, as one written on the CPU."""
    if isinstance(tree, torch.Tensor):
        return tree.detach().cpu()
    if isinstance(tree, dict):
        return {k: on_cpu(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(on_cpu(v) for v in tree)
    return tree


def _write_file(path: str, data) -> None:
    """Write bytes and fsync (plain OS writes, so a full disk is an OSError with ENOSPC)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


def load_checkpoint(path: str, for_resume: bool = False) -> dict:
    """Load a checkpoint written by `save_checkpoint`; a missing, corrupt, foreign or
    incomplete file raises ValueError naming the path. `config` comes back as a
    TrainConfig. `for_resume` also requires the optimiser, scheduler and RNG states."""
    if not isinstance(path, str) or not path:
        raise ValueError("no checkpoint path given")
    if os.path.isdir(path):
        raise ValueError(f"checkpoint {path!r} is a folder, not a checkpoint file")
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path!r} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        text = str(exc).strip()
        if "Weights only load failed" in text:
            first = "it holds objects other than tensors (pickled code is never run)"
        else:
            first = text.splitlines()[0][:200] if text else type(exc).__name__
        raise ValueError(f"checkpoint {path!r} is corrupt or not a torch file: {first}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path!r} is not a taichi-quad policy checkpoint "
                         f"(expected format {CHECKPOINT_FORMAT!r})")
    missing = [k for k in ("config", "iteration", "model") if k not in payload]
    if missing:
        raise ValueError(f"checkpoint {path!r} is incomplete: it has no {', '.join(missing)}")
    try:
        config = json.loads(payload["config"])
        if not isinstance(config, dict):
            raise ValueError("the config is not a JSON object")
        payload["config"] = TrainConfig.from_dict(config)
        extra = json.loads(payload.get("extra", "{}"))
        payload["extra"] = extra if isinstance(extra, dict) else {}
    except (TypeError, ValueError, RecursionError) as exc:
        raise ValueError(f"checkpoint {path!r} has an invalid config: {exc}") from None
    iteration = payload["iteration"]
    if isinstance(iteration, bool) or not isinstance(iteration, int) or iteration < 0:
        raise ValueError(f"checkpoint {path!r} has an invalid iteration {iteration!r}")
    model = payload["model"]
    if not isinstance(model, dict) or not model or not all(
            isinstance(v, torch.Tensor) for v in model.values()):
        raise ValueError(f"checkpoint {path!r} is incomplete: its model weights are missing or not tensors")
    bad = [k for k, v in model.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"checkpoint {path!r} holds non-finite weights ({', '.join(bad[:3])}); "
                         f"it is from a diverged run")
    if for_resume:
        if is_ppo(payload):
            raise ValueError(f"checkpoint {path!r} is a PPO run's: resume it with --algo ppo")
        missing = [k for k in ("optimizer", "scheduler", "torch_rng")
                   if not isinstance(payload.get(k), (dict, torch.Tensor)) or len(payload.get(k)) == 0]
        if missing:
            raise ValueError(f"checkpoint {path!r} cannot be resumed: it holds no {', '.join(missing)} "
                             f"state (a bare policy); start a new run instead")
    return payload


def is_ppo(payload: dict) -> bool:
    """Whether a loaded checkpoint is the PPO baseline's (`policies.ppo`: an actor-critic,
    not a CRNN policy of the BPTT trainer)."""
    return payload["extra"].get("algo") == "ppo"


def restore_training_state(payload: dict, path: str, policy, optimizer, scheduler) -> None:
    """Load a checkpoint's weights, optimiser and scheduler states into fresh objects;
    a checkpoint that does not fit them raises ValueError naming the path."""
    load_weights(policy, payload["model"], path)
    try:
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
    except (KeyError, ValueError, RuntimeError, TypeError, IndexError) as exc:
        raise ValueError(f"checkpoint {path!r} has an optimiser or scheduler state that does not "
                         f"match this run: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    rng = payload["torch_rng"]
    if not isinstance(rng, torch.Tensor) or rng.dtype != torch.uint8:
        raise ValueError(f"checkpoint {path!r} has an invalid RNG state")
    try:
        torch.set_rng_state(rng)
    except (RuntimeError, ValueError) as exc:
        raise ValueError(f"checkpoint {path!r} has an invalid RNG state: {exc}") from None


def load_weights(policy, state_dict: dict, path: str) -> None:
    try:
        policy.load_state_dict(state_dict)
    except (RuntimeError, KeyError, TypeError) as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        detail = " ".join(lines[:2]) if lines else type(exc).__name__
        raise ValueError(f"checkpoint {path!r} does not match the policy architecture: {detail}") from None


def load_policy(path: str) -> tuple[CRNNPolicy, TrainConfig]:
    """The policy of a checkpoint, in eval mode, with the config it was trained with.
    `path`: a checkpoint file, or the name of a shipped policy (`load_policy("single_agent")`;
    `policies.shipped`)."""
    path = checkpoint_path(path)
    payload = load_checkpoint(path)
    cfg = payload["config"]
    if is_ppo(payload):  # the PPO baseline's exported actor (policies.ppo)
        from .ppo.config import PPOConfig
        from .ppo.network import actor_for
        policy = actor_for(cfg, PPOConfig.from_dict(payload["extra"]["ppo"]))
    else:
        policy = policy_for(cfg)
    load_weights(policy, payload["model"], path)
    policy.eval()
    return policy, cfg
