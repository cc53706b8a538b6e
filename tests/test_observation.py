"""The observation and action contract between QuadEnv and the policy."""
import math

import torch

from policies.network import CRNNPolicy, policy_for
from policies.observation import (
    depth_input_hw,
    from_frame,
    policy_state,
    state_dim,
    target_velocity,
    thrust_action,
    to_frame,
    yaw_frame,
)
from taichi_quad import QuadEnv, SimConfig


def test_target_velocity_points_to_goal_clipped_to_max_speed():
    p = torch.tensor([[[0.0, 0.0, 0.0], [9.0, 0.0, 0.0]]])
    goal = torch.tensor([[10.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    v_set = target_velocity(p, goal, torch.tensor([3.0, 3.0]))
    torch.testing.assert_close(v_set[0], torch.tensor([[3.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    assert not v_set.requires_grad


def _env_facing_yaw(yaw: float, velocity):
    """One environment at the origin whose goal lies 10 m away at heading `yaw`: the
    body faces the goal, so its yaw-aligned frame is the world turned by `yaw`."""
    goal = torch.tensor([[10 * math.cos(yaw), 10 * math.sin(yaw), 0.0]], dtype=torch.float64)
    cfg = SimConfig(batch_size=1, randomize=False, dt_jitter=0.0)
    return QuadEnv(cfg, dtype=torch.float64).reset(goal=goal, velocity=torch.tensor([velocity], dtype=torch.float64),
                                                   scene=None)


def test_policy_state_fields_in_the_yaw_frame():
    yaw = 0.6
    env = _env_facing_yaw(yaw, [math.cos(yaw) * 2.0 - math.sin(yaw) * 1.0, math.sin(yaw) * 2.0 + math.cos(yaw), 0.5])
    frame = yaw_frame(env.R)
    max_speed = torch.tensor([4.0], dtype=torch.float64)
    margin = torch.tensor([0.25], dtype=torch.float64)
    v_set = target_velocity(env.p, env.goal, max_speed)
    state = policy_state(env, frame, v_set, margin, use_velocity=True)
    assert state.shape == (1, state_dim(True)) == (1, 10)
    # target velocity: towards the goal (straight ahead in Y), clipped to 4 m/s
    torch.testing.assert_close(state[0, 0:3], torch.tensor([4.0, 0.0, 0.0], dtype=torch.float64), atol=1e-9, rtol=0)
    # the body's up axis of a hovering drone, in Y: straight up
    torch.testing.assert_close(state[0, 3:6], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-9, rtol=0)
    assert state[0, 6].item() == 0.25
    # velocity: 2 m/s forward, 1 m/s left, 0.5 m/s up, in Y
    torch.testing.assert_close(state[0, 7:10], torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64), atol=1e-9, rtol=0)
    odometry_free = policy_state(env, frame, v_set, margin, use_velocity=False)
    assert odometry_free.shape == (1, state_dim(False)) == (1, 7)
    torch.testing.assert_close(odometry_free, state[:, :7])


def test_policy_state_does_not_depend_on_the_heading_of_the_world():
    """Turning the whole situation about z changes nothing the policy sees."""
    states = []
    for yaw in (0.0, 1.1, -2.5):
        env = _env_facing_yaw(yaw, [2.0 * math.cos(yaw), 2.0 * math.sin(yaw), 0.0])
        frame = yaw_frame(env.R)
        v_set = target_velocity(env.p, env.goal, torch.tensor([3.0], dtype=torch.float64))
        states.append(policy_state(env, frame, v_set, torch.tensor([0.2], dtype=torch.float64), use_velocity=True))
    for s in states[1:]:
        torch.testing.assert_close(s, states[0], atol=1e-9, rtol=0)


def test_thrust_action_adds_gravity_to_the_world_frame_command():
    frame = yaw_frame(_env_facing_yaw(0.9, [0.0, 0.0, 0.0]).R)
    command = torch.tensor([[1.0, -2.0, 0.5]], dtype=torch.float64)
    u = thrust_action(frame, command, 9.80665)
    torch.testing.assert_close(to_frame(frame, u - torch.tensor([0.0, 0.0, 9.80665], dtype=torch.float64)), command)
    torch.testing.assert_close(from_frame(frame, command) + torch.tensor([0.0, 0.0, 9.80665], dtype=torch.float64), u)


def test_network_input_sizes_follow_the_camera_of_the_config():
    from policies.config import TrainConfig

    cfg = TrainConfig(sim=SimConfig(depth_width=96, depth_height=64))
    assert depth_input_hw(cfg.sim) == (16, 24)
    policy = policy_for(cfg)
    cmd, _, _ = policy(torch.zeros(2, 16, 24), torch.zeros(2, 10), policy.initial_hidden(2))
    assert cmd.shape == (2, 3)
    assert isinstance(policy, CRNNPolicy) and policy.input_hw == (16, 24)


def test_train_config_batch_size_is_the_simulators():
    from policies.config import TrainConfig

    cfg = TrainConfig(batch_size=16)
    assert cfg.sim.batch_size == 16
    assert cfg.replace(batch_size=5).sim.batch_size == 5


def test_odometry_free_observation_carries_no_position():
    """Two episodes in empty space whose start and goal are shifted by the same horizontal
    offset see the same thing at every step (the drifting target is frozen at goal - p_0)."""
    from policies.bptt.trainer import Episodes, fly
    from policies.config import preset
    from policies.rollout import yaw_drift_angles

    cfg = preset("odometry-free").replace(batch_size=3, horizon=20)
    torch.manual_seed(0)
    policy = policy_for(cfg).double()
    runs = []
    for offset in (torch.zeros(3), torch.tensor([37.5, -12.25, 0.0])):
        g = torch.Generator().manual_seed(5)
        start = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 0.5], [-3.0, 1.0, -0.25]], dtype=torch.float64) + offset
        goal = start + torch.tensor([[20.0, 3.0, 0.0], [15.0, -4.0, 0.5], [25.0, 0.0, 0.0]], dtype=torch.float64)
        env = QuadEnv(cfg.sim, seed=3, dtype=torch.float64).reset(start=start, goal=goal, scene=None)
        drift = yaw_drift_angles(3, 5.0, cfg.sim.dt, g, dtype=torch.float64)
        episodes = Episodes(env, torch.full((3,), 4.0, dtype=torch.float64), torch.full((3,), 0.2, dtype=torch.float64),
                            drift, g)
        with torch.no_grad():
            runs.append(fly(cfg, policy, episodes))
    torch.testing.assert_close(runs[1].action, runs[0].action, rtol=0, atol=1e-12)
    torch.testing.assert_close(runs[1].v_set, runs[0].v_set, rtol=0, atol=0)
    assert not torch.allclose(runs[0].v_set[0], runs[0].v_set[-1])   # the target did drift
