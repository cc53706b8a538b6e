"""The command line: help from the config fields' docstrings, every old flag still
parses, --config, parse-time validation naming the option, shipped policies by name."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from policies.cli.main import build_parser
from policies.cli.options import apply_config_options, field_docs, flag_names
from policies.cli.pretrained import evaluation_of, headline
from policies.config import TrainConfig, preset
from policies.shipped import shipped_names, shipped_path

# Every long flag each command accepted before its options were generated from the
# docstrings (`taichi-quad CMD --help` of taichi-quad 0.1.0): all must still parse.
OLD_FLAGS = {
    "train": """--approach-speed-min --batch-size --batched-stem --camera-fov-x-half-tan --camera-pitch-deg
        --checkpoint-every-s --collision-radius --decay-alpha --decay-mode --depth-height --depth-noise-std
        --depth-width --disturbance-std --disturbance-tau --drag-linear --drag-linear-spread
        --drag-linear-up-scale --drag-quadratic --drag-quadratic-spread --dt --dt-jitter --figure-every
        --first-stride --gate-probability --grad-clip --gravity --help --horizon --iters --latency-lambda
        --latency-lambda-std --loss-acceleration --loss-jerk --loss-obstacle --loss-velocity
        --loss-velocity-estimate --lr --lr-final-fraction --margin-max --margin-min --no-progress
        --obstacle-split-weights --out --preset --randomize --resume --seed --speed-multiplier
        --split-obstacle-loss --stop-at --substeps --thrust-error-std --use-velocity --weight-decay
        --wind-std --yaw-rate""".split(),
    "eval": """--drift-bias-walk --drift-scale-std --drone-radius --episodes --goal-radius --help --json --plots
        --scene-file --scenes --seed --speeds --task --time-limit --velocity-input""".split(),
    "demo": "--episodes --eval-scenes --eval-speeds --help --iters --out".split(),
    "bench": "--help --json --only".split(),
}

# A valid value for each old train flag (the paper's defaults).
OLD_TRAIN_VALUES = {
    "--approach-speed-min": "0", "--batch-size": "8", "--batched-stem": "true", "--camera-fov-x-half-tan": "0.82",
    "--camera-pitch-deg": "10", "--checkpoint-every-s": "120", "--collision-radius": "0.15", "--decay-alpha": "0.92",
    "--decay-mode": "state", "--depth-height": "48", "--depth-noise-std": "0.02", "--depth-width": "64",
    "--disturbance-std": "0.2", "--disturbance-tau": "4", "--drag-linear": "0.375", "--drag-linear-spread": "0.075",
    "--drag-linear-up-scale": "1", "--drag-quadratic": "0.01", "--drag-quadratic-spread": "0.005",
    "--dt": "0.0666667", "--dt-jitter": "0.00666667", "--figure-every": "0", "--first-stride": "2",
    "--gate-probability": "0.5", "--grad-clip": "0", "--gravity": "9.80665", "--horizon": "20", "--iters": "10",
    "--latency-lambda": "12", "--latency-lambda-std": "1.2", "--loss-acceleration": "0.01", "--loss-jerk": "0.001",
    "--loss-obstacle": "2", "--loss-velocity": "1", "--loss-velocity-estimate": "0", "--lr": "0.001",
    "--lr-final-fraction": "0.01", "--margin-max": "0.3", "--margin-min": "0.1", "--obstacle-split-weights": "1,1",
    "--preset": "quick", "--randomize": "true", "--seed": "3", "--speed-multiplier": "1",
    "--split-obstacle-loss": "false", "--stop-at": "5", "--substeps": "10", "--thrust-error-std": "0.01",
    "--use-velocity": "true", "--weight-decay": "0.01", "--wind-std": "1,1,0.2", "--yaw-rate": "6",
}


def subparser(name):
    parser = build_parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return parser, action.choices[name]


def parse(argv):
    return build_parser().parse_args(argv)


def parse_error(argv, capsys) -> str:
    """The error a command line ends with: exit status 2, one line on stderr."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        parse(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# -- help ------------------------------------------------------------------------------------


def test_train_help_lists_docstrings_defaults_and_choices(capsys):
    with pytest.raises(SystemExit):
        parse(["train", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    sim_docs = field_docs(type(TrainConfig().sim))
    assert sim_docs["decay_alpha"].startswith("alpha (1/s), temporal gradient decay")
    for text in ("alpha (1/s), temporal gradient decay", "B, environments per iteration",
                 "Delta t, the control period in seconds", "theta_1 (1/m), quadratic drag"):
        assert text in out
    assert "--decay-alpha FLOAT" in out and "[default: 0.92 (paper," in out and "; bptt 0]" in out
    assert "--decay-mode {state,position_velocity,code}" in out
    assert "--preset {" in out and all(p in out for p in ("paper", "quick", "odometry-free", "bptt", "tiny"))
    assert "--iters INT" in out and "quick 300" in out
    assert "--config FILE.json" in out
    # every generated option has a description, not a bare `--name TYPE`
    _, train = subparser("train")
    for action in train._actions:
        if action.option_strings and action.dest.startswith("cfg_"):
            assert action.help and len(action.help.split("[")[0].strip()) > 5, action.option_strings


def test_eval_and_render_help_list_choices_and_defaults(capsys):
    from taichi_quad import scene_family_names

    for argv in (["eval", "--help"], ["render", "--help"], ["demo", "--help"]):
        with pytest.raises(SystemExit):
            parse(argv)
        out = " ".join(capsys.readouterr().out.split())
        assert ", ".join(scene_family_names()) in out, argv
    with pytest.raises(SystemExit):
        parse(["eval", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: 64)" in out and "(default: 4,7,10,13)" in out and "shipped policy" in out


@pytest.mark.parametrize("command", sorted(OLD_FLAGS))
def test_every_old_flag_is_still_accepted(command):
    _, sub = subparser(command)
    missing = set(OLD_FLAGS[command]) - set(flag_names(sub))
    assert not missing


def test_old_train_flags_parse_together_and_apply():
    argv = ["train", "--out", "runs/x"]
    for flag in OLD_FLAGS["train"]:
        if flag in ("--help", "--out", "--resume"):
            continue
        argv += [flag] if flag == "--no-progress" else [flag, OLD_TRAIN_VALUES[flag]]
    args = parse(argv)
    cfg = apply_config_options(preset(args.preset), args)
    assert (cfg.batch_size, cfg.sim.batch_size, cfg.horizon, cfg.iters, cfg.seed) == (8, 8, 20, 10, 3)
    assert cfg.gate_probability == 0.5 and cfg.sim.wind_std == (1.0, 1.0, 0.2)


# -- --config --------------------------------------------------------------------------------


def test_config_file_round_trip_with_override(tmp_path):
    saved = preset("quick").replace(iters=77, seed=5)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(saved.to_dict(), indent=2))
    args = parse(["train", "--out", str(tmp_path / "run"), "--config", str(path), "--lr", "0.005",
                  "--decay-alpha", "0.5"])
    cfg = apply_config_options(preset(args.preset), args)
    assert cfg.iters == 77 and cfg.seed == 5 and cfg.batch_size == saved.batch_size
    assert cfg.lr == 0.005 and cfg.sim.decay_alpha == 0.5
    # without overrides the file comes back unchanged
    args = parse(["train", "--out", str(tmp_path / "run"), "--config", str(path)])
    assert apply_config_options(preset("paper"), args).to_dict() == saved.to_dict()


def test_config_file_errors_name_the_option(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert "argument --config:" in parse_error(["train", "--out", str(tmp_path), "--config", str(bad)], capsys)
    assert "argument --config:" in parse_error(["train", "--out", str(tmp_path), "--config",
                                                str(tmp_path / "missing.json")], capsys)


# -- validation ------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, option, text", [
    (["eval", "single_agent", "--episodes", "0"], "--episodes", "[1, 65536]"),
    (["eval", "single_agent", "--speeds", "4,-1"], "--speeds", "(0, 50]"),
    (["eval", "single_agent", "--speeds", ""], "--speeds", "expected a number"),
    (["eval", "single_agent", "--drone-radius", "-0.1"], "--drone-radius", "(0, 5]"),
    (["eval", "single_agent", "--goal-radius", "0"], "--goal-radius", "(0, 1000]"),
    (["eval", "single_agent", "--time-limit", "nan"], "--time-limit", "finite"),
    (["eval", "single_agent", "--seed", "-1"], "--seed", "[0, 1099511627776]"),
    (["eval", "single_agent", "--scenes", "forest,moon"], "--scenes", "moon"),
    (["eval", "single_agent", "--velocity-input", "vio"], "--velocity-input", "'true', 'drift', 'none'"),
    (["eval", "single_agent", "--drift-bias-walk", "-1"], "--drift-bias-walk", "[0, 10]"),
    (["eval", "no_such_policy"], "CKPT", "list-pretrained"),
    (["demo", "--iters", "0"], "--iters", "[1, 100000000]"),
    (["demo", "--episodes", "-3"], "--episodes", "[1, 65536]"),
    (["demo", "--eval-speeds", "2,x"], "--eval-speeds", "number"),
    (["bench", "--only", "step,nope"], "--only", "nope"),
    (["render", "single_agent", "--speed", "0"], "--speed", "(0, 50]"),
    (["render", "single_agent", "--drones", "0"], "--drones", "[1, 16]"),
    (["render", "single_agent", "--width", "33"], "--width", "even"),
    (["render", "single_agent", "--width", "8"], "--width", "[32, 1920]"),
    (["render", "single_agent", "--out", "flight.avi"], "--out", ".mp4 or .gif"),
    (["render", "single_agent", "--scene", "moon"], "--scene", "forest"),
    (["train", "--out", "runs/x", "--gate-probability", "2"], "--gate-probability", "[0, 1]"),
    (["train", "--out", "runs/x", "--lr", "0"], "--lr", "(0, 10]"),
    (["train", "--out", "runs/x", "--iters", "1.5"], "--iters", "integer"),
    (["train", "--out", "runs/x", "--decay-mode", "sideways"], "--decay-mode", "state"),
    (["train", "--out", "runs/x", "--use-velocity", "maybe"], "--use-velocity", "true or false"),
    (["train", "--out", "runs/x", "--wind-std", "1,1"], "--wind-std", "3 comma-separated"),
    (["train", "--out", "runs/x", "--group-sizes", "4,8.5"], "--group-sizes", "integer"),
    (["compare", "--budget", "0", "--out", "runs/c"], "--budget", ">= 1"),
    (["compare", "--budget", "96", "--out", "runs/c", "--speed", "0"], "--speed", "(0, 50]"),
    (["compare", "--budget", "96", "--out", "runs/c", "--speed", "-3"], "--speed", "(0, 50]"),
    (["compare", "--budget", "96", "--out", "runs/c", "--methods", ""], "--methods", "at least 1"),
    (["compare", "--budget", "96", "--out", "runs/c", "--methods", "ppo,sac"], "--methods", "sac"),
    (["compare", "--budget", "96", "--out", "runs/c", "--episodes", "0"], "--episodes", "[1, 65536]"),
    (["export", "single_agent", "--format", "onnx", "--out", "x.onnx", "--check-steps", "100000"], "--check-steps",
     "[0, 1000]"),
    (["calibrate", "log.csv", "--out", "runs/cal", "--grid-points", "20"], "--grid-points", "[2, 12]"),
])
def test_bad_values_end_the_parse_naming_the_option(argv, option, text, capsys):
    line = parse_error(argv, capsys)
    assert f"argument {option}:" in line and text in line, line


def test_integer_tuples_parse_as_integers():
    args = parse(["train", "--out", "runs/x", "--preset", "swarm-cpu", "--group-sizes", "4,8"])
    cfg = apply_config_options(preset(args.preset), args)
    assert cfg.group_sizes == (4, 8) and all(type(g) is int for g in cfg.group_sizes)


def test_output_paths_are_checked_before_any_work(tmp_path, capsys):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    assert "argument --out:" in parse_error(["demo", "--out", str(a_file)], capsys)
    assert "argument --out:" in parse_error(["demo", "--out", str(a_file / "sub")], capsys)
    assert "argument --json:" in parse_error(["eval", "single_agent", "--json", str(tmp_path)], capsys)
    assert "argument --plots:" in parse_error(["eval", "single_agent", "--plots", str(a_file)], capsys)
    assert "argument --json:" in parse_error(["bench", "--json", str(tmp_path)], capsys)
    assert "argument --json:" in parse_error(["list-pretrained", "--json", str(tmp_path)], capsys)
    assert "argument --out:" in parse_error(["render", "single_agent", "--out", str(a_file / "f.gif")], capsys)


def test_coupled_config_fields_are_checked_naming_the_option():
    for argv, option in ((["--depth-width", "30"], "--depth-width"), (["--dt-jitter", "0.05"], "--dt-jitter"),
                         (["--margin-min", "0.5"], "--margin-min")):
        args = parse(["train", "--out", "runs/x", *argv])
        with pytest.raises(ValueError, match=f"argument {option}:"):
            apply_config_options(preset("quick"), args)
    # coupled values that agree pass: a small linear drag with a smaller spread
    args = parse(["train", "--out", "runs/x", "--drag-linear", "0.05", "--drag-linear-spread", "0.01"])
    assert apply_config_options(preset("quick"), args).sim.drag_linear == 0.05


def test_demo_iters_is_used_as_given():
    assert parse(["demo", "--iters", "7"]).iters == 7
    assert parse(["demo"]).iters is None


# -- shipped policies by name ----------------------------------------------------------------


def test_shipped_policies_are_discovered_with_their_evaluation():
    names = shipped_names()
    assert "single_agent" in names
    assert os.path.isfile(shipped_path("single_agent"))
    report = evaluation_of("single_agent")
    assert report and report["results"]
    line = headline(report)
    assert "success over 5 families" in line and "at 4 m/s" in line


def test_pyproject_ships_the_current_policies_as_package_data():
    """Every shipped policy's weights and evaluation JSON are package data, except a
    superseded one (its model card says so), which stays in the repository only."""
    from fnmatch import fnmatch
    from pathlib import Path

    import tomllib

    from policies.cli.pretrained import card_of, card_status

    root = Path(__file__).resolve().parents[1]
    setuptools = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    include, exclude = setuptools["package-data"]["policies"], setuptools["exclude-package-data"]["policies"]
    for f in (root / "policies" / "pretrained").iterdir():
        name = f.name.split(".")[0]
        if f.suffix in (".pt", ".json", ".md") and name in shipped_names():
            rel = f"pretrained/{f.name}"
            shipped = any(fnmatch(rel, p) for p in include) and not any(fnmatch(rel, p) for p in exclude)
            superseded = card_status(card_of(name)).startswith("superseded")
            assert shipped != superseded, rel


def _cli(args, cwd):
    env = dict(os.environ, PYTHONPATH="")
    return subprocess.run([sys.executable, "-m", "policies.cli.main", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_list_pretrained_from_another_directory(tmp_path):
    result = _cli(["list-pretrained"], tmp_path)
    assert result.returncode == 0, result.stderr
    assert "single_agent" in result.stdout and "success over" in result.stdout


@pytest.mark.slow
def test_eval_by_name_from_another_directory(tmp_path):
    result = _cli(["eval", "single_agent", "--scenes", "random", "--speeds", "4", "--episodes", "2",
                   "--time-limit", "1", "--json", "out/eval.json", "--quiet"], tmp_path)
    assert result.returncode == 0, result.stderr
    assert "random" in result.stdout and "success" in result.stdout
    report = json.loads((tmp_path / "out" / "eval.json").read_text())
    assert report["checkpoint"].endswith("single_agent.pt") and report["results"][0]["episodes"] == 2
