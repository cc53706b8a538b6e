"""`taichi_quad/Flight-v0` by name: `gymnasium.make` and `gymnasium.make_vec` after
`import taichi_quad.gym`, the paper's navigation task by default (the shipped policies'
observation contract, the evaluator's radii), the first-person `rgb_array` frame,
`QuadVectorEnv`'s documented defaults, and Stable-Baselines3's PPO on the registered
environment through `taichi_quad.gym.SB3VecEnv`."""
import subprocess
import sys

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import taichi_quad.gym as tq_gym  # noqa: E402
from taichi_quad.gym import FLIGHT_ID, QuadVectorEnv  # noqa: E402


def test_make_vec_by_name_flies_the_shipped_policies_contract():
    from policies.config import preset
    from policies.observation import state_dim

    env = gymnasium.make_vec(FLIGHT_ID, num_envs=4)
    assert env.num_envs == 4
    obs, _ = env.reset(seed=0)
    assert obs["depth"].shape == (4, 12, 16)
    assert obs["state"].shape == (4, state_dim(True)) == (4, 10)
    assert env.max_steps == preset("single-agent").horizon == 150
    assert (env.collision_radius, env.goal_radius) == (tq_gym.COLLISION_RADIUS, tq_gym.GOAL_RADIUS)
    obs, reward, terminated, truncated, _ = env.step(np.zeros((4, 3), np.float32))
    assert env.observation_space.contains(obs)
    assert reward.shape == (4,) and np.all(reward <= 0)  # minus the physics loss


def test_default_radii_are_the_evaluators_and_the_trainers():
    import inspect

    from policies.config import TrainConfig
    from policies.evaluation import evaluate

    params = inspect.signature(evaluate.evaluate).parameters
    assert tq_gym.GOAL_RADIUS == params["goal_radius"].default
    assert tq_gym.COLLISION_RADIUS == params["drone_radius"].default == TrainConfig().collision_radius
    assert tq_gym.EPISODE_STEPS == TrainConfig().horizon


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_make_by_name_renders_the_first_person_frame():
    env = gymnasium.make(FLIGHT_ID, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.std() > 0  # a scene, not a blank image
    inner = env.unwrapped.vector.env
    np.testing.assert_array_equal(frame, tq_gym.first_person_frame(inner))
    obs, reward, terminated, truncated, info = env.step(np.zeros(3, np.float32))
    assert isinstance(reward, float) and set(info) == {"collided", "arrived"}


def test_quad_vector_env_of_eight_with_its_documented_defaults():
    venv = QuadVectorEnv(num_envs=8)
    assert venv.max_steps == 150 and venv.collision_radius == 0.15 and venv.goal_radius == 5.0
    obs, _ = venv.reset(seed=0)
    assert obs["state"].shape == (8, 9)
    assert venv.render() is None
    assert "collision_radius" in QuadVectorEnv.__init__.__doc__


def test_registration_does_not_import_the_learning_side(tmp_path):
    code = "import sys, taichi_quad.gym; assert not any(m.split('.')[0] == 'policies' for m in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr


def test_gymnasiums_module_form_imports_and_registers(tmp_path):
    code = ("import gymnasium; env = gymnasium.make_vec('taichi_quad.gym:taichi_quad/Flight-v0', num_envs=2); "
            "assert env.num_envs == 2 and env.single_observation_space['state'].shape == (10,)")
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr


def test_sb3_ppo_learns_on_the_registered_environment():
    sb3 = pytest.importorskip("stable_baselines3")
    import torch

    from taichi_quad.gym import SB3VecEnv

    venv = gymnasium.make_vec(FLIGHT_ID, num_envs=4, horizon=12)
    model = sb3.PPO("MultiInputPolicy", SB3VecEnv(venv, seed=0), n_steps=16, batch_size=32, n_epochs=2, seed=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=128)
    assert model.num_timesteps >= 128
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    assert len(model.ep_info_buffer) == 0 or all(np.isfinite(e["r"]) for e in model.ep_info_buffer)


def test_ppo_trainer_uses_the_adapter_from_taichi_quad_gym():
    pytest.importorskip("stable_baselines3")
    from policies.ppo import trainer, vec_env

    assert trainer.SB3VecEnv is tq_gym.SB3VecEnv is vec_env.SB3VecEnv
