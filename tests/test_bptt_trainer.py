"""The BPTT trainer: learning, bit-for-bit resume, NaN handling, checkpoint errors."""
import json
import os

import pytest
import torch

from policies import checkpoint as C
from policies import config as TC
from policies.bptt import losses as L
from policies.bptt import trainer as T
from policies.cli import main as cli_main


def tiny(**changes):
    cfg = TC.preset("tiny")
    for k, v in changes.items():
        setattr(cfg, k, v)
    cfg.sim = cfg.sim.replace(batch_size=cfg.batch_size)
    return cfg


def read_metrics(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def test_tiny_training_run_lowers_the_loss(tmp_path):
    """The loss of a fixed held-out set of episodes falls with training."""
    cfg = tiny(iters=20, batch_size=8, horizon=30, lr=1e-2)
    held_out = 10_000
    torch.manual_seed(cfg.seed)
    from policies.network import CRNNPolicy
    with torch.no_grad():
        before = T.episode_losses(cfg, CRNNPolicy(), held_out)[0]["loss"].item()
    T.train(cfg, str(tmp_path), progress=False)
    rows = read_metrics(tmp_path)
    assert [r["iter"] for r in rows] == list(range(20))
    policy, _ = C.load_policy(str(tmp_path / "checkpoint.pt"))
    with torch.no_grad():
        after = T.episode_losses(cfg, policy, held_out)[0]["loss"].item()
    assert after < 0.92 * before, (before, after)  # measured: 1.63 -> 1.42
    for key in ("iter", "loss", "loss_velocity", "loss_obstacle", "loss_acceleration", "loss_jerk",
                "success", "avg_speed", "max_speed", "grad_norm", "wall_s"):
        assert key in rows[0]
    assert os.listdir(tmp_path / "tb")
    assert C.load_checkpoint(str(tmp_path / "checkpoint.pt"))["iteration"] == 20


def test_resume_continues_bit_for_bit(tmp_path):
    cfg = tiny(iters=4)
    T.train(cfg, str(tmp_path / "full"), progress=False)
    T.train(cfg, str(tmp_path / "half"), progress=False, stop_at=2)
    assert C.load_checkpoint(str(tmp_path / "half" / "checkpoint.pt"))["iteration"] == 2
    T.train(cfg, str(tmp_path / "half"), progress=False,
            resume=str(tmp_path / "half" / "checkpoint.pt"))
    full = C.load_checkpoint(str(tmp_path / "full" / "checkpoint.pt"))
    half = C.load_checkpoint(str(tmp_path / "half" / "checkpoint.pt"))
    assert half["iteration"] == full["iteration"] == 4
    for name, value in full["model"].items():
        assert torch.equal(value, half["model"][name]), name
    assert [r["loss"] for r in read_metrics(tmp_path / "full")] == [r["loss"] for r in read_metrics(tmp_path / "half")]


def test_init_from_starts_a_new_run_from_a_checkpoints_weights(tmp_path):
    """A warm start (the published code's --resume): iteration 0 holds the source's
    weights, not the seed's, with a fresh optimiser; a resumed run no longer needs it."""
    source = tmp_path / "source"
    T.train(tiny(iters=2, seed=5), str(source), progress=False)
    src = C.load_checkpoint(str(source / "checkpoint.pt"))
    cfg = tiny(iters=3, init_from=str(source / "checkpoint.pt"))
    T.train(cfg, str(tmp_path / "warm"), progress=False, stop_at=0)
    warm = C.load_checkpoint(str(tmp_path / "warm" / "checkpoint.pt"))
    T.train(tiny(iters=3), str(tmp_path / "cold"), progress=False, stop_at=0)
    cold = C.load_checkpoint(str(tmp_path / "cold" / "checkpoint.pt"))
    assert warm["iteration"] == 0 and warm["config"].init_from == cfg.init_from
    for name, value in src["model"].items():
        assert torch.equal(warm["model"][name], value), name
    assert any(not torch.equal(cold["model"][k], v) for k, v in src["model"].items())
    assert not warm["optimizer"]["state"]            # AdamW starts afresh
    os.remove(source / "checkpoint.pt")              # a resume reads only its own checkpoint
    T.train(cfg, str(tmp_path / "warm"), progress=False, resume=str(tmp_path / "warm" / "checkpoint.pt"))
    assert C.load_checkpoint(str(tmp_path / "warm" / "checkpoint.pt"))["iteration"] == 3


def test_init_from_refuses_bad_checkpoints_before_writing_anything(tmp_path):
    with pytest.raises(ValueError, match="no shipped policy"):
        T.train(tiny(init_from=str(tmp_path / "missing.pt")), str(tmp_path / "a"), progress=False)
    stride_one = tmp_path / "stride_one"
    T.train(tiny(iters=1, first_stride=1), str(stride_one), progress=False)
    with pytest.raises(ValueError, match="does not match the policy architecture"):
        T.train(tiny(init_from=str(stride_one / "checkpoint.pt")), str(tmp_path / "b"), progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_init_from_crosses_the_velocity_input():
    """The odometry-free state is the first 7 inputs of the state with velocity: a warm
    start drops the velocity columns of the state projection, or adds them at zero."""
    from policies.observation import policy_state, yaw_frame
    from taichi_quad import QuadEnv, SimConfig

    env = QuadEnv(SimConfig(batch_size=3))
    env.reset(start=torch.randn(3, 3), goal=torch.randn(3, 3) + 5, velocity=torch.randn(3, 3), scene=None)
    frame, v_set, margin = yaw_frame(env.R), torch.randn(3, 3), torch.rand(3)
    with_velocity = policy_state(env, frame, v_set, margin, use_velocity=True)
    assert torch.equal(policy_state(env, frame, v_set, margin, use_velocity=False), with_velocity[:, :7])
    source = C.load_checkpoint(C.__file__.replace("checkpoint.py", "pretrained/single_agent.pt"))["model"]
    odometry_free = T.warm_start(tiny(use_velocity=False, init_from="single_agent"))
    assert torch.equal(odometry_free["state_proj.weight"], source["state_proj.weight"][:, :7])
    assert all(torch.equal(odometry_free[k], v) for k, v in source.items() if k != "state_proj.weight")
    back = T.warm_start(tiny(init_from="no_odom"))["state_proj.weight"]
    assert back.shape == (192, 10) and not back[:, 7:].any()


def test_init_from_takes_a_shipped_policys_name(tmp_path):
    from policies.shipped import shipped_path
    T.train(tiny(iters=1, init_from="single_agent"), str(tmp_path), progress=False, stop_at=0)
    warm = C.load_checkpoint(str(tmp_path / "checkpoint.pt"))["model"]
    for name, value in C.load_checkpoint(shipped_path("single_agent"))["model"].items():
        assert torch.equal(warm[name], value), name


def test_nan_loss_stops_with_message_and_keeps_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    calls = {"n": 0}
    real = L.velocity_loss

    def poisoned(*args, **kwargs):
        calls["n"] += 1
        out = real(*args, **kwargs)
        return out * float("nan") if calls["n"] == 3 else out

    monkeypatch.setattr(L, "velocity_loss", poisoned)
    out = tmp_path / "run"
    code = cli_main(["train", "--preset", "tiny", "--out", str(out), "--iters", "5",
                     "--checkpoint-every-s", "0", "--no-progress"])
    assert code != 0
    err = capsys.readouterr().err
    assert "iteration 2" in err and "loss_velocity" in err
    ckpt = C.load_checkpoint(str(out / "checkpoint.pt"))
    assert ckpt["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())


def test_corrupt_and_foreign_checkpoints_get_clear_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="corrupt"):
        C.load_checkpoint(str(bad))
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="not a taichi-quad"):
        C.load_checkpoint(str(foreign))
    with pytest.raises(ValueError, match="does not exist"):
        C.load_checkpoint(str(tmp_path / "missing.pt"))


def test_unknown_preset_is_rejected(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["train", "--preset", "bogus", "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--preset" in err and "bogus" in err


def test_config_fields_are_options(tmp_path):
    import argparse

    from policies.cli.options import add_config_options, apply_config_options
    parser = argparse.ArgumentParser()
    add_config_options(parser)
    args = parser.parse_args(["--decay-alpha", "0", "--batch-size", "5", "--use-velocity", "false"])
    cfg = apply_config_options(TC.preset("quick"), args)
    assert cfg.sim.decay_alpha == 0 and cfg.batch_size == 5 and cfg.sim.batch_size == 5
    assert cfg.use_velocity is False


def test_gate_probability_adds_gate_walls_to_an_iterations_scenes():
    cfg = tiny(gate_probability=1.0)
    with_gates = T.draw_episodes(cfg, T.iteration_generator(0, 0))[0]
    cfg.gate_probability = 0.0
    without = T.draw_episodes(cfg, T.iteration_generator(0, 0))[0]
    assert with_gates.boxes.shape[1] == without.boxes.shape[1] + 4


def test_extra_family_replaces_an_iterations_scenes_by_an_evaluation_family():
    cfg = tiny(extra_family="urban", extra_family_probability=1.0)
    scene, start, goal, max_speed, _ = T.draw_episodes(cfg, T.iteration_generator(0, 0))
    assert scene.name == "urban" and scene.boxes.shape[1] == 12
    assert max_speed.min() >= 0.75 * cfg.speed_multiplier and max_speed.max() <= 3.25 * cfg.speed_multiplier
    # Probability 0 draws nothing extra: the iteration is the one without the option.
    plain = T.draw_episodes(tiny(), T.iteration_generator(0, 0))
    off = T.draw_episodes(tiny(extra_family="urban", extra_family_probability=0.0), T.iteration_generator(0, 0))
    assert off[0].name == plain[0].name != "urban" and torch.equal(off[1], plain[1])
    mixed = [T.draw_episodes(tiny(extra_family="urban", extra_family_probability=0.5),
                             T.iteration_generator(0, i))[0].name == "urban" for i in range(40)]
    assert 8 <= sum(mixed) <= 32


def test_a_second_extra_family_flies_in_a_share_of_the_other_iterations():
    cfg = tiny(extra_family="urban", extra_family_probability=0.5, extra_family_2="dynamic",
               extra_family_2_probability=1.0)
    names = [T.draw_episodes(cfg, T.iteration_generator(0, i))[0].name for i in range(40)]
    assert set(names) == {"urban", "dynamic"} and 8 <= names.count("urban") <= 32
    # The first family's iterations are the ones it flies without the second.
    alone = [T.draw_episodes(tiny(extra_family="urban", extra_family_probability=0.5),
                             T.iteration_generator(0, i))[0].name == "urban" for i in range(40)]
    assert alone == [name == "urban" for name in names]
    # Probability 0 draws nothing: the run without it.
    off = T.draw_episodes(tiny(extra_family="urban", extra_family_probability=0.5, extra_family_2="dynamic"),
                          T.iteration_generator(0, 3))
    plain = T.draw_episodes(tiny(extra_family="urban", extra_family_probability=0.5), T.iteration_generator(0, 3))
    assert off[0].name == plain[0].name and torch.equal(off[1], plain[1])


def test_a_third_extra_family_flies_in_a_share_of_the_iterations_that_fly_neither():
    two = tiny(extra_family="urban", extra_family_probability=0.3, extra_family_2="dynamic",
               extra_family_2_probability=0.3)
    three = tiny(extra_family="urban", extra_family_probability=0.3, extra_family_2="dynamic",
                 extra_family_2_probability=0.3, extra_family_3="walls", extra_family_3_probability=1.0)
    names2 = [T.draw_episodes(two, T.iteration_generator(0, i))[0].name for i in range(40)]
    names3 = [T.draw_episodes(three, T.iteration_generator(0, i))[0].name for i in range(40)]
    assert {"urban", "dynamic"} <= set(names2) and "walls" not in names2
    assert names3 == [name if name in ("urban", "dynamic") else "walls" for name in names2]


def test_the_wall_curriculum_widens_the_walls_from_a_step_to_wider_than_the_view():
    cfg = tiny(extra_family="walls", extra_family_probability=1.0, wall_curriculum_iters=100)
    cfg.validate()
    assert [cfg.wall_half_width(i) for i in (0, 50, 100, 400)] == [(1.0, 1.0), (1.0, 5.5), (1.0, 10.0), (1.0, 10.0)]
    assert tiny(extra_family="walls", extra_family_probability=1.0).wall_half_width(0) == (1.0, 10.0)
    first = T.draw_episodes(cfg, T.iteration_generator(0, 0), iteration=0)[0]
    last = T.draw_episodes(cfg, T.iteration_generator(0, 0), iteration=100)[0]
    assert first.name == last.name == "walls"
    assert torch.equal(first.boxes[:, 0, 4], torch.ones(cfg.batch_size))
    assert last.boxes[:, 0, 4].max() > 1.5
    # A run's iterations fly their own widths, drawn again alike by a resumed run.
    assert torch.equal(T.episode_env(cfg, 0).env.scene.boxes[:, 0, 4], torch.ones(cfg.batch_size))
    assert torch.equal(T.episode_env(cfg, 70).env.scene.boxes, T.episode_env(cfg, 70).env.scene.boxes)
    assert T.episode_env(cfg, 70).env.scene.boxes[:, 0, 4].max() > 1.5


@pytest.mark.parametrize("changes, field", [
    ({"extra_family_probability": 0.5}, "extra_family_probability"),
    ({"extra_family": "random", "extra_family_probability": 0.5}, "extra_family"),
    ({"extra_family": "urban", "extra_family_probability": 1.5}, "extra_family_probability"),
    ({"extra_family": "urban", "group_sizes": (2, 2)}, "extra_family"),
    ({"extra_family_3_probability": 0.5}, "extra_family_3_probability"),
    ({"extra_family": "urban", "extra_family_probability": 0.5, "wall_curriculum_iters": 10},
     "wall_curriculum_iters"),
])
def test_extra_family_refuses_what_it_cannot_draw(changes, field):
    with pytest.raises(ValueError, match=field):
        tiny(**changes).validate()


def test_variant_presets():
    assert TC.preset("odometry-free").use_velocity is False
    assert TC.preset("odometry-free").loss_velocity_estimate == 2.0
    assert TC.preset("bptt").sim.decay_alpha == 0.0
    for name in TC.PRESETS:
        TC.preset(name).validate()


def test_odometry_free_policy_trains_without_velocity_input(tmp_path):
    cfg = tiny(use_velocity=False, loss_velocity_estimate=2.0, iters=2)
    metrics = T.train(cfg, str(tmp_path), progress=False)
    assert metrics["loss_velocity_estimate"] > 0
    policy, loaded = C.load_policy(str(tmp_path / "checkpoint.pt"))
    assert loaded.use_velocity is False and policy.state_proj.in_features == 7


def test_exploration_pushes_the_command_in_one_window_per_episode():
    from policies.bptt.iteration import episode_env, exploration_pushes, fly
    from policies.network import policy_for

    cfg = tiny(batch_size=6, horizon=12, explore_push_std=2.0, explore_push_steps=4)
    push = exploration_pushes(cfg, T.iteration_generator(0, 0))
    assert push.shape == (12, 6, 3) and torch.all(push[..., 2] == 0)
    pushed = push[..., :2].norm(dim=-1) > 0
    assert torch.all(pushed.sum(0) == 4)                                       # 4 steps each
    first = pushed.double().argmax(0)
    assert torch.all(pushed[first + 3, torch.arange(6)])                        # one window of 4
    assert torch.all(push[first + 3, torch.arange(6)] == push[first, torch.arange(6)])   # one push each
    # Off: no push drawn, the iteration's draws unchanged; on: the same episodes, each drone
    # carried along its push from its window on, and not before it.
    policy = policy_for(cfg)
    plain = episode_env(tiny(batch_size=6, horizon=12), 0)
    assert plain.push is None
    on = episode_env(cfg, 0)
    torch.testing.assert_close(on.env.p, plain.env.p)
    torch.manual_seed(0)
    with torch.no_grad():
        free = fly(tiny(batch_size=6, horizon=12), policy, plain)
        kicked = fly(cfg, policy, on)
    push = on.push.cpu()
    first = (push[..., :2].norm(dim=-1) > 0).double().argmax(0)
    apart = (kicked.p - free.p).norm(dim=-1)                                   # [T, B]
    for b in range(6):
        k0 = int(first[b])
        if k0 > 0:
            assert apart[:k0, b].max() == 0, b                                  # the same flight until the push
        moved = (kicked.p[k0 + 3, b] - free.p[k0 + 3, b])[:2]
        assert (moved * push[k0, b, :2]).sum() > 0, (b, moved)                 # carried the way it was pushed
