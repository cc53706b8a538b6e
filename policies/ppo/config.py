"""`PPOConfig`: the PPO baseline's hyperparameters (paper Table S2 where it gives them).

Everything the two methods share (environments per batch, time steps per rollout and
episode, seed, simulator, the loss weights behind the reward) is the `TrainConfig` the
run also holds: parallel environments = `TrainConfig.batch_size`, N = `TrainConfig.horizon`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from taichi_quad.options import ConfigError, check_config, option


@dataclass
class PPOConfig:
    """Table S2: AdamW with weight decay 0.01, gamma 0.99, GAE lambda 0.95, clip range
    0.2, entropy coefficient 0.001, 5 epochs per rollout, the minibatch = the whole
    rollout (38 400 = 256 environments x 150 steps)."""
    total_steps: int = option(480_000_000, low=1, high=1e15)
    """Simulated environment steps of the run (Table S2: 12 500 iterations x 38 400)."""
    gamma: float = option(0.99, low=0, low_open=True, high=1)
    gae_lambda: float = option(0.95, low=0, low_open=True, high=1)
    clip_range: float = option(0.2, low=0, low_open=True, high=10)
    ent_coef: float = option(0.001, low=0, high=100)
    n_epochs: int = option(5, low=1, high=10_000)
    weight_decay: float = option(0.01, low=0, high=1)
    minibatches: int = option(1, low=1, high=1 << 30)
    """PPO's minibatches per epoch; 1: the whole rollout (Table S2)."""
    lr: float = option(3e-4, low=0, low_open=True, high=10)
    """PPO's AdamW learning rate (not in Table S2: Stable-Baselines3's default)."""
    hidden: int = option(192, low=1, high=65536)
    """Width of the one hidden layer of the actor's and of the critic's head."""
    goal_radius: float = option(1.0, low=0, low_open=True, high=1000, unit="m")
    """An episode ends on arrival within this distance (m) of its goal."""
    normalize_reward: bool = True
    """Learn from the reward divided by the running std of the discounted return
    (Stable-Baselines3's `VecNormalize`, rewards only, no clipping; Table S2 does not say).
    The crash penalty makes returns span two orders of magnitude: without the scaling
    the critic explained none of the return (explained variance 0 over 4M steps in the
    first comparison run). Logged rewards and the evaluation stay unscaled."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, rollout_steps: int | None = None) -> None:
        """ConfigError (a ValueError) naming the first field its table refuses; with
        `rollout_steps` (batch_size x horizon) also that the minibatches divide the rollout."""
        check_config(self)
        if rollout_steps is not None and rollout_steps % self.minibatches:
            raise ConfigError("PPOConfig", "minibatches", self.minibatches,
                              f"must divide the rollout's {rollout_steps} samples (batch_size x horizon)")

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
