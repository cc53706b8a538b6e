"""The paper's CRNN policy (Method, "Network architecture")."""
from __future__ import annotations

import contextlib
import math

import torch
from torch import nn

from .observation import depth_input_hw, state_dim

FEATURE_DIM = 192
"""Width of the image feature, the state projection and the GRU (paper: 192)."""
LEAKY_SLOPE = 0.05
HEAD_INIT_SCALE = 0.01
"""The published code scales the head's initial weights by 0.01: the first commands
are close to hover."""
STATE_PROJ_INIT_SCALE = 0.5
"""The published code's state projection (`v_proj`, with a bias) has its initial weights
scaled by 0.5."""
ACTION_DIM = 3
VELOCITY_ESTIMATE_DIM = 3


class DepthStem(nn.Module):
    """conv 32(k2) - 64(k3) - 128(k3), LeakyReLU(0.05), flatten, linear to 192.
    `first_stride` 2 follows the published code (the paper states stride 1). `input_hw`:
    the depth input's (height, width), from the observation contract."""

    def __init__(self, first_stride: int = 2, input_hw: tuple[int, int] = (12, 16)):
        super().__init__()
        h, w = input_hw
        if (h - 2) // first_stride + 1 < 5 or (w - 2) // first_stride + 1 < 5:
            raise ValueError(f"depth input {h}x{w} is too small for the stem with first stride {first_stride} "
                             "(the two 3x3 convolutions need at least 5x5 after the first)")
        h, w = (h - 2) // first_stride + 1, (w - 2) // first_stride + 1
        h, w = h - 4, w - 4
        self.layers = nn.Sequential(
            nn.Conv2d(1, 32, 2, stride=first_stride, bias=False), nn.LeakyReLU(LEAKY_SLOPE),
            nn.Conv2d(32, 64, 3, bias=False), nn.LeakyReLU(LEAKY_SLOPE),
            nn.Conv2d(64, 128, 3, bias=False), nn.LeakyReLU(LEAKY_SLOPE),
            nn.Flatten(), nn.Linear(128 * h * w, FEATURE_DIM, bias=False))

    def forward(self, depth_input: torch.Tensor) -> torch.Tensor:
        """`depth_input [N, H, W]` -> features `[N, 192]`."""
        return self.layers(depth_input.unsqueeze(1))


class CRNNPolicy(nn.Module):
    """Depth stem + state projection (with a bias, weights x 0.5 at init, as the code's
    `v_proj`), summed, into a GRU cell; a linear head gives the net acceleration command
    (3) and a velocity estimate (3), both in the yaw-aligned frame. `policies.rollout`
    turns them into the environment's world-frame action."""

    def __init__(self, use_velocity: bool = True, first_stride: int = 2, input_hw: tuple[int, int] = (12, 16),
                 generator: torch.Generator | None = None):
        """`generator`: draw the initial weights from it (`init_weights`); None: from
        torch's global RNG, as every torch module does."""
        super().__init__()
        self.use_velocity = use_velocity
        self.first_stride = first_stride
        self.input_hw = tuple(input_hw)
        with unallocated(generator):
            self.stem = DepthStem(first_stride, self.input_hw)
            self.state_proj = nn.Linear(state_dim(use_velocity), FEATURE_DIM)
            self.gru = nn.GRUCell(FEATURE_DIM, FEATURE_DIM)
            self.head = nn.Linear(FEATURE_DIM, ACTION_DIM + VELOCITY_ESTIMATE_DIM, bias=False)
        if generator is not None:
            init_weights(self.to_empty(device="cpu"), generator)
        with torch.no_grad():
            self.state_proj.weight.mul_(STATE_PROJ_INIT_SCALE)
            self.head.weight.mul_(HEAD_INIT_SCALE)
        self.activation = nn.LeakyReLU(LEAKY_SLOPE)
        self.register_load_state_dict_pre_hook(_zero_state_proj_bias_if_missing)

    def initial_hidden(self, batch_size: int) -> torch.Tensor:
        """The GRU's zero state [B, 192], on the policy's device."""
        return torch.zeros(batch_size, FEATURE_DIM, device=self.head.weight.device)

    def encode_depth(self, depth_input: torch.Tensor) -> torch.Tensor:
        return self.stem(depth_input)

    def recurrent_step(self, depth_feature: torch.Tensor, state: torch.Tensor,
                       hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (acceleration command [B, 3], velocity estimate [B, 3], new hidden [B, 192]),
        both outputs in the yaw-aligned frame."""
        x = self.activation(depth_feature + self.state_proj(state))
        hidden = self.gru(x, hidden)
        out = self.head(self.activation(hidden))
        return out[:, :ACTION_DIM], out[:, ACTION_DIM:], hidden

    def forward(self, depth_input, state, hidden):
        return self.recurrent_step(self.encode_depth(depth_input), state, hidden)


def unallocated(generator: torch.Generator | None):
    """The context in which a module whose weights `generator` will draw builds its
    layers: on the meta device, so that torch's initialisers draw nothing from the global
    RNG (the module then calls `init_weights(module.to_empty(device="cpu"), generator)`);
    with no generator, no change."""
    return torch.device("meta") if generator is not None else contextlib.nullcontext()


@torch.no_grad()
def init_weights(module: nn.Module, generator: torch.Generator) -> nn.Module:
    """Draw again, from `generator`, every initial weight of `module`'s linear,
    convolutional and GRU-cell layers, with torch's default initialisers (weights
    U(+-sqrt(6 / ((1 + 5) fan_in))), biases U(+-1/sqrt(fan_in)), GRU U(+-1/sqrt(hidden)))
    and in the order the layers were built: the same weights as building `module` after
    `torch.manual_seed(s)` when `generator` is seeded with s, without touching torch's
    global RNG."""
    for layer in module.modules():
        if isinstance(layer, (nn.Linear, nn.Conv2d)):
            nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
            if layer.bias is not None:
                bound = 1.0 / math.sqrt(layer.weight[0].numel()) if layer.weight[0].numel() > 0 else 0.0
                nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
        elif isinstance(layer, nn.GRUCell):
            std = 1.0 / math.sqrt(layer.hidden_size) if layer.hidden_size > 0 else 0.0
            for weight in layer.parameters():
                nn.init.uniform_(weight, -std, std, generator=generator)
    return module


def _zero_state_proj_bias_if_missing(module, state_dict, prefix, *args) -> None:
    """Checkpoints written before the state projection had its bias (taichi-quad 0.1)
    load with a zero bias: the same policy."""
    weight, bias = prefix + "state_proj.weight", prefix + "state_proj.bias"
    if weight in state_dict and bias not in state_dict:
        state_dict[bias] = state_dict[weight].new_zeros(state_dict[weight].shape[0])


def policy_for(cfg, generator: torch.Generator | None = None) -> CRNNPolicy:
    """The CRNN a TrainConfig describes: its state and depth-input sizes come from the
    observation contract of `cfg.sim`'s camera; initial weights from `generator`."""
    return CRNNPolicy(use_velocity=cfg.use_velocity, first_stride=cfg.first_stride,
                      input_hw=depth_input_hw(cfg.sim), generator=generator)
