"""The published recipe's last details against twins of the published code
(HenryHuYu/DiffPhysDrone): the start and goal draw (`env_cuda.py`, `reset`), the yaw
law (`src/dynamics_kernel.cu`, `update_state_vec`), the state projection (`model.py`,
`v_proj`), the dt draw (`main_cuda.py`) and the swarm's inter-drone gradient."""
import math

import numpy as np
import pytest
import torch

from policies.bptt import trainer as T
from policies.config import preset
from policies.network import STATE_PROJ_INIT_SCALE, CRNNPolicy
from policies.observation import state_dim
from taichi_quad import QuadEnv, Scene, SimConfig, obstacle_distance, random_scenes
from taichi_quad import dynamics as dyn
from taichi_quad import training_scenes as tsc
from taichi_quad.swarm import Swarm, draw_swarm

from conftest import random_state_and_params

F64 = torch.float64
GRAVITY = 9.80665


# -- start and goal -------------------------------------------------------------------------------
def code_start_goal_twin(max_speed: torch.Tensor, group_size: int, generator: torch.Generator):
    """`env_cuda.py`'s reset, line by line (torch on the CPU, one generator), for B drones
    in groups of G: p_init and p_end repeated over the batch, `scale` = (s, rd + 0.5,
    rand - 0.5), `p = p_init * scale + randn * 0.1`."""
    B = max_speed.shape[0]
    p_init = torch.tensor([[-1.5, -3., 1], [9.5, -3., 1], [-0.5, 1., 1], [8.5, 1., 1],
                           [0.0, 3., 1], [8.0, 3., 1], [-1.0, -1., 1], [9.0, -1., 1]],
                          dtype=F64).repeat(B // 8 + 7, 1)[:B]
    p_end = torch.tensor([[8., 3., 1], [0., 3., 1], [8., -1., 1], [0., -1., 1],
                          [8., -3., 1], [0., -3., 1], [8., 1., 1], [0., 1., 1]],
                         dtype=F64).repeat(B // 8 + 7, 1)[:B]
    scale = (max_speed[:, None] - 0.5).clamp_min(1)
    rd = torch.rand((B // group_size, 1), generator=generator, dtype=F64).repeat_interleave(group_size, 0)
    scale = torch.cat([scale, rd + 0.5, torch.rand(scale.shape, generator=generator, dtype=F64) - 0.5], -1)
    p = p_init * scale + torch.randn(scale.shape, generator=generator, dtype=F64) * 0.1
    p_target = p_end * scale + torch.randn(scale.shape, generator=generator, dtype=F64) * 0.1
    return p, p_target


def test_start_and_goal_are_the_codes_draw_number_for_number():
    for group_size, B in ((1, 64), (4, 64), (8, 256)):
        v_max = 0.75 + 2.5 * torch.rand(B // group_size, generator=torch.Generator().manual_seed(B),
                                        dtype=F64).repeat_interleave(group_size)
        ours = tsc.code_start_goal(tsc.code_x_scale(v_max), group_size, torch.Generator().manual_seed(3))
        twin = code_start_goal_twin(v_max, group_size, torch.Generator().manual_seed(3))
        for got, want in zip(ours, twin, strict=True):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-15)


def test_training_start_goal_lateral_offset_is_the_codes_at_every_speed():
    """At v_max 3 m/s the obstacles are stretched 2.8x sideways, start and goal not: the
    lateral offset is 2 or 6 m times U(0.5, 1.5) (p90 under 10 m; ours was 16.8 m)."""
    for v in (3.0, 12.0):
        scene, start, goal, _ = random_scenes(512, torch.Generator().manual_seed(5), max_speed=v,
                                              ground_voxels=True, dtype=F64)
        lateral = (goal[:, 1] - start[:, 1]).abs()
        assert float(lateral.quantile(0.9)) < 10.0 and float(lateral.max()) < 9.0 + 1.0
        assert float(lateral.min()) > 1.0 - 0.5  # every pattern crosses the corridor
        assert float(scene.spheres[..., 1].abs().max()) > 9.0 * tsc.code_y_stretch(torch.tensor(v)) * 0.9


def test_train_preset_single_agent_draws_the_codes_starts_and_goals():
    cfg = preset("single-agent").replace(batch_size=64, scene_yaw_rotation=False)
    g = T.iteration_generator(cfg.seed, 0)
    _, start, goal, max_speed, _ = T.draw_episodes(cfg, g)
    s = tsc.code_x_scale(max_speed.double())
    index = torch.arange(64) % 8
    x0 = torch.tensor(tsc.CODE_STARTS, dtype=F64)[index, 0]
    assert (start[:, 0].double() - x0 * s).abs().max() < 0.5
    lateral_factor = start[:, 1].double() / torch.tensor(tsc.CODE_STARTS, dtype=F64)[index, 1]
    assert lateral_factor.min() > 0.5 - 0.4 and lateral_factor.max() < 1.5 + 0.4


def test_a_swarm_group_shares_its_lateral_factor_and_yaw_but_not_its_patterns():
    from taichi_quad.swarm import group_scenes
    straight = group_scenes(8, 8, torch.Generator().manual_seed(2), dtype=F64)
    turned = group_scenes(8, 8, torch.Generator().manual_seed(2), dtype=F64, yaw_rotation=True)
    scene, start, goal, v_max = straight
    assert scene.batch_size == 8 and start.shape == (64, 3) and torch.equal(v_max[::8].repeat_interleave(8), v_max)
    # The eight drones of a group fly the eight patterns, four each way, with one lateral factor.
    index = torch.arange(64) % 8
    assert torch.equal(goal[:, 0] > start[:, 0], index % 2 == 0)
    lateral = (start[:, 1] / torch.tensor(tsc.CODE_STARTS, dtype=F64)[index, 1]).reshape(8, 8)
    assert float((lateral - lateral.mean(dim=1, keepdim=True)).abs().max()) < 0.35
    # The scene's yaw (drawn last) turns every drone of the group by the same angle.
    def angle(s_, g_):
        d = g_ - s_
        return torch.atan2(d[:, 1], d[:, 0])
    turn = torch.remainder(angle(turned[1], turned[2]) - angle(start, goal) + math.pi, 2 * math.pi) - math.pi
    turn = turn.reshape(8, 8)
    torch.testing.assert_close(turn, turn[:, :1].expand(8, 8), rtol=0, atol=1e-9)
    assert float(turn.abs().max()) <= 0.75 + 1e-9 and float(turn.abs().max()) > 0.1


# -- the yaw law ------------------------------------------------------------------------------------
def update_state_vec_twin(R, a_thr, v_pred, alpha, yaw_inertia):
    """`update_state_vec_cuda_kernel`, line by line in NumPy (float64)."""
    R_new = np.zeros_like(R)
    for b in range(R.shape[0]):
        ax, ay, az = a_thr[b, 0], a_thr[b, 1], a_thr[b, 2] + 9.80665
        thrust = math.sqrt(ax * ax + ay * ay + az * az)
        ux, uy, uz = ax / thrust, ay / thrust, az / thrust
        fx = R[b, 0, 0] * yaw_inertia[b] + v_pred[b, 0]
        fy = R[b, 1, 0] * yaw_inertia[b] + v_pred[b, 1]
        fz = R[b, 2, 0] * yaw_inertia[b] + v_pred[b, 2]
        t = math.sqrt(fx * fx + fy * fy + fz * fz)
        fx = (1 - alpha[b]) * (fx / t) + alpha[b] * R[b, 0, 0]
        fy = (1 - alpha[b]) * (fy / t) + alpha[b] * R[b, 1, 0]
        fz = (1 - alpha[b]) * (fz / t) + alpha[b] * R[b, 2, 0]
        fz = (fx * ux + fy * uy) / -uz
        t = math.sqrt(fx * fx + fy * fy + fz * fz)
        fx, fy, fz = fx / t, fy / t, fz / t
        R_new[b, 0] = (fx, uy * fz - uz * fy, ux)
        R_new[b, 1] = (fy, uz * fx - ux * fz, uy)
        R_new[b, 2] = (fz, ux * fy - uy * fx, uz)
    return R_new


def test_attitude_is_the_codes_update_state_vec():
    """The step's new attitude against the twin, fed what the code feeds it: the
    filtered command as a net acceleration (u_hat - g), the raw target vector and
    alpha = e^{-r dt}."""
    state, action, params = random_state_and_params(64, seed=21)
    out = dyn.dynamics_step(state, action, params)
    u_hat = out[:, dyn.U_HAT:dyn.U_HAT + 3].numpy()
    upright = u_hat[:, 2] > 0.5
    assert upright.sum() > 50
    p = params.numpy()
    alpha = np.exp(-p[:, dyn.PARAM_YAW_RATE] * p[:, dyn.PARAM_DT])
    want = update_state_vec_twin(state[:, dyn.ROT:].reshape(-1, 3, 3).numpy(),
                                 u_hat - np.array([0.0, 0.0, GRAVITY]),
                                 p[:, dyn.PARAM_HEADING:dyn.PARAM_HEADING + 3], alpha, p[:, dyn.PARAM_YAW_INERTIA])
    got = out[:, dyn.ROT:].reshape(-1, 3, 3).numpy()
    # atol: the kernel's normalisations carry NORM_EPS = 1e-12 under the square root.
    np.testing.assert_allclose(got[upright], want[upright], rtol=0, atol=1e-9)


def test_yaw_inertia_holds_the_heading_near_the_goal_and_not_far_from_it():
    """h = n(5 f + t): a target 0.5 m to the side barely turns the drone, one 50 m to the
    side turns it as a unit target would."""
    cfg = SimConfig(batch_size=2, randomize=False)
    turned = []
    for distance in (0.5, 50.0):
        env = QuadEnv(cfg, dtype=F64).reset(scene=None, start=torch.zeros(2, 3, dtype=F64),
                                            goal=torch.tensor([[10.0, 0, 0], [10.0, 0, 0]], dtype=F64))
        hover = torch.tensor([[0.0, 0.0, GRAVITY]] * 2, dtype=F64)
        for _ in range(10):
            env.step(hover, heading=torch.tensor([[0.0, distance, 0.0]] * 2, dtype=F64))
        turned.append(math.atan2(float(env.R[0, 1, 0]), float(env.R[0, 0, 0])))
    assert turned[1] > 0.9 and turned[0] < 0.4 * turned[1]


def test_initial_heading_is_built_like_the_codes_from_the_goal_direction():
    cfg = SimConfig(batch_size=6, initial_heading_std=0.0)
    start = torch.randn(6, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    goal = start + torch.tensor([[5.0, 3.0, 1.0]] * 6, dtype=F64)
    env = QuadEnv(cfg, seed=4, dtype=F64).reset(scene=None, start=start, goal=goal)
    to_goal = (goal - start) / (goal - start).norm(dim=1, keepdim=True)
    want = update_state_vec_twin(np.zeros((6, 3, 3)), env.u_hat.numpy() - np.array([0.0, 0.0, GRAVITY]),
                                 to_goal.numpy(), np.zeros(6), np.full(6, 5.0))
    np.testing.assert_allclose(env.R.numpy(), want, rtol=0, atol=1e-12)
    noisy = QuadEnv(SimConfig(batch_size=2000), seed=4, dtype=F64).reset(
        scene=None, goal=torch.tensor([[20.0, 0.0, 0.0]] * 2000, dtype=F64))
    yaw = torch.atan2(noisy.R[:, 1, 0], noisy.R[:, 0, 0])
    assert 0.15 < float(yaw.std()) < 0.25  # N(0, 0.2^2) per axis around a unit vector


# -- the dt draw ------------------------------------------------------------------------------------
def test_dt_is_drawn_once_per_step_for_the_batch_or_per_environment():
    for draw, equal in (("batch", True), ("environment", False)):
        env = QuadEnv(SimConfig(batch_size=8, dt_draw=draw), seed=2).reset(scene=None)
        env.step(env.u_hat.contiguous())
        assert bool((env.last_dt == env.last_dt[0]).all()) == equal
        assert (env.last_dt - 1 / 15).abs().max() < 0.05 / 15 * 5


# -- the state projection -------------------------------------------------------------------------
def test_state_projection_has_the_codes_bias_and_init_scale():
    torch.manual_seed(0)
    policy = CRNNPolicy()
    fan_in = state_dim(True)
    assert policy.state_proj.bias is not None and policy.state_proj.bias.shape == (192,)
    bound = STATE_PROJ_INIT_SCALE / math.sqrt(fan_in)  # nn.Linear draws U(-1/sqrt(fan_in), +) then x 0.5
    assert float(policy.state_proj.weight.detach().abs().max()) <= bound + 1e-7
    assert float(policy.state_proj.weight.detach().abs().max()) > 0.9 * bound


def test_a_checkpoint_without_the_projection_bias_loads_as_the_same_policy():
    torch.manual_seed(1)
    old = CRNNPolicy()
    with torch.no_grad():
        old.state_proj.bias.zero_()
    weights = {k: v for k, v in old.state_dict().items() if k != "state_proj.bias"}
    new = CRNNPolicy()
    new.load_state_dict(weights)
    assert torch.equal(new.state_proj.bias, torch.zeros(192))
    depth, state = torch.randn(3, 12, 16), torch.randn(3, state_dim(True))
    hidden = torch.zeros(3, 192)
    for got, want in zip(new(depth, state, hidden), old(depth, state, hidden), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)


# -- the swarm's inter-drone gradient --------------------------------------------------------------
def test_other_drone_gradient_flag_holds_the_other_drone_fixed():
    empty = Scene.create(batch_size=1, dtype=F64)
    pts = torch.tensor([[[0.0, 0.0, 0.0]], [[0.35, 0.1, 0.05]]], dtype=F64, requires_grad=True)
    grads = {}
    for flag in (True, False):
        swarm = Swarm(group_size=2, radius=0.15, height_ratio=0.5, other_drone_gradient=flag)
        d = obstacle_distance(empty, pts, signed=True, swarm=swarm)[0, 0]  # drone 0's distance to drone 1
        grads[flag] = torch.autograd.grad(d, pts)[0][:, 0]
    torch.testing.assert_close(grads[False][0], grads[True][0], rtol=0, atol=0)
    assert float(grads[True][1].norm()) > 0.5 and torch.equal(grads[False][1], torch.zeros(3, dtype=F64))


def test_swarm_presets_use_the_codes_own_drone_gradient():
    for name in ("swarm", "swarm-cpu"):
        cfg = preset(name)
        assert cfg.swarm_gradient == "own"
    cfg = preset("swarm-cpu").replace(batch_size=8, horizon=4, group_sizes=(4, 4))
    for gradient, flag in (("own", False), ("both", True)):
        episodes = T.episode_env(cfg.replace(swarm_gradient=gradient), 0)
        assert episodes.env.swarm.other_drone_gradient is flag


def test_swap_scenes_train_a_share_of_a_swarm_runs_iterations_with_gates_narrowing():
    """`swap_probability`: the groups of an iteration fly the swap task's wall, G / 2 drones
    a side, each to the start of the one facing it; the curriculum narrows the gates from
    up to 4 m at iteration 0 to up to 1.5 m at `swap_curriculum_iters`."""
    cfg = preset("swarm-cpu").replace(batch_size=16, horizon=4, group_sizes=(8, 8), swap_probability=1.0,
                                      swap_curriculum_iters=100)
    cfg.validate()
    assert [cfg.swap_gate_side(i) for i in (0, 50, 100, 300)] == [4.0, 2.75, 1.5, 1.5]

    swarm = draw_swarm((8, 8), (0.1, 0.15), 0.5, torch.Generator().manual_seed(0))

    def gate_sides(iteration):
        scene, start, goal, max_speed, _ = T.draw_episodes(cfg, T.iteration_generator(0, iteration), swarm,
                                                           iteration)
        assert scene.name == "swap" and scene.batch_size == 2 and start.shape == (16, 3)
        # Each drone's goal is the start of the drone facing it, across the wall at x = 0.
        assert torch.equal(torch.sign(start[:, 0]), -torch.sign(goal[:, 0]))
        assert torch.equal(max_speed[:8], max_speed[:1].expand(8))  # one speed a group
        below = scene.boxes[:, 2]   # the box below the opening: its y half-extent is half the side
        return 2 * below[:, 4]

    early = torch.cat([gate_sides(i) for i in range(0, 8)])
    late = torch.cat([gate_sides(i) for i in range(100, 108)])
    assert early.min() >= 1.0 - 1e-6 and early.max() > 2.0 and early.max() <= 4.0 + 1e-6
    assert late.min() >= 1.0 - 1e-6 and late.max() <= 1.5 + 1e-6
    # Off (the preset), the swarm iteration is the training distribution's, drawn as before.
    plain = preset("swarm-cpu").replace(batch_size=16, horizon=4, group_sizes=(8, 8))
    assert T.draw_episodes(plain, T.iteration_generator(0, 0), swarm)[0].name != "swap"
    for changes in ({"swap_probability": 0.5, "group_sizes": (1, 1)},
                    {"swap_probability": 0.5, "group_sizes": (3, 3), "batch_size": 6},
                    {"swap_curriculum_iters": 10}):
        with pytest.raises(ValueError, match="swap"):
            preset("swarm-cpu").replace(**changes).validate()


def test_swarm_forest_scenes_train_their_share_of_a_swarm_runs_iterations_abreast():
    """`swarm_forest_probability`: the groups of an iteration fly `forest` family scenes,
    G drones abreast 1 m apart, each to the goal straight ahead of it, one speed a group;
    the share is of all iterations, beside the swap's."""
    cfg = preset("swarm-cpu").replace(batch_size=16, horizon=4, group_sizes=(8, 8), swap_probability=0.3,
                                      swarm_forest_probability=0.4)
    cfg.validate()
    swarm = draw_swarm((8, 8), (0.1, 0.15), 0.5, torch.Generator().manual_seed(0))
    names = []
    for iteration in range(200):
        scene, start, goal, max_speed, _ = T.draw_episodes(cfg, T.iteration_generator(0, iteration), swarm,
                                                           iteration)
        names.append(scene.name)
        if scene.name != "forest":
            continue
        assert scene.batch_size == 2 and start.shape == (16, 3)
        lateral = (start[:, 1] - start[:, 1].reshape(2, 8).mean(1).repeat_interleave(8)).reshape(2, 8)
        # Abreast 1 m apart (each start jittered by 0.1 m), each goal straight across the forest.
        assert torch.allclose(lateral, torch.arange(-3.5, 4.0, 1.0).expand(2, 8), atol=0.5)
        assert torch.allclose(goal[:, 1] - start[:, 1], (goal[:, 1] - start[:, 1]).reshape(2, 8)[:, :1]
                              .repeat_interleave(8, 0).flatten(), atol=0.5)
        assert torch.equal(max_speed[:8], max_speed[:1].expand(8)) and max_speed.min() > 0
        assert (obstacle_distance(scene.to(torch.float64), start.double().reshape(2, 8, 3)) > 0).all()
    share = {name: names.count(name) / len(names) for name in ("forest", "swap")}
    assert abs(share["forest"] - 0.4) < 0.1 and abs(share["swap"] - 0.3) < 0.1, share
    for changes in ({"swarm_forest_probability": 0.5, "group_sizes": (1, 1)},
                    {"swarm_forest_probability": 0.6, "swap_probability": 0.5}):
        with pytest.raises(ValueError, match="swarm_forest_probability"):
            preset("swarm-cpu").replace(**changes).validate()
