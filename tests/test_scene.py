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
from taichi_quad import training_scenes as tsc
from taichi_quad.eval_scenes import EVALUATION_FAMILIES, SCENE_FAMILIES, scene_family_names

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


def test_legacy_scenes_have_the_documented_counts_and_sizes():
    scene, start, goal, v_max = random_scenes(300, torch.Generator().manual_seed(1), distribution="legacy")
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
    _, _, goal_fixed, v_fixed = random_scenes(4, torch.Generator().manual_seed(2), max_speed=5.0, distribution="legacy")
    assert (v_fixed == 5.0).all()
    torch.testing.assert_close(goal_fixed[:, 0], torch.full((4,), 2 * 1.6 + 8 * 4.5))


@pytest.mark.parametrize("options", [{}, {"gates": True}, {"ground_bumps": 4}, {"yaw_rotation": True},
                                     {"gates": True, "yaw_rotation": True, "ground_bumps": 2}])
def test_legacy_start_and_goal_are_clear_of_obstacles(options):
    scene, start, goal, _ = random_scenes(64, torch.Generator().manual_seed(3), dtype=torch.float64,
                                          distribution="legacy", **options)
    bare = obstacles_only(scene)
    assert obstacle_distance(bare, start).min().item() >= 1.0
    if not options.get("gates"):
        assert obstacle_distance(bare, goal).min().item() >= 1.0
    assert (start[:, 2] - scene.ground_z).min() >= 0.5


def test_legacy_gates_add_a_wall_with_an_opening_on_the_path():
    scene, start, goal, _ = random_scenes(16, torch.Generator().manual_seed(4), gates=True, dtype=torch.float64,
                                          distribution="legacy")
    assert scene.boxes.shape[1] == 34
    wall_x = scene.boxes[:, 30, 0]
    frac = (wall_x - start[:, 0]) / (goal[:, 0] - start[:, 0])
    hole = start + frac[:, None] * (goal - start)
    # The hole's centre is free (at least 0.5 m to any surface), a point 2 m aside is in the wall.
    assert obstacle_distance(obstacles_only(scene), hole).min().item() >= 0.5 - 1e-9
    beside = hole + torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64)
    wall = Scene.create(boxes=scene.boxes[:, 30:], batch_size=16)
    assert (obstacle_distance(wall, beside, signed=True) < 0).all()


def test_legacy_yaw_rotation_preserves_distances_from_the_start():
    plain = random_scenes(8, torch.Generator().manual_seed(5), dtype=torch.float64, distribution="legacy")
    turned = random_scenes(8, torch.Generator().manual_seed(5), yaw_rotation=True, dtype=torch.float64,
                           distribution="legacy")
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


def test_fig5_is_the_papers_site_an_open_run_up_then_trunks_and_blocks():
    """The odometry-free test site: nothing in the first 20 m, every obstacle in the band
    x 20..35 m within 6 m of the axis, blocks standing on the ground, the goal 10 m
    behind the band; the same site at every speed."""
    from taichi_quad import eval_scenes as es

    slow = scene_family("fig5", 32, torch.Generator().manual_seed(5), max_speed=4.0, dtype=torch.float64)
    fast = scene_family("fig5", 32, torch.Generator().manual_seed(5), max_speed=10.0, dtype=torch.float64)
    assert torch.equal(slow[0].packed(), fast[0].packed()) and torch.equal(slow[2], fast[2])
    scene, start, goal, _ = slow
    band = (es.FIG5_RUN_UP, es.FIG5_RUN_UP + es.FIG5_BAND)
    trunks, blocks = scene.cylinders, scene.boxes
    assert trunks.shape[1] == es.FIG5_TRUNKS and blocks.shape[1] == es.FIG5_BLOCKS
    assert scene.spheres.shape[1] == 0 and scene.cylinders_h.shape[1] == 0
    near_x = torch.cat([trunks[..., 0] - trunks[..., 2], blocks[..., 0] - blocks[..., 3]], 1)
    far_x = torch.cat([trunks[..., 0] + trunks[..., 2], blocks[..., 0] + blocks[..., 3]], 1)
    assert near_x.min() >= band[0] - es.FIG5_TRUNK_RADIUS[1] and far_x.max() <= band[1] + es.FIG5_TRUNK_RADIUS[1]
    assert torch.cat([trunks[..., 1], blocks[..., 1]], 1).abs().max() <= es.FIG5_HALF_WIDTH
    torch.testing.assert_close(blocks[..., 2] - blocks[..., 5], torch.full_like(blocks[..., 2], tsc.GROUND_Z))
    assert torch.equal(goal[:, 0], torch.full((32,), band[1] + es.FIG5_BEHIND, dtype=torch.float64))
    run_up = torch.stack([torch.linspace(0, band[0] - 1, 50), torch.zeros(50), torch.zeros(50)], -1)
    clear = obstacle_distance(obstacles_only(scene), (start[:, None, :] * torch.tensor([0, 1, 1]) +
                                                      run_up[None]).contiguous())
    assert clear.min() > 0.5
    assert "fig5" not in EVALUATION_FAMILIES and set(EVALUATION_FAMILIES) == set(SCENE_FAMILIES) - {"fig5", "walls"}


def test_walls_put_one_wall_across_the_line_as_wide_as_asked():
    """The wall curriculum's scenes: one building on the ground across the start-goal
    line, which meets it at least WALLS_INSIDE inside its nearer edge; the width is
    the only draw that the largest half-width changes."""
    from taichi_quad import eval_scenes as es

    def walls(high):
        return scene_family("walls", 256, torch.Generator().manual_seed(3), max_speed=4.0, dtype=torch.float64,
                            wall_half_width=(1.0, high))

    narrow, wide = walls(1.0), walls(10.0)
    for scene, start, goal, _ in (narrow, wide):
        x, y, z, _, hy, hz = scene.boxes[:, 0].unbind(-1)
        assert scene.boxes.shape[1] == 1 and scene.num_primitives == 1
        torch.testing.assert_close(z - hz, torch.full_like(z, tsc.GROUND_Z))
        line_y = start[:, 1] + (x - start[:, 0]) / (goal[:, 0] - start[:, 0]) * (goal[:, 1] - start[:, 1])
        inside = hy - (line_y - y).abs()  # how far the line meets the wall inside its nearer edge
        assert inside.min() >= es.WALLS_INSIDE - 1e-9 and (x > start[:, 0] + 1.0).all() and (x < goal[:, 0]).all()
    assert torch.equal(narrow[0].boxes[:, 0, 4], torch.ones(256, dtype=torch.float64))
    hy = wide[0].boxes[:, 0, 4]
    assert hy.min() >= 1.0 and hy.max() <= 10.0 and hy.max() > 8.0
    assert torch.equal(narrow[1], wide[1]) and torch.equal(narrow[2], wide[2])
    for column in (0, 2, 3, 5):  # x, z, depth and height: drawn alike whatever the width
        assert torch.equal(narrow[0].boxes[:, 0, column], wide[0].boxes[:, 0, column])
    assert torch.equal(scene_family("walls", 256, torch.Generator().manual_seed(3), max_speed=4.0,
                                    dtype=torch.float64)[0].boxes, wide[0].boxes)  # the default widths
    with pytest.raises(ValueError, match="wall_half_width is the walls family's"):
        scene_family("urban", 2, wall_half_width=(3.0, 3.0))
    with pytest.raises(ValueError, match=r"wall_half_width = \(4, 3\) m, needs 0.5 <= low <= high <= 30"):
        scene_family("walls", 2, wall_half_width=(4.0, 3.0))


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


# -- distribution="code" (the default): the published training code's ------------------------
def code_scenes(B, seed, **options):
    return random_scenes(B, torch.Generator().manual_seed(seed), dtype=torch.float64, **options)


def test_code_scenes_have_the_published_counts_ranges_and_lateral_stretch():
    scene, start, goal, v_max = code_scenes(400, 11)
    assert scene.spheres.shape == (400, 30, 4) and scene.boxes.shape == (400, 30, 6)
    assert scene.cylinders.shape == (400, 30, 3) and scene.cylinders_h.shape == (400, 2, 3)
    assert v_max.min() >= 0.75 and v_max.max() <= 3.25 and (scene.ground_z == -1.0).all()
    s, w = tsc.code_x_scale(v_max)[:, None], tsc.code_y_stretch(v_max)[:, None]
    roof = torch.isfinite(scene.ceiling_z)
    assert 0.4 < roof.double().mean() < 0.6
    plain = slice(tsc.CODE_CANOPIES, None)   # spheres and boxes that are never canopies
    sph, box, cyl, bar = scene.spheres[:, plain], scene.boxes[:, plain], scene.cylinders, scene.cylinders_h
    kept = lambda r: r > 0   # slots emptied near start and goal are left out
    for rows, extent, r_lo, r_hi in ((sph, 3, 0.4, 0.6), (box, 3, 0.2, 0.3), (cyl, 2, 0.05, 0.4), (bar, 2, 0.05, 0.15)):
        k = kept(rows[..., extent])
        r = rows[..., extent][k]
        assert r.min() >= r_lo and r.max() <= r_hi
        # x in [e + 0.3, 8 s - 0.3 - e] (the end margin 0.3 / s, scaled by s)
        x, e, s_k = rows[..., 0][k], rows[..., extent][k], s.expand_as(rows[..., 0])[k]
        assert (x >= e * s_k + 0.3 - 1e-9).all() and (x <= 8 * s_k - 0.3 - e * s_k + 1e-9).all()
    for rows in (sph, box, cyl):
        y_pre = (rows[..., 1] / w)[kept(rows[..., -1 if rows is not box else 3])]
        assert y_pre.abs().max() <= 9.0 and y_pre.abs().max() > 8.9
    z = sph[..., 2][kept(sph[..., 3])]
    assert z.min() >= -1.0 and z.max() <= 5.0 and z.max() > 4.8
    assert bar[..., 1].min() >= 0.0 and bar[..., 1].max() <= 6.0
    # Wide at low speed: the lateral spread is 18 (v + 4) / s.
    spread = lambda v: code_scenes(64, 12, max_speed=v)[0].cylinders[..., 1].abs().max().item()
    assert 0.95 < spread(1.0) / (9 * 5.0) <= 1.0 and 0.95 < spread(3.0) / (9 * 7 / 2.5) <= 1.0
    # Longer at high speed: obstacles in x in [0, 8 s].
    assert scene.cylinders[..., 0].max() <= 8 * s.max() and scene.cylinders[v_max > 3, :, 0].max() > 8 * 2.3


def test_code_roof_underside_and_tree_canopies():
    scene, _, _, _ = code_scenes(400, 13)
    roof = torch.isfinite(scene.ceiling_z)
    under = scene.ceiling_z[roof]
    assert under.min() >= 0.5 and under.max() <= 3.5 and under.min() < 0.7 and under.max() > 3.3
    assert (scene.boxes[roof, 0, 3:] == 0).all(), "the code's roof takes box slot 0"
    k = tsc.CODE_CANOPIES
    canopy, box = scene.spheres[~roof, :k], scene.boxes[~roof, :k]
    on = canopy[..., 3] > 0
    assert canopy[..., 3][on].min() >= 0.4 + 1.5 and canopy[..., 3][on].max() <= 0.6 + 1.5
    assert canopy[..., 2][on].min() >= -1 + 2.5 and canopy[..., 2][on].max() <= 5 + 2.5
    on_b = (box[..., 3:] > 0).all(-1)
    assert box[..., 3:][on_b].min() >= 0.2 + 1.5 and box[..., 3:][on_b].max() <= 0.3 + 1.5
    # Each canopy sits on a trunk: same y as vertical cylinder i (spheres) or 15 + i (boxes).
    trunks = scene.cylinders[~roof]
    torch.testing.assert_close(canopy[..., 1], trunks[:, :k, 1])
    torch.testing.assert_close(box[..., 1], trunks[:, k:2 * k, 1])
    assert (scene.spheres[roof, :k, 3].max() <= 0.6)


def test_code_start_and_goal_cross_the_corridor_in_both_directions():
    scene, start, goal, v_max = code_scenes(256, 14)
    s = tsc.code_x_scale(v_max)
    forward = goal[:, 0] > start[:, 0]
    assert forward.double().mean() == 0.5
    index = torch.arange(256) % 8
    starts, goals = (torch.tensor(p, dtype=torch.float64)[index] for p in (tsc.CODE_STARTS, tsc.CODE_GOALS))
    jitter_s = start[:, 0] - starts[:, 0] * s
    jitter_g = goal[:, 0] - goals[:, 0] * s
    for j in (jitter_s, jitter_g):
        assert j.abs().max() < 0.5 and 0.08 < j.std() < 0.12
    # y: the pattern's times one lateral factor U(0.5, 1.5) shared by start and goal, not the
    # obstacles' stretch: a lateral offset of 2 or 6 m times that factor at every speed.
    lateral_s, lateral_g = start[:, 1] / starts[:, 1], goal[:, 1] / goals[:, 1]
    assert ((lateral_s - lateral_g).abs() < 0.5 / 1.0).all()
    assert lateral_s.min() > 0.5 - 0.4 and lateral_s.max() < 1.5 + 0.4
    # z ~ U(-0.5, 0.5) shared by start and goal, plus the jitter, kept 0.5 m above the ground.
    torch.testing.assert_close((start[:, 2] - goal[:, 2]).std(), torch.tensor(0.1 * 2 ** 0.5, dtype=torch.float64),
                               atol=0.03, rtol=0)
    for z in (start[:, 2], goal[:, 2]):
        assert z.min() >= -0.5 - 1e-12 and z.max() <= 0.5 + 0.5
    assert (goal[:, 0] - start[:, 0]).abs().min() > 8 - 0.5
    # Start and goal are free of obstacles: every surface (ground and roof too) >= 0.5 m away.
    assert obstacle_distance(scene, start).min() >= 0.5 - 1e-9 and obstacle_distance(scene, goal).min() >= 0.5 - 1e-9


@pytest.mark.parametrize("options", [{"gates": True}, {"ground_voxels": True}, {"yaw_rotation": True},
                                     {"scaffold": True}, {"ground_bumps": 3},
                                     {"gates": True, "ground_voxels": True, "yaw_rotation": True, "scaffold": True}])
def test_code_start_and_goal_stay_clear_with_every_option(options):
    for seed in (15, 16):   # the scaffold is drawn in half the calls
        scene, start, goal, _ = code_scenes(64, seed, **options)
        for point in (start, goal):
            assert obstacle_distance(scene, point).min().item() >= 0.5 - 1e-9


def test_code_yaw_rotation_turns_the_scene_and_preserves_distances():
    plain = code_scenes(16, 17)
    turned = code_scenes(16, 17, yaw_rotation=True)
    for rows in ("spheres", "cylinders"):
        a, b = getattr(plain[0], rows), getattr(turned[0], rows)
        both = (a[..., -1] > 0) & (b[..., -1] > 0)
        assert both.double().mean() > 0.9
        n = 3 if rows == "spheres" else 2
        d = lambda r, p, n=n: (r[..., :n] - p[:, None, :n]).norm(dim=-1)
        torch.testing.assert_close(d(a, plain[1])[both], d(b, turned[1])[both])
    torch.testing.assert_close((plain[2] - plain[1]).norm(dim=1), (turned[2] - turned[1]).norm(dim=1))
    angle = lambda s, g: torch.atan2(g[:, 1] - s[:, 1], g[:, 0] - s[:, 0])
    turn = torch.remainder(angle(turned[1], turned[2]) - angle(plain[1], plain[2]) + math.pi, 2 * math.pi) - math.pi
    assert turn.abs().max() <= 0.75 + 1e-9 and turn.abs().max() > 0.3
    torch.testing.assert_close(plain[0].cylinders_h, turned[0].cylinders_h)


def test_code_ground_voxels_add_half_buried_spheres_and_flat_ground_boxes():
    scene, _, _, v_max = code_scenes(64, 18, ground_voxels=True)
    assert scene.boxes.shape[1] == 30 + 10 and scene.spheres.shape[1] == 30
    ground_spheres = scene.spheres[:, :2]
    emptied = ground_spheres[..., 3] == 0  # a surface within 0.5 m of a start or goal
    assert emptied.double().mean() < 0.2
    ground_spheres = ground_spheres[~emptied]
    r, cz = ground_spheres[..., 3], ground_spheres[..., 2]
    assert r.min() >= 8 and r.max() <= 14
    footprint = (r.square() - (cz + 1).square()).sqrt()
    assert (cz < -1).all() and footprint.min() >= 2 - 1e-9 and footprint.max() <= 6 + 1e-9
    s = tsc.code_x_scale(v_max)[:, None].expand(64, 2)[~emptied]
    x = ground_spheres[..., 0]
    # Footprint kept 0.3 m inside [0, 8 s] where it fits (else at the upper bound, as in the code).
    lo, hi = footprint + 0.3, 8 * s - 0.3 - footprint
    assert (x <= hi + 1e-9).all() and ((x >= lo - 1e-9) | (lo > hi)).all()
    flat = scene.boxes[:, 30:]
    flat = flat[(flat[..., 3:] > 0).all(-1)]   # boxes emptied near a start or goal left out
    assert len(flat) > 0.9 * 64 * 10
    torch.testing.assert_close(flat[:, 2] - flat[:, 5], torch.full_like(flat[:, 2], -1.0))
    assert flat[:, 3:5].max() <= 3.0 and flat[:, 5].max() <= 2.0 and flat[:, 3:].min() >= 0.1


def test_code_gate_is_a_square_opening_dropped_near_obstacles():
    scene, _, _, v_max = code_scenes(128, 19, gates=True)
    assert scene.boxes.shape[1] == 34
    wall = scene.boxes[:, 30:]
    s = tsc.code_x_scale(v_max)
    kept = (wall[..., 3:] > 0).all(-1).all(-1)
    assert 0 < kept.double().mean() < 1, "some gates are dropped, most not"
    left, right, top, bottom = wall.unbind(1)
    centre = torch.stack([left[:, 0], 0.5 * (left[:, 1] + right[:, 1]), 0.5 * (top[:, 2] + bottom[:, 2])], -1)
    half = 0.5 * (left[:, 1] - right[:, 1]) - 5.0
    assert (half[kept] >= 0.5 - 1e-9).all() and (half[kept] <= 1.0 + 1e-9).all()
    x_pre = centre[kept, 0] / s[kept]
    assert x_pre.min() >= 3 and x_pre.max() <= 5 and centre[kept, 1].abs().max() <= 1
    assert centre[kept, 2].min() >= 0 and centre[kept, 2].max() <= 1
    # The opening's centre is free; kept gates had no obstacle within 0.5 m of it.
    others = dataclasses.replace(scene, boxes=scene.boxes[:, :30])
    assert obstacle_distance(others, centre)[kept].min() >= 0.5 - 1e-9
    assert obstacle_distance(scene, centre)[kept].min() >= 0.5 - 1e-9
    dropped = wall[~kept, 0, :3]   # a dropped gate keeps its centre row, with empty extents
    assert (wall[~kept, :, 3:] == 0).all() and len(dropped) > 0


def test_code_scaffold_in_half_the_calls_is_a_grid_of_thin_bars():
    with_scaffold = 0
    for seed in range(20, 40):
        scene, _, _, v_max = code_scenes(8, seed, scaffold=True)
        n = scene.cylinders.shape[1] - 30
        assert n in (0, 35) and scene.cylinders_h.shape[1] - 2 == (15 if n else 0)
        if n:
            with_scaffold += 1
            bars = torch.cat([scene.cylinders[:, 30:, 2], scene.cylinders_h[:, 2:, 2]], 1)
            on = bars > 0
            assert bars[on].min() >= 0.02 and bars[on].max() <= 0.03
            x = scene.cylinders[:, 30:, 0].reshape(8, 5, 7)
            spacing = x[:, 1:, 0] - x[:, :-1, 0]
            assert spacing.min() >= 1 - 1e-9 and spacing.max() <= 2 + 1e-9
    assert 5 <= with_scaffold <= 15
    with pytest.raises(ValueError, match="distribution='code'"):
        random_scenes(2, distribution="legacy", scaffold=True)


def test_code_scenes_are_deterministic_and_legacy_differs():
    opts = dict(gates=True, ground_voxels=True, yaw_rotation=True, scaffold=True, ground_bumps=2)
    a, b, c = code_scenes(8, 41, **opts), code_scenes(8, 41, **opts), code_scenes(8, 42, **opts)
    assert torch.equal(a[0].packed(), b[0].packed()) and torch.equal(a[1], b[1]) and torch.equal(a[2], b[2])
    assert not torch.equal(a[0].packed(), c[0].packed())
    with pytest.raises(ValueError, match="unknown scene distribution"):
        random_scenes(2, distribution="paper")


def test_batch_operations_refuse_what_would_give_an_empty_or_wrong_scene():
    two = Scene.create(spheres=torch.ones(2, 1, 4), sphere_velocities=torch.ones(2, 1, 3))
    assert torch.equal(two.index(-1).spheres, two.index(1).spheres)
    for i in (2, -3, 1.0, True):
        with pytest.raises(IndexError, match="scene index"):
            two.index(i)
    for n in (0, -1, 2.0):
        with pytest.raises(ValueError, match="batch_size must be an integer >= 1"):
            two.index(0).repeat(n)
    for dt in (float("nan"), torch.tensor([0.1, float("inf")])):
        with pytest.raises(ValueError, match="dt must be finite"):
            two.advance(dt)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 0"):
        Scene.create(batch_size=-1)
    with pytest.raises(ValueError, match="ground_z 5 is not below ceiling_z 1"):
        Scene.create(ground_z=5.0, ceiling_z=1.0)
