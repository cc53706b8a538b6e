"""QuadEnv: the randomisation drawn at reset (statistics, nominal values when off,
determinism), the disturbance process, the camera the depth is rendered with, and the
environment's stepping (scenes, attitude, input checks). The kernel's own tests, and the
gradient and decay tests, are in test_dynamics.py."""
import math

import pytest
import torch

from taichi_quad import QuadEnv, Scene, SimConfig, camera_rotation, render_depth

from reference.geometry import reference_depth
from reference.render import render_depth_eager

F64 = torch.float64
LARGE = 20_000
"""Environments for the statistics: the sample mean of a std-s draw is within 4.5 s /
sqrt(LARGE) = 0.032 s of the truth, the sample std within 3% (about 6 sigma)."""


def assert_normal(x, mean, std):
    x = x.double().flatten()
    assert abs(x.mean().item() - mean) < 4.5 * std / math.sqrt(x.numel()), f"mean {x.mean().item()} vs {mean}"
    assert x.std().item() == pytest.approx(std, rel=0.03)


def reset_env(cfg, seed=0, **kwargs):
    return QuadEnv(cfg, seed=seed, dtype=F64).reset(scene=None, **kwargs)


# -- the draws at reset -----------------------------------------------------------------
def test_reset_draws_yaw_rate_camera_pitch_and_fov_per_environment_as_the_code():
    env = reset_env(SimConfig(batch_size=LARGE))
    assert_normal(env.yaw_rate, 6.0, 0.6)
    assert_normal(env.camera_pitch_deg, 10.0, 1.0)
    fov = env.camera_fov_x_half_tan / 0.82           # U(0.95, 1.05)
    assert fov.min() >= 0.95 and fov.max() <= 1.05
    assert fov.min() < 0.951 and fov.max() > 1.049
    assert abs(fov.mean().item() - 1.0) < 4.5 * (0.1 / math.sqrt(12)) / math.sqrt(LARGE)
    assert fov.std().item() == pytest.approx(0.1 / math.sqrt(12), rel=0.03)


def test_reset_draws_initial_velocity_and_command_noise_around_hover():
    cfg = SimConfig(batch_size=LARGE)
    env = reset_env(cfg)
    for axis in range(3):
        assert_normal(env.v[:, axis], 0.0, 0.2)
    hover = torch.tensor([0.0, 0.0, cfg.gravity], dtype=F64)
    noise = env.u_hat - hover
    for axis in range(3):
        assert_normal(noise[:, axis], 0.0, 0.1)
    # the drone was holding that command: the delayed command equals it, a = the net command
    assert torch.equal(env.u_delayed, env.u_hat)
    torch.testing.assert_close(env.a, noise, rtol=0, atol=1e-14)
    # attitude as the dynamics sets it: up along the thrust, forward towards the goal
    torch.testing.assert_close(env.R[:, :, 2], env.u_hat / env.u_hat.norm(dim=1, keepdim=True))
    torch.testing.assert_close(env.R.transpose(1, 2) @ env.R, torch.eye(3, dtype=F64).expand(LARGE, 3, 3))
    # forward: the goal's direction +x plus N(0, 0.2^2) per axis, made orthogonal to up
    # (tests/test_recipe.py checks the construction against the published code's)
    forward = env.R[:, :, 0]
    assert (forward[:, 0] > 0.3).all() and float(forward[:, 0].mean()) > 0.95
    yaw = torch.atan2(forward[:, 1], forward[:, 0])
    assert abs(float(yaw.mean())) < 0.02 and 0.17 < float(yaw.std()) < 0.23
    # the disturbance starts stationary
    for axis in range(3):
        assert_normal(env.disturbance[:, axis], 0.0, 0.2)


def test_explicit_initial_velocity_wins_over_the_draw():
    v0 = torch.tensor([[1.0, -2.0, 0.5], [0.0, 0.0, 0.0]], dtype=F64)
    env = reset_env(SimConfig(batch_size=2), velocity=v0)
    assert torch.equal(env.v, v0)


def test_batch_fov_draw_shares_one_factor_across_the_batch():
    env = reset_env(SimConfig(batch_size=64, camera_fov_draw="batch"))
    fov = env.camera_fov_x_half_tan
    assert fov.shape == (64,) and (fov == fov[0]).all() and fov[0] != 0.82
    assert 0.95 * 0.82 <= fov[0] <= 1.05 * 0.82
    assert env.camera_pitch_deg.unique().numel() == 64   # the pitch stays per environment


def test_spreads_of_zero_turn_each_draw_off():
    cfg = SimConfig(batch_size=8, yaw_rate_std=0.0, camera_pitch_std_deg=0.0, camera_fov_spread=0.0,
                    initial_velocity_std=0.0, initial_command_std=0.0, camera_pitch_deg=20.0)
    env = reset_env(cfg)
    assert (env.yaw_rate == 6.0).all() and (env.camera_pitch_deg == 20.0).all()
    assert (env.camera_fov_x_half_tan == 0.82).all()
    assert (env.v == 0).all() and (env.a == 0).all()
    assert (env.u_hat == torch.tensor([0.0, 0.0, cfg.gravity], dtype=F64)).all()
    assert not (env.latency_lambda == 12.0).all()        # the other draws stay on


def test_randomize_false_flies_the_nominal_model_exactly():
    cfg = SimConfig(batch_size=16, randomize=False)
    env = QuadEnv(cfg, seed=3, dtype=F64).reset()
    hover = torch.tensor([0.0, 0.0, cfg.gravity], dtype=F64)
    assert (env.yaw_rate == cfg.yaw_rate).all()
    assert (env.camera_pitch_deg == cfg.camera_pitch_deg).all()
    assert (env.camera_fov_x_half_tan == cfg.camera_fov_x_half_tan).all()
    assert (env.latency_lambda == cfg.latency_lambda).all() and (env.thrust_scale == 1.0).all()
    assert (env.drag_linear == cfg.drag_linear).all() and (env.drag_quadratic == cfg.drag_quadratic).all()
    assert (env.wind == 0).all() and (env.disturbance == 0).all()
    assert (env.v == 0).all() and (env.a == 0).all()
    assert (env.u_hat == hover).all() and (env.u_delayed == hover).all()
    assert (env.R[:, :, 2] == torch.tensor([0.0, 0.0, 1.0], dtype=F64)).all()
    for _ in range(5):
        env.step(hover.expand(16, 3).contiguous())
    assert (env.disturbance == 0).all()
    # the depth is the nominal camera's
    nominal = render_depth(env.scene, env.p, camera_rotation(env.R, cfg.camera_pitch_deg),
                           fov_x_half_tan=cfg.camera_fov_x_half_tan)
    assert torch.equal(env.render_depth(), nominal)


def test_randomize_false_consumes_the_same_draws_so_a_seed_gives_the_same_scenes():
    on = QuadEnv(SimConfig(batch_size=4), seed=5).reset()
    off = QuadEnv(SimConfig(batch_size=4, randomize=False), seed=5).reset()
    for env in (on, off):
        for _ in range(3):
            env.step(torch.tensor([[0.5, 0.0, 9.8]] * 4))
        env.reset()
    assert torch.equal(on.scene.spheres, off.scene.spheres)
    assert torch.equal(on.p, off.p) and torch.equal(on.goal, off.goal)


# -- the disturbance ----------------------------------------------------------------------
def _disturbance_path(process, steps):
    cfg = SimConfig(batch_size=LARGE // 2, dt_jitter=0.0, disturbance_process=process)
    env = reset_env(cfg, seed=1)
    hover = torch.tensor([[0.0, 0.0, cfg.gravity]], dtype=F64).expand(cfg.batch_size, 3).contiguous()
    path = [env.disturbance.clone()]
    for _ in range(steps):
        env.step(hover)
        path.append(env.disturbance.clone())
    return torch.stack(path), cfg


def _lag_regression(path, lag):
    x, y = path[:-lag].flatten(), path[lag:].flatten()
    return (x * y).sum().item() / (x * x).sum().item()


@pytest.mark.parametrize("process", ["code", "ou"])
def test_disturbance_keeps_std_0_2_and_decorrelates_as_its_process_says(process):
    path, cfg = _disturbance_path(process, steps=30)
    ratio = cfg.dt / cfg.disturbance_tau
    keep = math.sqrt(1 - ratio) if process == "code" else math.exp(-ratio)
    assert path[-1].std().item() == pytest.approx(cfg.disturbance_std, rel=0.03)
    # regression of d_{k+1} on d_k: 0.9916 (code, about e^{-dt / 8 s}) or 0.9835 (ou, e^{-dt / 4 s})
    assert _lag_regression(path, 1) == pytest.approx(keep, abs=2e-3)
    assert _lag_regression(path, 15) == pytest.approx(keep ** 15, abs=6e-3)


def test_code_disturbance_is_the_published_update_step_by_step():
    """d_{k+1} = d_k sqrt(1 - dt_k/4) + 0.2 sqrt(dt_k/4) xi_k: recovered xi is N(0, 1)."""
    cfg = SimConfig(batch_size=LARGE // 4)
    env = reset_env(cfg, seed=2)
    hover = torch.tensor([[0.0, 0.0, cfg.gravity]], dtype=F64).expand(cfg.batch_size, 3).contiguous()
    xi = []
    for _ in range(4):
        d = env.disturbance.clone()
        env.step(hover)
        ratio = (env.last_dt / 4.0)[:, None]
        xi.append((env.disturbance - d * torch.sqrt(1 - ratio)) / (0.2 * torch.sqrt(ratio)))
    xi = torch.stack(xi)
    assert_normal(xi, 0.0, 1.0)
    assert abs(torch.corrcoef(torch.stack([xi[1:].flatten(), xi[:-1].flatten()]))[0, 1].item()) < 0.02


# -- the yaw rate in the dynamics ---------------------------------------------------------
def test_each_environment_turns_towards_the_heading_at_its_own_yaw_rate():
    """With every other draw off and hover thrust, one step blends the forward axis
    f = x towards h = y with weight w = 1 - e^{-yaw_rate dt}: tan(angle) = w / (1 - w)."""
    cfg = SimConfig(batch_size=6, dt_jitter=0.0, latency_lambda_std=0.0, thrust_error_std=0.0,
                    drag_quadratic_spread=0.0, drag_linear_spread=0.0, wind_std=(0.0, 0.0, 0.0),
                    disturbance_std=0.0, initial_velocity_std=0.0, initial_command_std=0.0,
                    initial_heading_std=0.0, yaw_rate_std=2.0, yaw_inertia=0.0)
    env = reset_env(cfg, seed=4)
    assert env.yaw_rate.unique().numel() == 6
    hover = torch.tensor([[0.0, 0.0, cfg.gravity]] * 6, dtype=F64)
    env.step(hover, heading=torch.tensor([[0.0, 1.0, 0.0]] * 6, dtype=F64))
    w = 1 - torch.exp(-env.yaw_rate * cfg.dt)
    angle = torch.atan2(env.R[:, 1, 0], env.R[:, 0, 0])
    torch.testing.assert_close(torch.tan(angle), w / (1 - w), rtol=1e-10, atol=0)


# -- the camera -----------------------------------------------------------------------------
def test_depth_is_rendered_with_each_environments_pitch_and_fov():
    cfg = SimConfig(batch_size=4, camera_pitch_std_deg=8.0, camera_fov_spread=0.4)  # wide, to see it
    env = QuadEnv(cfg, seed=6, dtype=F64).reset()
    assert env.camera_pitch_deg.unique().numel() == 4 and env.camera_fov_x_half_tan.unique().numel() == 4
    for _ in range(5):
        env.step(torch.tensor([[1.0, 0.3, 9.8]] * 4, dtype=F64))
    depth = env.render_depth()
    cam = env.camera_rotation()
    for b in range(4):
        torch.testing.assert_close(cam[b], camera_rotation(env.R[b], float(env.camera_pitch_deg[b])),
                                   rtol=0, atol=1e-15)
    ref = torch.as_tensor(reference_depth(env.scene, env.p, cam, tan_x=env.camera_fov_x_half_tan))
    assert ((depth - ref).abs() / ref).max() < 1e-6
    eager = render_depth_eager(env.scene, env.p, cam, fov_x_half_tan=env.camera_fov_x_half_tan)
    assert ((depth - eager).abs() / eager).max() < 1e-6
    nominal = render_depth(env.scene, env.p, camera_rotation(env.R, 10.0), fov_x_half_tan=0.82)
    assert not torch.equal(depth, nominal)


def test_draws_and_flight_are_deterministic_given_the_seed():
    def run(seed):
        env = QuadEnv(SimConfig(batch_size=4), seed=seed).reset()
        draws = torch.cat([env.yaw_rate, env.camera_pitch_deg, env.camera_fov_x_half_tan])
        for _ in range(10):
            env.step(torch.tensor([[1.0, 0.0, 9.8]] * 4))
        return draws, env.state.clone(), env.disturbance.clone(), env.render_depth()

    a, b, c = run(3), run(3), run(4)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    assert not torch.equal(a[0], c[0]) and not torch.equal(a[1], c[1])


@pytest.mark.parametrize("field, value", [
    ("disturbance_process", "bogus"), ("camera_fov_draw", "iteration"), ("camera_fov_spread", 1.0),
    ("camera_fov_spread", -0.1), ("yaw_rate_std", -1.0), ("camera_pitch_std_deg", -1.0),
    ("initial_velocity_std", -0.2), ("initial_command_std", -0.1), ("disturbance_tau", 0.1),
])
def test_invalid_randomisation_config_raises_value_error_naming_field(field, value):
    with pytest.raises(ValueError, match=field):
        SimConfig(**{field: value})


# -- stepping (moved from test_dynamics.py) ------------------------------------------------
def test_env_is_deterministic_given_seed_and_actions():
    def run(seed):
        env = QuadEnv(SimConfig(batch_size=4), seed=seed).reset()  # fresh random scenes
        for _k in range(20):
            env.step(torch.tensor([[1.0, 0.0, 9.8]] * 4))
        return env.state.clone(), env.render_depth()

    (state_a, depth_a), (state_b, depth_b) = run(3), run(3)
    assert torch.equal(state_a, state_b) and torch.equal(depth_a, depth_b)
    assert not torch.equal(run(3)[0], run(4)[0])


def test_reset_draws_a_fresh_scene_per_environment():
    env = QuadEnv(SimConfig(batch_size=3), seed=0).reset()
    assert env.scene.batch_size == 3 and env.max_speed.shape == (3,)
    torch.testing.assert_close(env.p, env.scene.start)
    torch.testing.assert_close(env.goal, env.scene.goal)
    first = env.scene.spheres.clone()
    env.reset()
    assert not torch.equal(first, env.scene.spheres)
    # starts clear: obstacles >= 1 m away, the ground (z = -1) >= 0.5 m below
    assert (env.obstacle_distance(env.p[:, None])[:, 0] >= 0.5 - 1e-6).all()
    with pytest.raises(ValueError, match="scene"):
        env.reset(scene="forest")


def test_float32_follows_float64():
    def run(dtype):
        env = QuadEnv(SimConfig(batch_size=4), seed=11, dtype=dtype).reset(scene=None)
        for _k in range(50):
            env.step(torch.tensor([[1.0, 0.5, 9.8]] * 4, dtype=dtype))
        return env.state.double()

    torch.testing.assert_close(run(torch.float32), run(torch.float64), rtol=1e-4, atol=1e-4)


def test_hover_command_holds_position_without_noise():
    cfg = SimConfig(batch_size=2, randomize=False, dt_jitter=0.0)
    env = QuadEnv(cfg, dtype=torch.float64).reset(scene=None)
    hover = torch.tensor([[0.0, 0.0, cfg.gravity]] * 2, dtype=torch.float64)
    for _ in range(100):
        env.step(hover)
    assert env.p.abs().max() < 1e-9
    torch.testing.assert_close(env.R[0], torch.eye(3, dtype=torch.float64))


def test_attitude_up_axis_follows_thrust_and_forward_follows_heading():
    cfg = SimConfig(batch_size=1, randomize=False, dt_jitter=0.0)
    goal = torch.tensor([[0.0, 1000.0, 0.0]], dtype=torch.float64)
    env = QuadEnv(cfg, dtype=torch.float64).reset(goal=goal, scene=None)
    thrust = torch.tensor([[0.0, 3.0, 9.8]], dtype=torch.float64)
    for _ in range(60):
        env.step(thrust)
    R = env.R[0]
    torch.testing.assert_close(R[:, 2], thrust[0] / thrust[0].norm(), atol=1e-6, rtol=0)
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-9, rtol=0)
    # forward axis: the goal's direction +y, made orthogonal to the tilted up axis
    h = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    up = R[:, 2]
    expected = (h - (h @ up) * up) / (h - (h @ up) * up).norm()
    torch.testing.assert_close(R[:, 0], expected, atol=1e-6, rtol=0)


def test_constant_command_reaches_drag_limited_speed():
    """With linear drag only, a constant horizontal thrust a_x settles at v = a_x / theta_2."""
    cfg = SimConfig(batch_size=1, randomize=False, dt_jitter=0.0, drag_quadratic=0.0)
    env = QuadEnv(cfg, dtype=torch.float64).reset(scene=None)
    cmd = torch.tensor([[1.5, 0.0, cfg.gravity]], dtype=torch.float64)
    for _ in range(600):
        env.step(cmd)
    assert abs(env.v[0, 0].item() - 1.5 / cfg.drag_linear) < 2e-2


BAD_ACTIONS = {
    "shape": (torch.zeros(4, 2), "shape"),
    "batch": (torch.zeros(3, 3), "shape"),
    "dtype": (torch.zeros(4, 3, dtype=torch.float64), "dtype"),
    "noncontig": (torch.zeros(3, 4).t(), "contiguous"),
    "nan": (torch.full((4, 3), float("nan")), "NaN"),
    "type": (None, "torch.Tensor"),
}


@pytest.mark.parametrize("case", sorted(BAD_ACTIONS))
def test_bad_action_raises_value_error_naming_problem(case):
    env = QuadEnv(SimConfig(batch_size=4)).reset()
    action, word = BAD_ACTIONS[case]
    with pytest.raises(ValueError, match=word):
        env.step(action)


def test_action_on_other_device_is_rejected():
    env = QuadEnv(SimConfig(batch_size=4)).reset()
    with pytest.raises(ValueError, match="device"):
        env.step(torch.zeros(4, 3, device="meta"))


@pytest.mark.parametrize("field, value", [("dt", 0.0), ("dt", -0.1), ("latency_lambda", -1.0),
                                          ("batch_size", 0), ("decay_mode", "bogus"),
                                          ("decay_alpha", -1.0), ("drag_linear", -0.1)])
def test_invalid_config_raises_value_error_naming_field(field, value):
    with pytest.raises(ValueError, match=field):
        SimConfig(**{field: value})


def test_a_moving_scene_of_batch_one_is_shared_by_every_environment():
    from taichi_quad import Scene
    scene = Scene.create(spheres=[[5.0, 0.0, 0.0, 0.5]], sphere_velocities=[[0.0, 1.0, 0.0]])
    env = QuadEnv(SimConfig(batch_size=3), seed=0).reset(scene=scene)
    for _ in range(15):
        env.step(torch.tensor([[0.0, 0.0, 9.80665]] * 3))
    assert env.scene.batch_size == 3
    moved = env.scene.spheres[:, 0, 1]
    torch.testing.assert_close(moved, env.time.to(moved.dtype))  # y = v t, each env its own clock


def test_bad_constructor_arguments_and_use_before_reset_are_named():
    with pytest.raises(ValueError, match="config must be a SimConfig"):
        QuadEnv({"batch_size": 2})
    for seed in (None, 1.5, True, -1):
        with pytest.raises(ValueError, match="seed must be an integer"):
            QuadEnv(SimConfig(batch_size=2), seed=seed)
    env = QuadEnv(SimConfig(batch_size=2))
    for call in (env.render_depth, env.depth_input, env.camera_rotation, lambda: env.v, lambda: env.R,
                 lambda: env.obstacle_distance(torch.zeros(2, 1, 3))):
        with pytest.raises(RuntimeError, match=r"call reset\(\) before"):
            call()


def test_reset_and_sensing_arguments_of_the_wrong_kind_are_named():
    env = QuadEnv(SimConfig(batch_size=2))
    for scene in (123, {"spheres": []}):
        with pytest.raises(ValueError, match="scene must be a Scene"):
            env.reset(scene=scene)
    with pytest.raises(ValueError, match="scene has a batch of 3: must be 1"):
        env.reset(scene=Scene.create(batch_size=3))
    with pytest.raises(ValueError, match="swarm must be"):
        env.reset(swarm="groups of 2")
    env.reset(scene=None)
    for max_depth in (-1.0, float("nan"), "far", True):
        with pytest.raises(ValueError, match="max_depth must be"):
            env.render_depth(max_depth=max_depth)
    for points in (torch.zeros(2, 3), torch.zeros(3, 1, 3), [[0.0, 0.0, 0.0]]):
        with pytest.raises(ValueError, match=r"points must be a tensor of shape \[B = 2, K, 3\]"):
            env.obstacle_distance(points)
    with pytest.raises(ValueError, match="generator must be"):
        env.depth_input(generator=7)
