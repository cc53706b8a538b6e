"""Data-parallel training (policies.bptt.distributed): 2 ranks on this machine over gloo.

One spawned pair of processes does everything that needs two ranks (starting them costs
more than the work): one iteration's all-reduced gradient and step, and `train` run
straight and stopped-and-resumed. A torchrun subprocess runs the CLI entry point."""
import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from policies import checkpoint as C
from policies import config as TC
from policies.bptt import distributed as D
from policies.bptt import trainer as T
from policies.network import policy_for

WORLD = 2
ITERS = 4


def deterministic_config():
    """`tiny` with every per-environment draw of the simulator off (nominal dynamics, no
    dt jitter, no depth noise): N ranks x B/N must then reproduce 1 rank x B."""
    cfg = TC.preset("tiny").replace(iters=ITERS, checkpoint_every_s=0.0)
    cfg.sim = cfg.sim.replace(randomize=False, dt_jitter=0.0, depth_noise_std=0.0, batch_size=cfg.batch_size)
    cfg.validate()
    return cfg


def warm_config(folder) -> TC.TrainConfig:
    """`deterministic_config` warm-started from the two ranks' full run."""
    return deterministic_config().replace(init_from=os.path.join(str(folder), "full", "checkpoint.pt"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank: int, port: int, folder: str) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=WORLD)
    try:
        torch.set_num_threads(1)
        cfg = deterministic_config()
        share = D.setup(cfg)
        assert share is not None and share.rank == rank
        torch.manual_seed(cfg.seed)
        policy = policy_for(cfg)
        optimizer, _ = T.make_optimizer(cfg, policy)
        metrics, _ = T.train_iteration(cfg, policy, optimizer, 0, share)
        torch.save({"grads": [p.grad.clone() for p in policy.parameters()],
                    "params": [p.detach().clone() for p in policy.parameters()],
                    "metrics": metrics}, os.path.join(folder, f"step_rank{rank}.pt"))
        T.train(cfg, os.path.join(folder, "full"), progress=False)
        T.train(cfg, os.path.join(folder, "half"), progress=False, stop_at=2)
        T.train(cfg, os.path.join(folder, "half"), progress=False,
                resume=os.path.join(folder, "half", "checkpoint.pt"))
        T.train(warm_config(folder), os.path.join(folder, "warm"), progress=False, stop_at=1)
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    """The files the two ranks wrote (spawned once for the module)."""
    folder = tmp_path_factory.mktemp("ranks")
    os.environ["TAICHI_QUAD_THREADS"] = "1"
    try:
        mp.spawn(_rank_main, args=(_free_port(), str(folder)), nprocs=WORLD, join=True)
    finally:
        os.environ.pop("TAICHI_QUAD_THREADS")
    return folder


def _one_rank_step():
    cfg = deterministic_config()
    torch.manual_seed(cfg.seed)
    policy = policy_for(cfg)
    optimizer, _ = T.make_optimizer(cfg, policy)
    metrics, _ = T.train_iteration(cfg, policy, optimizer, 0)
    return [p.grad.clone() for p in policy.parameters()], metrics


@pytest.mark.slow
def test_two_ranks_keep_identical_parameters_after_a_step(two_ranks):
    ranks = [torch.load(two_ranks / f"step_rank{r}.pt") for r in range(WORLD)]
    for a, b in zip(ranks[0]["params"], ranks[1]["params"], strict=True):
        assert torch.equal(a, b)
    for a, b in zip(ranks[0]["grads"], ranks[1]["grads"], strict=True):
        assert torch.equal(a, b)


@pytest.mark.slow
def test_two_ranks_of_half_the_batch_give_the_gradient_of_one_rank(two_ranks):
    rank0 = torch.load(two_ranks / "step_rank0.pt")
    grads, metrics = _one_rank_step()
    assert sum(g.abs().sum().item() for g in grads) > 0
    for one, two in zip(grads, rank0["grads"], strict=True):
        torch.testing.assert_close(two, one, rtol=1e-4, atol=1e-6 * max(1.0, one.abs().max().item()))
    for key in ("loss", "loss_velocity", "success", "avg_speed", "max_speed", "grad_norm"):
        assert rank0["metrics"][key] == pytest.approx(metrics[key], rel=1e-4, abs=1e-7), key


@pytest.mark.parametrize("group_size", [1, 2])
def test_split_episodes_are_the_single_process_episodes(group_size):
    """Rank r's environments are rows [r B/N, (r+1) B/N) of the single process's draw,
    whole swarm groups (with their scene) when drones fly in groups."""
    cfg = deterministic_config().replace(group_sizes=(group_size, group_size))
    whole = T.episode_env(cfg, 3)
    for rank in range(WORLD):
        share = D.Share(rank, WORLD)
        part = T.episode_env(cfg, 3, share=share)
        lo, hi = share.bounds(cfg.batch_size, group_size)
        assert part.env.batch_size == share.size == hi - lo == cfg.batch_size // WORLD
        assert torch.equal(part.env.p, whole.env.p[lo:hi])
        assert torch.equal(part.env.goal, whole.env.goal[lo:hi])
        assert torch.equal(part.max_speed, whole.max_speed[lo:hi])
        scenes = slice(lo // group_size, hi // group_size)
        assert torch.equal(part.env.scene.packed(), whole.env.scene.packed()[scenes])
        assert (part.env.swarm is None) == (group_size == 1)


@pytest.mark.slow
def test_distributed_run_resumes_bit_for_bit_and_rank0_alone_writes(two_ranks):
    full = C.load_checkpoint(str(two_ranks / "full" / "checkpoint.pt"))
    half = C.load_checkpoint(str(two_ranks / "half" / "checkpoint.pt"))
    assert full["iteration"] == half["iteration"] == ITERS
    for name, value in full["model"].items():
        assert torch.equal(value, half["model"][name]), name
    rows = [json.loads(line) for line in open(two_ranks / "full" / "metrics.jsonl")]
    assert [r["iter"] for r in rows] == list(range(ITERS))
    resumed = [json.loads(line) for line in open(two_ranks / "half" / "metrics.jsonl")]
    assert [r["loss"] for r in resumed] == [r["loss"] for r in rows]
    assert sorted(os.listdir(two_ranks)) == ["full", "half", "step_rank0.pt", "step_rank1.pt", "warm"]


@pytest.mark.slow
def test_a_warm_start_reaches_every_rank(two_ranks, tmp_path):
    """Rank 0 reads --init-from and sends it: the two ranks' first iteration (each flying
    half the batch) has the loss of one process flying the whole batch from those weights,
    which a rank left at random weights would not give."""
    T.train(warm_config(two_ranks), str(tmp_path), progress=False, stop_at=1)
    one = json.loads(open(tmp_path / "metrics.jsonl").readline())
    two = json.loads(open(two_ranks / "warm" / "metrics.jsonl").readline())
    cold = json.loads(open(two_ranks / "full" / "metrics.jsonl").readline())
    assert two["loss"] == pytest.approx(one["loss"], rel=1e-4)
    assert abs(cold["loss"] - one["loss"]) > 1e-3 * abs(one["loss"])


def test_uneven_shares_cover_the_batch_once_in_whole_groups():
    assert [D.Share(r, 3).bounds(8) for r in range(3)] == [(0, 2), (2, 5), (5, 8)]
    assert [D.Share(r, 3).bounds(12, 2) for r in range(3)] == [(0, 4), (4, 8), (8, 12)]
    assert [D.Share(r, 2).bounds(12, 4) for r in range(2)] == [(0, 4), (4, 12)]


def _torchrun_train(out, *options):
    """argv and environment of `taichi-quad train --preset tiny` on 2 ranks under torchrun."""
    argv = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={WORLD}",
            "-m", "policies.cli.main", "train", "--preset", "tiny", "--out", str(out), "--no-progress", *options]
    return argv, dict(os.environ, TAICHI_QUAD_THREADS="1", OMP_NUM_THREADS="1")


@pytest.mark.slow
def test_torchrun_trains_through_the_cli(tmp_path):
    out = tmp_path / "run"
    argv, env = _torchrun_train(out, "--iters", "2")
    proc = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    assert [r["iter"] for r in rows] == [0, 1]
    assert C.load_checkpoint(str(out / "checkpoint.pt"))["iteration"] == 2


@pytest.mark.slow
def test_sigint_to_torchrun_stops_every_rank_after_one_iteration_with_a_final_checkpoint(tmp_path):
    """torchrun passes the signal to each rank once; the ranks agree to stop after the
    same iteration and rank 0 writes the checkpoint of the iterations done."""
    out = tmp_path / "run"
    argv, env = _torchrun_train(out, "--iters", "100000")
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 200
        while not (out / "metrics.jsonl").exists() or not (out / "metrics.jsonl").read_text().strip():
            assert proc.poll() is None and time.time() < deadline, "no iteration finished"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode != 0
    assert "stopped by SIGINT" in err, err[-3000:]
    payload = C.load_checkpoint(str(out / "checkpoint.pt"), for_resume=True)
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    assert payload["extra"]["interrupted"] and payload["iteration"] == len(rows) >= 1
