"""The evaluation protocol (policies/evaluation/protocol.py): one home for the collision
radius, the goal radius and the time-limit rule, which the evaluations take as defaults."""
import inspect

import pytest
import torch

from policies.config import TrainConfig
from policies.evaluation import evaluate, odometry, protocol, swarm, video
from policies.evaluation.protocol import PROTOCOL, EvalProtocol


def test_the_time_limit_is_twice_the_straight_flight_to_the_farthest_goal_plus_5_s_unless_given():
    start = torch.zeros(2, 3)
    goal = torch.tensor([[30.0, 0.0, 0.0], [40.0, 0.0, 0.0]])
    assert PROTOCOL.steps(start, goal, 8.0, 0.1) == 150           # 2 x 40 / 8 + 5 = 15 s
    assert EvalProtocol(time_limit=3.0).steps(start, goal, 8.0, 1 / 15) == 45
    assert EvalProtocol(time_limit=0.01).steps(start, goal, 8.0, 1 / 15) == 2


def test_the_collision_radius_is_the_one_training_counts_and_every_evaluation_defaults_to_the_protocol():
    assert PROTOCOL.collision_radius == TrainConfig().collision_radius
    defaults = lambda f: inspect.signature(f).parameters
    for f in (evaluate.evaluate, odometry.compare_odometry, video.fly):
        assert defaults(f)["drone_radius"].default == PROTOCOL.collision_radius, f.__name__
        assert defaults(f)["goal_radius"].default == PROTOCOL.goal_radius, f.__name__
    assert defaults(swarm.evaluate_swarm)["drone_radius"].default == PROTOCOL.collision_radius


@pytest.mark.parametrize("family, speed", [("random", 4.0), ("forest", 4.0), ("random", 7.0)])
def test_a_familys_episodes_are_drawn_again_alike_from_seed_name_and_speed(family, speed):
    draw = lambda: torch.rand(4, generator=protocol.family_generator(3, family, speed))
    assert torch.equal(draw(), draw())
    others = {(f, s) for f in ("random", "forest") for s in (4.0, 7.0)} - {(family, speed)}
    assert all(not torch.equal(draw(), torch.rand(4, generator=protocol.family_generator(3, f, s)))
               for f, s in others)


def test_a_familys_episodes_do_not_depend_on_the_other_families_of_the_run():
    alone = list(evaluate.scene_batches(["urban"], (), 3, 7.0, 0))
    listed = list(evaluate.scene_batches(["forest", "urban"], (), 3, 7.0, 0))
    assert [name for name, *_ in listed] == ["forest", "urban"]
    (_, _, start, goal), (_, _, start2, goal2) = alone[0], listed[1]
    assert torch.equal(start, start2) and torch.equal(goal, goal2)


def test_family_numbers_are_fixed_and_new_families_are_appended():
    # The committed evaluations flew these numbers (the default families in order).
    assert [protocol.family_number(n) for n in ("random", "forest", "urban", "dynamic", "gate", "fig5",
                                                "walls")] == list(range(7))
    with pytest.raises(ValueError, match="unknown scene family 'moon'"):
        protocol.family_generator(0, "moon", 4.0)
