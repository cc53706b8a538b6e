"""Checkpoint I/O (policies/checkpoint.py): what is written comes back, a resumed optimiser
continues as the original would, a failed write keeps the previous file, and what is not
a usable checkpoint is refused naming the file."""
import errno
import os

import pytest
import torch

from policies import checkpoint as C
from policies.bptt.iteration import make_optimizer
from policies.config import preset
from policies.network import policy_for
from policies.shipped import shipped_names, shipped_path


def trained(cfg, steps=2):
    """A policy, optimiser and scheduler after `steps` AdamW steps on a made-up loss."""
    torch.manual_seed(0)
    policy = policy_for(cfg)
    optimizer, scheduler = make_optimizer(cfg, policy)
    for _ in range(steps):
        step(policy, optimizer, scheduler)
    return policy, optimizer, scheduler


def step(policy, optimizer, scheduler):
    optimizer.zero_grad()
    sum((p ** 2).sum() for p in policy.parameters()).backward()
    optimizer.step()
    scheduler.step()


def test_a_checkpoint_gives_back_its_weights_config_iteration_and_extra(tmp_path):
    cfg = preset("tiny").replace(seed=5)
    policy, optimizer, scheduler = trained(cfg)
    path = str(tmp_path / "checkpoint.pt")
    C.save_checkpoint(path, cfg, policy, optimizer, scheduler, iteration=7, extra={"note": [1, 2]})
    payload = C.load_checkpoint(path, for_resume=True)
    assert payload["iteration"] == 7 and payload["extra"] == {"note": [1, 2]}
    assert payload["config"] == cfg
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in payload["model"].items())
    loaded, loaded_cfg = C.load_policy(path)
    assert loaded_cfg == cfg and not loaded.training


def test_a_restored_run_takes_the_same_next_step_as_the_run_it_continues(tmp_path):
    cfg = preset("tiny")
    policy, optimizer, scheduler = trained(cfg)
    path = str(tmp_path / "checkpoint.pt")
    C.save_checkpoint(path, cfg, policy, optimizer, scheduler, iteration=2)
    fresh = policy_for(cfg)
    fresh_optimizer, fresh_scheduler = make_optimizer(cfg, fresh)
    C.restore_training_state(C.load_checkpoint(path, for_resume=True), path, fresh, fresh_optimizer, fresh_scheduler)
    step(policy, optimizer, scheduler)
    step(fresh, fresh_optimizer, fresh_scheduler)
    assert all(torch.equal(a, b) for a, b in zip(policy.parameters(), fresh.parameters(), strict=True))
    assert fresh_scheduler.get_last_lr() == scheduler.get_last_lr()


def test_a_failed_write_keeps_the_previous_checkpoint_and_leaves_no_temporary(tmp_path, monkeypatch):
    cfg = preset("tiny")
    policy, optimizer, scheduler = trained(cfg)
    path = str(tmp_path / "checkpoint.pt")
    C.save_checkpoint(path, cfg, policy, optimizer, scheduler, iteration=1)
    before = open(path, "rb").read()

    def full_disk(target, data):
        open(target, "wb").write(bytes(data)[:10])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(C, "_write_file", full_disk)
    with pytest.raises(C.OutputWriteError, match="no space left on device.*previous checkpoint is kept"):
        C.save_checkpoint(path, cfg, policy, optimizer, scheduler, iteration=2)
    assert open(path, "rb").read() == before
    assert os.listdir(tmp_path) == ["checkpoint.pt"]


def test_what_is_not_a_usable_checkpoint_is_refused_naming_the_file(tmp_path):
    cfg = preset("tiny")
    policy = policy_for(cfg)
    bare = str(tmp_path / "bare.pt")
    C.save_checkpoint(bare, cfg, policy)
    with pytest.raises(ValueError, match=f"{bare}.*cannot be resumed"):
        C.load_checkpoint(bare, for_resume=True)
    pickled = str(tmp_path / "pickled.pt")
    torch.save({"format": C.CHECKPOINT_FORMAT, "config": "{}", "iteration": 0, "model": {}, "code": object()}, pickled)
    with pytest.raises(ValueError, match="objects other than tensors"):
        C.load_checkpoint(pickled)
    diverged = str(tmp_path / "diverged.pt")
    with torch.no_grad():
        next(policy.parameters())[0] = float("nan")
    C.save_checkpoint(diverged, cfg, policy)
    with pytest.raises(ValueError, match=f"{diverged}.*non-finite weights"):
        C.load_checkpoint(diverged)
    with pytest.raises(ValueError, match="does not exist"):
        C.load_checkpoint(str(tmp_path / "missing.pt"))


@pytest.mark.parametrize("name", shipped_names())
def test_every_shipped_checkpoint_still_loads_as_a_policy_of_its_config(name):
    policy, cfg = C.load_policy(shipped_path(name))
    assert policy.use_velocity == cfg.use_velocity
    assert not C.is_ppo(C.load_checkpoint(shipped_path(name)))
