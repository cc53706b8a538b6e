"""Nearest obstacle points and the differentiable distance against the NumPy twin,
known cases, and finite differences."""
import math

import pytest
import torch

from taichi_quad import Scene, nearest_point, obstacle_distance, random_scenes
from taichi_quad.distance import signed_obstacle_distance_and_normal

from reference.geometry import reference_nearest


def random_points(B, K, seed):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-1.0, -9.0, -1.5], dtype=torch.float64)
    hi = torch.tensor([12.0, 9.0, 3.5], dtype=torch.float64)
    return lo + (hi - lo) * torch.rand(B, K, 3, generator=g, dtype=torch.float64)


@pytest.fixture(scope="module")
def scene():
    scene, _, _, _ = random_scenes(5, torch.Generator().manual_seed(21), gates=True, ground_bumps=2,
                                   dtype=torch.float64)
    return scene


def test_nearest_points_and_signed_distances_match_numpy_twin(scene):
    pos = random_points(5, 200, seed=22)
    q_ref, s_ref = reference_nearest(scene, pos)
    q = nearest_point(scene, pos)
    s, _ = signed_obstacle_distance_and_normal(scene, pos)
    assert q.shape == (5, 200, 3) and s.shape == (5, 200)
    torch.testing.assert_close(q, torch.as_tensor(q_ref), rtol=0, atol=1e-5)
    torch.testing.assert_close(s, torch.as_tensor(s_ref), rtol=0, atol=1e-5)
    assert (s < 0).any() and (s > 0).any(), "the sample should include points inside obstacles"


def test_float32_points_match_twin(scene):
    pos = random_points(5, 50, seed=23).float()
    q_ref, _ = reference_nearest(scene, pos)
    q = nearest_point(scene.to(torch.float32), pos)
    assert q.dtype == torch.float32
    torch.testing.assert_close(q.double(), torch.as_tensor(q_ref), rtol=0, atol=2e-5)


def test_one_point_per_env_equals_batched_sub_samples(scene):
    pos = random_points(5, 10, seed=24)
    batched = obstacle_distance(scene, pos)
    assert batched.shape == (5, 10)
    for k in range(10):
        single = obstacle_distance(scene, pos[:, k].contiguous())
        assert single.shape == (5,)
        torch.testing.assert_close(single, batched[:, k], rtol=0, atol=0)


def test_distance_is_norm_to_nearest_point(scene):
    pos = random_points(5, 30, seed=25)
    torch.testing.assert_close(obstacle_distance(scene, pos), (pos - nearest_point(scene, pos)).norm(dim=-1))


def test_gradcheck_float64_unsigned_and_signed(scene):
    pos = random_points(5, 6, seed=26).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: obstacle_distance(scene, p), (pos,), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(lambda p: obstacle_distance(scene, p, signed=True), (pos,),
                                    eps=1e-6, atol=1e-6)


def test_gradient_is_unit_vector_from_nearest_point(scene):
    pos = random_points(5, 20, seed=27).requires_grad_(True)
    obstacle_distance(scene, pos).sum().backward()
    q = nearest_point(scene, pos.detach())
    expected = (pos.detach() - q) / (pos.detach() - q).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(pos.grad, expected)


def test_known_cases_ground_ceiling_sphere_box_cylinders():
    scene = Scene.create(spheres=[[0.0, 0.0, 5.0, 1.0]], boxes=[[10.0, 0.0, 0.0, 1.0, 2.0, 3.0]],
                         cylinders=[[0.0, 20.0, 0.5]], cylinders_h=[[-10.0, 2.0, 0.5]],
                         ground_z=-1.0, ceiling_z=8.0)
    pos = torch.tensor([[[3.0, 3.0, 0.0],      # ground below, 1 m
                        [0.0, 0.0, 3.0],       # sphere above, 1 m
                        [0.0, 0.0, 5.5],       # inside sphere, 0.5 m to its top
                        [10.5, 0.5, 0.0],      # inside box, nearest face +x at 0.5
                        [0.0, 22.0, 4.0],      # vertical cylinder, 1.5 m
                        [-10.0, 9.0, 3.0],     # horizontal cylinder below z=3 ... 0.5 m
                        [3.0, 3.0, 7.5]]],     # ceiling, 0.5 m
                       dtype=torch.float64)
    q = nearest_point(scene, pos)[0]
    s, n = signed_obstacle_distance_and_normal(scene, pos)
    expected_q = [[3.0, 3.0, -1.0], [0.0, 0.0, 4.0], [0.0, 0.0, 6.0], [11.0, 0.5, 0.0],
                  [0.0, 20.5, 4.0], [-10.0, 9.0, 2.5], [3.0, 3.0, 8.0]]
    torch.testing.assert_close(q, torch.tensor(expected_q, dtype=torch.float64))
    torch.testing.assert_close(s[0], torch.tensor([1.0, 1.0, -0.5, -0.5, 1.5, 0.5, 0.5], dtype=torch.float64))
    torch.testing.assert_close(n[0, 3], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(n[0, 6], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))


def test_box_outside_corner_region_is_nearest_to_its_corner():
    scene = Scene.create(boxes=[[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]])
    pos = torch.tensor([[2.0, 3.0, 1.5]], dtype=torch.float64)
    torch.testing.assert_close(nearest_point(scene, pos), torch.tensor([[1.0, 1.0, 1.0]], dtype=torch.float64))
    assert obstacle_distance(scene, pos).item() == pytest.approx(math.sqrt(1 + 4 + 0.25))


def test_empty_slots_are_never_nearest():
    scene = Scene.create(spheres=[[0.0, 0.0, 0.0, 0.0]], boxes=[[0.0, 0.0, 0.0, 0.0, 1.0, 1.0]],
                         cylinders=[[0.0, 0.0, 0.0]], ground_z=-4.0)
    pos = torch.zeros(1, 3, dtype=torch.float64)
    torch.testing.assert_close(nearest_point(scene, pos), torch.tensor([[0.0, 0.0, -4.0]], dtype=torch.float64))


def test_moving_sphere_is_nearest_where_it_has_moved_to():
    scene = Scene.create(spheres=[[0.0, 0.0, 0.0, 1.0]], sphere_velocities=[[2.0, 0.0, 0.0]])
    later = scene.advance(torch.tensor([1.5]))
    pos = torch.tensor([[6.0, 0.0, 0.0]], dtype=torch.float64)
    assert obstacle_distance(scene, pos).item() == pytest.approx(5.0)
    assert obstacle_distance(later, pos).item() == pytest.approx(2.0)


def test_scene_batch_of_one_is_shared(scene):
    one = scene.index(2)
    pos = random_points(4, 7, seed=28)
    shared = nearest_point(one, pos)
    for b in range(4):
        torch.testing.assert_close(shared[b], torch.as_tensor(reference_nearest(one, pos[b:b + 1])[0][0]))


@pytest.mark.parametrize("pos, match", [
    (torch.zeros(5, 2), "shape"),
    (torch.zeros(5, 3, 3, 1), "shape"),
    (torch.zeros(3, 3), "matches neither 1 nor B"),
    (torch.full((5, 3), float("nan")), "NaN"),
    (torch.zeros(5, 3, dtype=torch.int64), "float32 or float64"),
])
def test_bad_points_are_rejected_by_name(scene, pos, match):
    with pytest.raises(ValueError, match=match):
        obstacle_distance(scene, pos)
