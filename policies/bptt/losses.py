"""The paper's physics-driven objective (Method, "Training environment and
physics-driven objective function"): one function per term, and `loss_terms`, their
weighted sum over a rollout (the weights are TrainConfig fields).

All trajectories are time-major: `[T, B, ...]`. Each term returns `[B]` (the
per-environment mean over time) so the trainer can report per-environment numbers.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..observation import target_velocity
from ..rollout import Trajectory
from .config import TrainConfig

BARRIER_BETA1 = 2.5
"""beta_1, scale of the softplus barrier."""
BARRIER_BETA2 = 32.0
"""beta_2, sharpness of the softplus barrier (1/m)."""
AVERAGE_WINDOW_S = 2.0
"""The velocity term compares the target with a 2 s moving average of velocity."""


def moving_average(v: torch.Tensor, window: int) -> torch.Tensor:
    """v_bar_k = mean(v_{k-window+1} .. v_k), over the steps available at the start."""
    csum = torch.cumsum(v, dim=0)
    shifted = torch.cat([torch.zeros_like(csum[:window]), csum[:-window]], dim=0)[: v.shape[0]]
    count = torch.arange(1, v.shape[0] + 1, dtype=v.dtype).clamp(max=window)
    return (csum - shifted) / count.view(-1, *([1] * (v.dim() - 1)))


# L_v = 1/T sum_k SmoothL1(|v_set_k - v_bar_k|, 0)
def velocity_loss(v: torch.Tensor, v_set: torch.Tensor, dt: float) -> torch.Tensor:
    window = max(1, round(AVERAGE_WINDOW_S / dt))
    error = (v_set.detach() - moving_average(v, window)).norm(dim=-1)
    return F.smooth_l1_loss(error, torch.zeros_like(error), reduction="none").mean(0)


# L_c = 1/T sum_k v_c max(1 - (d - r), 0)^2 + beta_1 ln(1 + e^{-beta_2 (d - r)})
def obstacle_loss(clearance: torch.Tensor, approach_speed: torch.Tensor,
                  approach_speed_min: float = 0.0, split_weights: tuple | None = None) -> torch.Tensor:
    """`clearance [T, B]` = d - r_q (distance to the nearest obstacle minus the drone's
    radius/margin), `approach_speed [T, B]` = v_c (no gradient), clamped below at
    `approach_speed_min` (paper 0; the published code 1). `split_weights = (w_q, w_s)`
    gives the published code's variant: w_q * quadratic + w_s * softplus."""
    v_c = approach_speed.detach().clamp(min=approach_speed_min)
    quadratic = v_c * F.relu(1.0 - clearance) ** 2
    barrier = BARRIER_BETA1 * F.softplus(-BARRIER_BETA2 * clearance)
    if split_weights is not None:
        return (split_weights[0] * quadratic + split_weights[1] * barrier).mean(0)
    return (quadratic + barrier).mean(0)


# L_a = 1/T sum_k |a_k|^2
def acceleration_loss(a: torch.Tensor) -> torch.Tensor:
    return (a ** 2).sum(-1).mean(0)


# L_j = 1/(T-1) sum_k |(a_k - a_{k+1}) / dt|^2
def jerk_loss(a: torch.Tensor, dt: float) -> torch.Tensor:
    return (((a[1:] - a[:-1]) / dt) ** 2).sum(-1).mean(0)


# Odometry-free variant: MSE of the velocity estimate against the true velocity.
def velocity_estimate_loss(v_estimate: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return ((v_estimate - v.detach()) ** 2).sum(-1).mean(0)


def loss_terms(cfg: TrainConfig, traj: Trajectory) -> dict[str, torch.Tensor]:
    """Every term of the objective (mean over environments) and under "loss" their sum
    weighted by `cfg.loss_weights()`:
    L = lambda_v L_v + lambda_c L_c + lambda_a L_a + lambda_j L_j (+ lambda_vest L_vest)."""
    dt = cfg.sim.dt
    v_set = target_velocity(traj.p, traj.goal, traj.max_speed)
    clearance = traj.distance - traj.margin[None, :]
    split = cfg.obstacle_split_weights if cfg.split_obstacle_loss else None
    terms = {
        "loss_velocity": velocity_loss(traj.v, v_set, dt).mean(),
        "loss_obstacle": obstacle_loss(clearance, traj.approach_speed, cfg.approach_speed_min, split).mean(),
        "loss_acceleration": acceleration_loss(traj.a).mean(),
        "loss_jerk": jerk_loss(traj.a, dt).mean(),
        "loss_velocity_estimate": velocity_estimate_loss(traj.v_estimate, traj.v).mean(),
    }
    terms["loss"] = sum(weight * terms[name] for name, weight in cfg.loss_weights().items())
    return terms
