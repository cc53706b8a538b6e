"""A deployable policy step: `Pilot` turns what a flight stack measures into the thrust
acceleration command, keeping the policy's hidden state between calls; no `QuadEnv`.

Frames (docs/deployment.md, "Frames"): world W (x, y horizontal, z up; gravity (0, 0, -g)); body B,
the attitude R [3, 3] whose columns are the body's forward, left and up axes in W;
camera C, the body pitched up by `camera_pitch_deg` about its left axis, looking along
its forward axis (depth = distance along it); yaw-aligned Y, the body's forward axis
made horizontal, left, and world up, in which the network sees its vectors and gives
its outputs.

One step calls the functions the rollout calls for one step (`policies.observation`:
`target_velocity` / `clip_speed`, `yaw_frame`, `policy_state`; `policies.rollout`:
`policy_action`), so that flown from the same observations it gives the evaluator's
commands bit for bit. The depth frame is used as given: the evaluator's policy sees the
image of one step earlier (`TrainConfig.depth_timing` "previous"), which a camera whose
latency is about one control period supplies by itself.
"""
from __future__ import annotations

from types import SimpleNamespace

import torch

from taichi_quad import depth_to_policy_input
from taichi_quad.render import DEPTH_CLAMP

from ..checkpoint import load_policy
from ..network import CRNNPolicy
from ..observation import clip_speed, policy_state, target_velocity, yaw_frame
from ..rollout import policy_action

ROTATION_TOLERANCE = 1e-3
"""An attitude R is a rotation matrix when |R^T R - I| and |det R - 1| stay below this."""


def _vector(name: str, x, shape: tuple, dtype: torch.dtype, allow_inf: bool = False) -> torch.Tensor:
    """`x` as a float tensor of `shape`; ValueError naming `name` otherwise (NaN, and inf
    unless `allow_inf`, included)."""
    try:
        t = torch.as_tensor(x, dtype=dtype)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name} must be an array of numbers (shape {list(shape)}), got {type(x).__name__}") from None
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(t.shape)}")
    if bool(torch.isnan(t).any()) or (not allow_inf and not bool(torch.isfinite(t).all())):
        raise ValueError(f"{name} contains NaN" + ("" if allow_inf else " or inf"))
    return t


def _integer_array(x) -> bool:
    """Whether `x` is a numpy array or tensor of integers or booleans (a depth image in
    millimetres, say, as many depth cameras give it)."""
    dtype = getattr(x, "dtype", None)
    if isinstance(dtype, torch.dtype):
        return not dtype.is_floating_point and not dtype.is_complex
    return dtype is not None and getattr(dtype, "kind", "f") in "iub"


class Pilot:
    """One policy flying one drone. `step(...)` -> the thrust acceleration command u [3]
    (world frame, m/s^2, gravity not included: hover is (0, 0, g)) for the flight
    controller, to be sent now; the velocity estimate of that step is `last_velocity_estimate`."""

    def __init__(self, policy: CRNNPolicy, cfg, max_speed: float, margin: float | None = None):
        if isinstance(max_speed, bool) or not isinstance(max_speed, (int, float)) or not 0 < max_speed <= 50:
            raise ValueError(f"max_speed must be a number in (0, 50] m/s, got {max_speed!r}")
        if margin is not None:
            _check_margin(margin)
        self.policy = policy.eval()
        self.cfg = cfg
        self.dtype = torch.float32
        self.max_speed = torch.full((1,), float(max_speed), dtype=self.dtype)
        self.margin = 0.5 * (cfg.margin_min + cfg.margin_max) if margin is None else float(margin)
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str, max_speed: float, margin: float | None = None) -> Pilot:
        """A Pilot of a checkpoint file or a shipped policy's name (`Pilot.from_checkpoint("single_agent",
        max_speed=7.0)`), flying at most `max_speed` m/s with margin r_q `margin` (default: the
        middle of the training range)."""
        policy, cfg = load_policy(path)
        return cls(policy, cfg, max_speed, margin)

    def reset(self) -> None:
        """Start a new flight: the hidden state back to zeros."""
        self.hidden = self.policy.initial_hidden(1).to(self.dtype)
        self.last_velocity_estimate = None

    def step(self, depth, R, velocity=None, goal=None, position=None, target=None, margin: float | None = None):
        """One control step.
        - `depth [H, W]`: the camera's planar depth image in metres, floats (64 x 48
          for the shipped policy; beyond the sensor's range: any depth >= 24 m, inf
          included);
        - `R [3, 3]`: attitude, columns forward, left, up of the body in the world;
        - `velocity [3]` (world, m/s): required with odometry, None (refused otherwise)
          odometry-free;
        - the target: `goal [3]` and `position [3]` (world, m), or `target [3]`, the
          vector from the drone to where it should fly (world, m; its norm clipped to
          the maximum speed gives the target velocity);
        - `margin`: r_q (m), the clearance asked for; default the Pilot's.
        Returns u [3] (world, m/s^2)."""
        c = self.cfg.sim
        if _integer_array(depth):
            raise ValueError(f"depth must be a float image in metres, got {depth.dtype} (an integer image, "
                             f"millimetres say, must be converted: depth_mm / 1000)")
        depth = _vector("depth", depth, (c.depth_height, c.depth_width), self.dtype, allow_inf=True)
        if bool((depth < 0).any()):
            raise ValueError("depth must be >= 0 m (a planar depth image in metres)")
        depth = depth.clamp(max=DEPTH_CLAMP[1])  # no return (inf) is any depth beyond the input's range
        R = _vector("R", R, (3, 3), self.dtype)
        if (float((R.T @ R - torch.eye(3)).abs().max()) > ROTATION_TOLERANCE
                or abs(float(torch.linalg.det(R)) - 1.0) > ROTATION_TOLERANCE):
            raise ValueError("R must be a rotation matrix (orthonormal columns forward, left, up; det +1)")
        R = R[None]
        if self.policy.use_velocity and velocity is None:
            raise ValueError("this policy flies with odometry: give the velocity")
        if not self.policy.use_velocity and velocity is not None:
            raise ValueError("this policy is odometry-free: it takes no velocity (pass velocity=None)")
        v = _vector("velocity", velocity, (3,), self.dtype)[None] if velocity is not None else None
        if target is not None:
            if goal is not None or position is not None:
                raise ValueError("give either target, or goal and position, not both")
            v_set = clip_speed(_vector("target", target, (3,), self.dtype)[None], self.max_speed)
        elif goal is not None and position is not None:
            v_set = target_velocity(_vector("position", position, (3,), self.dtype)[None],
                                    _vector("goal", goal, (3,), self.dtype)[None], self.max_speed)
        else:
            raise ValueError("give the target: target, or goal and position")
        margin = torch.full((1,), self.margin if margin is None else _check_margin(margin), dtype=self.dtype)
        with torch.no_grad():
            depth_input = depth_to_policy_input(depth[None].contiguous(), noise_std=0.0)
            feature = self.policy.encode_depth(depth_input)
            frame = yaw_frame(R)
            state = policy_state(SimpleNamespace(R=R, v=v), frame, v_set, margin, self.policy.use_velocity)
            action, v_estimate, self.hidden = policy_action(self.policy, feature, state, self.hidden, frame,
                                                            c.gravity, self.cfg.damped_command)
        if not bool(torch.isfinite(action).all()):
            raise ValueError(f"the policy produced a non-finite command {action[0].tolist()}; none is sent "
                             f"(call reset() before flying on)")
        self.last_velocity_estimate = v_estimate[0]
        return action[0]


def _check_margin(margin) -> float:
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin <= 10:
        raise ValueError(f"margin must be a number in [0, 10] m, got {margin!r}")
    return float(margin)
