"""Policy checkpoints: one file format that every side (trainers, evaluator, CLI)
reads and writes through this module.

A checkpoint is a dict saved by `torch.save` and read with `weights_only=True` (no
pickled code runs on load): `format`, `config` (the TrainConfig as JSON), `iteration`,
`model`, `optimizer`, `scheduler` (state dicts; empty for a bare policy), `torch_rng`
and `extra` (JSON). Writes are atomic: a temporary file in the same folder, then
`os.replace`.
"""
from __future__ import annotations

import json
import os

import torch

from .bptt.config import TrainConfig
from .network import CRNNPolicy, policy_for

CHECKPOINT_FORMAT = "taichi-quad-policy-v1"


def save_checkpoint(path: str, cfg: TrainConfig, policy, optimizer=None, scheduler=None, iteration: int = 0,
                    extra: dict | None = None) -> None:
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
    """Load a checkpoint written by `save_checkpoint`; a missing, corrupt or foreign
    file raises ValueError naming the path. `config` comes back as a TrainConfig."""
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
    """The policy of a checkpoint, in eval mode, with the config it was trained with."""
    payload = load_checkpoint(path)
    cfg = payload["config"]
    policy = policy_for(cfg)
    try:
        policy.load_state_dict(payload["model"])
    except RuntimeError as exc:
        raise ValueError(f"checkpoint {path!r} does not match the policy architecture: {exc}") from None
    policy.eval()
    return policy, cfg
