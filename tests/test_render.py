"""The culled Taichi depth renderer against its NumPy twin, the eager caster, and cases
with known answers; the camera helpers."""
import math

import pytest
import torch

from taichi_quad import NO_HIT_DEPTH, Scene, camera_rotation, depth_to_policy_input, random_scenes, render_depth

from conftest import random_rotation
from reference.geometry import reference_depth, reference_rays
from reference.render import render_depth_eager

EYE = torch.eye(3, dtype=torch.float64)[None]
ORIGIN = torch.zeros(1, 3, dtype=torch.float64)


def random_poses(scene, B, seed, dtype=torch.float64):
    """Cameras inside the corridor of `scene`, any attitude."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.stack([torch.rand(B, generator=g, dtype=torch.float64) * 12 - 1,
                       torch.rand(B, generator=g, dtype=torch.float64) * 12 - 6,
                       torch.rand(B, generator=g, dtype=torch.float64) * 2.5 - 0.8], dim=1)
    return pos.to(dtype), random_rotation(B, g, dtype)


def assert_depth_close(depth, ref, rtol=1e-4):
    err = (torch.as_tensor(ref) - depth.double()).abs() / torch.as_tensor(ref).abs().clamp_min(1e-9)
    assert err.max().item() < rtol, f"max relative depth error {err.max().item():.3g}"


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_depth_matches_numpy_twin_on_random_scenes_and_poses(dtype):
    scene, _, _, _ = random_scenes(6, torch.Generator().manual_seed(1), gates=True, ground_bumps=3, dtype=dtype)
    pos, R = random_poses(scene, 6, seed=2, dtype=dtype)
    depth = render_depth(scene, pos, R)
    assert depth.shape == (6, 48, 64) and depth.dtype == dtype
    ref = reference_depth(scene, pos, R)
    assert_depth_close(depth, ref, rtol=1e-4 if dtype == torch.float64 else 2e-4)
    assert (ref < NO_HIT_DEPTH).mean() > 0.5, "the test poses should mostly see obstacles"


def test_eager_caster_matches_numpy_twin():
    scene, start, _, _ = random_scenes(4, torch.Generator().manual_seed(3), dtype=torch.float64)
    pos, R = random_poses(scene, 4, seed=4)
    assert_depth_close(render_depth_eager(scene, pos, R, width=32, height=24),
                       reference_depth(scene, pos, R, width=32, height=24))


@pytest.mark.parametrize("tile, width, height", [(8, 64, 48), (1, 16, 12), (3, 37, 23), (16, 64, 48)])
def test_culling_never_changes_a_pixel(tile, width, height):
    scene, start, _, _ = random_scenes(8, torch.Generator().manual_seed(5), yaw_rotation=True, dtype=torch.float64)
    pos, R = random_poses(scene, 8, seed=6)
    pos[:4] = start[:4]
    R[:4] = EYE
    culled = render_depth(scene, pos, R, width=width, height=height, tile=tile)
    full = render_depth(scene, pos, R, width=width, height=height, cull=False)
    assert torch.equal(culled, full)



def test_culling_never_changes_a_pixel_for_cameras_at_the_edges_of_the_screen_bounds():
    """Cameras just outside, on and inside spheres, boxes and cylinders, any attitude:
    where the screen bounds are steepest (a sphere filling the view, a cylinder grazed)."""
    g = torch.Generator().manual_seed(41)
    spheres = [[4.0, 0.0, 1.0, 0.7], [2.0, 3.0, 0.5, 1.2]]
    boxes = [[6.0, -2.0, 1.0, 0.5, 0.8, 0.6]]
    cylinders = [[3.0, -1.5, 0.4], [8.0, 2.0, 1.0]]
    cylinders_h = [[5.0, 2.5, 0.3]]
    scene = Scene.create(spheres=spheres, boxes=boxes, cylinders=cylinders, cylinders_h=cylinders_h)
    centres = ([s[:3] for s in spheres] + [b[:3] for b in boxes] + [[c[0], c[1], 1.0] for c in cylinders]
               + [[c[0], 0.0, c[1]] for c in cylinders_h])
    reach = [s[3] for s in spheres] + [0.6] + [c[2] for c in cylinders] + [cylinders_h[0][2]]
    B = 96
    which = torch.randint(0, len(centres), (B,), generator=g)
    offset = torch.nn.functional.normalize(torch.randn(B, 3, generator=g, dtype=torch.float64), dim=1)
    scale = torch.tensor(reach, dtype=torch.float64)[which] * (torch.rand(B, generator=g, dtype=torch.float64)
                                                               * 0.2 + 0.9)
    pos = torch.tensor(centres, dtype=torch.float64)[which] + offset * scale[:, None]
    R = random_rotation(B, g, torch.float64)
    for tile in (8, 3):
        culled = render_depth(scene, pos, R, tile=tile)
        assert torch.equal(culled, render_depth(scene, pos, R, cull=False))
    assert (culled < 2.0).float().mean() > 0.2, "the cameras should be close to what they see"


@pytest.mark.parametrize("tile", [8, 3])
def test_max_depth_clamps_the_image_exactly(tile):
    scene, start, goal, _ = random_scenes(8, torch.Generator().manual_seed(42), yaw_rotation=True, dtype=torch.float64)
    pos, R = random_poses(scene, 8, seed=43)
    pos[:4], R[:4] = frontal_cameras(start[:4], goal[:4])
    full = render_depth(scene, pos, R, tile=tile)
    for max_depth in (24.0, 3.0):
        clamped = render_depth(scene, pos, R, tile=tile, max_depth=max_depth)
        assert torch.equal(clamped, full.clamp(max=max_depth))
        assert ((full > max_depth) & (full < NO_HIT_DEPTH)).any(), "some obstacles lie beyond max_depth"
    # The policy input clamps at 24 m, so rendering to 24 m gives it exactly.
    clamped = render_depth(scene, pos, R, tile=tile, max_depth=24.0)
    assert torch.equal(depth_to_policy_input(clamped, noise_std=0.0), depth_to_policy_input(full, noise_std=0.0))

def frontal_cameras(start, goal):
    """Level cameras at the starts looking down the corridor (along x, towards the goal's
    side): every obstacle of a training scene is ahead of them."""
    forward = torch.zeros_like(start)
    forward[:, 0] = torch.sign(goal[:, 0] - start[:, 0])
    up = torch.tensor([[0.0, 0.0, 1.0]], dtype=start.dtype).expand_as(forward)
    return start.clone(), torch.stack([forward, torch.cross(up, forward, dim=1), up], dim=2).contiguous()


@pytest.mark.parametrize("tile, width, height", [(8, 64, 48), (3, 37, 23)])
def test_culling_never_changes_a_pixel_of_a_frontal_view_down_the_corridor(tile, width, height):
    scene, start, goal, _ = random_scenes(8, torch.Generator().manual_seed(30), dtype=torch.float64)
    pos, R = frontal_cameras(start, goal)
    ahead = (scene.spheres[..., 0] - pos[:, None, 0]) * R[:, None, 0, 0]
    assert (ahead > 0).all(), "every sphere is in front of the camera"
    culled = render_depth(scene, pos, R, width=width, height=height, tile=tile)
    assert torch.equal(culled, render_depth(scene, pos, R, width=width, height=height, cull=False))
    assert (culled < NO_HIT_DEPTH).float().mean() > 0.5


def test_scene_batch_of_one_is_shared_by_all_cameras():
    scene, _, _, _ = random_scenes(1, torch.Generator().manual_seed(7), dtype=torch.float64)
    pos, R = random_poses(scene, 5, seed=8)
    shared = render_depth(scene, pos, R)
    for b in range(5):
        assert torch.equal(shared[b], render_depth(scene, pos[b:b + 1], R[b:b + 1])[0])


def per_camera_fov(B, seed, dtype=torch.float64):
    """One tan(fov_x / 2) per camera, narrow to wide (0.4-1.6)."""
    return (0.4 + 1.2 * torch.rand(B, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_per_camera_fov_matches_both_twins(dtype):
    scene, _, _, _ = random_scenes(6, torch.Generator().manual_seed(21), ground_bumps=2, dtype=dtype)
    pos, R = random_poses(scene, 6, seed=22, dtype=dtype)
    fov = per_camera_fov(6, seed=23, dtype=dtype)
    depth = render_depth(scene, pos, R, fov_x_half_tan=fov)
    rtol = 1e-4 if dtype == torch.float64 else 2e-4
    assert_depth_close(depth, reference_depth(scene, pos, R, tan_x=fov), rtol=rtol)
    assert_depth_close(depth, render_depth_eager(scene, pos, R, fov_x_half_tan=fov), rtol=rtol)
    # the fov matters: the same cameras with one shared fov see other images
    assert not torch.equal(depth, render_depth(scene, pos, R, fov_x_half_tan=0.82))


def test_per_camera_fov_equals_rendering_each_camera_with_its_own_scalar_fov():
    scene, _, _, _ = random_scenes(1, torch.Generator().manual_seed(24), dtype=torch.float64)
    pos, R = random_poses(scene, 5, seed=25)
    fov = per_camera_fov(5, seed=26)
    batched = render_depth(scene, pos, R, fov_x_half_tan=fov)
    for b in range(5):
        one = render_depth(scene, pos[b:b + 1], R[b:b + 1], fov_x_half_tan=float(fov[b]))
        assert torch.equal(batched[b], one[0])
    # a tensor of one element is shared like a number
    assert torch.equal(render_depth(scene, pos, R, fov_x_half_tan=torch.tensor([0.7], dtype=torch.float64)),
                       render_depth(scene, pos, R, fov_x_half_tan=0.7))


@pytest.mark.parametrize("tile, width, height", [(8, 64, 48), (3, 37, 23)])
def test_culling_never_changes_a_pixel_with_per_camera_fov(tile, width, height):
    scene, start, _, _ = random_scenes(8, torch.Generator().manual_seed(27), yaw_rotation=True, dtype=torch.float64)
    pos, R = random_poses(scene, 8, seed=28)
    pos[:4] = start[:4]
    R[:4] = EYE
    fov = per_camera_fov(8, seed=29)
    fov[0], fov[1] = 0.05, 3.0          # very narrow and very wide
    culled = render_depth(scene, pos, R, width=width, height=height, fov_x_half_tan=fov, tile=tile)
    full = render_depth(scene, pos, R, width=width, height=height, fov_x_half_tan=fov, cull=False)
    assert torch.equal(culled, full)


@pytest.mark.parametrize("fov, match", [
    (torch.full((2,), 0.8, dtype=torch.float64), r"shape \[3\]"),
    (torch.tensor([0.8, -0.1, 0.8], dtype=torch.float64), "positive"),
    (torch.tensor([0.8, float("nan"), 0.8], dtype=torch.float64), "positive"),
    (torch.tensor([1, 1, 1]), "float"),
    (0.0, "positive"),
    ("wide", "number or a tensor"),
])
def test_bad_fov_is_rejected_by_name(fov, match):
    scene, _, _, _ = random_scenes(3, torch.Generator().manual_seed(9), dtype=torch.float64)
    pos, R = random_poses(scene, 3, seed=10)
    with pytest.raises(ValueError, match="fov_x_half_tan") as info:
        render_depth(scene, pos, R, fov_x_half_tan=fov)
    assert info.match(match)


def one_sphere(centre, r, ground=None):
    return Scene.create(spheres=[[*centre, r]], ground_z=ground)


def test_sphere_straight_ahead_gives_distance_to_its_front():
    # Odd image: the centre pixel's ray is the optical axis.
    depth = render_depth(one_sphere((5.0, 0.0, 0.0), 1.0), ORIGIN, EYE, width=5, height=5)
    assert depth[0, 2, 2].item() == pytest.approx(4.0, abs=1e-12)
    # Seen from behind the sphere, or beside it, it is not there.
    assert (render_depth(one_sphere((-5.0, 0.0, 0.0), 1.0), ORIGIN, EYE) == NO_HIT_DEPTH).all()


def test_box_edge_on_gives_distance_to_the_edge():
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    yaw45 = torch.tensor([[[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    scene = Scene.create(boxes=[[3.0, 3.0, 0.0, 1.0, 1.0, 1.0]])
    depth = render_depth(scene, ORIGIN, yaw45, width=5, height=5)
    assert depth[0, 2, 2].item() == pytest.approx(2 * math.sqrt(2), abs=1e-12)


def test_rays_parallel_to_a_box_face_hit_only_inside_its_slab():
    inside_slab = Scene.create(boxes=[[5.0, 0.0, 0.0, 1.0, 1.0, 1.0]])
    above_slab = Scene.create(boxes=[[5.0, 0.0, 2.0, 1.0, 1.0, 1.0]])
    # Row 2 of a 5-row image has d_z = 0: parallel to the top and bottom faces.
    depth = render_depth(inside_slab, ORIGIN, EYE, width=5, height=5)
    assert depth[0, 2, 2].item() == pytest.approx(4.0, abs=1e-12)
    assert (render_depth(above_slab, ORIGIN, EYE, width=5, height=5)[0, 2] == NO_HIT_DEPTH).all()


def test_rays_parallel_to_the_ground_never_hit_it_and_others_hit_at_planar_depth():
    scene = Scene.create(ground_z=-1.0)
    depth = render_depth(scene, ORIGIN, EYE, width=5, height=5, fov_x_half_tan=0.8)
    assert (depth[0, :3] == NO_HIT_DEPTH).all()            # horizon and above
    tan_y = 0.8
    for u in (3, 4):
        d_z = (1 - 2 * (u + 0.5) / 5) * tan_y
        torch.testing.assert_close(depth[0, u], torch.full((5,), -1.0 / d_z, dtype=torch.float64))


def test_camera_inside_an_obstacle_sees_its_exit_surface():
    d = torch.as_tensor(reference_rays(EYE, 16, 12, 0.82))[0]
    inside_sphere = render_depth(one_sphere((0.0, 0.0, 0.0), 2.0), ORIGIN, EYE, width=16, height=12)
    torch.testing.assert_close(inside_sphere[0], 2.0 / d.norm(dim=-1))
    inside_box = render_depth(Scene.create(boxes=[[0.0, 0.0, 0.0, 1.0, 2.0, 3.0]]), ORIGIN, EYE, width=5, height=5)
    assert inside_box[0, 2, 2].item() == pytest.approx(1.0, abs=1e-12)
    inside_cylinder = render_depth(Scene.create(cylinders=[[0.5, 0.0, 1.5]]), ORIGIN, EYE, width=5, height=5)
    assert inside_cylinder[0, 2, 2].item() == pytest.approx(2.0, abs=1e-12)


def test_a_wall_shows_constant_planar_depth_to_the_image_edges():
    wall = Scene.create(boxes=[[11.0, 0.0, 0.0, 1.0, 50.0, 50.0]])
    torch.testing.assert_close(render_depth(wall, ORIGIN, EYE), torch.full((1, 48, 64), 10.0, dtype=torch.float64))


def test_top_left_pixel_looks_up_and_left():
    d_corner = torch.as_tensor(reference_rays(EYE, 64, 48, 0.82))[0, 0, 0]
    target = ORIGIN[0] + 10.0 * d_corner
    depth = render_depth(one_sphere(target.tolist(), 0.01), ORIGIN, EYE)
    assert depth[0, 0, 0].item() == pytest.approx(10.0, abs=0.02)
    assert (depth[0] < NO_HIT_DEPTH).sum() == 1
    # Mirror: the bottom-right pixel sees the sphere placed down and right.
    depth = render_depth(one_sphere((10.0 * d_corner * torch.tensor([1.0, -1.0, -1.0])).tolist(), 0.01), ORIGIN, EYE)
    assert depth[0, 47, 63].item() == pytest.approx(10.0, abs=0.02) and (depth[0] < NO_HIT_DEPTH).sum() == 1


def test_hits_beyond_no_hit_depth_read_no_hit_depth():
    far = one_sphere((NO_HIT_DEPTH + 5.0, 0.0, 0.0), 1.0)
    assert (render_depth(far, ORIGIN, EYE) == NO_HIT_DEPTH).all()
    assert NO_HIT_DEPTH >= 50


def test_empty_slots_are_never_seen():
    scene = Scene.create(spheres=[[3.0, 0.0, 0.0, 0.0]], boxes=[[3.0, 0.0, 0.0, 1.0, 0.0, 1.0]],
                         cylinders=[[3.0, 0.0, 0.0]])
    assert (render_depth(scene, ORIGIN, EYE) == NO_HIT_DEPTH).all()


@pytest.mark.parametrize("make, match", [
    (lambda s, p, R: (s, p[:, :2], R), "pos must be"),
    (lambda s, p, R: (s, p, R[:, :2]), "R must be"),
    (lambda s, p, R: (s, p[:2], R[:2]), "matches neither 1 nor B"),
    (lambda s, p, R: (s, p.clone().fill_(float("nan")), R), "pos contains NaN"),
    (lambda s, p, R: (s, p, R * 1.1), "not orthonormal"),
    (lambda s, p, R: (s, p, R.float()), "share a float dtype"),
])
def test_bad_camera_input_is_rejected_by_name(make, match):
    scene, _, _, _ = random_scenes(3, torch.Generator().manual_seed(9), dtype=torch.float64)
    pos, R = random_poses(scene, 3, seed=10)
    with pytest.raises(ValueError, match=match):
        render_depth(*make(scene, pos, R))


def test_camera_rotation_pitches_forward_up_about_left():
    R = random_rotation(4, torch.Generator().manual_seed(11), torch.float64)
    cam = camera_rotation(R, 20.0)
    p = math.radians(20.0)
    torch.testing.assert_close(cam[:, :, 0], math.cos(p) * R[:, :, 0] + math.sin(p) * R[:, :, 2])
    torch.testing.assert_close(cam[:, :, 1], R[:, :, 1])
    torch.testing.assert_close(cam.transpose(1, 2) @ cam, torch.eye(3, dtype=torch.float64).expand(4, 3, 3))
    torch.testing.assert_close(camera_rotation(EYE, 90.0)[0, :, 0], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))


def test_camera_rotation_takes_one_pitch_per_camera():
    R = random_rotation(4, torch.Generator().manual_seed(12), torch.float64)
    pitch = torch.tensor([0.0, 10.0, -3.5, 21.0], dtype=torch.float64)
    cam = camera_rotation(R, pitch)
    for b in range(4):
        torch.testing.assert_close(cam[b], camera_rotation(R[b], float(pitch[b])), rtol=0, atol=1e-15)
    assert torch.equal(cam[0], R[0])


def test_policy_input_normalises_clamps_and_max_pools_to_16_by_12():
    depth = torch.full((2, 48, 64), 10.0)
    depth[0, 0, 0] = 0.1       # clamped to 0.3 -> 3 / 0.3 - 0.6 = 9.4, the max of its pool
    depth[1] = 1000.0          # clamped to 24 -> 3 / 24 - 0.6
    x = depth_to_policy_input(depth, noise_std=0.0)
    assert x.shape == (2, 12, 16)
    assert x[0, 0, 0].item() == pytest.approx(3 / 0.3 - 0.6, rel=1e-6)
    assert x[0, 1, 1].item() == pytest.approx(3 / 10 - 0.6, rel=1e-6)
    assert torch.allclose(x[1], torch.full((12, 16), 3 / 24 - 0.6))


def test_policy_input_noise_is_seeded_with_std_0_02():
    depth = torch.full((64, 48, 64), 5.0, dtype=torch.float64)
    a = depth_to_policy_input(depth, generator=torch.Generator().manual_seed(1))
    b = depth_to_policy_input(depth, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    # The max of 16 N(0, 0.02^2) draws has mean 0.02 x 1.766.
    shift = (a - (3 / 5 - 0.6)).mean().item()
    assert shift == pytest.approx(0.02 * 1.766, rel=0.05)


def test_fused_policy_input_kernel_matches_eager_twin_and_noise_varies_with_seed():
    from reference.render import depth_to_policy_input_eager
    g = torch.Generator().manual_seed(3)
    depth = 0.1 + 30 * torch.rand(5, 48, 64, generator=g, dtype=torch.float64)
    torch.testing.assert_close(depth_to_policy_input(depth, noise_std=0.0),
                               depth_to_policy_input_eager(depth), rtol=1e-12, atol=1e-12)
    a = depth_to_policy_input(depth, generator=torch.Generator().manual_seed(1))
    c = depth_to_policy_input(depth, generator=torch.Generator().manual_seed(2))
    assert not torch.equal(a, c)
    # noise never moves a pooled value by more than a few std
    assert (a - depth_to_policy_input_eager(depth)).abs().max() < 0.02 * 6



def test_pixel_noise_is_standard_normal_and_uncorrelated_and_is_what_the_input_adds():
    from taichi_quad.render import pixel_noise

    from reference.render import depth_to_policy_input_eager
    n = pixel_noise(16, 48, 64, seed=7)
    assert torch.equal(n, pixel_noise(16, 48, 64, seed=7))
    assert not torch.equal(n, pixel_noise(16, 48, 64, seed=8))
    flat = n.flatten()
    assert abs(flat.mean().item()) < 0.01 and flat.std().item() == pytest.approx(1.0, abs=0.01)
    # quantiles of N(0, 1)
    q = torch.quantile(flat[:100_000], torch.tensor([0.025, 0.16, 0.5, 0.84, 0.975], dtype=flat.dtype))
    torch.testing.assert_close(q, torch.tensor([-1.96, -0.994, 0.0, 0.994, 1.96], dtype=flat.dtype),
                               atol=0.03, rtol=0)
    # neighbouring pixels and the same pixel in two frames are uncorrelated
    for a, b in [(n[:, :, 1:], n[:, :, :-1]), (n[:, 1:], n[:, :-1]), (n[1:], n[:-1])]:
        assert abs(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1].item()) < 0.01
    # the fused kernel adds exactly std * pixel_noise before pooling
    depth = 0.5 + 20 * torch.rand(3, 48, 64, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    seed = int(torch.randint(0, 2**32 - 1, (1,), generator=torch.Generator().manual_seed(5)))
    fused = depth_to_policy_input(depth, 0.02, torch.Generator().manual_seed(5))
    twin = depth_to_policy_input_eager(depth, noise=0.02 * pixel_noise(3, 48, 64, seed))
    torch.testing.assert_close(fused, twin, rtol=1e-12, atol=1e-12)
