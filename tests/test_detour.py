"""The detour target (`taichi_quad.detour`) on hand-made scenes: towards the nearer
edge of a blocking wall, never through it, the plain target when the line is clear."""
import math

import pytest
import torch

from taichi_quad import Scene
from taichi_quad.detour import DETOUR_CLEARANCE, detour_target

F64 = torch.float64
ORIGIN = torch.zeros(1, 3, dtype=F64)
GOAL = torch.tensor([[15.0, 0.0, 0.0]], dtype=F64)


def wall(y_low, y_high, x=5.0, z_low=-1.0, z_high=5.0):
    box = [[x, 0.5 * (y_low + y_high), 0.5 * (z_low + z_high), 0.1, 0.5 * (y_high - y_low), 0.5 * (z_high - z_low)]]
    return Scene.create(boxes=torch.tensor([box], dtype=F64), ground_z=-1.0, dtype=F64)


def inside_grown_wall(points, y_low, y_high, x=5.0):
    c = DETOUR_CLEARANCE
    return ((points[:, 0] > x - 0.1 - c + 1e-9) & (points[:, 0] < x + 0.1 + c - 1e-9)
            & (points[:, 1] > y_low - c + 1e-9) & (points[:, 1] < y_high + c - 1e-9))


def test_a_wide_wall_bends_the_target_to_its_nearer_edge_and_not_through_it():
    target = detour_target(wall(-4.0, 6.0), ORIGIN, GOAL)[0]
    corner = torch.tensor([5.0 - 0.1 - DETOUR_CLEARANCE, -4.0 - DETOUR_CLEARANCE], dtype=F64)
    direction = target[:2] / target[:2].norm()
    torch.testing.assert_close(direction, corner / corner.norm(), rtol=0, atol=1e-12)
    assert math.isclose(float(target.norm()), 15.0, rel_tol=1e-12)       # the plain target's length
    path = torch.linspace(0, 1, 400, dtype=F64)[:, None] * corner[None]   # p -> the edge
    assert not inside_grown_wall(path, -4.0, 6.0).any()
    # Mirrored, the other edge is the nearer one.
    mirrored = detour_target(wall(-6.0, 4.0), ORIGIN, GOAL)[0]
    assert mirrored[1] > 0 and math.isclose(float(mirrored[1]), -float(target[1]), rel_tol=1e-12)


def test_a_clear_line_keeps_the_plain_target():
    for scene in (wall(3.0, 13.0), wall(-4.0, 6.0, x=30.0), wall(-4.0, 6.0, z_low=2.0, z_high=5.0)):
        torch.testing.assert_close(detour_target(scene, ORIGIN, GOAL), GOAL - ORIGIN, rtol=0, atol=0)


def test_a_drone_sliding_sideways_keeps_its_side():
    still = detour_target(wall(-4.0, 6.0), ORIGIN, GOAL)[0]
    sliding_left = detour_target(wall(-4.0, 6.0), ORIGIN, GOAL, velocity=torch.tensor([[1.0, 1.0, 0.0]], dtype=F64))
    assert still[1] < 0 and sliding_left[0, 1] > 0       # the far edge, on the side it is moving to
    slow = detour_target(wall(-4.0, 6.0), ORIGIN, GOAL, velocity=torch.tensor([[1.0, 0.1, 0.0]], dtype=F64))
    torch.testing.assert_close(slow[0], still, rtol=0, atol=0)
    # A lower commit speed lets a slower slide choose the side.
    for around in ("blocker", "cluster"):
        drifting = detour_target(wall(-4.0, 6.0), ORIGIN, GOAL, velocity=torch.tensor([[1.0, 0.1, 0.0]], dtype=F64),
                                 commit_speed=0.05, around=around)
        assert drifting[0, 1] > 0


def test_a_trunk_bends_the_target_to_a_tangent_point_outside_it():
    trunk = Scene.create(cylinders=torch.tensor([[[5.0, 0.2, 0.3]]], dtype=F64), dtype=F64)
    target = detour_target(trunk, ORIGIN, GOAL)[0]
    assert target[1] < 0                                   # the trunk's centre is left of the line
    # The ray along the target touches the grown circle (r + c) but does not enter it.
    d = target[:2] / target[:2].norm()
    centre = torch.tensor([5.0, 0.2], dtype=F64)
    miss = (centre - (centre @ d) * d).norm()
    assert math.isclose(float(miss), 0.3 + DETOUR_CLEARANCE, rel_tol=1e-9)


def test_each_environment_of_a_batch_gets_its_own_detour():
    scene = Scene.create(boxes=torch.stack([wall(-4.0, 6.0).boxes[0], wall(3.0, 13.0).boxes[0]]), dtype=F64)
    p = torch.zeros(2, 3, dtype=F64)
    goal = GOAL.expand(2, 3).contiguous()
    target = detour_target(scene, p, goal)
    assert target[0, 1] < 0
    torch.testing.assert_close(target[1], goal[1], rtol=0, atol=0)


def test_the_detour_target_bends_the_velocity_loss_not_the_policy_input():
    from policies.bptt import trainer as T
    from policies.bptt.losses import loss_terms
    from policies.config import preset
    from policies.network import policy_for
    from policies.rollout import rollout
    from taichi_quad import QuadEnv

    cfg = preset("tiny").replace(batch_size=2, velocity_target="detour")
    torch.manual_seed(0)
    policy = policy_for(cfg)
    scene = Scene.create(boxes=wall(-4.0, 6.0).boxes.expand(2, 1, 6).contiguous(), ground_z=-1.0)
    env = QuadEnv(cfg.sim, seed=1).reset(start=torch.zeros(2, 3), goal=GOAL.float().expand(2, 3).contiguous(),
                                         scene=scene, velocity=torch.zeros(2, 3))  # at rest: the nearer edge
    traj = rollout(policy, env, 5, torch.full((2,), 3.0), torch.full((2,), 0.2), torch.Generator().manual_seed(2),
                   loss_target=T.loss_target_for(cfg))
    assert traj.v_loss.shape == traj.v_set.shape
    assert (traj.v_set[0, :, 1].abs() < 0.1).all() and (traj.v_loss[0, :, 1] < -1.0).all()
    assert torch.allclose(traj.v_loss.norm(dim=-1), traj.v_set.norm(dim=-1), atol=1e-5)  # both clipped to 3 m/s
    bent = loss_terms(cfg, traj)["loss_velocity"]
    traj.v_loss = None
    assert not torch.isclose(bent, loss_terms(cfg, traj)["loss_velocity"])
    assert T.loss_target_for(preset("tiny")) is None


# -- around="cluster" -------------------------------------------------------------------------

def buildings(*rows):
    """Boxes standing on the ground (z -1..5) from (x, y_low, y_high, half depth) rows."""
    boxes = [[x, 0.5 * (lo + hi), 2.0, half_x, 0.5 * (hi - lo), 3.0] for x, lo, hi, half_x in rows]
    return Scene.create(boxes=torch.tensor([boxes], dtype=F64), ground_z=-1.0, dtype=F64)


def entered_footprints(scene, start, direction, length, clearance=DETOUR_CLEARANCE, steps=2000):
    """Indices of the boxes whose footprint grown by `clearance` a point of the segment
    start + s direction, s in [0, length], lies strictly inside (sampled densely)."""
    s = torch.linspace(0, 1, steps, dtype=F64)[:, None] * length
    points = start[None, :2] + s * direction[None, :2] / direction[:2].norm()
    boxes = scene.boxes[0]
    lo, hi = boxes[:, :2] - boxes[:, 3:5] - clearance, boxes[:, :2] + boxes[:, 3:5] + clearance
    inside = ((points[:, None] > lo[None] + 1e-9) & (points[:, None] < hi[None] - 1e-9)).all(-1)
    return set(inside.any(0).nonzero()[:, 0].tolist())


def test_buildings_side_by_side_are_passed_as_one():
    # The first blocker spans y -1..2; its neighbour (y 2.6..6, 0.6 m away: their grown
    # footprints overlap) stands behind its left edge, another (y -4..-1.8) behind its right one.
    scene = buildings((5.0, -1.0, 2.0, 0.5), (5.0, 2.6, 6.0, 0.5), (5.0, -4.0, -1.8, 0.5))
    alone = detour_target(scene, ORIGIN, GOAL, around="blocker")[0]
    assert entered_footprints(scene, ORIGIN[0], alone, 5.0)      # its way out runs into a neighbour
    target = detour_target(scene, ORIGIN, GOAL, around="cluster")[0]
    assert math.isclose(float(target.norm()), 15.0, rel_tol=1e-12)
    # Towards the outer edge of the pair on the right (y -4.5 at x 4: less turn than y 6.5 on
    # the left), and the way there, and a clearance past it, enters no grown footprint.
    corner = torch.tensor([4.0, -4.0 - DETOUR_CLEARANCE], dtype=F64)
    torch.testing.assert_close(target[:2] / target[:2].norm(), corner / corner.norm(), rtol=0, atol=1e-9)
    assert not entered_footprints(scene, ORIGIN[0], target, float(corner.norm()) + DETOUR_CLEARANCE)


def test_the_cluster_keeps_the_side_the_drone_slides_to_and_goes_round_that_sides_neighbours():
    scene = buildings((5.0, -1.0, 2.0, 0.5), (5.5, 2.2, 6.0, 0.5), (5.0, -4.0, -1.8, 0.5))
    sliding_left = torch.tensor([[1.0, 1.0, 0.0]], dtype=F64)
    target = detour_target(scene, ORIGIN, GOAL, velocity=sliding_left, around="cluster")[0]
    corner = torch.tensor([5.0 - DETOUR_CLEARANCE, 6.0 + DETOUR_CLEARANCE], dtype=F64)  # the neighbour's outer corner
    torch.testing.assert_close(target[:2] / target[:2].norm(), corner / corner.norm(), rtol=0, atol=1e-9)
    assert not entered_footprints(scene, ORIGIN[0], target, float(corner.norm()))


def test_a_wall_beside_the_drone_does_not_block_a_clear_line():
    # A wall parallel to the line, 0.3 m beside the drone (inside the clearance): the line is
    # clear, so the cluster rule keeps the plain target (the first-blocker rule bends it).
    scene = Scene.create(boxes=torch.tensor([[[5.0, 0.5, 2.0, 5.0, 0.2, 3.0]]], dtype=F64), ground_z=-1.0, dtype=F64)
    torch.testing.assert_close(detour_target(scene, ORIGIN, GOAL, around="cluster"), GOAL - ORIGIN, rtol=0, atol=0)
    assert not torch.equal(detour_target(scene, ORIGIN, GOAL, around="blocker"), GOAL - ORIGIN)


@pytest.mark.parametrize("scene", [wall(-4.0, 6.0), wall(-6.0, 4.0), wall(3.0, 13.0), wall(-4.0, 6.0, x=30.0),
                                   Scene.create(cylinders=torch.tensor([[[5.0, 0.2, 0.3]]], dtype=F64), dtype=F64)])
def test_one_obstacle_far_from_the_drone_is_passed_alike_by_both_rules(scene):
    for velocity in (None, torch.tensor([[1.0, 1.0, 0.0]], dtype=F64)):
        torch.testing.assert_close(detour_target(scene, ORIGIN, GOAL, velocity, around="cluster"),
                                   detour_target(scene, ORIGIN, GOAL, velocity, around="blocker"), rtol=0, atol=1e-12)


def test_an_unknown_rule_is_refused_naming_it():
    with pytest.raises(ValueError, match="around must be one of blocker, cluster, got 'gap'"):
        detour_target(wall(-4.0, 6.0), ORIGIN, GOAL, around="gap")


def test_configs_from_before_the_option_keep_the_first_blocker_rule():
    from policies.config import TrainConfig, preset

    cfg = preset("single-agent").replace(velocity_target="detour")
    assert cfg.detour_around == "cluster"
    old = cfg.to_dict()
    del old["detour_around"]                       # a config.json written before the option
    assert TrainConfig.from_dict(old).detour_around == "blocker"
    assert TrainConfig.from_dict(cfg.to_dict()).detour_around == "cluster"


@pytest.mark.parametrize("side", [1.0, 1.5])
def test_a_drone_at_a_gates_height_is_sent_through_the_opening_not_round_the_wall(side):
    from taichi_quad.training_scenes import gate_wall_boxes

    scene = Scene.create(boxes=gate_wall_boxes(10.0, 0.0, 1.0, torch.tensor([side], dtype=F64), -1.0, 6.0),
                         ground_z=-1.0, dtype=F64)
    goal = torch.tensor([[20.0, 0.0, 1.0]], dtype=F64)
    for y, z in ((0.0, 1.0), (0.3, 1.0), (-0.3, 0.8)):
        p = torch.tensor([[6.0, y, z]], dtype=F64)
        target = detour_target(scene, p, goal, around="cluster")[0]
        crossing = p[0, 1] + target[1] / target[0] * (10.0 - p[0, 0])    # where the target's line meets the wall
        assert abs(float(crossing)) < 0.5 * side, (y, z, target)
    # Below the opening the boxes under it are in the way: the target leaves the line.
    low = detour_target(scene, torch.tensor([[6.0, 0.0, -0.5]], dtype=F64), goal, around="cluster")[0]
    assert abs(float(low[1])) > 1.0


@pytest.mark.parametrize("around", ["blocker", "cluster"])
def test_a_swarm_groups_drones_share_their_groups_scene(around):
    # Two groups of three drones, one scene each (a swarm's layout: a group's drones are consecutive rows).
    scenes = [wall(-4.0, 6.0), wall(3.0, 13.0)]
    both = Scene.create(boxes=torch.cat([s.boxes for s in scenes]), ground_z=-1.0, dtype=F64)
    p = torch.tensor([[0.0, y, 0.0] for y in (-1.0, 0.0, 1.0)] * 2, dtype=F64)
    goal = GOAL.expand(6, 3).contiguous()
    target = detour_target(both, p, goal, around=around)
    for row in range(6):
        alone = detour_target(scenes[row // 3], p[row:row + 1], goal[row:row + 1], around=around)
        torch.testing.assert_close(target[row:row + 1], alone, rtol=0, atol=0)
    with pytest.raises(ValueError, match="a scene batch of 2 cannot serve 5 drones"):
        detour_target(both, p[:5], goal[:5], around=around)


@pytest.mark.parametrize("around", ["blocker", "cluster"])
def test_a_wall_wider_than_the_view_sends_a_drone_at_rest_left_when_asked(around):
    view = math.atan(0.82)                                  # the single-agent camera's half-angle
    wide = wall(-4.0, 6.0, x=2.0)                           # both edges far outside the view
    nearer = detour_target(wide, ORIGIN, GOAL, around=around)[0]
    left = detour_target(wide, ORIGIN, GOAL, around=around, view_half_angle=view)[0]
    assert nearer[1] < 0 < left[1]                          # the nearer edge is the right one
    # An edge in view keeps the nearer side; a sliding drone keeps its own.
    narrow = wall(-0.5, 3.0, x=5.0)
    torch.testing.assert_close(detour_target(narrow, ORIGIN, GOAL, around=around, view_half_angle=view),
                               detour_target(narrow, ORIGIN, GOAL, around=around), rtol=0, atol=0)
    sliding_right = torch.tensor([[1.0, -1.0, 0.0]], dtype=F64)
    assert detour_target(wide, ORIGIN, GOAL, sliding_right, around=around, view_half_angle=view)[0, 1] < 0
