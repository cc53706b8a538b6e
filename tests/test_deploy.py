"""A Pilot flown from a QuadEnv's measurements gives the evaluator's commands bit for bit."""
import math

import numpy as np
import pytest
import torch

from policies.checkpoint import load_policy
from policies.deploy import Pilot
from policies.deploy.export import SHIPPED_POLICY
from policies.evaluation.evaluate import evaluate_batch
from taichi_quad import QuadEnv, scene_family

SPEED = 7.0
SEED = 2
TIME_LIMIT_S = 3.0


@pytest.fixture(scope="module")
def noise_free():
    """The shipped policy with the depth noise off: the Pilot adds no noise."""
    policy, cfg = load_policy(SHIPPED_POLICY)
    cfg = cfg.replace(sim=cfg.sim.replace(depth_noise_std=0.0))
    scene, start, goal, _ = scene_family("forest", 1, torch.Generator().manual_seed(SEED), max_speed=SPEED)
    return policy, cfg, scene, start.float().contiguous(), goal.float().contiguous()


@pytest.mark.parametrize("depth_timing, damped_command", [(None, None), ("previous", True), ("same", True)],
                         ids=["shipped_config", "previous_image_damped", "same_image_damped"])
def test_pilot_flown_from_a_quadenv_gives_the_evaluators_commands_bit_for_bit(noise_free, depth_timing,
                                                                              damped_command):
    policy, cfg, scene, start, goal = noise_free
    if depth_timing is not None:
        cfg = cfg.replace(depth_timing=depth_timing, damped_command=damped_command)
    traj, _, _ = evaluate_batch(policy, cfg, scene, start, goal, SPEED, SEED, drone_radius=0.15,
                                goal_radius=5.0, time_limit=TIME_LIMIT_S)
    steps = traj.action.shape[0]
    assert steps >= 30 and traj.action.abs().max() > 0
    pilot = Pilot(policy, cfg, max_speed=SPEED)
    env = QuadEnv(cfg.sim.replace(batch_size=1), seed=SEED).reset(start=start, goal=goal, scene=scene)
    previous = None
    for k in range(steps):
        frame = env.render_depth()[0]
        # The evaluator's policy sees the image of the previous step (of x_0 at k = 0).
        seen = frame if cfg.depth_timing == "same" or previous is None else previous
        previous = frame
        u = pilot.step(seen, env.R[0], velocity=env.v[0], goal=env.goal[0], position=env.p[0])
        assert torch.equal(u, traj.action[k, 0]), f"step {k}: {u} != {traj.action[k, 0]}"
        assert torch.equal(pilot.last_velocity_estimate, traj.v_estimate[k, 0])
        env.step(u[None].contiguous())
    assert torch.equal(env.p[0], traj.p[-1, 0])


def test_target_vector_equals_goal_and_position_and_reset_forgets(noise_free):
    policy, cfg, scene, start, goal = noise_free
    env = QuadEnv(cfg.sim.replace(batch_size=1), seed=SEED).reset(start=start, goal=goal, scene=scene)
    depth, R, v = env.render_depth()[0], env.R[0], env.v[0]
    by_goal = Pilot(policy, cfg, max_speed=SPEED)
    by_target = Pilot(policy, cfg, max_speed=SPEED)
    first = by_goal.step(depth, R, v, goal=goal[0], position=start[0])
    assert torch.equal(first, by_target.step(depth, R, v, target=goal[0] - start[0]))
    second = by_goal.step(depth, R, v, goal=goal[0], position=start[0])
    assert not torch.equal(first, second), "the hidden state carries over between steps"
    by_goal.reset()
    assert torch.equal(first, by_goal.step(depth, R, v, goal=goal[0], position=start[0]))


def test_pilot_rejects_missing_or_malformed_measurements(noise_free):
    policy, cfg, *_ = noise_free
    pilot = Pilot(policy, cfg, max_speed=SPEED)
    depth, R = torch.full((48, 64), 30.0), torch.eye(3)
    with pytest.raises(ValueError, match="flies with odometry"):
        pilot.step(depth, R, target=[10.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"depth must have shape \[48, 64\]"):
        pilot.step(torch.ones(12, 16), R, [0.0, 0.0, 0.0], target=[10.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="give the target"):
        pilot.step(depth, R, [0.0, 0.0, 0.0], goal=[10.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        pilot.step(depth, R, [float("nan"), 0.0, 0.0], target=[10.0, 0.0, 0.0])


def test_pilot_names_every_bad_argument_and_sends_no_nan_command(noise_free):
    policy, cfg, *_ = noise_free
    for speed in (float("nan"), -1.0, 0.0, "7"):
        with pytest.raises(ValueError, match="max_speed must be"):
            Pilot(policy, cfg, max_speed=speed)
    with pytest.raises(ValueError, match="margin must be"):
        Pilot(policy, cfg, max_speed=SPEED, margin=float("nan"))
    pilot = Pilot(policy, cfg, max_speed=SPEED)
    depth, R, v, target = torch.full((48, 64), 30.0), torch.eye(3), [0.0, 0.0, 0.0], [10.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="rotation matrix"):
        pilot.step(depth, 2 * torch.eye(3), v, target=target)
    with pytest.raises(ValueError, match="rotation matrix"):
        pilot.step(depth, torch.diag(torch.tensor([1.0, 1.0, -1.0])), v, target=target)  # a reflection
    with pytest.raises(ValueError, match="depth must be an array of numbers"):
        pilot.step("depth.png", R, v, target=target)
    with pytest.raises(ValueError, match="depth must be >= 0"):
        pilot.step(-depth, R, v, target=target)
    with pytest.raises(ValueError, match="margin must be"):
        pilot.step(depth, R, v, target=target, margin=-0.1)
    with pytest.raises(ValueError, match="depth must be a float image in metres, got uint16"):
        pilot.step(np.full((48, 64), 30_000, np.uint16), R, v, target=target)  # millimetres
    with pytest.raises(ValueError, match="depth must be a float image"):
        pilot.step(torch.full((48, 64), 30, dtype=torch.int32), R, v, target=target)
    # No return (inf) is a depth beyond the input's range, as 30 m is.
    assert torch.equal(Pilot(policy, cfg, max_speed=SPEED).step(torch.full((48, 64), math.inf), R, v, target=target),
                       Pilot(policy, cfg, max_speed=SPEED).step(depth, R, v, target=target))
    pilot.hidden = torch.full_like(pilot.hidden, float("nan"))  # a corrupted hidden state
    with pytest.raises(ValueError, match="non-finite command"):
        pilot.step(depth, R, v, target=target)


def test_an_odometry_free_pilot_refuses_a_velocity_it_would_ignore():
    pilot = Pilot.from_checkpoint("no_odom", max_speed=SPEED)
    depth, R, target = torch.full((48, 64), 30.0), torch.eye(3), [10.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="odometry-free: it takes no velocity"):
        pilot.step(depth, R, velocity=[1.0, 0.0, 0.0], target=target)
    assert torch.isfinite(pilot.step(depth, R, target=target)).all()
