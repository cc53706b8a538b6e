"""A run folder records how its run was started (config.json's "run": preset, package
version, git commit), groups its TensorBoard scalars (loss/, train/) and logs its
hyperparameters; `--config` reads such a config.json back."""
import json
import re
import subprocess

import pytest

import taichi_quad
from policies import runfolder
from policies.cli.main import main
from policies.tensorboard import hparams, scalar_tag


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["train", "--preset", "tiny", "--out", str(out), "--quiet"]) == 0
    return out


def test_config_records_the_preset_version_and_commit(run):
    record = json.loads((run / "config.json").read_text())["run"]
    assert record["preset"] == "tiny" and record["version"] == taichi_quad.__version__
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=runfolder.os.path.dirname(runfolder.__file__),
                          capture_output=True, text=True)
    if head.returncode == 0:
        assert record["git_commit"] == head.stdout.strip() and re.fullmatch(r"[0-9a-f]{40}", record["git_commit"])
    else:
        assert record["git_commit"] is None


def test_a_resumed_run_keeps_its_preset_and_config_reads_back(run, tmp_path):
    assert main(["train", "--resume", str(run / "checkpoint.pt"), "--out", str(run), "--iters", "5", "--quiet"]) == 0
    assert json.loads((run / "config.json").read_text())["run"]["preset"] == "tiny"
    out = tmp_path / "from_config"
    assert main(["train", "--config", str(run / "config.json"), "--iters", "1", "--out", str(out), "--quiet"]) == 0
    record = json.loads((out / "config.json").read_text())
    assert record["iters"] == 1 and record["run"]["preset"] is None


def test_tensorboard_scalars_are_grouped_and_hparams_logged(run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tb"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"loss/loss", "loss/loss_velocity", "train/success", "train/grad_norm", "train/lr"} <= tags
    assert all(t.split("/")[0] in ("loss", "train", "hparam") for t in tags)
    hparam_tags = set(events.PluginTagToContent("hparams"))
    assert "_hparams_/session_start_info" in hparam_tags and "hparam/loss" in tags


def test_scalar_tags_and_hparam_values():
    assert scalar_tag("loss") == "loss/loss" and scalar_tag("loss_jerk") == "loss/loss_jerk"
    assert scalar_tag("ppo_value_loss") == "loss/ppo_value_loss" and scalar_tag("reward") == "train/reward"
    flat = hparams({"lr": 1e-3, "group_sizes": (1,), "sim": {"dt": 0.1}, "init_from": ""})
    assert flat == {"lr": 1e-3, "group_sizes": "(1,)", "sim.dt": 0.1, "init_from": ""}
