"""`PPOConfig`: the PPO baseline's hyperparameters (paper Table S2 where it gives them).

Everything the two methods share (environments per batch, time steps per rollout and
episode, seed, simulator, the loss weights behind the reward) is the `TrainConfig` the
run also holds: parallel environments = `TrainConfig.batch_size`, N = `TrainConfig.horizon`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass
class PPOConfig:
    """Table S2: AdamW with weight decay 0.01, gamma 0.99, GAE lambda 0.95, clip range
    0.2, entropy coefficient 0.001, 5 epochs per rollout, the minibatch = the whole
    rollout (38 400 = 256 environments x 150 steps)."""
    total_steps: int = 480_000_000
    """Simulated environment steps of the run (Table S2: 12 500 iterations x 38 400)."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.001
    n_epochs: int = 5
    weight_decay: float = 0.01
    minibatches: int = 1
    """Minibatches per epoch; 1: the whole rollout (Table S2)."""
    lr: float = 3e-4
    """Not in Table S2: Stable-Baselines3's default."""
    hidden: int = 192
    """Width of the one hidden layer of the actor's and of the critic's head."""
    goal_radius: float = 1.0
    """An episode ends on arrival within this distance (m) of its goal."""
    normalize_reward: bool = True
    """Learn from the reward divided by the running std of the discounted return
    (Stable-Baselines3's `VecNormalize`, rewards only, no clipping; Table S2 does not say).
    The crash penalty makes returns span two orders of magnitude: without the scaling
    the critic explained none of the return (explained variance 0 over 4M steps in the
    first comparison run). Logged rewards and the evaluation stay unscaled."""

    def validate(self, rollout_steps: int | None = None) -> None:
        """Range checks; with `rollout_steps` (batch_size x horizon) also that the
        minibatches divide the rollout."""
        def bad(name, why):
            return ValueError(f"PPOConfig.{name} = {getattr(self, name)!r}: {why}")
        for name in ("total_steps", "n_epochs", "minibatches", "hidden"):
            if getattr(self, name) < 1:
                raise bad(name, "must be >= 1")
        for name in ("gamma", "gae_lambda"):
            if not 0 < getattr(self, name) <= 1:
                raise bad(name, "must be in (0, 1]")
        for name in ("clip_range", "lr", "goal_radius"):
            if getattr(self, name) <= 0:
                raise bad(name, "must be > 0")
        if self.ent_coef < 0 or self.weight_decay < 0:
            raise bad("ent_coef" if self.ent_coef < 0 else "weight_decay", "must be >= 0")
        if rollout_steps is not None and rollout_steps % self.minibatches:
            raise bad("minibatches", f"must divide the rollout's {rollout_steps} samples (batch_size x horizon)")

    def replace(self, **changes) -> PPOConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PPOConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown PPOConfig fields: {sorted(unknown)}")
        return cls(**d)
