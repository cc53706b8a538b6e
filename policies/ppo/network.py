"""The PPO baseline's networks in plain torch: the CRNN's convolutional stem and state
projection (`CRNNFeatures`, the features both the actor's and the critic's heads read)
and `PPOActor`, the deterministic actor in the interface `policies.rollout` flies, so
that `taichi-quad eval` evaluates a PPO checkpoint like a BPTT one."""
from __future__ import annotations

import torch
from torch import nn

from ..network import ACTION_DIM, FEATURE_DIM, LEAKY_SLOPE, DepthStem, init_weights, unallocated
from ..observation import depth_input_hw, state_dim


class CRNNFeatures(nn.Module):
    """LeakyReLU(stem(depth) + W state): the CRNN's input to its GRU, without the GRU
    (`policies.network.CRNNPolicy`: the same stem, projection and activation)."""

    def __init__(self, use_velocity: bool, first_stride: int, input_hw: tuple[int, int]):
        super().__init__()
        self.stem = DepthStem(first_stride, tuple(input_hw))
        self.state_proj = nn.Linear(state_dim(use_velocity), FEATURE_DIM, bias=False)
        self.activation = nn.LeakyReLU(LEAKY_SLOPE)

    def forward(self, depth: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.combine(self.stem(depth), state)

    def combine(self, depth_feature: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.activation(depth_feature + self.state_proj(state))


HEAD_ACTIVATION = nn.Tanh
"""Activation of the heads' hidden layer (Stable-Baselines3's default)."""


def head(hidden: int, out: int) -> nn.Sequential:
    """One hidden layer and a linear output: SB3's `mlp_extractor.policy_net` and `action_net`."""
    return nn.Sequential(nn.Linear(FEATURE_DIM, hidden), HEAD_ACTIVATION(), nn.Linear(hidden, out))


class PPOActor(nn.Module):
    """The PPO policy's mean action as a `CRNNPolicy` look-alike: `encode_depth`,
    `recurrent_step` (no recurrence: the hidden state passes through unchanged) and
    `initial_hidden`. `recurrent_step` returns (command, zero velocity estimate, hidden),
    so the rollout's command a_pred - v_pred is the PPO action itself."""

    def __init__(self, use_velocity: bool = True, first_stride: int = 2, input_hw: tuple[int, int] = (12, 16),
                 hidden: int = FEATURE_DIM, generator: torch.Generator | None = None):
        super().__init__()
        self.use_velocity = use_velocity
        with unallocated(generator):   # no generator: torch's global RNG, as every torch module
            self.features = CRNNFeatures(use_velocity, first_stride, input_hw)
            self.policy_head = head(hidden, ACTION_DIM)
        if generator is not None:
            init_weights(self.to_empty(device="cpu"), generator)

    def initial_hidden(self, batch_size: int) -> torch.Tensor:
        return torch.zeros(batch_size, 1)

    def encode_depth(self, depth_input: torch.Tensor) -> torch.Tensor:
        return self.features.stem(depth_input)

    def recurrent_step(self, depth_feature, state, hidden):
        command = self.policy_head(self.features.combine(depth_feature, state.to(depth_feature.dtype)))
        return command, torch.zeros_like(command), hidden

    def forward(self, depth_input, state, hidden):
        return self.recurrent_step(self.encode_depth(depth_input), state, hidden)


def actor_for(cfg, ppo, generator: torch.Generator | None = None) -> PPOActor:
    """The PPOActor of a TrainConfig (observation sizes) and a PPOConfig (head width),
    its initial weights drawn from `generator`."""
    return PPOActor(use_velocity=cfg.use_velocity, first_stride=cfg.first_stride,
                    input_hw=depth_input_hw(cfg.sim), hidden=ppo.hidden, generator=generator)
