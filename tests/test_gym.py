"""taichi_quad.gym: Gymnasium's own checks on the single-environment view, and the vector
API's spaces, seeding and reset semantics."""
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402

from taichi_quad.gym import QuadSingleEnv, QuadVectorEnv  # noqa: E402

RADII = dict(collision_radius=0.15, goal_radius=1.0)


def hover(n):
    return np.zeros((n, 3), np.float32)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_single_env_view_passes_gymnasium_check_env():
    check_env(QuadSingleEnv(8, **RADII), skip_render_check=True)


def test_observations_lie_in_the_batched_spaces():
    venv = QuadVectorEnv(3, 10, **RADII)
    obs, info = venv.reset(seed=1)
    assert venv.observation_space.contains(obs) and info == {}
    assert obs["depth"].shape == (3, 12, 16) and obs["state"].shape == (3, 9)
    assert venv.single_action_space.shape == (3,)
    obs, reward, terminated, truncated, _ = venv.step(venv.action_space.sample())
    assert venv.observation_space.contains(obs)
    assert reward.shape == terminated.shape == truncated.shape == (3,)


def test_same_seed_same_episodes_other_seed_other_episodes():
    def run(seed):
        venv = QuadVectorEnv(2, 10, **RADII)
        obs, _ = venv.reset(seed=seed)
        out = [obs["state"]]
        for _ in range(3):
            obs, reward, *_ = venv.step(hover(2))
            out += [obs["depth"], reward]
        return out
    a, b, c = run(5), run(5), run(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_time_limit_truncates_and_same_step_autoreset_starts_new_episodes():
    venv = QuadVectorEnv(4, 3, collision_radius=0.0, goal_radius=1e-3)
    venv.reset(seed=0)
    for _ in range(2):
        _, _, terminated, truncated, info = venv.step(hover(4))
        assert not truncated.any()
    obs, _, terminated, truncated, info = venv.step(hover(4))
    done = terminated | truncated
    assert truncated[~terminated].all() and done.all()
    assert info["_final_obs"].all() and info["final_info"][0]["episode_steps"] == 3
    assert (venv.episode_step == 0).all()
    assert not np.array_equal(info["final_obs"][0]["state"], obs["state"][0])


def test_arrival_terminates():
    venv = QuadVectorEnv(2, 5, collision_radius=0.0, goal_radius=1e6)
    venv.reset(seed=0)
    _, _, terminated, truncated, info = venv.step(hover(2))
    assert terminated.all() and not truncated.any() and info["final_info"][1]["arrived"]


def test_reset_mask_restarts_only_the_marked_environments():
    def run(mask):
        venv = QuadVectorEnv(3, 20, autoreset_mode=AutoresetMode.DISABLED, **RADII)
        venv.reset(seed=2)
        venv.step(hover(3))
        if mask is not None:
            venv.reset(options={"reset_mask": np.array(mask)})
        for _ in range(2):
            obs, *_ = venv.step(hover(3))
        return obs, venv
    (kept, _), (masked, venv) = run(None), run([True, False, False])
    assert np.array_equal(kept["state"][1:], masked["state"][1:])
    assert not np.array_equal(kept["state"][0], masked["state"][0])
    assert venv.episode_step.tolist() == [2, 3, 3]
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.array([1, 0, 0])})


def test_next_step_autoreset_spends_one_step_on_the_reset():
    venv = QuadVectorEnv(2, 5, collision_radius=0.0, goal_radius=1e6, autoreset_mode="NextStep")
    venv.reset(seed=0)
    _, _, terminated, _, info = venv.step(hover(2))
    assert terminated.all() and info == {}
    _, reward, terminated, truncated, _ = venv.step(hover(2))
    assert (reward == 0).all() and not (terminated | truncated).any()
    assert (venv.episode_step == 0).all()


def test_bad_arguments_raise_one_line_errors():
    with pytest.raises(ValueError, match="num_envs"):
        QuadVectorEnv(0, 10, **RADII)
    with pytest.raises(ValueError, match="max_steps"):
        QuadVectorEnv(2, 1, **RADII)
    venv = QuadVectorEnv(2, 10, **RADII)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(hover(2))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 3), np.float32))


def test_scene_options_draw_random_scenes_with_those_keywords():
    import torch
    from gymnasium.utils import seeding

    from taichi_quad import random_scenes

    options = {"ground_voxels": True, "yaw_rotation": True, "gates": True}
    venv = QuadVectorEnv(8, 10, speed_multiplier=2.0, scene_options=options, **RADII)
    venv.reset(seed=5)
    rng, _ = seeding.np_random(5)
    g = torch.Generator().manual_seed(int(rng.integers(0, 2**62)))
    expected, start, _, _ = random_scenes(8, g, speed_multiplier=2.0, **options)
    torch.testing.assert_close(venv.env.scene.boxes, expected.boxes.to(venv.env.scene.boxes.dtype))
    torch.testing.assert_close(venv.env.p, start.float())
    # Not what the defaults draw: ground voxels add 10 boxes and a gate 4.
    default = QuadVectorEnv(8, 10, speed_multiplier=2.0, **RADII)
    default.reset(seed=5)
    assert default.env.scene.boxes.shape[1] + 14 == venv.env.scene.boxes.shape[1]
    # An environment reset on its own keeps the batch's obstacle count.
    venv.reset(options={"reset_mask": np.array([True] + [False] * 7)})
    assert venv.env.scene.boxes.shape == expected.boxes.shape


def test_scene_options_refuse_unknown_keywords_and_the_scaffold():
    with pytest.raises(ValueError, match="unknown random_scenes keyword.*'groud_voxels'"):
        QuadVectorEnv(2, 10, scene_options={"groud_voxels": True}, **RADII)
    with pytest.raises(ValueError, match="scaffold"):
        QuadVectorEnv(2, 10, scene_options={"scaffold": True}, **RADII)


def test_vector_env_names_every_bad_argument():
    import numpy as np

    from taichi_quad.gym import QuadVectorEnv

    for kwargs, name in (({"collision_radius": float("nan")}, "collision_radius"),
                         ({"collision_radius": -0.1}, "collision_radius"),
                         ({"goal_radius": 0.0}, "goal_radius"),
                         ({"speed_multiplier": -1.0}, "speed_multiplier"),
                         ({"margin_range": (0.1, float("nan"))}, "margin_range"),
                         ({"sim": {"batch_size": 2}}, "sim must be a SimConfig")):
        with pytest.raises(ValueError, match=name):
            QuadVectorEnv(2, **kwargs)
    env = QuadVectorEnv(2, max_steps=4)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="marks no environment"):
        env.reset(options={"reset_mask": np.zeros(2, dtype=bool)})


def test_vector_env_names_arguments_of_the_wrong_type_and_reset_checks_seed_and_options():
    for kwargs, name in (({"substeps": 1.5}, "substeps"), ({"substeps": True}, "substeps"),
                         ({"substeps": "2"}, "substeps"), ({"margin_range": None}, "margin_range"),
                         ({"scene_options": [("ground_voxels", True)]}, "scene_options must be a dict"),
                         ({"task": "goal"}, "task must be a FlightTask")):
        with pytest.raises(ValueError, match=name):
            QuadVectorEnv(2, **kwargs)
    env = QuadVectorEnv(2, max_steps=4)
    for seed in (-1, 1.5, "0", True):
        with pytest.raises(ValueError, match="seed must be None or an integer"):
            env.reset(seed=seed)
    with pytest.raises(ValueError, match="options must be a dict"):
        env.reset(seed=0, options=["reset_mask"])
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['rest_mask'\]"):
        env.reset(seed=0, options={"rest_mask": np.ones(2, bool)})
    with pytest.raises(ValueError, match="unknown key"):
        QuadSingleEnv(max_steps=4).reset(seed=0, options={"reset_mask": np.ones(1, bool)})
