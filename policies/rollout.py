"""One batched episode of a policy through the differentiable simulator.

Shared by the trainer (with gradients) and the evaluator (without)."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .network import CRNNPolicy
from .observation import policy_state, thrust_action, yaw_frame


@dataclass
class Trajectory:
    """Time-major records of one rollout of T steps over B environments. Entries at
    index k are the state after step k (k = 0..T-1)."""
    p: torch.Tensor                # [T, B, 3]
    v: torch.Tensor                # [T, B, 3]
    a: torch.Tensor                # [T, B, 3]
    action: torch.Tensor           # [T, B, 3] thrust command sent to the env
    v_estimate: torch.Tensor       # [T, B, 3] the head's velocity estimate (world frame)
    distance: torch.Tensor         # [T, B] centre-to-obstacle distance, min over sub-steps
    dt: torch.Tensor               # [T, B]
    goal: torch.Tensor             # [B, 3]
    max_speed: torch.Tensor        # [B]
    margin: torch.Tensor           # [B]
    start: torch.Tensor            # [B, 3]
    depth: list = field(default_factory=list)   # per step [B, 12, 16] (when recorded)
    stem_inputs: list = field(default_factory=list)
    stem_features: list = field(default_factory=list)

    @property
    def approach_speed(self) -> torch.Tensor:
        """v_c = -d(distance)/dt, by finite differences (no gradient); 0 at the start."""
        d = self.distance.detach()
        prev = torch.cat([d[:1], d[:-1]], dim=0)
        return (prev - d) / self.dt


def rollout(policy: CRNNPolicy, env, horizon: int, max_speed: torch.Tensor, margin: torch.Tensor,
            generator: torch.Generator, substeps: int = 10, batched_stem: bool = False,
            record_depth: bool = False, done_fn=None) -> Trajectory:
    """Fly `policy` for `horizon` steps in `env` (already reset). With `done_fn(p [B, 3],
    distance [B]) -> [B] bool` (evaluation), stop early once every environment has been
    done at some step.

    With `batched_stem` (training), the CNN stem runs without gradient at each step and
    its features become leaves; after `loss.backward()`, `replay_stem` runs the stem
    on the T*B stored inputs in chunks and backpropagates the features' gradients: the
    same parameter gradients as per-step autograd (the depth input needs no gradient),
    keeping the activations of one chunk instead of all T steps."""
    B = env.batch_size
    hidden = policy.initial_hidden(B).to(env.dtype)
    start = env.p.detach().clone()
    records = {k: [] for k in ("p", "v", "a", "action", "v_estimate", "distance", "dt")}
    traj_extra = {"depth": [], "stem_inputs": [], "stem_features": []}
    fractions = torch.arange(1, substeps + 1, dtype=env.dtype) / substeps
    gravity = env.config.gravity
    done = torch.zeros(B, dtype=torch.bool)
    for _ in range(horizon):
        depth_input = env.depth_input(generator)
        if record_depth:
            traj_extra["depth"].append(depth_input)
        if batched_stem:
            with torch.no_grad():
                feature = policy.encode_depth(depth_input)
            feature.requires_grad_(True)
            traj_extra["stem_inputs"].append(depth_input)
            traj_extra["stem_features"].append(feature)
        else:
            feature = policy.encode_depth(depth_input)
        frame = yaw_frame(env.R)
        state = policy_state(env, frame, max_speed, margin, policy.use_velocity)
        command, v_est_local, hidden = policy.recurrent_step(feature, state, hidden)
        action = thrust_action(frame, command, gravity)
        p_prev = env.p
        env.step(action)
        # Sub-steps along the segment p_k -> p_{k+1}, as the published code sampled them.
        points = p_prev[:, None, :] + (env.p - p_prev)[:, None, :] * fractions[None, :, None]
        distance = env.obstacle_distance(points).min(dim=1).values
        records["p"].append(env.p)
        records["v"].append(env.v)
        records["a"].append(env.a)
        records["action"].append(action)
        records["v_estimate"].append(torch.einsum("bij,bj->bi", frame, v_est_local))
        records["distance"].append(distance)
        records["dt"].append(env.last_dt.to(env.dtype))
        if done_fn is not None:
            done |= done_fn(env.p.detach(), distance.detach())
            if done.all():
                break
    stacked = {k: torch.stack(v) for k, v in records.items()}
    return Trajectory(goal=env.goal, max_speed=max_speed, margin=margin, start=start,
                      **stacked, **traj_extra)


REPLAY_CHUNK = 256
"""Samples per batched stem call in `replay_stem`: oneDNN's convolutions run fastest
here at a few hundred samples (measured on 2 cores: 256 -> 0.62 s for all 9600 samples
of a `paper` iteration, 9600 at once -> 0.97 s)."""


def replay_stem(policy: CRNNPolicy, traj: Trajectory, chunk: int = REPLAY_CHUNK) -> None:
    """Backpropagate the stored stem features' gradients through batched stem calls of
    `chunk` samples each (the parameter gradients add up over chunks)."""
    if not traj.stem_features:
        return
    grads = torch.cat([f.grad if f.grad is not None else torch.zeros_like(f) for f in traj.stem_features])
    inputs = torch.cat(traj.stem_inputs)
    for i in range(0, inputs.shape[0], chunk):
        policy.encode_depth(inputs[i:i + chunk]).backward(grads[i:i + chunk])
