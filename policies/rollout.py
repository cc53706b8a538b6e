"""One batched episode of a policy through the differentiable simulator.

Shared by the trainer (with gradients) and the evaluator (without). One control step k,
with the published training loop's timing (`depth_timing="previous"`):
  1. the policy input: the depth image of state x_{k-1} (rendered before the previous
     step; at k = 0 that of x_0) and the state vector of x_k (`policy_state`);
  2. the head's outputs a_pred, v_pred (yaw-aligned frame) give the command
     c = a_pred - v_pred (`damped_command`; the velocity estimate acts as a damping
     term) and the environment's action u = Y c + (0, 0, g) (`policy_action`);
  3. `env.step(u)`: the simulator applies the previous step's action (its one-step
     delay) and moves to x_{k+1}; the obstacle distances of x_{k+1} are sampled.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace

import torch

from .network import CRNNPolicy
from .observation import clip_speed, policy_state, target_velocity, thrust_action, yaw_frame

DEPTH_TIMINGS = ("previous", "same")
"""`previous`: the image is one control step older than the state (published code);
`same`: image and state of the same step."""
DISTANCE_SAMPLINGS = ("velocity", "chord")
"""`velocity`: S points p + v tau, tau evenly in [0, dt] from the new state (published
code); `chord`: S points on the flown segment p_k -> p_{k+1}, fractions 1/S .. 1."""


@dataclass
class Trajectory:
    """Time-major records of one rollout of T steps over B environments. Entries at
    index k are the state after step k (x_{k+1}) unless said otherwise."""
    p: torch.Tensor                # [T, B, 3]
    v: torch.Tensor                # [T, B, 3]
    a: torch.Tensor                # [T, B, 3]
    action: torch.Tensor           # [T, B, 3] thrust acceleration sent to the env at step k
    command: torch.Tensor          # [T, B, 3] commanded net acceleration u_k - (0, 0, g) (0 at hover)
    v_estimate: torch.Tensor       # [T, B, 3] the head's velocity estimate at step k (world frame)
    v_observed: torch.Tensor       # [T, B, 3] true velocity of the state x_k the policy observed
    v_set: torch.Tensor            # [T, B, 3] target velocity the policy was given at step k
    sample_distance: torch.Tensor  # [T, B, S] centre-to-obstacle distance at the S samples of step k
    distance: torch.Tensor         # [T, B] min over the samples
    dt: torch.Tensor               # [T, B]
    goal: torch.Tensor             # [B, 3]
    max_speed: torch.Tensor        # [B]
    margin: torch.Tensor           # [B]
    start: torch.Tensor            # [B, 3]
    sample_dt: float = 1.0 / 15.0  # time between consecutive samples' instants (velocity sampling)
    v_loss: torch.Tensor | None = None  # [T, B, 3] the velocity loss's target where it differs from v_set
    depth: list = field(default_factory=list)   # per step [B, 12, 16] (when recorded)
    stem_inputs: list = field(default_factory=list)
    stem_features: list = field(default_factory=list)

    def to(self, device) -> Trajectory:
        """The trajectory with every tensor on `device`, detached (the evaluator reads its
        statistics on the CPU: one copy per rollout, none per step)."""
        def move(x):
            if isinstance(x, torch.Tensor):
                return x.detach().to(device)
            if isinstance(x, list):
                return [move(v) for v in x]
            return x
        return dataclasses.replace(self, **{f.name: move(getattr(self, f.name)) for f in dataclasses.fields(self)})

    @property
    def approach_speed(self) -> torch.Tensor:
        """v_c = -d(distance)/dt per step, by finite differences (no gradient); 0 at the start."""
        d = self.distance.detach()
        prev = torch.cat([d[:1], d[:-1]], dim=0)
        return (prev - d) / self.dt


def policy_action(policy: CRNNPolicy, feature: torch.Tensor, state: torch.Tensor, hidden: torch.Tensor,
                  frame: torch.Tensor, gravity: float, damped_command: bool = True):
    """One recurrent step of the policy from its depth feature and state vector; returns
    (action u [B, 3] world thrust acceleration, velocity estimate [B, 3] world, new hidden).
    u = Y (a_pred - v_pred) + (0, 0, g) with `damped_command`, else Y a_pred + (0, 0, g)."""
    a_pred, v_pred, hidden = policy.recurrent_step(feature, state, hidden)
    command = a_pred - v_pred if damped_command else a_pred
    return thrust_action(frame, command, gravity), torch.einsum("bij,bj->bi", frame, v_pred), hidden


def drifting_target(target: torch.Tensor, drift_angle: torch.Tensor) -> torch.Tensor:
    """The target vector turned about world z by `drift_angle [B]` (rad): the
    odometry-free target, frozen at its first value and rotated every step."""
    c, s = torch.cos(drift_angle), torch.sin(drift_angle)
    x, y = target[:, 0], target[:, 1]
    return torch.stack([c * x - s * y, s * x + c * y, target[:, 2]], dim=1)


@dataclass(frozen=True)
class Observer:
    """What an evaluation's rollout feeds the policy and watches for; the default is
    training's: the true state, the target towards the goal, every step flown, no image kept.

    - `odometry(p [B, 3], v [B, 3], k) -> (p_fed, v_fed)`: the policy is fed that position
      (in its target v_set = goal - p_fed, clipped) and velocity instead of the true state
      x_k (`policies.evaluation.state_estimate`);
    - `reference(p_fed [B, 3]) -> [B, 3]`: the target v_set is towards that point,
      `point - p_fed` clipped, instead of towards the goal (the swap task's reference
      through its gate, `policies.evaluation.swarm`);
    - `frozen_target`: the target vector frozen at goal - p_0 (odometry-free evaluation:
      the policy never sees its position); a rollout's `yaw_drift` freezes it too and turns it;
    - `done(p [B, 3], distance [B]) -> [B] bool`: stop early once every environment has
      been done at some step (the evaluation protocol's end of an episode);
    - `record_depth`: keep every step's depth input in `Trajectory.depth`."""
    odometry: Callable | None = None
    reference: Callable | None = None
    frozen_target: bool = False
    done: Callable | None = None
    record_depth: bool = False

    def replace(self, **changes) -> Observer:
        return dataclasses.replace(self, **changes)


TRAINING_OBSERVER = Observer()
"""Training's observer (the default of `rollout`)."""


def rollout(policy: CRNNPolicy, env, horizon: int, max_speed: torch.Tensor, margin: torch.Tensor,
            generator: torch.Generator, substeps: int = 10, distance_sampling: str = "chord",
            depth_timing: str = "same", damped_command: bool = True, yaw_drift: torch.Tensor | None = None,
            batched_stem: bool = False, loss_target=None, observer: Observer = TRAINING_OBSERVER,
            command_push: torch.Tensor | None = None) -> Trajectory:
    """Fly `policy` for `horizon` steps in `env` (already reset); see the module docstring.

    `yaw_drift [B]` (rad per step): the target vector is frozen at goal - p_0 and turned
    by this angle every step, and the forward axis turns towards it (the heading target
    t of the dynamics, as in the published code): the policy never sees its position.
    None: v_set = (goal - p_k) clipped to the maximum speed (unless the observer freezes it).

    With `loss_target(env, target [B, 3]) -> [B, 3]` (training), the velocity loss's
    target is that vector, clipped to the maximum speed (`Trajectory.v_loss`), in place
    of the policy's v_set, whose unclipped vector it receives (e.g.
    `taichi_quad.detour.detour_target`); the policy still sees v_set.

    With `batched_stem` (training), the CNN stem runs without gradient at each step and
    its features become leaves; after `loss.backward()`, `replay_stem` runs the stem
    on the T*B stored inputs in chunks and backpropagates the features' gradients: the
    same parameter gradients as per-step autograd (the depth input needs no gradient),
    keeping the activations of one chunk instead of all T steps.

    `observer` (evaluation): what the policy is fed beyond the true state, when the
    rollout stops and whether it keeps the depth inputs (`Observer`).

    `command_push [T, B, 3]` (training's exploration): added to the policy's command
    at each step before the simulator takes it, an external force (the trajectory's
    `action` and `command` stay the policy's)."""
    if depth_timing not in DEPTH_TIMINGS:
        raise ValueError(f"depth_timing must be one of {DEPTH_TIMINGS}, got {depth_timing!r}")
    if distance_sampling not in DISTANCE_SAMPLINGS:
        raise ValueError(f"distance_sampling must be one of {DISTANCE_SAMPLINGS}, got {distance_sampling!r}")
    B, dtype, device = env.batch_size, env.dtype, env.device
    env.draw_ahead(horizon)  # the steps' randomness on the device in one copy
    max_speed, margin = max_speed.to(device), margin.to(device)
    if yaw_drift is None and observer.frozen_target:
        yaw_drift = torch.zeros(B, dtype=dtype, device=device)  # frozen at goal - p_0, never turned
    yaw_drift = None if yaw_drift is None else yaw_drift.to(device)
    odometry, reference, done_fn = observer.odometry, observer.reference, observer.done
    hidden = policy.initial_hidden(B).to(device, dtype)
    start = env.p.detach().clone()
    names = ("p", "v", "a", "action", "command", "v_estimate", "v_observed", "v_set", "sample_distance", "dt",
             "v_loss")
    records = {k: [] for k in names}
    traj_extra = {"depth": [], "stem_inputs": [], "stem_features": []}
    sample_dt = env.config.dt / max(substeps - 1, 1)
    if distance_sampling == "velocity":
        offsets = torch.arange(substeps, dtype=dtype, device=device) * sample_dt        # tau_i, evenly in [0, dt]
    else:
        offsets = torch.arange(1, substeps + 1, dtype=dtype, device=device) / substeps  # fractions of the segment
    gravity = torch.tensor([0.0, 0.0, env.config.gravity], dtype=dtype, device=device)
    target = (env.goal - env.p).detach() if yaw_drift is not None else None
    done = torch.zeros(B, dtype=torch.bool, device=device)
    older_depth = depth_timing == "previous"
    previous_depth = None
    for k in range(horizon):
        # 1. The observation: depth (of x_{k-1} or x_k) and the state vector of x_k.
        need_current = not older_depth or previous_depth is None or k < horizon - 1
        current_depth = env.depth_input(generator) if need_current else None
        depth_input = previous_depth if older_depth and previous_depth is not None else current_depth
        previous_depth = current_depth
        if observer.record_depth:
            traj_extra["depth"].append(depth_input)
        if batched_stem:
            with torch.no_grad():
                feature = policy.encode_depth(depth_input)
            feature.requires_grad_(True)
            traj_extra["stem_inputs"].append(depth_input)
            traj_extra["stem_features"].append(feature)
        else:
            feature = policy.encode_depth(depth_input)
        observed, p_observed = env, env.p
        if odometry is not None:
            p_observed, v_fed = odometry(env.p.detach(), env.v.detach(), k)
            observed = SimpleNamespace(R=env.R, v=v_fed)
        if target is not None:
            target = drifting_target(target, yaw_drift)
            v_set = clip_speed(target, max_speed.to(dtype))
            heading = target.contiguous()
            plain = target
        else:
            aim = env.goal if reference is None else reference(p_observed.detach())
            v_set = target_velocity(p_observed, aim, max_speed.to(dtype))
            heading = None if odometry is None and reference is None else (aim - p_observed).detach().contiguous()
            plain = aim - p_observed.detach()
        if loss_target is not None:
            records["v_loss"].append(clip_speed(loss_target(env, plain).to(dtype), max_speed.to(dtype)))
        frame = yaw_frame(env.R)
        state = policy_state(observed, frame, v_set, margin, policy.use_velocity)
        # 2. The action.
        action, v_estimate, hidden = policy_action(policy, feature, state, hidden, frame,
                                                   env.config.gravity, damped_command)
        records["v_observed"].append(env.v.detach())
        records["v_set"].append(v_set)
        # 3. The simulator step and the obstacle distances of the new state.
        p_prev = env.p
        env.step(action if command_push is None else action + command_push[k], heading=heading)
        if distance_sampling == "velocity":
            points = env.p[:, None, :] + env.v[:, None, :] * offsets[None, :, None]
        else:
            points = p_prev[:, None, :] + (env.p - p_prev)[:, None, :] * offsets[None, :, None]
        records["sample_distance"].append(env.obstacle_distance(points))
        records["p"].append(env.p)
        records["v"].append(env.v)
        records["a"].append(env.a)
        records["action"].append(action)
        records["command"].append(action - gravity)
        records["v_estimate"].append(v_estimate)
        records["dt"].append(env.last_dt.to(dtype))
        if done_fn is not None:
            done |= done_fn(env.p.detach(), records["sample_distance"][-1].detach().min(dim=1).values)
            if done.all():
                break
    stacked = {k: torch.stack(v) if v else None for k, v in records.items()}
    return Trajectory(goal=env.goal, max_speed=max_speed, margin=margin, start=start,
                      distance=stacked["sample_distance"].min(dim=2).values, sample_dt=sample_dt,
                      **stacked, **traj_extra)


def yaw_drift_angles(batch_size: int, rate_std_deg_per_s: float, dt: float, generator: torch.Generator,
                     dtype=torch.float32) -> torch.Tensor:
    """Per-episode drift angle per step: N(0, (rate_std dt)^2), rate_std in deg/s
    (published code: 5 deg/s at 15 Hz)."""
    std = math.radians(rate_std_deg_per_s) * dt
    return std * torch.randn(batch_size, generator=generator, dtype=torch.float64).to(dtype)


REPLAY_CHUNK = 256
"""Samples per batched stem call in `replay_stem`: oneDNN's convolutions run fastest
here at a few hundred samples (README, benchmarks)."""


def replay_stem(policy: CRNNPolicy, traj: Trajectory, chunk: int = REPLAY_CHUNK) -> None:
    """Backpropagate the stored stem features' gradients through batched stem calls of
    `chunk` samples each (the parameter gradients add up over chunks)."""
    if not traj.stem_features:
        return
    grads = torch.cat([f.grad if f.grad is not None else torch.zeros_like(f) for f in traj.stem_features])
    inputs = torch.cat(traj.stem_inputs)
    for i in range(0, inputs.shape[0], chunk):
        policy.encode_depth(inputs[i:i + chunk]).backward(grads[i:i + chunk])
