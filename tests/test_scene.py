"""Scenes: files, validation, moving obstacles, and the generators' distributions."""
import dataclasses
import glob
import json
import math
import os

import pytest
import torch

import taichi_quad
from taichi_quad import Scene, load_scene, obstacle_distance, random_scenes, scene_family
from taichi_quad import scene as sc
from taichi_quad.eval_scenes import SCENE_FAMILIES, scene_family_names

SCENE_DIR = os.path.join(os.path.dirname(taichi_quad.__file__), "scenes")


def obstacles_only(scene):
    """The scene without ground and ceiling."""
    B = scene.batch_size
    return dataclasses.replace(scene, ground_z=torch.full((B,), -math.inf, dtype=scene.dtype),
                               ceiling_z=torch.full((B,), math.inf, dtype=scene.dtype))


def test_bundled_scene_files_load_with_start_and_goal_clear_of_obstacles():
    paths = sorted(glob.glob(os.path.join(SCENE_DIR, "*.json")))
    assert len(paths) >= 2
    for path in paths:
        scene = load_scene(path)
        assert scene.batch_size == 1 and scene.start is not None and scene.goal is not None
        assert scene.num_primitives > 0
        for point in (scene.start, scene.goal):
            assert obstacle_distance(scene, point).item() >= 0.5, path


def test_file_round_trip_keeps_every_key(tmp_path):
    d = {"name": "t", "ground_z": -1.0, "ceiling_z": 3.0, "spheres": [[1.0, 2.0, 0.5, 0.4]],
         "cylinders": [[3.0, 0.0, 0.2]], "cylinders_h": [[4.0, 1.0, 0.1]],
         "boxes": [[5.0, 0.0, 0.0, 0.2, 0.3, 0.4]], "sphere_velocities": [[0.0, 1.0, 0.0]],
         "start": [0.0, 0.0, 0.0], "goal": [9.0, 0.0, 0.0]}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(d))
    assert load_scene(str(path)).to_dict() == d
    assert Scene.from_dict(d).to_dict() == d


def test_absent_ground_and_ceiling_stay_absent():
    scene = Scene.from_dict({"spheres": [[1.0, 0.0, 0.0, 0.5]]})
    assert math.isinf(scene.ground_z.item()) and scene.ground_z.item() < 0
    assert math.isinf(scene.ceiling_z.item()) and scene.ceiling_z.item() > 0
    assert scene.to_dict() == {"spheres": [[1.0, 0.0, 0.0, 0.5]]}


@pytest.mark.parametrize("d, match", [
    ({"spheres": [[0, 0, 0, 1], [0, 0, 1]]}, r"'spheres' row 1"),
    ({"boxes": [[0, 0, 0, 1, 1, "a"]]}, r"'boxes' row 0"),
    ({"cylinders": [[0, 0, -1]]}, r"'cylinders' row 0: negative radius"),
    ({"cylinders_h": [[0, 0, float("nan")]]}, r"'cylinders_h' row 0: non-finite"),
    ({"spheres": [[0, 0, 0, 1]], "sphere_velocities": [[1, 0, 0], [0, 1, 0]]}, r"'sphere_velocities'"),
    ({"sphere_velocities": [[1, 0]]}, r"'sphere_velocities' row 0"),
    ({"spheres": {"a": 1}}, r"'spheres' must be a list"),
    ({"ground": -1}, r"unknown scene key"),
    ({"ground_z": "low"}, r"'ground_z'"),
    ({"start": [0, 0]}, r"'start'"),
    ({"goal": [0, 0, True]}, r"'goal'"),
])
def test_malformed_scene_names_key_and_row(d, match):
    with pytest.raises(ValueError, match=match):
        Scene.from_dict(d)


def test_invalid_json_file_is_a_value_error(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{spheres: ")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_scene(str(path))


def test_advance_moves_spheres_and_cylinders_by_velocity_times_dt():
    scene = Scene.create(spheres=torch.zeros(2, 1, 4, dtype=torch.float64) + torch.tensor([0, 0, 0, 1.0]),
                         sphere_velocities=torch.tensor([[[1.0, 2.0, 3.0]], [[0.0, -1.0, 0.0]]]),
                         cylinders=torch.tensor([[[5.0, 0.0, 0.2]], [[5.0, 0.0, 0.2]]]),
                         cylinder_velocities=torch.tensor([[[0.5, 0.0]], [[0.0, 0.5]]]), batch_size=2)
    assert scene.has_motion
    moved = scene.advance(torch.tensor([0.1, 0.2]))
    torch.testing.assert_close(moved.spheres[:, 0], torch.tensor([[0.1, 0.2, 0.3, 1.0], [0.0, -0.2, 0.0, 1.0]],
                                                                 dtype=torch.float64))
    torch.testing.assert_close(moved.cylinders[:, 0], torch.tensor([[5.05, 0.0, 0.2], [5.0, 0.1, 0.2]],
                                                                   dtype=torch.float64))
    torch.testing.assert_close(scene.advance(0.1).spheres[1, 0, :3],
                               torch.tensor([0.0, -0.1, 0.0], dtype=torch.float64))
    assert scene.spheres[0, 0, 0].item() == 0.0, "advance must not modify the scene"
    with pytest.raises(ValueError, match="dt must be"):
        scene.advance(torch.ones(3))


def test_random_scenes_have_the_published_counts_and_sizes():
    scene, start, goal, v_max = random_scenes(300, torch.Generator().manual_seed(1))
    assert scene.spheres.shape == (300, 30, 4) and scene.boxes.shape == (300, 30, 6)
    assert scene.cylinders.shape == (300, 30, 3) and scene.cylinders_h.shape == (300, 2, 3)
    assert start.shape == goal.shape == (300, 3) and v_max.shape == (300,)
    r = scene.spheres[..., 3]
    assert r.min() >= 0.4 and r.max() <= 0.6
    h = scene.boxes[..., 3:]
    assert h.min() >= 0.2 and h.max() <= 0.3
    for rows in (scene.cylinders, scene.cylinders_h):
        assert rows[..., -1].min() >= 0.05 and rows[..., -1].max() <= 0.4
    assert (scene.ground_z == -1.0).all()
    roofed = torch.isfinite(scene.ceiling_z).float().mean().item()
    assert 0.4 < roofed < 0.6
    assert v_max.min() >= 0.75 and v_max.max() <= 3.25
    assert (start[:, 2].abs() <= 0.5).all() and (goal[:, 0] > start[:, 0] + 8).all()
    # Obstacles fill an 18 m wide corridor whose length grows with the max speed.
    assert scene.spheres[..., 1].abs().max() <= 9.0 and scene.spheres[..., 1].abs().max() > 8.5
    extent = scene.spheres[..., 0].amax(1) - scene.spheres[..., 0].amin(1)
    fast = v_max > 2.5
    assert extent[fast].mean() > extent[v_max < 1.5].mean() * 1.5


def test_speed_multiplier_and_fixed_max_speed():
    _, _, goal, v = random_scenes(50, torch.Generator().manual_seed(2), speed_multiplier=2.0)
    assert v.min() >= 1.5 and v.max() <= 6.5
    _, _, goal_fixed, v_fixed = random_scenes(4, torch.Generator().manual_seed(2), max_speed=5.0)
    assert (v_fixed == 5.0).all()
    torch.testing.assert_close(goal_fixed[:, 0], torch.full((4,), 2 * 1.6 + 8 * 4.5))


@pytest.mark.parametrize("options", [{}, {"gates": True}, {"ground_bumps": 4}, {"yaw_rotation": True},
                                     {"gates": True, "yaw_rotation": True, "ground_bumps": 2}])
def test_random_scene_start_and_goal_are_clear_of_obstacles(options):
    scene, start, goal, _ = random_scenes(64, torch.Generator().manual_seed(3), dtype=torch.float64, **options)
    bare = obstacles_only(scene)
    assert obstacle_distance(bare, start).min().item() >= 1.0
    if not options.get("gates"):
        assert obstacle_distance(bare, goal).min().item() >= 1.0
    assert (start[:, 2] - scene.ground_z).min() >= 0.5


def test_gates_add_a_wall_with_an_opening_on_the_path():
    scene, start, goal, _ = random_scenes(16, torch.Generator().manual_seed(4), gates=True, dtype=torch.float64)
    assert scene.boxes.shape[1] == 34
    wall_x = scene.boxes[:, 30, 0]
    frac = (wall_x - start[:, 0]) / (goal[:, 0] - start[:, 0])
    hole = start + frac[:, None] * (goal - start)
    # The hole's centre is free (at least 0.5 m to any surface), a point 2 m aside is in the wall.
    assert obstacle_distance(obstacles_only(scene), hole).min().item() >= 0.5 - 1e-9
    beside = hole + torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64)
    wall = Scene.create(boxes=scene.boxes[:, 30:], batch_size=16)
    assert (obstacle_distance(wall, beside, signed=True) < 0).all()


def test_yaw_rotation_preserves_distances_from_the_start():
    plain = random_scenes(8, torch.Generator().manual_seed(5), dtype=torch.float64)
    turned = random_scenes(8, torch.Generator().manual_seed(5), yaw_rotation=True, dtype=torch.float64)
    d = lambda s, start: (s.spheres[..., :3] - start[:, None]).norm(dim=-1)
    torch.testing.assert_close(d(plain[0], plain[1]), d(turned[0], turned[1]))
    torch.testing.assert_close((plain[2] - plain[1]).norm(dim=1), (turned[2] - turned[1]).norm(dim=1))
    assert not torch.allclose(plain[0].spheres, turned[0].spheres)
    torch.testing.assert_close(plain[0].boxes[..., 3:], turned[0].boxes[..., 3:])


@pytest.mark.parametrize("family", sorted(SCENE_FAMILIES))
def test_scene_families_are_deterministic_and_start_clear(family):
    a = scene_family(family, 6, torch.Generator().manual_seed(6), dtype=torch.float64)
    b = scene_family(family, 6, torch.Generator().manual_seed(6), dtype=torch.float64)
    c = scene_family(family, 6, torch.Generator().manual_seed(7), dtype=torch.float64)
    for x, y in zip(a[1:], b[1:], strict=False):
        assert torch.equal(x, y)
    for key in ("spheres", "cylinders", "cylinders_h", "boxes", "ceiling_z", "sphere_velocities"):
        assert torch.equal(getattr(a[0], key), getattr(b[0], key))
    assert not torch.equal(a[0].packed(), c[0].packed())
    scene, start, goal, v_max = a
    assert start.shape == goal.shape == (6, 3) and v_max.shape == (6,)
    assert scene.num_primitives > 0 and scene.name == family
    assert obstacle_distance(obstacles_only(scene), start).min().item() >= 1.0


def test_families_differ_from_training_as_documented():
    g = lambda: torch.Generator().manual_seed(8)
    forest = scene_family("forest", 4, g(), dtype=torch.float64)[0]
    assert forest.cylinders.shape[1] == 45 and forest.boxes.shape[1] == 0
    urban = scene_family("urban", 4, g(), dtype=torch.float64)[0]
    assert urban.boxes[..., 3:5].max() > 1.0 and urban.cylinders[..., 2].max() <= 0.12
    dynamic = scene_family("dynamic", 4, g(), dtype=torch.float64)[0]
    assert dynamic.has_motion and not random_scenes(4, g())[0].has_motion
    gate = scene_family("gate", 4, g(), dtype=torch.float64)[0]
    assert gate.boxes.shape[1] == 4 and gate.spheres.shape[1] == 0


def test_unknown_family_lists_the_known_ones():
    with pytest.raises(ValueError, match="dynamic.*forest.*gate.*random.*urban"):
        scene_family("desert", 2)


def test_random_scenes_are_deterministic_given_the_seed():
    a = random_scenes(8, torch.Generator().manual_seed(9), gates=True, ground_bumps=2, yaw_rotation=True)
    b = random_scenes(8, torch.Generator().manual_seed(9), gates=True, ground_bumps=2, yaw_rotation=True)
    c = random_scenes(8, torch.Generator().manual_seed(10), gates=True, ground_bumps=2, yaw_rotation=True)
    assert torch.equal(a[0].packed(), b[0].packed()) and torch.equal(a[2], b[2])
    assert not torch.equal(a[0].packed(), c[0].packed())


def test_packed_layout_marks_empty_slots_and_types():
    scene = Scene.create(spheres=[[0, 0, 0, 1.0], [0, 0, 0, 0.0]], boxes=[[0, 0, 0, 1.0, 0.0, 1.0]],
                         cylinders=[[0, 0, 0.5]], ground_z=-2.0)
    packed = scene.packed()
    assert packed.shape == (1, 1 + 4, sc.PACK_WIDTH)
    assert packed[0, 0, sc.HEADER_GROUND] == -2.0 and math.isinf(packed[0, 0, sc.HEADER_CEILING])
    assert packed[0, 1:, sc.ROW_TYPE].tolist() == [sc.PRIM_SPHERE, sc.PRIM_EMPTY, sc.PRIM_CYLINDER, sc.PRIM_EMPTY]


def test_family_names_come_from_the_registry():
    assert scene_family_names() == tuple(SCENE_FAMILIES) and scene_family_names()[0] == "random"
    assert taichi_quad.scene_family_names() == scene_family_names()


@pytest.mark.parametrize("module", ["render", "distance", "geometry"])
def test_kernels_import_only_the_scene_batch_not_the_generators(module):
    import ast
    path = os.path.join(os.path.dirname(taichi_quad.__file__), module + ".py")
    with open(path) as f:
        tree = ast.parse(f.read())
    imported = {node.module for node in ast.walk(tree)
                if isinstance(node, ast.ImportFrom) and node.module}
    assert not {m for m in imported if m.split(".")[-1] in ("training_scenes", "eval_scenes")}
