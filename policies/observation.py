"""The observation and action contract between `QuadEnv` and the policy.

Observation at step k (all built from the environment's state):
- depth input `[B, 12, 16]`: the 64x48 depth image seen by the camera (pitched up by
  `SimConfig.camera_pitch_deg`), normalised `3 / clamp(depth, 0.3, 24) - 0.6`, noised
  (std `depth_noise_std`), max-pooled 4x4. No gradient.
- state vector `[B, 10]` (`[B, 7]` odometry-free), in the yaw-aligned frame Y (forward
  = the body's forward axis made horizontal, left, world up):
  target velocity v_set (3, towards the goal, |v_set| = min(|goal - p|, max_speed), no
  gradient), body up axis (3), margin r_q (1), velocity (3, omitted odometry-free).
Action: the policy's head gives a net acceleration command c in Y; the environment
receives the thrust acceleration u = Y c - g = Y c + (0, 0, 9.80665) (world frame).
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


def target_velocity(p: torch.Tensor, goal: torch.Tensor, max_speed: torch.Tensor) -> torch.Tensor:
    """v_set: towards the goal, magnitude min(|goal - p|, max_speed); no gradient.
    p [..., B, 3], goal [B, 3], max_speed [B]."""
    with torch.no_grad():
        to_goal = goal - p
        dist = to_goal.norm(dim=-1, keepdim=True)
        return to_goal / dist.clamp(min=1e-6) * torch.minimum(dist, max_speed[..., None])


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


def policy_state(env, frame: torch.Tensor, max_speed: torch.Tensor, margin: torch.Tensor,
                 use_velocity: bool) -> torch.Tensor:
    v_set = target_velocity(env.p, env.goal, max_speed)
    parts = [to_frame(frame, v_set), to_frame(frame, env.R[:, :, 2]), margin[:, None]]
    if use_velocity:
        parts.append(to_frame(frame, env.v))
    return torch.cat(parts, dim=1)


def thrust_action(frame: torch.Tensor, acceleration_command: torch.Tensor, gravity: float) -> torch.Tensor:
    """u = Y c + (0, 0, g): the environment's action from the head's output."""
    u = from_frame(frame, acceleration_command)
    return (u + torch.tensor([0.0, 0.0, gravity], dtype=u.dtype)).contiguous()
