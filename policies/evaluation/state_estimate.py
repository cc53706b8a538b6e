"""What state the policy is fed in evaluation: the state estimate the rollout uses (for
the odometry comparison of the paper's Fig. 5, see `policies.evaluation.odometry`).

Velocity inputs (`VELOCITY_INPUTS`, `taichi-quad eval --velocity-input`):
- `true`: the true position (in the target v_set = goal - p, clipped) and velocity
  (a motion-capture system; the default of a policy trained with velocity input);
- `drift`: a drifting estimate of both, the VIO-like model below (same policies);
- `none`: odometry-free, for a policy trained without velocity input (its default): no
  velocity, and the target vector frozen at goal - p_0, its value at the start, so no
  position either; the yaw follows the frozen target. Training turns the frozen target
  by a per-episode drift rate (`TrainConfig.yaw_drift_deg_per_s`) as a regulariser;
  the evaluation does not: its attitude estimate is exact.

The drift model (`DriftModel`), per episode b and control step k of period dt:
  scale error      s_b ~ N(0, sigma_s^2)                        (one per episode, all axes)
  bias random walk beta_0 = 0, beta_{k+1} = beta_k + sigma_b sqrt(dt) xi_k, xi_k ~ N(0, I_3)
                   so Var(beta_k) = sigma_b^2 k dt per axis (linear in time)
  fed velocity     v^_k = (1 + s_b) v_k + beta_k
  fed position     p^_k = p_k + e_k, e_0 = 0, e_{k+1} = e_k + (v^_k - v_k) dt
                   (the position estimate integrates the velocity estimate)
The draws come from a generator seeded by the evaluation seed (`policies.seeds.VELOCITY_DRIFT`), so
an episode's drift is the same at every speed and run, and independent of its depth noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..rollout import Observer
from ..seeds import VELOCITY_DRIFT, derived_generator

VELOCITY_INPUTS = ("true", "drift", "none")
BIAS_WALK_STD = 0.1
"""sigma_b (m/s/sqrt(s)): the velocity bias' random-walk intensity."""
SCALE_STD = 0.05
"""sigma_s: std of the per-episode velocity scale error."""


@dataclass(frozen=True)
class DriftModel:
    """The VIO-like velocity estimate's parameters (module docstring)."""
    bias_walk_std: float = BIAS_WALK_STD
    scale_std: float = SCALE_STD

    def __post_init__(self) -> None:
        for name in ("bias_walk_std", "scale_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"DriftModel.{name} must be a finite number >= 0, got {value!r}")


def drift_generator(seed: int) -> torch.Generator:
    return derived_generator(VELOCITY_DRIFT, int(seed))


def draw_scale_error(model: DriftModel, batch_size: int, generator: torch.Generator) -> torch.Tensor:
    """s [B] ~ N(0, sigma_s^2)."""
    return model.scale_std * torch.randn(batch_size, generator=generator, dtype=torch.float64)


def bias_step(bias: torch.Tensor, model: DriftModel, dt: float, generator: torch.Generator) -> torch.Tensor:
    """beta_{k+1} = beta_k + sigma_b sqrt(dt) xi_k, xi_k ~ N(0, I_3); bias [B, 3] float64."""
    xi = torch.randn(bias.shape, generator=generator, dtype=torch.float64).to(bias.device)
    return bias + model.bias_walk_std * math.sqrt(dt) * xi


class DriftingOdometry:
    """The rollout's `odometry(p, v, k) -> (p^, v^)` hook of the drift model for one batch
    of episodes; keeps v^_k - v_k of every step in `velocity_error` ([B, 3] each)."""

    def __init__(self, model: DriftModel, batch_size: int, dt: float, generator: torch.Generator):
        self.model, self.dt, self.generator = model, float(dt), generator
        self.scale_error = draw_scale_error(model, batch_size, generator)
        self.bias = torch.zeros(batch_size, 3, dtype=torch.float64)
        self.position_error = torch.zeros(batch_size, 3, dtype=torch.float64)
        self.velocity_error: list[torch.Tensor] = []
        self.steps = 0

    def __call__(self, p: torch.Tensor, v: torch.Tensor, k: int):
        if k != self.steps:
            raise ValueError(f"DriftingOdometry is called once per step in order: expected step {self.steps}, got {k}")
        v64 = v.detach().to(torch.float64)
        if self.bias.device != v64.device:  # the drift lives where the state does (drawn on the CPU)
            self.scale_error, self.bias = self.scale_error.to(v64.device), self.bias.to(v64.device)
            self.position_error = self.position_error.to(v64.device)
        error = self.scale_error[:, None] * v64 + self.bias                  # v^_k - v_k
        p_fed = p.detach() + self.position_error.to(p.dtype)
        self.velocity_error.append(error.to(v.dtype))
        self.position_error = self.position_error + error * self.dt           # e_{k+1}
        self.bias = bias_step(self.bias, self.model, self.dt, self.generator)  # beta_{k+1}
        self.steps += 1
        return p_fed, (v64 + error).to(v.dtype)

    def errors(self) -> torch.Tensor:
        """v^ - v of every step so far, [T, B, 3], on the CPU (as the evaluator's trajectory)."""
        return torch.stack(self.velocity_error).cpu()


def resolve_velocity_input(use_velocity: bool, velocity_input: str | None) -> str:
    """The velocity input to fly a policy with: `velocity_input`, or its default (true for
    a policy trained with velocity input, none without); ValueError (one line) when the
    policy cannot fly with it."""
    if velocity_input is None:
        return "true" if use_velocity else "none"
    if velocity_input not in VELOCITY_INPUTS:
        raise ValueError(f"velocity input must be one of {', '.join(VELOCITY_INPUTS)}, got {velocity_input!r}")
    if use_velocity and velocity_input == "none":
        raise ValueError("velocity input none needs a policy trained without velocity input (the odometry-free "
                         "preset); this one was trained with it: use true or drift")
    if not use_velocity and velocity_input != "none":
        raise ValueError(f"velocity input {velocity_input} needs a policy trained with velocity input; this one is "
                         "odometry-free (trained without it) and flies only with none")
    return velocity_input


def observer_for(velocity_input: str, batch_size: int, dt: float, seed: int,
                 drift: DriftModel | None = None) -> Observer:
    """The rollout's `Observer` of a resolved velocity input: true, the default; drift, a
    `DriftingOdometry` of `drift` (default `DriftModel()`) for one batch; none, the
    frozen target."""
    if velocity_input == "drift":
        return Observer(odometry=DriftingOdometry(drift or DriftModel(), batch_size, dt, drift_generator(seed)))
    return Observer(frozen_target=velocity_input == "none")


def velocity_input_of(observer: Observer) -> str:
    """The velocity input an observer feeds: none with the frozen target, drift with an
    odometry hook, else true."""
    return "none" if observer.frozen_target else "drift" if observer.odometry is not None else "true"
