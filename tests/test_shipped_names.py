"""A shipped policy's name works wherever a checkpoint goes: `load_policy`,
`Pilot.from_checkpoint`, `taichi-quad export`, `odometry-compare`, `train --init-from`;
and every CKPT argument's help says so."""
import argparse
import os

import pytest
import torch

from policies.checkpoint import load_policy
from policies.cli.main import build_parser, main
from policies.deploy import Pilot
from policies.shipped import checkpoint_path, shipped_path


def test_load_policy_by_name_is_the_shipped_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # from any directory
    by_name, cfg = load_policy("single_agent")
    by_path, _ = load_policy(shipped_path("single_agent"))
    for a, b in zip(by_name.state_dict().values(), by_path.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert cfg.use_velocity


def test_a_missing_file_keeps_its_own_error():
    assert checkpoint_path("runs/none/checkpoint.pt") == "runs/none/checkpoint.pt"
    with pytest.raises(ValueError, match="does not exist"):
        load_policy("no_such_policy")


def test_pilot_from_a_shipped_name_flies_one_step():
    pilot = Pilot.from_checkpoint("single_agent", max_speed=7.0)
    R = torch.eye(3)
    u = pilot.step(torch.full((48, 64), 30.0), R, velocity=torch.zeros(3), goal=torch.tensor([20.0, 0, 0]),
                   position=torch.zeros(3))
    assert u.shape == (3,) and torch.isfinite(u).all()


def test_export_by_name_writes_a_checked_file(tmp_path):
    out = tmp_path / "policy.pt"
    assert main(["export", "single_agent", "--format", "torchscript", "--out", str(out), "--check-steps", "2"]) == 0
    assert os.path.getsize(out) > 0


def test_odometry_compare_and_init_from_take_names():
    args = build_parser().parse_args(["odometry-compare", "--odometry", "single_agent", "--no-odometry", "no_odom",
                                      "--out", "runs/odometry_names"])
    assert args.odometry == shipped_path("single_agent") and args.no_odometry == shipped_path("no_odom")
    args = build_parser().parse_args(["train", "--preset", "tiny", "--init-from", "single_agent",
                                      "--out", "runs/init_names"])
    from policies.shipped import resolve_checkpoint
    assert resolve_checkpoint(args.cfg_init_from) == shipped_path("single_agent")


def _ckpt_actions(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                for inner in sub._actions:
                    if inner.metavar == "CKPT":
                        yield name, inner


def test_every_ckpt_help_says_a_shipped_name_is_taken():
    actions = list(_ckpt_actions(build_parser()))
    commands = {name for name, _ in actions}
    assert {"eval", "render", "export", "odometry-compare", "train"} <= commands
    for name, action in actions:
        assert "shipped policy" in (action.help or ""), (name, action.option_strings or action.dest)
