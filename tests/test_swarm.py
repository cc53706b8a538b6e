"""Swarms: groups of drones sharing a scene and seeing each other (taichi_quad/swarm.py),
the swarm presets and the swap task's classification (policies/evaluation/swarm.py)."""
import math

import numpy as np
import pytest
import torch

from policies.bptt import trainer as T
from policies.config import TrainConfig, preset
from taichi_quad import QuadEnv, Scene, SimConfig, obstacle_distance, random_scenes, render_depth
from taichi_quad.distance import nearest_point
from taichi_quad.render import NO_HIT_DEPTH
from taichi_quad.swarm import Swarm, group_scenes, pairwise_distances

from reference.geometry import reference_depth, reference_nearest, reference_rays, reference_spheroid_nearest
from reference.render import render_depth_eager

F64 = torch.float64


def facing(forward) -> torch.Tensor:
    """[B, 3, 3] level camera axes (forward, left, up) facing each horizontal direction."""
    f = torch.as_tensor(forward, dtype=F64) * torch.tensor([1.0, 1.0, 0.0], dtype=F64)
    f = torch.nn.functional.normalize(f, dim=1)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand_as(f)
    return torch.stack([f, torch.cross(up, f, dim=1), up], dim=2).contiguous()


def random_cameras(B, g, spread=1.5):
    pos = spread * torch.randn(B, 3, generator=g, dtype=F64)
    q, _ = torch.linalg.qr(torch.randn(B, 3, 3, generator=g, dtype=F64))
    q = q * torch.linalg.det(q).sign()[:, None, None]
    return pos.contiguous(), q.contiguous()


# -- seeing each other ------------------------------------------------------------------------
def test_two_drones_on_a_collision_course_see_each_other_in_depth():
    swarm = Swarm(group_size=2, radius=0.15, height_ratio=0.5)
    pos = torch.tensor([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]], dtype=F64)
    R = facing([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    empty = Scene.create(batch_size=1, dtype=F64)
    depth = render_depth(empty, pos, R, swarm=swarm)
    alone = render_depth(empty, pos, R)
    assert bool((alone == NO_HIT_DEPTH).all())
    # The centre rays meet the other drone's near side, on its surface, just beyond 3 - r.
    rays = torch.as_tensor(reference_rays(R, 64, 48, 0.82))
    for b in range(2):
        centre = depth[b, 23:25, 31:33]
        assert bool(((centre > 3.0 - 0.15) & (centre < 3.0 - 0.1)).all())
        v = pos[b] + centre[..., None] * rays[b, 23:25, 31:33] - pos[1 - b]
        on_surface = (v[..., 0] ** 2 + v[..., 1] ** 2) / 0.15 ** 2 + v[..., 2] ** 2 / 0.075 ** 2
        torch.testing.assert_close(on_surface, torch.ones_like(on_surface), rtol=0, atol=1e-9)
        hit = depth[b] < NO_HIT_DEPTH
        # Flattened: it spans more columns than rows (semi-axes r, r, r / 2).
        rows, cols = hit.any(dim=1).sum().item(), hit.any(dim=0).sum().item()
        assert 0 < rows < cols
    for ref in (render_depth_eager(empty, pos, R, swarm=swarm),
                torch.as_tensor(reference_depth(empty, pos, R, swarm=swarm))):
        torch.testing.assert_close(depth, ref, rtol=0, atol=1e-9)


def test_swarm_render_is_exact_with_culling_against_both_twins():
    g = torch.Generator().manual_seed(3)
    swarm = Swarm(group_size=4, radius=0.13, height_ratio=0.5)
    scene, _, _, _ = random_scenes(2, g, dtype=F64)
    pos, R = random_cameras(8, g, spread=1.0)
    pos = pos + torch.tensor([3.0, 0.0, 0.5], dtype=F64)
    depth = render_depth(scene, pos, R, swarm=swarm)
    assert torch.equal(depth, render_depth(scene, pos, R, swarm=swarm, cull=False))
    assert torch.equal(depth, render_depth(scene, pos, R, swarm=swarm, tile=3))
    torch.testing.assert_close(depth, render_depth_eager(scene, pos, R, swarm=swarm), rtol=0, atol=1e-9)
    torch.testing.assert_close(depth, torch.as_tensor(reference_depth(scene, pos, R, swarm=swarm)),
                               rtol=0, atol=1e-9)
    alone = torch.as_tensor(reference_depth(scene, pos, R))
    assert bool((depth < alone - 1e-9).any()) and bool((depth <= alone + 1e-9).all())  # the drones show up


# -- distance -------------------------------------------------------------------------------
@pytest.mark.parametrize("height_ratio", [0.5, 0.25, 1.0])
def test_drone_distance_matches_the_spheroid_geometry(height_ratio):
    g = torch.Generator().manual_seed(5)
    swarm = Swarm(group_size=2, radius=0.14, height_ratio=height_ratio)
    empty = Scene.create(batch_size=1, dtype=F64)
    K = 64
    # Points from far outside to deep inside, with on-axis and equatorial cases.
    scale = torch.cat([torch.full((K // 2,), 0.05), torch.full((K // 2,), 0.6)])
    offset = torch.randn(K, 3, generator=g, dtype=F64) * scale[:, None].to(F64)
    offset[0] = torch.tensor([0.0, 0.0, 0.03])
    offset[1] = torch.tensor([0.02, -0.01, 0.0])
    offset[2] = torch.tensor([0.0, 0.0, 0.0])
    offset[3] = torch.tensor([0.5, 0.0, 0.0])
    centre = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    pts = torch.stack([centre + offset, centre.expand(K, 3)]).contiguous()        # [2, K, 3]
    s = obstacle_distance(empty, pts, signed=True, swarm=swarm)[0]
    q = nearest_point(empty, pts, swarm=swarm)[0]
    for k in range(K):
        q_ref, s_ref = reference_spheroid_nearest(pts[0, k].numpy(), centre.numpy(), 0.14, height_ratio)
        assert abs(s[k].item() - s_ref) < 1e-9, (k, s[k].item(), s_ref)
        # The nearest point is on the surface and p - q is normal to it there.
        v = (q[k] - centre).numpy()
        assert abs((v[0] ** 2 + v[1] ** 2) / 0.14 ** 2 + v[2] ** 2 / (height_ratio * 0.14) ** 2 - 1) < 1e-9
        if k != 2:  # at the centre both poles are nearest
            assert np.abs(q[k].numpy() - q_ref).max() < 1e-6
    # Against the whole twin: scene surfaces and drones together.
    scene, _, _, _ = random_scenes(1, g, dtype=F64)
    q_ref, s_ref = reference_nearest(scene, pts, swarm=swarm)
    torch.testing.assert_close(obstacle_distance(scene, pts, signed=True, swarm=swarm), torch.as_tensor(s_ref),
                               rtol=0, atol=1e-9)


def test_drone_distance_gradient_reaches_both_drones_and_moves_them_apart():
    swarm = Swarm(group_size=2, radius=0.15, height_ratio=0.5)
    empty = Scene.create(batch_size=1, dtype=F64)
    g = torch.Generator().manual_seed(7)
    pts = torch.tensor([[[0.0, 0.0, 0.0], [0.3, 0.1, 0.05]], [[0.4, 0.05, 0.1], [0.9, 0.3, -0.1]]],
                       dtype=F64) + 0.01 * torch.randn(2, 2, 3, generator=g, dtype=F64)
    pts.requires_grad_(True)
    # d(b = 0) + d(b = 1): each point sees the other drone's point of the same index.
    assert torch.autograd.gradcheck(lambda x: obstacle_distance(empty, x, signed=True, swarm=swarm), (pts,))
    d = obstacle_distance(empty, pts[:, :1], signed=True, swarm=swarm)[0, 0]
    grad0, grad1 = torch.autograd.grad(d, pts)[0][:, 0]
    torch.testing.assert_close(grad1, -grad0)
    apart = (pts[0, 0] - pts[1, 0]).detach()
    assert float(grad0 @ apart) > 0 and float(grad1 @ -apart) > 0  # ascent separates them
    # One descent step on an avoidance penalty separates them.
    x = pts.detach()[:, :1].clone().requires_grad_(True)
    penalty = torch.relu(1.0 - obstacle_distance(empty, x, signed=True, swarm=swarm)).square().sum()
    penalty.backward()
    moved = x.detach() - 0.05 * x.grad
    assert (moved[0, 0] - moved[1, 0]).norm() > (x[0, 0] - x[1, 0]).detach().norm()


# -- groups ---------------------------------------------------------------------------------
def test_groups_share_exactly_one_scene():
    g = torch.Generator().manual_seed(11)
    scene, start, goal, v_max = group_scenes(3, 4, g, dtype=F64)
    assert scene.batch_size == 3 and start.shape == (12, 3) and goal.shape == (12, 3)
    assert torch.equal(v_max, v_max[::4].repeat_interleave(4))
    # Every start and goal has its clearance from its group's scene.
    swarm = Swarm(group_size=4, radius=0.1)
    for points in (start, goal):
        alone = torch.cat([obstacle_distance(scene.index(b // 4), points[b:b + 1].contiguous()) for b in range(12)])
        assert bool((alone > 0.5 - 1e-9).all())
    # Drone b flies in scene b // 4: its image is that scene's image with its group.
    pos, R = start.contiguous(), facing(goal - start)
    depth = render_depth(scene, pos, R, swarm=swarm)
    for group in range(3):
        rows = slice(4 * group, 4 * group + 4)
        alone = render_depth(scene.index(group), pos[rows].contiguous(), R[rows].contiguous(), swarm=swarm)
        assert torch.equal(depth[rows], alone)
    # Training episodes of the swarm preset: one scene per group in the environment.
    cfg = preset("swarm-cpu").replace(batch_size=16, horizon=4, iters=1)
    env = T.episode_env(cfg, 0).env
    assert env.swarm is not None and env.scene.batch_size == 16 // env.swarm.group_size
    assert env.swarm.group_size in (4, 8) and 0.1 <= env.swarm.radius <= 0.15
    # A group's drones share one clock.
    env.step(torch.tensor([0.0, 0.0, 9.80665]).expand(16, 3).contiguous())
    G = env.swarm.group_size
    assert torch.equal(env.last_dt, env.last_dt[::G].repeat_interleave(G))


def test_a_drone_never_sees_the_drones_of_another_group():
    swarm = Swarm(group_size=2, radius=0.15)
    empty = Scene.create(batch_size=1, dtype=F64)
    # Group 0: drones 0, 1 far apart; group 1: drones 2, 3 right in front of drone 0.
    pos = torch.tensor([[0.0, 0.0, 0.0], [0.0, 30.0, 0.0], [1.0, 0.0, 0.0], [1.5, 0.0, 0.0]], dtype=F64)
    R = facing([[1.0, 0.0, 0.0]] * 4)
    depth = render_depth(empty, pos, R, swarm=swarm)
    assert bool((depth[0] == NO_HIT_DEPTH).all())
    assert bool((depth[2] < NO_HIT_DEPTH).any())        # drone 2 sees drone 3, its own group
    d = obstacle_distance(empty, pos, swarm=swarm)
    assert d[0].item() > 29 and abs(d[2].item() - 0.35) < 1e-12
    pair = pairwise_distances(pos, 2)
    assert pair.shape == (4, 2) and math.isinf(pair[0, 0].item()) and abs(pair[0, 1].item() - 30) < 1e-12


def test_a_group_of_one_is_the_single_agent_case_bit_for_bit():
    g = torch.Generator().manual_seed(13)
    scene, start, goal, _ = random_scenes(4, g)
    cfg = SimConfig(batch_size=4)
    runs = []
    for swarm in (None, Swarm(group_size=1, radius=0.12)):
        env = QuadEnv(cfg, seed=2).reset(start=start, goal=goal, scene=scene, swarm=swarm)
        record = []
        for k in range(4):
            action = torch.tensor([0.5 * k, -0.3, 9.9]).expand(4, 3).contiguous()
            env.step(action)
            pts = (env.p[:, None] + env.v[:, None] * torch.linspace(0, 1 / 15, 3)[None, :, None]).contiguous()
            record += [env.state.detach().clone(), env.render_depth(), env.obstacle_distance(pts).detach()]
        runs.append(record)
    assert all(torch.equal(a, b) for a, b in zip(*runs, strict=True))
    # The single-agent preset draws no swarm: its episodes are those of before.
    cfg = preset("tiny")
    assert cfg.group_sizes == (1, 1)
    assert T.episode_env(cfg, 0).env.swarm is None


def test_swarm_config_is_validated():
    with pytest.raises(ValueError, match="group_sizes"):
        TrainConfig(batch_size=12, group_sizes=(4, 8))
    with pytest.raises(ValueError, match="drone_radius_range"):
        TrainConfig(drone_radius_range=(0.2, 0.1))
    with pytest.raises(ValueError, match="drone_height_ratio"):
        TrainConfig(drone_height_ratio=0.0)
    with pytest.raises(ValueError, match="not a multiple"):
        render_depth(Scene.create(batch_size=1), torch.zeros(3, 3), torch.eye(3).expand(3, 3, 3).contiguous(),
                     swarm=Swarm(group_size=2))
    with pytest.raises(ValueError, match="group_size"):
        Swarm(group_size=0)
    p = preset("swarm")
    assert (p.batch_size, p.horizon, p.group_sizes, p.gate_probability) == (256, 180, (4, 8), 1.0)
    assert (p.obstacle_loss, p.loss_clearance, p.loss_collision) == ("code", 2.0, 5.0)
    assert p.sim.camera_fov_x_half_tan == 0.82


# -- the swap task's classification on scripted trajectories ---------------------------------
def scripted_swap(steps_per_leg=20, through_wall=None, meet=False, stop_short=False):
    """Positions [T, 6, 3] of one swap run, one drone moving at a time: drones 0-2 pass
    the gate to a point 1 m above their goals (the start of the drone facing them), then
    3-5 pass it to their goals, then 0-2 descend. `through_wall`: that drone flies
    straight to its goal through the wall; `meet`: drone 4's goal is drone 3's;
    `stop_short`: every drone's goal moved 1.5 m back towards its start."""
    from policies.evaluation.swarm import swap_task

    scene, start, goal, _ = swap_task(1, torch.Generator().manual_seed(0), dtype=F64)
    below = scene.boxes[0, 2]   # the box below the opening
    gate = torch.stack([below[0], below[1], below[2] + below[5] + 0.5])
    target = goal.clone()
    if stop_short:
        target = goal - 1.5 * torch.nn.functional.normalize(goal - start, dim=1)
    if meet:
        target[4] = target[3]
    up = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    ahead = torch.tensor([1.0, 0.0, 0.0], dtype=F64)

    def through(j, end):
        if j == through_wall:
            return [start[j], end]
        side = 1.0 if start[j, 0] < 0 else -1.0
        return [start[j], gate - side * ahead, gate + side * ahead, end]

    schedule = ([(j, through(j, target[j] + up)) for j in range(3)] + [(i, through(i, target[i])) for i in range(3, 6)]
                + [(j, [target[j] + up, target[j]]) for j in range(3)])
    p, frames = start.clone(), []
    for j, waypoints in schedule:
        for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
            for s in torch.arange(1, steps_per_leg + 1, dtype=F64) / steps_per_leg:
                p = p.clone()
                p[j] = a + s * (b - a)
                frames.append(p)
    return scene, torch.stack(frames), start, goal


def test_swap_classification_on_scripted_trajectories():
    from policies.evaluation.swarm import classify_swarm, summarize_swarm

    scene, p, start, goal = scripted_swap()
    dt = torch.full(p.shape[:2], 1.0 / 15, dtype=F64)
    ok = classify_swarm(p, start, goal, dt, scene, 6, drone_radius=0.15)
    assert ok.success.tolist() == [True] and not bool(ok.collision.any())
    # It ends at the first step with all six within 1.2 m of their goals.
    arrived = [k for k in range(p.shape[0]) if all((p[k, j] - goal[j]).norm() < 1.2 for j in range(6))]
    assert int(ok.end_step[0]) == arrived[0]
    torch.testing.assert_close(ok.completion_time[0], (ok.end_step[0] + 1).double() / 15)
    assert 0.3 < float(ok.min_inter_drone[0]) < 1.5
    row = summarize_swarm(ok)
    assert row["success_rate"] == 1.0 and row["scene_collisions_per_drone"] == [0] * 6

    # Drone 5 flies straight through the wall: a scene collision of drone 5 alone.
    scene, p, start, goal = scripted_swap(through_wall=5)
    bad = classify_swarm(p, start, goal, dt, scene, 6, drone_radius=0.15)
    assert bad.success.tolist() == [False] and bad.collision.tolist() == [True]
    assert bad.scene_collision[0].tolist() == [False] * 5 + [True]
    assert not bool(bad.drone_collision.any())

    # Drones 3 and 4 end on one point: a collision between them, counted for both.
    scene, p, start, goal = scripted_swap(meet=True)
    hit = classify_swarm(p, start, goal, dt, scene, 6, drone_radius=0.15)
    assert hit.success.tolist() == [False]
    assert hit.drone_collision[0].tolist() == [False, False, False, True, True, False]
    assert float(hit.min_inter_drone[0]) < 0.3 and not bool(hit.scene_collision.any())

    # Stopping 1.5 m short: no collision, not arrived: a timeout.
    scene, p, start, goal = scripted_swap(stop_short=True)
    late = classify_swarm(p, start, goal, dt, scene, 6, drone_radius=0.15)
    assert late.timeout.tolist() == [True] and not bool(late.collision.any())
    assert summarize_swarm(late)["completion_time"] is None


def test_swap_gate_side_sets_the_opening_and_keeps_the_draws():
    from policies.evaluation.swarm import SWAP_GATE_SIDE, SwapOptions, task_batch

    narrow_scene, narrow_start, _, narrow_gate = task_batch("swap", 3, 2.0, seed=4)
    wide_scene, wide_start, _, wide_gate = task_batch("swap", 3, 2.0, seed=4, swap=SwapOptions(gate_side=1.5))
    torch.testing.assert_close(narrow_gate, wide_gate)
    torch.testing.assert_close(narrow_start, wide_start)       # the same draws at every side
    for scene, side in ((narrow_scene, SWAP_GATE_SIDE), (wide_scene, 1.5)):
        boxes = scene.boxes.double()
        # The opening's centre: between the left and right boxes, the lower and upper ones.
        y = 0.5 * ((boxes[:, 0, 1] + boxes[:, 0, 4]) + (boxes[:, 1, 1] - boxes[:, 1, 4]))
        z = 0.5 * ((boxes[:, 2, 2] + boxes[:, 2, 5]) + (boxes[:, 3, 2] - boxes[:, 3, 5]))
        centre = torch.stack([torch.zeros_like(y), y, z], -1)[:, None]
        clearance = obstacle_distance(scene.to(F64), centre.contiguous())[:, 0]
        torch.testing.assert_close(clearance, torch.full_like(clearance, 0.5 * side))
        # task_batch's gate centres (one per drone) are that centre.
        gate = (narrow_gate if side == SWAP_GATE_SIDE else wide_gate).double().reshape(3, 6, 3)
        torch.testing.assert_close(gate, centre.expand(3, 6, 3), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="gate side"):
        SwapOptions(gate_side=0.1)
    with pytest.raises(ValueError, match="unknown swap reference"):
        SwapOptions(reference="wall")


@pytest.mark.parametrize("flag, value", [("--gate-side", "2"), ("--swap-reference", "gate")])
def test_eval_swap_options_are_refused_outside_the_swap_task(capsys, flag, value):
    from policies.cli.main import main

    assert main(["eval", "swarm", "--task", "swarm-forest", flag, value]) == 2     # refused before flying
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{flag} applies to --task swap" in err[0]


def test_gate_reference_points_at_the_gate_until_across_then_at_the_goal():
    from policies.evaluation.swarm import gate_reference

    start = torch.tensor([[-4.0, 1.5, 0.0], [4.0, -1.5, 0.0]], dtype=F64)
    goal = torch.tensor([[4.0, 1.5, 0.0], [-4.0, -1.5, 0.0]], dtype=F64)
    gate = torch.tensor([[0.0, 0.2, 0.1], [0.0, 0.2, 0.1]], dtype=F64)
    reference = gate_reference(start, goal, gate)
    # Both on their start's side: the direction to the gate, at the distance to the goal.
    p = torch.tensor([[-3.0, 1.0, 0.0], [0.5, 0.0, 0.3]], dtype=F64)
    aim = reference(p)
    for b in range(2):
        to_gate, to_aim = gate[b] - p[b], aim[b] - p[b]
        torch.testing.assert_close(torch.linalg.cross(to_gate, to_aim), torch.zeros(3, dtype=F64), atol=1e-12, rtol=0)
        assert float(to_gate @ to_aim) > 0
        torch.testing.assert_close(to_aim.norm(), (goal[b] - p[b]).norm())
    # Across the wall (x = 0): the goal itself.
    across = torch.tensor([[0.1, 1.0, 0.0], [-0.1, 0.0, 0.3]], dtype=F64)
    torch.testing.assert_close(reference(across), goal)


def test_swap_with_the_gate_reference_gives_each_drone_the_gate_as_its_first_target():
    from policies.checkpoint import load_policy
    from policies.evaluation.swarm import SwapOptions, fly_task, task_batch
    from policies.shipped import resolve_checkpoint

    policy, cfg = load_policy(resolve_checkpoint("swarm"))
    swap = SwapOptions(reference="gate")
    _, traj, _, _ = fly_task(policy, cfg, "swap", 1, 2.0, 3, 0.15, 1.2, time_limit=0.5, swap=swap)
    _, start, goal, gate = task_batch("swap", 1, 2.0, 3, swap)
    to_gate = torch.nn.functional.normalize((gate - start).double(), dim=1)
    first = traj.v_set[0].double()
    torch.testing.assert_close(torch.nn.functional.normalize(first, dim=1), to_gate, atol=1e-5, rtol=0)
    torch.testing.assert_close(first.norm(dim=1), torch.full((6,), 2.0, dtype=F64), atol=1e-5, rtol=0)
    # The default reference: straight at the goal.
    _, traj, _, _ = fly_task(policy, cfg, "swap", 1, 2.0, 3, 0.15, 1.2, time_limit=0.5)
    to_goal = torch.nn.functional.normalize((goal - start).double(), dim=1)
    torch.testing.assert_close(torch.nn.functional.normalize(traj.v_set[0].double(), dim=1), to_goal,
                               atol=1e-5, rtol=0)


def test_swap_figure_shows_the_paths_not_the_whole_wall():
    from types import SimpleNamespace

    from policies.evaluation.figures import SWARM_VIEW_MARGIN, plt, swarm_trajectories_figure

    scene, p, start, goal = scripted_swap()
    traj = SimpleNamespace(p=p, start=start, goal=goal, dt=torch.full(p.shape[:2], 1.0 / 15, dtype=F64))
    fig = swarm_trajectories_figure(traj, scene, 6)
    (x0, x1), (y0, y1) = fig.axes[0].get_xlim(), fig.axes[0].get_ylim()
    plt.close(fig)
    reach = torch.cat([p.reshape(-1, 3), start, goal])
    assert x0 == pytest.approx(float(reach[:, 0].min()) - SWARM_VIEW_MARGIN)
    assert x1 == pytest.approx(float(reach[:, 0].max()) + SWARM_VIEW_MARGIN)
    assert y1 == pytest.approx(float(reach[:, 1].max()) + SWARM_VIEW_MARGIN)
    assert y1 - y0 < 20, "the wall runs on for 60 m either side; the view stays on the drones"


def test_the_gate_reference_is_refused_for_an_odometry_free_policy(capsys):
    from policies.cli.main import main as cli

    assert cli(["eval", "no_odom", "--task", "swap", "--swap-reference", "gate", "--episodes", "2", "--quiet"]) == 2
    assert "odometry-free policy" in capsys.readouterr().err
