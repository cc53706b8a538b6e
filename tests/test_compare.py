"""`taichi-quad compare` on a tiny budget: its JSON in the contracted form and its figure."""
import json
import os
import signal

import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

from policies.cli.main import main  # noqa: E402
from policies.config import preset  # noqa: E402
from policies.evaluation.compare import METHODS, compare, samples_to_reach  # noqa: E402


@pytest.mark.slow
def test_compare_on_a_tiny_budget_writes_its_json_and_figure(tmp_path):
    out = str(tmp_path / "cmp")
    status = main(["compare", "--budget", "96", "--eval-every", "48", "--episodes", "1", "--preset", "tiny",
                   "--speed", "4", "--out", out])
    assert status == 0
    with open(os.path.join(out, "compare.json")) as f:
        result = json.load(f)
    assert set(result) == {"curves", "samples_to_reach_ppo_best", "samples_to_reach_success"}
    for level, reach in result["samples_to_reach_success"].items():
        assert set(reach) == set(METHODS)
        assert all(reach[m] == samples_to_reach(result["curves"][m], float(level)) for m in METHODS)
    assert set(result["curves"]) == set(METHODS) == set(result["samples_to_reach_ppo_best"])
    for curve in result["curves"].values():
        assert [p[0] for p in curve] == [0, 48, 96]
        assert all(0 <= p[1] <= 1 and (p[2] is None or p[2] > 0) for p in curve)
    best = max(p[1] for p in result["curves"]["ppo"])
    assert result["samples_to_reach_ppo_best"]["ppo"] == samples_to_reach(result["curves"]["ppo"], best)
    assert os.path.getsize(os.path.join(out, "compare.png")) > 10_000
    with open(os.path.join(out, "compare_setup.json")) as f:
        assert json.load(f)["ppo_scenes"] == {**preset("tiny").scene_options(), "gates": False}
    for method in METHODS:
        assert os.path.exists(os.path.join(out, method, "curve.json"))
        # every method's final policy is a checkpoint that eval flies
        assert main(["eval", os.path.join(out, method, "checkpoint.pt"), "--scenes", "random", "--speeds", "4",
                     "--episodes", "1", "--json", os.path.join(out, method, "eval.json")]) == 0


def test_samples_to_reach_is_the_first_evaluation_at_the_level():
    curve = [[0, 0.0, None], [10, 0.5, 2.0], [20, 0.25, 2.1], [30, 0.75, 2.2]]
    assert samples_to_reach(curve, 0.5) == 10
    assert samples_to_reach(curve, 0.75) == 30
    assert samples_to_reach(curve, 0.8) is None


@pytest.mark.parametrize("kwargs, message", [
    (dict(budget=10, eval_every=48), "budget"),
    (dict(budget=96, eval_every=10), "eval_every"),
    (dict(budget=96, eval_every=48, methods=("sac",)), "unknown methods"),
])
def test_bad_arguments_raise_before_training(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        compare(preset("tiny"), out_dir=str(tmp_path), **kwargs)


@pytest.mark.parametrize("changes, field", [({"init_from": "single_agent"}, "init_from"),
                                            ({"extra_family": "urban", "extra_family_probability": 0.5},
                                             "extra_family"),
                                            ({"gate_probability": 0.5}, "gate_probability")])
def test_a_comparison_refuses_a_warm_start_or_an_extra_family(tmp_path, changes, field):
    with pytest.raises(ValueError, match=field):
        compare(preset("tiny").replace(**changes), budget=96, eval_every=48, out_dir=str(tmp_path))
    assert not os.listdir(tmp_path)


def test_cli_reports_bad_budget_in_one_line(tmp_path, capsys):
    assert main(["compare", "--budget", "1", "--preset", "tiny", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "budget" in err[0]


@pytest.mark.slow
def test_a_finished_curve_of_the_same_setup_is_read_not_trained_again(tmp_path):
    out = str(tmp_path / "cmp")
    kwargs = dict(budget=48, eval_every=48, episodes=1, speed=4.0)
    first = compare(preset("tiny"), out_dir=out, methods=("bptt_decay",), progress=lambda m: None, **kwargs)
    messages = []
    both = compare(preset("tiny"), out_dir=out, methods=("bptt_decay", "bptt_no_decay"), progress=messages.append,
                   **kwargs)
    assert both["curves"]["bptt_decay"] == first["curves"]["bptt_decay"]
    assert any(m.startswith("bptt_decay: reusing") for m in messages)
    assert not any(m.startswith("bptt_no_decay: reusing") for m in messages)
    # another setup (here the seed) trains again
    messages.clear()
    compare(preset("tiny").replace(seed=1), out_dir=out, methods=("bptt_decay",), progress=messages.append, **kwargs)
    assert not any("reusing" in m for m in messages)


def test_a_curve_written_before_a_new_config_field_matches_when_the_field_holds_its_default():
    from policies.evaluation.compare import method_setup, same_setup
    from policies.ppo.config import PPOConfig

    cfg = preset("tiny")
    setup = method_setup("ppo", cfg, PPOConfig(), budget=48, eval_every=48, episodes=1, speed=4.0)
    assert same_setup(setup, setup)
    older = json.loads(json.dumps(setup))           # as written before these fields existed
    del older["config"]["loss_ground_affinity"], older["config"]["sim"]["dt_jitter"], older["ppo"]["gamma"]
    assert same_setup(older, setup)
    for changed in (cfg.replace(loss_ground_affinity=1.0), cfg.replace(sim=cfg.sim.replace(dt_jitter=0.0))):
        assert not same_setup(older, method_setup("ppo", changed, PPOConfig(), 48, 48, 1, 4.0))
    assert not same_setup(older, method_setup("ppo", cfg, PPOConfig(gamma=0.9), 48, 48, 1, 4.0))
    assert not same_setup(setup, method_setup("ppo", cfg.replace(seed=5), PPOConfig(), 48, 48, 1, 4.0))
    assert not same_setup(None, setup)


def test_a_ppo_curve_from_before_ppo_drew_the_configs_scenes_matches_only_where_they_are_the_defaults():
    from policies.evaluation.compare import method_setup, same_setup
    from policies.ppo.config import PPOConfig

    for name, matches in (("quick", True), ("single-agent", False)):
        setup = method_setup("ppo", preset(name), PPOConfig(), budget=48, eval_every=48, episodes=1, speed=4.0)
        older = {k: v for k, v in setup.items() if k != "ppo_scenes"}
        assert same_setup(older, setup) is matches, name
    gates = method_setup("ppo", preset("quick").replace(gate_probability=1.0), PPOConfig(), 48, 48, 1, 4.0)
    assert gates["ppo_scenes"]["gates"] is True
    assert not same_setup({k: v for k, v in gates.items() if k != "ppo_scenes"}, gates)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bptt_decay", "ppo"])
def test_an_interrupted_comparison_continues_where_it_stopped(tmp_path, method):
    from policies.bptt.trainer import TrainingInterrupted

    kwargs = dict(budget=4 * 48, eval_every=48, episodes=1, speed=4.0, methods=(method,))
    reference = compare(preset("tiny"), out_dir=str(tmp_path / "whole"), progress=lambda m: None, **kwargs)

    def stop_at_the_second_evaluation(message):
        if "samples        48 " in message:
            os.kill(os.getpid(), signal.SIGTERM)

    out = str(tmp_path / "cut")
    with pytest.raises(TrainingInterrupted, match="SIGTERM") as stopped:
        compare(preset("tiny").replace(checkpoint_every_s=0.0), out_dir=out, progress=stop_at_the_second_evaluation,
                **kwargs)
    assert str(stopped.value).endswith("the same command continues it") and "--resume" not in str(stopped.value)
    assert not os.path.exists(os.path.join(out, method, "curve.json"))
    messages = []
    resumed = compare(preset("tiny").replace(checkpoint_every_s=0.0), out_dir=out, progress=messages.append, **kwargs)
    assert any(m.startswith(f"{method}: continuing the interrupted run") for m in messages)
    samples = [p[0] for p in resumed["curves"][method]]
    assert samples == [0, 48, 96, 144, 192]
    if method == "bptt_decay":            # BPTT continues bit for bit; PPO with fresh episodes
        assert resumed["curves"][method] == reference["curves"][method]


def test_ppo_minibatches_that_do_not_divide_the_rollout_fail_before_training(tmp_path):
    from policies.ppo.config import PPOConfig
    with pytest.raises(ValueError, match="minibatches"):
        compare(preset("tiny"), budget=48, eval_every=48, out_dir=str(tmp_path), ppo=PPOConfig(minibatches=5))


def test_reward_plateau_tells_a_flat_tail_from_a_rising_one():
    from policies.evaluation.compare import reward_plateau
    rising = [float(i) for i in range(100)]                       # gains as much at the end as anywhere
    saturating = [1.0 - 0.9 ** i for i in range(100)]             # the last tenth gains ~0.003 of ~1
    assert not reward_plateau(rising)["flattened"]
    plateau = reward_plateau(saturating)
    assert plateau["flattened"] and 0 < plateau["last_tenth_gain"] < 0.01 * plateau["total_gain"]
    assert reward_plateau([-1.0] * 50)["flattened"]               # no gain at all
    # Peaked in the 7th tenth, dipped, partly recovered in the last: below its peak, so
    # it no longer gains, although the last tenth is well above the one before it.
    peaked = [0.0] * 10 + [6.0] * 50 + [7.0] * 10 + [5.0] * 10 + [3.0] * 10 + [5.5] * 10
    plateau = reward_plateau(peaked)
    assert plateau["tenths"] == [0, 6, 6, 6, 6, 6, 7, 5, 3, 5.5]
    assert plateau["best_earlier_index"] == 6 and plateau["total_gain"] == 7.0
    assert plateau["last_tenth_gain"] == -1.5 and plateau["flattened"]
    still_rising = peaked[:-10] + [9.0] * 10                      # a new high in the last tenth
    assert not reward_plateau(still_rising)["flattened"]
    assert reward_plateau(still_rising)["total_gain"] == 9.0
    with pytest.raises(ValueError, match="20 iterations"):
        reward_plateau([0.0] * 10)


def test_figure_adds_the_reward_panel_when_ppo_has_a_plateau(tmp_path):
    from PIL import Image

    from policies.evaluation.compare import figure, reward_plateau
    curves = {m: [[0, 0.0, None], [100, 0.5, 2.0], [200, 0.6, 2.1]] for m in METHODS}
    rewards = [-5.0 + 0.1 * k for k in range(40)]
    result = {"curves": curves, "samples_to_reach_ppo_best": {m: 200 for m in METHODS}}
    figure(result, str(tmp_path / "one.png"), 3.0)
    figure({**result, "ppo_reward_plateau": reward_plateau(rewards)}, str(tmp_path / "two.png"), 3.0, rewards)
    one, two = Image.open(tmp_path / "one.png").size, Image.open(tmp_path / "two.png").size
    assert two[1] == one[1] and two[0] > 1.8 * one[0]
