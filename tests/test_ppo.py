"""The PPO baseline: its reward is minus the trainer's per-step loss, the trainer's loss is
the time-mean of that per-step loss, a few PPO updates change the policy, and its
checkpoint is flown by the evaluator."""
import os

import numpy as np
import pytest
import torch

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

from gymnasium.vector import AutoresetMode  # noqa: E402

from policies.bptt.config import preset  # noqa: E402
from policies.bptt.losses import step_loss, step_loss_terms  # noqa: E402
from policies.bptt.trainer import episode_losses  # noqa: E402
from policies.checkpoint import load_policy  # noqa: E402
from policies.evaluation.evaluate import evaluate_batch  # noqa: E402
from policies.network import policy_for  # noqa: E402
from policies.ppo.config import PPOConfig  # noqa: E402
from policies.ppo.network import PPOActor  # noqa: E402
from policies.ppo.task import history_trajectory, make_vector_env, ppo_train_config  # noqa: E402
from policies.ppo.trainer import export_actor, make_model, train_ppo  # noqa: E402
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
    assert main(["train", "--algo", "ppo", "--preset", "tiny", "--stop-at", "1", "--out", out]) == 2
