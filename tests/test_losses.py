"""Each loss term on hand-made trajectories with known values."""
import math

import torch

from policies import losses as L


def test_moving_average_over_window_and_warm_up():
    v = torch.arange(1.0, 7.0).view(6, 1, 1)  # 1..6
    avg = L.moving_average(v, 3).view(-1)
    torch.testing.assert_close(avg, torch.tensor([1.0, 1.5, 2.0, 3.0, 4.0, 5.0]))


def test_target_velocity_points_to_goal_clipped_to_max_speed():
    p = torch.tensor([[[0.0, 0.0, 0.0], [9.0, 0.0, 0.0]]])
    goal = torch.tensor([[10.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    v_set = L.target_velocity(p, goal, torch.tensor([3.0, 3.0]))
    torch.testing.assert_close(v_set[0], torch.tensor([[3.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    assert not v_set.requires_grad


def test_velocity_loss_is_smooth_l1_of_average_error():
    dt = 1.0 / 15
    T = 60
    v = torch.zeros(T, 2, 3, requires_grad=True)
    v_set = torch.zeros(T, 2, 3)
    v_set[:, 0, 0] = 0.5   # error 0.5: quadratic branch 0.5 * 0.5^2 = 0.125
    v_set[:, 1, 0] = 3.0   # error 3: linear branch 3 - 0.5 = 2.5
    loss = L.velocity_loss(v, v_set, dt)
    torch.testing.assert_close(loss, torch.tensor([0.125, 2.5]))
    loss.sum().backward()
    assert v.grad.abs().sum() > 0


def test_obstacle_loss_known_values():
    clearance = torch.tensor([[0.5], [0.8]])
    speed = torch.tensor([[2.0], [-1.0]])
    loss = L.obstacle_loss(clearance, speed)
    # step 0: 2 * (1 - 0.5)^2 + 2.5 ln(1 + e^{-16}); step 1: v_c clamped to 0, 2.5 ln(1 + e^{-25.6})
    expected = (2 * 0.25 + 2.5 * math.log1p(math.exp(-16)) + 2.5 * math.log1p(math.exp(-25.6))) / 2
    torch.testing.assert_close(loss, torch.tensor([expected]))
    # the published code clamps v_c below at 1
    loss_code = L.obstacle_loss(clearance, speed, approach_speed_min=1.0)
    torch.testing.assert_close(loss_code - loss, torch.tensor([1.0 * 0.2 ** 2 / 2]))


def test_obstacle_barrier_is_large_in_contact_and_approach_speed_has_no_gradient():
    clearance = torch.tensor([[0.0]], requires_grad=True)
    speed = torch.tensor([[1.0]], requires_grad=True)
    loss = L.obstacle_loss(clearance, speed)
    torch.testing.assert_close(loss, torch.tensor([1.0 + 2.5 * math.log(2)]))
    loss.sum().backward()
    assert speed.grad is None or speed.grad.abs().sum() == 0
    # d/dc [ (1-c)^2 + 2.5 ln(1+e^{-32c}) ] at 0 = -2 - 2.5 * 32 / 2
    torch.testing.assert_close(clearance.grad, torch.tensor([[-2.0 - 40.0]]))


def test_acceleration_and_jerk_losses():
    dt = 0.1
    a = torch.zeros(3, 1, 3)
    a[1, 0, 2] = 1.0
    torch.testing.assert_close(L.acceleration_loss(a), torch.tensor([1.0 / 3]))
    # two jumps of 1 over dt=0.1: (10^2 + 10^2) / 2
    torch.testing.assert_close(L.jerk_loss(a, dt), torch.tensor([100.0]))


def test_velocity_estimate_loss_is_mse_against_detached_truth():
    v = torch.ones(4, 2, 3, requires_grad=True)
    est = torch.zeros(4, 2, 3, requires_grad=True)
    loss = L.velocity_estimate_loss(est, v)
    torch.testing.assert_close(loss, torch.tensor([3.0, 3.0]))
    loss.sum().backward()
    assert v.grad is None
