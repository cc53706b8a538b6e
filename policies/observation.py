"""The observation and action contract between `QuadEnv` and the policy.

Observation at step k (all built from the environment's state):
- depth input `[B, 12, 16]`: the 64x48 depth image of the previous state x_{k-1} (the
  published timing; `depth_timing="same"`: of x_k) seen by the camera (pitched up by
  `SimConfig.camera_pitch_deg`), normalised `3 / clamp(depth, 0.3, 24) - 0.6`, noised
  (std `depth_noise_std`), max-pooled 4x4. No gradient.
- state vector `[B, 10]` (`[B, 7]` odometry-free), vectors in the yaw-aligned frame Y
  (forward = the body's forward axis made horizontal, left, world up):
  target velocity v_set (3, towards the goal, |v_set| = min(|goal - p|, max_speed), or
  the drifting target of the odometry-free variant; no gradient), the body's up axis
  (3), margin r_q (1), velocity (3, omitted odometry-free).
Action: the policy's head gives a_pred and v_pred in Y; the command is the net
acceleration c = a_pred - v_pred, and the environment receives the thrust acceleration
u = Y c - g = Y c + (0, 0, 9.80665) (world frame).
"""
from __future__ import annotations

import torch

from taichi_quad.render import POLICY_POOL


def depth_input_hw(sim) -> tuple[int, int]:
    """(height, width) of the policy's depth input for a SimConfig's camera: the image
    max-pooled POLICY_POOL x POLICY_POOL (64x48 -> 16x12)."""
    return sim.depth_height // POLICY_POOL, sim.depth_width // POLICY_POOL


def state_dim(use_velocity: bool) -> int:
    """target velocity (3) + up axis (3) + margin (1) [+ velocity (3)]."""
    return 10 if use_velocity else 7


def clip_speed(target: torch.Tensor, max_speed: torch.Tensor) -> torch.Tensor:
    """The target vector [..., B, 3] with its norm clipped to max_speed [B]; no gradient."""
    with torch.no_grad():
        norm = target.norm(dim=-1, keepdim=True)
        return target / norm.clamp(min=1e-6) * torch.minimum(norm, max_speed[..., None])


def target_velocity(p: torch.Tensor, goal: torch.Tensor, max_speed: torch.Tensor) -> torch.Tensor:
    """v_set: towards the goal, magnitude min(|goal - p|, max_speed); no gradient.
    p [..., B, 3], goal [B, 3], max_speed [B]."""
    return clip_speed(goal - p.detach(), max_speed)


def yaw_frame(R: torch.Tensor) -> torch.Tensor:
    """[B, 3, 3] with columns: horizontal forward, left, world up (no gradient)."""
    R = R.detach()
    forward = R[:, :, 0].clone()
    forward[:, 2] = 0
    norm = forward.norm(dim=1, keepdim=True)
    fallback = torch.zeros_like(forward)
    fallback[:, 0] = 1
    forward = torch.where(norm > 1e-6, forward / norm.clamp(min=1e-6), fallback)
    up = torch.zeros_like(forward)
    up[:, 2] = 1
    return torch.stack([forward, torch.cross(up, forward, dim=1), up], dim=2)


def to_frame(frame: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """World vectors [B, 3] -> coordinates in `frame` [B, 3, 3]."""
    return torch.einsum("bji,bj->bi", frame, x)


def from_frame(frame: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return torch.einsum("bij,bj->bi", frame, x)


def policy_state(env, frame: torch.Tensor, v_set: torch.Tensor, margin: torch.Tensor,
                 use_velocity: bool) -> torch.Tensor:
    """The state vector [B, 10] ([B, 7] odometry-free): v_set in Y (3), the body's up
    axis in Y (3), the margin r_q (1), the velocity in Y (3, with odometry). The published
    code gives the third row of R (world up in body axes) instead: the same tilt in the
    body's axes; here every vector of the state is in the one frame Y."""
    parts = [to_frame(frame, v_set), to_frame(frame, env.R[:, :, 2]), margin[:, None].to(frame.dtype)]
    if use_velocity:
        parts.append(to_frame(frame, env.v))
    return torch.cat(parts, dim=1)


def thrust_action(frame: torch.Tensor, acceleration_command: torch.Tensor, gravity: float) -> torch.Tensor:
    """u = Y c + (0, 0, g): the environment's action from the head's output."""
    u = from_frame(frame, acceleration_command)
    return (u + torch.tensor([0.0, 0.0, gravity], dtype=u.dtype, device=u.device)).contiguous()
