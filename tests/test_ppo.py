"""The PPO baseline: its reward is minus the trainer's per-step loss, the trainer's loss is
the time-mean of that per-step loss, a few PPO updates change the policy, its
checkpoint is flown by the evaluator, and a PPO run stops and resumes as a BPTT run does."""
import json
import os
import signal

import numpy as np
import pytest
import torch

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")
pytestmark = pytest.mark.slow

from gymnasium.vector import AutoresetMode  # noqa: E402

from policies.bptt.losses import step_loss, step_loss_terms  # noqa: E402
from policies.bptt.trainer import episode_losses  # noqa: E402
from policies.checkpoint import load_policy  # noqa: E402
from policies.config import preset  # noqa: E402
from policies.evaluation.evaluate import evaluate_batch  # noqa: E402
from policies.network import policy_for  # noqa: E402
from policies.ppo.config import PPOConfig  # noqa: E402
from policies.ppo.network import PPOActor  # noqa: E402
from policies.ppo.task import history_trajectory, make_vector_env, ppo_scene_options, ppo_train_config  # noqa: E402
from policies.ppo.trainer import (  # noqa: E402
    export_actor,
    make_model,
    ppo_training_state,
    restore_ppo_training_state,
    train_ppo,
)
from policies.runfolder import RunFolderError  # noqa: E402
from taichi_quad import scene_family  # noqa: E402


def tiny(**changes):
    return ppo_train_config(preset("tiny").replace(**changes))


@pytest.mark.parametrize("obstacle_loss", ["paper", "chord"])
def test_reward_is_minus_the_trainers_per_step_loss_on_the_same_rollout(obstacle_loss):
    cfg = tiny(batch_size=4, horizon=16, obstacle_loss=obstacle_loss)
    venv = make_vector_env(cfg, PPOConfig(), autoreset_mode=AutoresetMode.DISABLED)
    venv.reset(seed=3)
    rng = np.random.default_rng(0)
    rewards, collided = [], []
    for _ in range(cfg.horizon):
        _, reward, *_ = venv.step(rng.normal(0.0, 3.0, (4, 3)).astype(np.float32))
        rewards.append(reward)
        collided.append(venv.collided.clone())
    loss = step_loss(cfg, history_trajectory(venv, cfg.horizon)).double()
    steps_left = torch.arange(cfg.horizon - 1, -1, -1, dtype=torch.float64)[:, None]
    crash = torch.stack(collided)
    expected = torch.where(crash, -loss * (1 + steps_left), -loss)
    assert (~crash).sum() > 0
    torch.testing.assert_close(torch.as_tensor(np.stack(rewards)), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("obstacle_loss", ["paper", "code", "chord"])
def test_trainers_loss_is_the_time_mean_of_the_per_step_loss(obstacle_loss):
    cfg = preset("tiny").replace(velocity_window="trailing", obstacle_loss=obstacle_loss, horizon=40,
                                 smoothness_on="acceleration" if obstacle_loss == "code" else "command")
    torch.manual_seed(0)
    terms, traj = episode_losses(cfg, policy_for(cfg), iteration=0)
    per_step = step_loss_terms(cfg, traj)
    assert per_step["loss_jerk"].shape == (39, 4) and per_step["loss_velocity"].shape == (40, 4)
    for name, value in per_step.items():
        torch.testing.assert_close(value.mean(), terms[name], rtol=1e-5, atol=1e-6, msg=name)
    jerk_correction = cfg.loss_jerk * per_step["loss_jerk"].sum(0).mean() * (1 / 39 - 1 / 40)
    torch.testing.assert_close(step_loss(cfg, traj).mean() + jerk_correction, terms["loss"], rtol=1e-5, atol=1e-6)


def test_per_step_loss_refuses_the_forward_window():
    cfg = preset("tiny")
    _, traj = episode_losses(cfg, policy_for(cfg), iteration=0)
    with pytest.raises(ValueError, match="trailing"):
        step_loss(cfg, traj)


def test_a_few_ppo_updates_change_the_policy():
    cfg, ppo = tiny(), PPOConfig(total_steps=48)
    torch.manual_seed(0)
    model, _ = make_model(cfg, ppo)
    before = {k: v.clone() for k, v in export_actor(model, cfg, ppo).state_dict().items()}
    model.learn(2 * cfg.batch_size * cfg.horizon)
    after = export_actor(model, cfg, ppo).state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert set(changed) == set(before), f"unchanged: {sorted(set(before) - set(changed))}"
    assert model.logger.name_to_value["train/n_updates"] == 2 * ppo.n_epochs


def test_train_ppo_writes_the_bptt_outputs_and_the_evaluator_flies_its_checkpoint(tmp_path):
    cfg, ppo = preset("tiny"), PPOConfig(total_steps=96)
    seen = []
    metrics = train_ppo(cfg, ppo, str(tmp_path), progress=False, on_iteration=lambda it, s, a: seen.append(s))
    assert seen == [48, 96] and metrics["samples"] == 96 and "ppo_value_loss" in metrics
    assert {"metrics.jsonl", "config.json", "tb", "checkpoint.pt"} <= set(os.listdir(tmp_path))
    policy, loaded_cfg = load_policy(str(tmp_path / "checkpoint.pt"))
    assert isinstance(policy, PPOActor) and loaded_cfg.velocity_window == "trailing"
    g = torch.Generator().manual_seed(0)
    scene, start, goal, _ = scene_family("random", 2, g, max_speed=3.0)
    traj, outcome, _ = evaluate_batch(policy, loaded_cfg, scene, start, goal, 3.0, 0, 0.15, 5.0, time_limit=1.0)
    assert traj.p.shape[1] == 2 and outcome.success.shape == (2,)


def test_train_algo_ppo_on_the_command_line(tmp_path, capsys):
    from policies.cli.main import main
    out = str(tmp_path / "run")
    assert main(["train", "--algo", "ppo", "--preset", "tiny", "--iters", "1", "--out", out, "--no-progress"]) == 0
    assert "PPO iteration 0, 48 samples" in capsys.readouterr().out
    assert isinstance(load_policy(os.path.join(out, "checkpoint.pt"))[0], PPOActor)
    # The folder holds a run: a new one needs --resume or --force (one line, exit 2).
    assert main(["train", "--algo", "ppo", "--preset", "tiny", "--out", out, "--no-progress"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    # A warm start is BPTT's: PPO refuses it (one line, exit 2, nothing written).
    other = str(tmp_path / "warm")
    assert main(["train", "--algo", "ppo", "--preset", "tiny", "--init-from", "single_agent", "--out", other,
                 "--no-progress"]) == 2
    assert "PPO trains its own actor-critic" in capsys.readouterr().err and not os.path.exists(other)
    # So is a mix of evaluation scenes: PPO's environment draws the training distribution only.
    assert main(["train", "--algo", "ppo", "--preset", "tiny", "--extra-family", "urban",
                 "--extra-family-probability", "0.5", "--out", other, "--no-progress"]) == 2
    assert "PPO's environment" in capsys.readouterr().err and not os.path.exists(other)


def rows(folder):
    with open(os.path.join(folder, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def test_ppo_training_state_round_trips_into_a_fresh_model():
    cfg, ppo = tiny(), PPOConfig(total_steps=48)
    torch.manual_seed(0)
    model, _ = make_model(cfg, ppo)
    model.learn(cfg.batch_size * cfg.horizon)
    state = ppo_training_state(model)
    numpy_draw = np.random.rand()
    fresh, _ = make_model(cfg, ppo)
    restore_ppo_training_state(fresh, state, "test.pt")
    for key, value in model.policy.state_dict().items():      # actor and critic
        assert torch.equal(value, fresh.policy.state_dict()[key]), key
    saved_opt, fresh_opt = model.policy.optimizer.state_dict(), fresh.policy.optimizer.state_dict()
    for i, param_state in saved_opt["state"].items():
        assert torch.equal(param_state["exp_avg_sq"], fresh_opt["state"][i]["exp_avg_sq"])
    assert fresh.num_timesteps == model.num_timesteps == 48
    assert float(fresh.get_env().ret_rms.var) == float(model.get_env().ret_rms.var) != 1.0
    assert np.random.rand() == numpy_draw          # numpy's RNG continues where the state was taken
    other, _ = make_model(tiny(use_velocity=False), ppo)
    with pytest.raises(ValueError, match="does not fit this PPO run"):
        restore_ppo_training_state(other, state, "test.pt")


def test_ppo_run_stops_resumes_and_keeps_the_folder_rules(tmp_path):
    cfg, ppo = preset("tiny"), PPOConfig(total_steps=3 * 48)
    out = str(tmp_path / "run")
    train_ppo(cfg, ppo, out, progress=False, stop_at=1)
    ckpt = os.path.join(out, "checkpoint.pt")
    first = torch.load(ckpt, weights_only=True)
    assert first["iteration"] == 1 and [r["iter"] for r in rows(out)] == [0]
    with pytest.raises(RunFolderError, match="already holds a run"):
        train_ppo(cfg, ppo, out, progress=False)
    seen = []
    metrics = train_ppo(cfg, ppo, out, progress=False, resume=ckpt, on_iteration=lambda it, s, a: seen.append(s))
    assert seen == [96, 144] and metrics["samples"] == 144
    assert [r["iter"] for r in rows(out)] == [0, 1, 2]
    final = torch.load(ckpt, weights_only=True)
    assert final["iteration"] == 3 and final["trainer_state"]["num_timesteps"] == 144
    assert json.loads(final["extra"])["samples"] == 144
    with pytest.raises(ValueError, match="at iteration 3, past the run's 2 iterations"):
        train_ppo(cfg, ppo.replace(total_steps=96), out, progress=False, resume=ckpt)


def test_a_sigterm_stops_a_ppo_run_with_a_checkpoint_it_resumes_from(tmp_path):
    from policies.bptt.trainer import TrainingInterrupted
    from policies.cli.main import main

    cfg, ppo = preset("tiny"), PPOConfig(total_steps=4 * 48)
    out = str(tmp_path / "run")
    with pytest.raises(TrainingInterrupted, match="--algo ppo --resume"):
        train_ppo(cfg, ppo, out, progress=False, on_iteration=lambda it, s, a: os.kill(os.getpid(), signal.SIGTERM))
    ckpt = os.path.join(out, "checkpoint.pt")
    assert torch.load(ckpt, weights_only=True)["iteration"] == 1 and len(rows(out)) == 1
    # A BPTT resume of it, and a PPO resume of a BPTT checkpoint, are refused in one line.
    assert main(["train", "--resume", ckpt, "--out", out, "--no-progress"]) == 2
    bptt_out = str(tmp_path / "bptt")
    assert main(["train", "--preset", "tiny", "--iters", "1", "--out", bptt_out, "--no-progress"]) == 0
    assert main(["train", "--algo", "ppo", "--resume", os.path.join(bptt_out, "checkpoint.pt"), "--out",
                 bptt_out, "--no-progress"]) == 2
    assert main(["train", "--algo", "ppo", "--resume", ckpt, "--out", out, "--iters", "2", "--no-progress"]) == 0
    assert [r["iter"] for r in rows(out)] == [0, 1]


def test_a_full_disk_stops_a_ppo_run_in_one_line_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch, capsys):
    import errno

    from policies import checkpoint as C
    from policies.cli.main import main

    real, calls = C._write_file, {"n": 0}

    def full_disk(path, data):
        calls["n"] += 1
        if calls["n"] >= 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(path, data)

    monkeypatch.setattr(C, "_write_file", full_disk)
    out = str(tmp_path / "run")
    assert main(["train", "--algo", "ppo", "--preset", "tiny", "--iters", "3", "--checkpoint-every-s", "0",
                 "--out", out, "--no-progress"]) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no space left on device" in err[0] and "previous checkpoint is kept" in err[0]
    assert C.load_checkpoint(os.path.join(out, "checkpoint.pt"))["iteration"] == 1


def test_ppo_trains_on_the_configs_scenes_as_bptt_does():
    cfg = ppo_train_config(preset("single-agent").replace(batch_size=4, horizon=8))
    venv = make_vector_env(cfg, PPOConfig())
    assert venv.scene_options == {"distribution": "code", "yaw_rotation": True, "ground_bumps": 0,
                                  "ground_voxels": True, "scaffold": False, "gates": False}
    venv.reset(seed=0)
    assert (venv.env.scene.spheres[:, :2, 3] >= 8.0).all()   # ground voxels: two huge half-buried spheres
    assert ppo_scene_options(preset("swarm-cpu"))["gates"] is True   # gate_probability 1: a gate in every scene


@pytest.mark.parametrize("changes, word", [({"gate_probability": 0.5}, "gate_probability"),
                                           ({"scaffold": True}, "scaffold")])
def test_ppo_refuses_scenes_its_environment_cannot_draw_before_writing(tmp_path, changes, word):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=word):
        train_ppo(preset("tiny").replace(**changes), PPOConfig(total_steps=96), str(out), progress=False)
    assert not out.exists()
