"""The paper's physics-driven objective (Method, "Training environment and
physics-driven objective function"): one function per term, and `loss_terms`, their
weighted sum over a rollout (the weights are TrainConfig fields).

All trajectories are time-major: `[T, B, ...]`. Each term returns `[B]` (the
per-environment mean over time) so the trainer can report per-environment numbers.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..config import TrainConfig
from ..rollout import Trajectory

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
    count = torch.arange(1, v.shape[0] + 1, dtype=v.dtype, device=v.device).clamp(max=window)
    return (csum - shifted) / count.view(-1, *([1] * (v.dim() - 1)))


def forward_average(v: torch.Tensor, window: int) -> torch.Tensor:
    """v_bar_j = mean(v_{j+1} .. v_{j+window}) for j = 0 .. T - window - 1 ([T - window, ...])."""
    csum = torch.cumsum(v, dim=0)
    return (csum[window:] - csum[:-window]) / window


def average_window(dt: float, horizon: int) -> int:
    """Steps in the 2 s average (30 at 15 Hz), shortened to fit a short horizon."""
    return max(1, min(round(AVERAGE_WINDOW_S / dt), horizon - 1))


# L_v = mean_j SmoothL1(|v_set_j - v_bar_j|, 0), v_bar the 2 s average of the velocity.
def velocity_loss(v: torch.Tensor, v_set: torch.Tensor, dt: float, window: str = "forward") -> torch.Tensor:
    """The paper asks for a 2 s moving average and does not say where the window sits.
    "forward" (published code): v_bar_j averages the next 30 steps, compared with the
    target of step j + 1 (T - 30 terms); "trailing": the last 30 steps, compared with
    the target of the same step (T terms)."""
    steps = average_window(dt, v.shape[0])
    if window == "forward":
        error = (v_set.detach()[1:v.shape[0] - steps + 1] - forward_average(v, steps)).norm(dim=-1)
    elif window == "trailing":
        error = (v_set.detach() - moving_average(v, steps)).norm(dim=-1)
    else:
        raise ValueError(f"window must be 'forward' or 'trailing', got {window!r}")
    return F.smooth_l1_loss(error, torch.zeros_like(error), reduction="none").mean(0)


def _time_mean(x: torch.Tensor) -> torch.Tensor:
    """[T, B, ...] -> [B]: the mean over every axis but the environments'."""
    return x.transpose(0, 1).reshape(x.shape[1], -1).mean(1)


# Clearance and collision parts of the avoidance term, each weighted by the approach speed:
#   clearance = mean v_c max(1 - (d - r), 0)^2,   collision = mean v_c ln(1 + e^{-beta_2 (d - r)})
def clearance_loss(clearance: torch.Tensor, approach_speed: torch.Tensor) -> torch.Tensor:
    return _time_mean(approach_speed.detach() * F.relu(1.0 - clearance) ** 2)


def collision_loss(clearance: torch.Tensor, approach_speed: torch.Tensor) -> torch.Tensor:
    return _time_mean(approach_speed.detach() * F.softplus(-BARRIER_BETA2 * clearance))


# L_c = mean v_c (max(1 - (d - r), 0)^2 + beta_1 ln(1 + e^{-beta_2 (d - r)}))   (paper prose)
def obstacle_loss(clearance: torch.Tensor, approach_speed: torch.Tensor,
                  approach_speed_min: float = 0.0) -> torch.Tensor:
    """`clearance [T, B, ...]` = d - r_q (distance to the nearest obstacle minus the
    drone's radius/margin), `approach_speed` v_c of the same shape (no gradient), clamped
    below at `approach_speed_min` (paper 0: the factor nullifies the penalty of a drone
    that stops or moves away). v_c multiplies both the quadratic and the barrier."""
    v_c = approach_speed.detach().clamp(min=approach_speed_min)
    return clearance_loss(clearance, v_c) + BARRIER_BETA1 * collision_loss(clearance, v_c)


def sample_approach_speed(sample_distance: torch.Tensor, sample_dt: float) -> torch.Tensor:
    """v_c at samples 1 .. S-1 of each step: -(d_i - d_{i-1}) / (dt / (S - 1)) ([T, B, S-1])."""
    d = sample_distance.detach()
    return -(d[..., 1:] - d[..., :-1]) / sample_dt


# L_a = mean_k |u_k|^2
def acceleration_loss(u: torch.Tensor) -> torch.Tensor:
    return (u ** 2).sum(-1).mean(0)


# L_j = mean_k |(u_{k+1} - u_k) / dt|^2
def jerk_loss(u: torch.Tensor, dt: float) -> torch.Tensor:
    return (((u[1:] - u[:-1]) / dt) ** 2).sum(-1).mean(0)


# L_vest = mean_k mean_axes (v_est_k - v_k)^2: the velocity-estimate head against the true
# velocity of the state it observed.
def velocity_estimate_loss(v_estimate: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return ((v_estimate - v.detach()) ** 2).mean(-1).mean(0)


# L_g = mean_k relu(z_k)^2: the published code's ground affinity (world z; the ground
# plane is at z = -1), which its `+` typo adds to every run at weight 1.
def ground_affinity_loss(p: torch.Tensor) -> torch.Tensor:
    return (F.relu(p[..., 2]) ** 2).mean(0)


CODE_APPROACH_SPEED_MIN = 1.0
"""The "code" avoidance form clamps each sample's v_c below at 1 m/s."""


def _term_inputs(cfg: TrainConfig, traj: Trajectory):
    """(clearance c = d - r_q, approach speed v_c, the sequence the smoothness terms act
    on) of a trajectory for the config's avoidance form and smoothness target."""
    margin = traj.margin.to(traj.sample_distance.dtype)
    if cfg.obstacle_loss == "chord":
        clearance = traj.distance - margin[None, :]
        v_c = traj.approach_speed.clamp(min=cfg.approach_speed_min)
    else:
        clearance = traj.sample_distance[..., 1:] - margin[None, :, None]
        v_c = sample_approach_speed(traj.sample_distance, traj.sample_dt)
        v_c = v_c.clamp(min=CODE_APPROACH_SPEED_MIN if cfg.obstacle_loss == "code" else cfg.approach_speed_min)
    smooth = traj.command if cfg.smoothness_on == "command" else traj.a
    return clearance, v_c, smooth


def loss_terms(cfg: TrainConfig, traj: Trajectory) -> dict[str, torch.Tensor]:
    """Every term of the objective (mean over environments) and under "loss" their sum
    weighted by `cfg.loss_weights()`:
        L = lambda_v L_v + lambda_c L_c + lambda_a L_a + lambda_j L_j + lambda_vest L_vest + lambda_g L_g
    ("paper"/"chord" avoidance), or with w_cl clearance + w_co collision in place of
    lambda_c L_c ("code" avoidance)."""
    dt = cfg.sim.dt
    clearance, v_c, smooth = _term_inputs(cfg, traj)
    terms = {
        "loss_velocity": velocity_loss(traj.v, traj.v_set if traj.v_loss is None else traj.v_loss, dt,
                                       cfg.velocity_window).mean(),
        "loss_obstacle": obstacle_loss(clearance, v_c).mean(),
        "loss_clearance": clearance_loss(clearance, v_c).mean(),
        "loss_collision": collision_loss(clearance, v_c).mean(),
        "loss_acceleration": acceleration_loss(smooth).mean(),
        "loss_jerk": jerk_loss(smooth, dt).mean(),
        "loss_velocity_estimate": velocity_estimate_loss(traj.v_estimate, traj.v_observed).mean(),
        "loss_ground_affinity": ground_affinity_loss(traj.p).mean(),
    }
    terms["loss"] = sum(weight * terms[name] for name, weight in cfg.loss_weights().items())
    return terms


# -- per step: the reward of the PPO baseline -------------------------------------------------
def _per_step(term, *sequences: torch.Tensor) -> torch.Tensor:
    """`term`'s value at every step, [T, B]: each step becomes a one-step sequence of its
    own (time folded into the batch), so the term's mean over time is the value itself."""
    T, B = sequences[0].shape[:2]
    return term(*(x.reshape(1, T * B, *x.shape[2:]) for x in sequences)).reshape(T, B)


def step_loss_terms(cfg: TrainConfig, traj: Trajectory, horizon: int | None = None) -> dict[str, torch.Tensor]:
    """Every term of `loss_terms` per step and environment, by the same term functions:
    "loss_jerk" is [T-1, B] (the difference of steps k-1 and k), every other term [T, B],
    and each term's mean over its steps and environments is `loss_terms`' value. Needs the
    causal velocity average, `velocity_window="trailing"` (the forward window's step j
    depends on the next 30 steps). `horizon`: the episode's length when `traj` holds only
    its first T steps (the velocity window is that of the whole episode; default T)."""
    if cfg.velocity_window != "trailing":
        raise ValueError(f"per-step losses need velocity_window='trailing' (causal), got {cfg.velocity_window!r}")
    dt = cfg.sim.dt
    clearance, v_c, smooth = _term_inputs(cfg, traj)
    v_bar = moving_average(traj.v, average_window(dt, horizon or traj.v.shape[0]))
    pairs = torch.stack([smooth[:-1], smooth[1:]])                       # [2, T-1, B, 3]
    return {
        "loss_velocity": _per_step(lambda v, s: velocity_loss(v, s, dt, "trailing"), v_bar,
                                   traj.v_set if traj.v_loss is None else traj.v_loss),
        "loss_obstacle": _per_step(obstacle_loss, clearance, v_c),
        "loss_clearance": _per_step(clearance_loss, clearance, v_c),
        "loss_collision": _per_step(collision_loss, clearance, v_c),
        "loss_acceleration": _per_step(acceleration_loss, smooth),
        "loss_jerk": jerk_loss(pairs.reshape(2, -1, 3), dt).reshape(pairs.shape[1:3]),
        "loss_velocity_estimate": _per_step(velocity_estimate_loss, traj.v_estimate, traj.v_observed),
        "loss_ground_affinity": _per_step(ground_affinity_loss, traj.p),
    }


def step_loss(cfg: TrainConfig, traj: Trajectory, horizon: int | None = None) -> torch.Tensor:
    """l_k [T, B], the weighted sum of `step_loss_terms` at step k (the jerk of steps k-1
    and k; none at k = 0): the objective's share of step k, which the PPO baseline's
    reward -l_k uses. `loss_terms` is each term's mean weighted by the same weights."""
    terms = step_loss_terms(cfg, traj, horizon)
    terms["loss_jerk"] = torch.cat([torch.zeros_like(terms["loss_velocity"][:1]), terms["loss_jerk"]])
    return sum(weight * terms[name] for name, weight in cfg.loss_weights().items())
