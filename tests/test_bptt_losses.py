"""Each loss term on hand-made trajectories with known values."""
import math

import torch

from policies.bptt import losses as L
from policies.config import TrainConfig
from policies.rollout import Trajectory


def test_moving_average_over_window_and_warm_up():
    v = torch.arange(1.0, 7.0).view(6, 1, 1)  # 1..6
    avg = L.moving_average(v, 3).view(-1)
    torch.testing.assert_close(avg, torch.tensor([1.0, 1.5, 2.0, 3.0, 4.0, 5.0]))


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
    # step 0: 2 ((1 - 0.5)^2 + 2.5 ln(1 + e^{-16})); step 1: v_c clamped to 0, no penalty
    expected = 2 * (0.25 + 2.5 * math.log1p(math.exp(-16))) / 2
    torch.testing.assert_close(loss, torch.tensor([expected]))
    # clamped below at 1, the receding step costs 1 ((1 - 0.8)^2 + 2.5 ln(1 + e^{-25.6}))
    loss_clamped = L.obstacle_loss(clearance, speed, approach_speed_min=1.0)
    torch.testing.assert_close(loss_clamped - loss, torch.tensor([(0.2 ** 2 + 2.5 * math.log1p(math.exp(-25.6))) / 2]))


def test_approach_speed_switches_the_barrier_off_for_a_receding_or_stopped_drone():
    clearance = torch.full((3, 1), 0.01)   # almost touching: barrier 2.5 ln(1 + e^{-0.32}) ~ 1.4
    for v_c in (0.0, -2.0):
        assert L.obstacle_loss(clearance, torch.full((3, 1), v_c)).item() == 0.0
    assert L.obstacle_loss(clearance, torch.full((3, 1), 1.0)).item() > 1.0


def test_sample_approach_speed_is_the_per_sample_closing_rate():
    # samples every 1/135 s: distances closing by 0.01 m then opening by 0.02 m
    d = torch.tensor([[[1.0, 0.99, 1.01]]])
    v_c = L.sample_approach_speed(d, 1 / 135)
    torch.testing.assert_close(v_c, torch.tensor([[[1.35, -2.7]]]))


def test_forward_velocity_window_averages_the_next_steps_against_the_next_target():
    dt = 1 / 15
    T, window = 40, 30
    v = torch.zeros(T, 1, 3)
    v[:, 0, 0] = torch.arange(T, dtype=torch.float32)   # v_k = k along x
    v_set = torch.zeros(T, 1, 3)
    loss = L.velocity_loss(v, v_set, dt, window="forward")
    # term j: mean(v_{j+1} .. v_{j+30}) = j + 15.5, for j = 0 .. T - 31 (T - 30 terms)
    errors = torch.arange(T - window, dtype=torch.float32) + 15.5
    torch.testing.assert_close(loss, (errors - 0.5).mean().view(1))
    # the trailing window compares each step with its own last 30 steps
    trailing = L.velocity_loss(v, v_set, dt, window="trailing")
    assert trailing.item() < loss.item()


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
    torch.testing.assert_close(loss, torch.tensor([1.0, 1.0]))   # mean over the axes
    loss.sum().backward()
    assert v.grad is None


def _trajectory(T=20, B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    rn = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64)
    sample_distance = (rn(T, B, 4) * 0.3).abs() + 0.2
    return Trajectory(p=rn(T, B, 3), v=rn(T, B, 3), a=rn(T, B, 3), action=rn(T, B, 3), command=rn(T, B, 3),
                      v_estimate=rn(T, B, 3), v_observed=rn(T, B, 3), v_set=rn(T, B, 3),
                      sample_distance=sample_distance, distance=sample_distance.min(dim=2).values,
                      sample_dt=1 / 45, dt=torch.full((T, B), 1 / 15, dtype=torch.float64),
                      goal=rn(B, 3) * 10, max_speed=torch.full((B,), 3.0, dtype=torch.float64),
                      margin=torch.full((B,), 0.2, dtype=torch.float64), start=rn(B, 3))


def test_total_loss_is_the_weighted_sum_of_the_terms_with_the_config_weights():
    traj = _trajectory()
    cfg = TrainConfig(loss_velocity=1.5, loss_obstacle=0.5, loss_acceleration=0.25, loss_jerk=2.0,
                      loss_velocity_estimate=3.0, horizon=20)
    terms = L.loss_terms(cfg, traj)
    expected = (1.5 * terms["loss_velocity"] + 0.5 * terms["loss_obstacle"] + 0.25 * terms["loss_acceleration"]
                + 2.0 * terms["loss_jerk"] + 3.0 * terms["loss_velocity_estimate"])
    torch.testing.assert_close(terms["loss"], expected, rtol=1e-12, atol=0)
    assert all(terms[name] > 0 for name in cfg.loss_weights())
    # The paper's L_c is the clearance part plus beta_1 times the collision part.
    torch.testing.assert_close(terms["loss_obstacle"], terms["loss_clearance"] + 2.5 * terms["loss_collision"])
    # The code form weighs clearance and collision on their own (v_c clamped at 1), not L_c.
    code = cfg.replace(obstacle_loss="code", loss_clearance=3.0, loss_collision=7.5)
    code_terms = L.loss_terms(code, traj)
    expected_code = (1.5 * code_terms["loss_velocity"] + 3.0 * code_terms["loss_clearance"]
                     + 7.5 * code_terms["loss_collision"] + 0.25 * code_terms["loss_acceleration"]
                     + 2.0 * code_terms["loss_jerk"] + 3.0 * code_terms["loss_velocity_estimate"])
    torch.testing.assert_close(code_terms["loss"], expected_code, rtol=1e-12, atol=0)
    assert code_terms["loss_clearance"] >= terms["loss_clearance"]   # v_c >= 1 everywhere
    # The smoothness terms act on the commands by default, on the simulated acceleration as an option.
    torch.testing.assert_close(terms["loss_acceleration"], L.acceleration_loss(traj.command).mean())
    on_acc = L.loss_terms(cfg.replace(smoothness_on="acceleration"), traj)
    torch.testing.assert_close(on_acc["loss_acceleration"], L.acceleration_loss(traj.a).mean())
    # A weight of zero drops exactly its term.
    without_jerk = L.loss_terms(cfg.replace(loss_jerk=0.0), traj)
    torch.testing.assert_close(without_jerk["loss"], expected - 2.0 * terms["loss_jerk"], rtol=1e-12, atol=0)


def test_ground_affinity_is_the_codes_pull_below_z_zero_and_off_by_default():
    traj = _trajectory(T=3, B=2)
    traj.p[:, 0, 2] = torch.tensor([-0.5, 0.3, 1.2], dtype=torch.float64)   # 1 m above the ground: z = 0
    traj.p[:, 1, 2] = torch.tensor([-0.9, -0.1, 0.0], dtype=torch.float64)  # never above z = 0
    torch.testing.assert_close(L.ground_affinity_loss(traj.p),
                               torch.tensor([(0.3 ** 2 + 1.2 ** 2) / 3, 0.0], dtype=torch.float64))
    cfg = TrainConfig(horizon=3)
    assert cfg.loss_ground_affinity == 0.0          # left out unless asked for
    off, on = L.loss_terms(cfg, traj), L.loss_terms(cfg.replace(loss_ground_affinity=1.0), traj)
    torch.testing.assert_close(on["loss"] - off["loss"], torch.tensor((0.3 ** 2 + 1.2 ** 2) / 6, dtype=torch.float64))
    # Its gradient pulls only the points above z = 0 down.
    p = traj.p.clone().requires_grad_(True)
    L.ground_affinity_loss(p).sum().backward()
    torch.testing.assert_close(p.grad[:, 0, 2], torch.tensor([0.0, 0.6, 2.4], dtype=torch.float64) / 3)
    assert not bool(p.grad[:, 1].any()) and not bool(p.grad[..., :2].any())


def test_approach_speed_is_positive_towards_an_obstacle_and_negative_away():
    traj = _trajectory(T=4, B=2)
    # env 0 closes in at 1.5 m per step, env 1 recedes at 0.75 m per step.
    traj.distance = torch.tensor([[6.0, 1.0], [4.5, 1.75], [3.0, 2.5], [1.5, 3.25]], dtype=torch.float64)
    v_c = traj.approach_speed
    torch.testing.assert_close(v_c[1:, 0], torch.full((3,), 1.5 * 15, dtype=torch.float64))
    torch.testing.assert_close(v_c[1:, 1], torch.full((3,), -0.75 * 15, dtype=torch.float64))
    assert (v_c[0] == 0).all()
