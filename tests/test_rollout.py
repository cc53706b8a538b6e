"""One batched episode through the simulator (policies/rollout.py): its records, its early
stop, its target and the odometry-free drift of the target."""
import math

import pytest
import torch

from policies.config import preset
from policies.network import policy_for
from policies.rollout import Observer, Trajectory, drifting_target, rollout, yaw_drift_angles
from taichi_quad import QuadEnv

B = 3


def flight(horizon=6, **kwargs):
    """A rollout of the tiny config's policy in empty space (float64), goals 20 m ahead."""
    cfg = preset("tiny").replace(batch_size=B)
    torch.manual_seed(0)
    policy = policy_for(cfg).double()
    start = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 0.5], [-3.0, 1.0, -0.25]], dtype=torch.float64)
    env = QuadEnv(cfg.sim, seed=3, dtype=torch.float64).reset(start=start, goal=start + torch.tensor(
        [20.0, 0.0, 0.0], dtype=torch.float64), scene=None)
    with torch.no_grad():
        return rollout(policy, env, horizon, torch.full((B,), 4.0, dtype=torch.float64),
                       torch.full((B,), 0.2, dtype=torch.float64), torch.Generator().manual_seed(1), **kwargs), start


def test_a_rollout_records_every_step_time_major_from_where_the_episode_started():
    traj, start = flight(horizon=6)
    for name in ("p", "v", "a", "action", "command", "v_estimate", "v_observed", "v_set"):
        assert getattr(traj, name).shape == (6, B, 3), name
    assert traj.distance.shape == traj.dt.shape == (6, B)
    assert torch.equal(traj.start, start)
    # v_set: towards the goal from the state the policy saw, clipped to the maximum speed.
    assert torch.all(traj.v_set.norm(dim=-1) <= 4.0 + 1e-9)
    assert torch.all(traj.v_set[0, :, 0] > 3.9)
    # The policy observed the state before each step: the velocity after step k is what it saw at k + 1.
    torch.testing.assert_close(traj.v_observed[1:], traj.v[:-1], rtol=0, atol=0)


class DoneAt:
    """An `Observer.done` by which environment b is done at step `steps[b]` alone."""

    def __init__(self, steps):
        self.steps, self.calls = torch.tensor(steps), 0

    def __call__(self, p, distance):
        done = self.steps == self.calls
        self.calls += 1
        return done


def test_a_rollout_stops_once_every_environment_has_been_done_at_some_step():
    traj, _ = flight(horizon=10, observer=Observer(done=DoneAt([0, 0, 0])))
    assert traj.p.shape[0] == 1
    traj, _ = flight(horizon=10, observer=Observer(done=DoneAt([0, 3, 1])))
    assert traj.p.shape[0] == 4
    traj, _ = flight(horizon=10, observer=Observer(done=DoneAt([0, 30, 1])))
    assert traj.p.shape[0] == 10


def test_a_reference_point_replaces_the_goal_as_the_target():
    point = torch.tensor([[0.0, 10.0, 0.0]] * B, dtype=torch.float64)
    traj, _ = flight(horizon=1, observer=Observer(reference=lambda p: point))
    _, start = flight(horizon=1)
    expected = (point - start) / (point - start).norm(dim=1, keepdim=True) * 4.0
    torch.testing.assert_close(traj.v_set[0], expected, rtol=0, atol=1e-9)


def test_bad_timing_or_sampling_names_are_refused():
    with pytest.raises(ValueError, match="depth_timing"):
        flight(depth_timing="later")
    with pytest.raises(ValueError, match="distance_sampling"):
        flight(distance_sampling="random")


def test_the_drifting_target_turns_about_world_z_keeping_its_length_and_height():
    target = torch.tensor([[2.0, 0.0, 0.5], [1.0, 1.0, -1.0]], dtype=torch.float64)
    turned = drifting_target(target, torch.tensor([math.pi / 2, math.pi], dtype=torch.float64))
    torch.testing.assert_close(turned, torch.tensor([[0.0, 2.0, 0.5], [-1.0, -1.0, -1.0]], dtype=torch.float64),
                               rtol=0, atol=1e-12)


def test_yaw_drift_per_step_has_the_standard_deviation_of_the_rate_times_dt():
    angles = yaw_drift_angles(200_000, 5.0, 1 / 15, torch.Generator().manual_seed(0), dtype=torch.float64)
    assert angles.std().item() == pytest.approx(math.radians(5.0) / 15, rel=0.01)
    assert abs(angles.mean().item()) < 3 * math.radians(5.0) / 15 / math.sqrt(200_000)


def test_approach_speed_is_the_rate_at_which_the_distance_shrinks():
    T = 4
    distance = torch.tensor([[5.0], [4.0], [2.5], [2.5]], dtype=torch.float64)
    zeros = torch.zeros(T, 1, 3)
    traj = Trajectory(p=zeros, v=zeros, a=zeros, action=zeros, command=zeros, v_estimate=zeros, v_observed=zeros,
                      v_set=zeros, sample_distance=distance[..., None], distance=distance,
                      dt=torch.full((T, 1), 0.5, dtype=torch.float64), goal=zeros[0], max_speed=torch.ones(1),
                      margin=torch.ones(1), start=zeros[0])
    assert traj.approach_speed[:, 0].tolist() == [0.0, 2.0, 3.0, 0.0]


def test_the_true_goal_target_asks_an_odometry_free_drone_back_to_its_line():
    """velocity_target="true-goal": the loss's target is goal - p_k of the true position
    (clipped), the policy's input the frozen, drifting target; for a policy that sees its
    position the two are the same."""
    from policies.bptt.iteration import loss_target_for

    cfg = preset("tiny").replace(batch_size=3, use_velocity=False, yaw_drift=True, velocity_target="true-goal")
    torch.manual_seed(0)
    policy = policy_for(cfg)
    start, goal = torch.zeros(3, 3), torch.tensor([[30.0, 0.0, 0.0], [0.0, 30.0, 0.0], [20.0, -20.0, 1.0]])
    max_speed = torch.full((3,), 4.0)
    env = QuadEnv(cfg.sim, seed=3).reset(start=start, goal=goal, velocity=torch.tensor([[0.0, 2.0, 0.0]] * 3))
    drift = torch.tensor([0.02, -0.03, 0.01])   # rad per step
    traj = rollout(policy, env, 8, max_speed, torch.full((3,), 0.2), torch.Generator().manual_seed(4),
                   yaw_drift=drift, loss_target=loss_target_for(cfg))
    before = torch.cat([start[None], traj.p[:-1].detach()])           # p_k at each step's observation
    to_goal = goal[None] - before
    expected = to_goal * (max_speed[None, :, None] / to_goal.norm(dim=-1, keepdim=True)).clamp(max=1)
    torch.testing.assert_close(traj.v_loss, expected)
    assert (traj.v_loss - traj.v_set).norm(dim=-1)[-1].min() > 0.1      # the input drifted and froze; the loss did not
    seeing = cfg.replace(use_velocity=True, yaw_drift=False)
    env = QuadEnv(cfg.sim, seed=3).reset(start=start, goal=goal)
    traj = rollout(policy_for(seeing), env, 4, max_speed, torch.full((3,), 0.2), torch.Generator().manual_seed(4),
                   loss_target=loss_target_for(seeing))
    torch.testing.assert_close(traj.v_loss, traj.v_set)
