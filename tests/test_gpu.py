"""The simulator's arch and device (taichi_quad._ti): the CPU is the default; on CUDA the
same kernels read and write CUDA tensors and give the CPU's numbers.

The CUDA tests run a child process with TAICHI_QUAD_ARCH=cuda (one Taichi arch per
process) that computes `scenario()` and compare it with the same scenario on the CPU in
this process; they skip without CUDA. `python tests/test_gpu.py OUT.pt` runs the child."""
import os
import subprocess
import sys

import pytest
import torch

import taichi_quad as tq
from taichi_quad import _ti

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(),
                                reason="runs the kernels on a CUDA device; this machine has none "
                                       "(the CPU is the tested default)")


def scenario() -> dict:
    """Ten steps of 64 environments in random training scenes (float64) under fixed
    thrust commands with a depth image after each, the policy input, obstacle distances
    of 5 points per environment, and the gradient of a loss of them with respect to the
    commands; every tensor on the running device, returned on the CPU."""
    dev = tq.device()
    env = tq.QuadEnv(tq.SimConfig(batch_size=64), seed=3, dtype=torch.float64).reset()
    base = torch.tensor([0.5, -0.3, 9.9], dtype=torch.float64, device=dev).expand(64, 3).clone()
    command = base.requires_grad_(True)
    depths = []
    for k in range(10):
        env.step(command + 0.05 * k)
        depths.append(env.render_depth())
    offsets = torch.linspace(0.0, 1.0, 5, dtype=torch.float64, device=dev)
    points = env.p[:, None, :] + env.v[:, None, :] * offsets[None, :, None]
    distance = env.obstacle_distance(points)
    (env.p.sum() + env.v.square().sum() + distance.sum()).backward()
    out = {"p": env.p, "v": env.v, "R": env.R, "depth": torch.stack(depths), "policy_input": env.depth_input(),
           "distance": distance, "command_grad": command.grad}
    devices = {name: str(x.device) for name, x in out.items()}
    return {"devices": devices, **{name: x.detach().cpu() for name, x in out.items()}}


TRAINING_ITERATIONS = 3


def training_scenario(checkpoint: str | None = None) -> dict:
    """TRAINING_ITERATIONS BPTT iterations (B 8, 24 steps, the `tiny` preset's random
    scenes and dynamics) with the policy, its optimiser, the rollout and the loss on the
    running device: each iteration's loss terms and gradient norm, and the final
    weights, on the CPU; `checkpoint`: also written there. TF32 is off, so that the
    GPU's float32 convolutions and products round as the CPU's do."""
    from policies.bptt.iteration import initial_policy, make_optimizer, train_iteration
    from policies.checkpoint import save_checkpoint
    from policies.config import preset

    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    cfg = preset("tiny").replace(batch_size=8, horizon=24, iters=TRAINING_ITERATIONS)
    policy = initial_policy(cfg).to(tq.device())
    optimizer, scheduler = make_optimizer(cfg, policy)
    losses, norms = [], []
    for it in range(TRAINING_ITERATIONS):
        metrics, _ = train_iteration(cfg, policy, optimizer, it)
        scheduler.step()
        losses.append([metrics[k] for k in sorted(metrics) if k.startswith("loss")])
        norms.append(metrics["grad_norm"])
    if checkpoint:
        save_checkpoint(checkpoint, cfg, policy, optimizer, scheduler, iteration=TRAINING_ITERATIONS)
    return {"losses": torch.tensor(losses, dtype=torch.float64), "grad_norms": torch.tensor(norms),
            "weights": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
            "device": str(next(policy.parameters()).device)}


def _run_on_cuda(tmp_path, what: str = "kernels") -> dict:
    out = tmp_path / "cuda.pt"
    env = dict(os.environ, TAICHI_QUAD_ARCH="cuda")
    proc = subprocess.run([sys.executable, __file__, str(out), what], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return torch.load(out)


def test_cpu_is_the_default_arch():
    assert _ti.arch() == "cpu" or os.environ.get(_ti.ARCH_VARIABLE) == "cuda"
    assert tq.device().type == _ti.arch()


def test_an_unknown_arch_is_refused_in_one_line():
    env = dict(os.environ, TAICHI_QUAD_ARCH="tpu")
    proc = subprocess.run([sys.executable, "-c", "import taichi_quad"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode != 0
    assert "TAICHI_QUAD_ARCH must be one of cpu, cuda, got 'tpu'" in proc.stderr
    with pytest.raises(ValueError, match="arch must be one of cpu, cuda"):
        tq.init(arch="metal")


@pytest.mark.skipif(torch.cuda.is_available(),
                    reason="checks the refusal on a machine without CUDA; here CUDA is present and the CUDA tests run")
def test_cuda_without_a_device_fails_clearly():
    with pytest.raises(RuntimeError, match="needs a CUDA device"):
        tq.init(arch="cuda")
    assert _ti.arch() == "cpu"


def test_inputs_on_another_device_are_rejected_naming_it():
    """Every input check follows the running device (here the CPU): a tensor elsewhere
    (the meta device stands in for a GPU) is refused with its name and device."""
    scene = tq.random_scenes(2, torch.Generator().manual_seed(0))[0]
    other = {"device": "meta"}
    R = torch.eye(3).expand(2, 3, 3)
    with pytest.raises(ValueError, match="pos must be on cpu .* got device meta"):
        tq.render_depth(scene, torch.zeros(2, 3, **other), R.to("meta"))
    with pytest.raises(ValueError, match="pos must be on cpu .* got device meta"):
        tq.obstacle_distance(scene, torch.zeros(2, 4, 3, **other))
    with pytest.raises(ValueError, match="depth must be on cpu .* got device meta"):
        tq.depth_to_policy_input(torch.zeros(2, 48, 64, **other), 0.0)
    env = tq.QuadEnv(tq.SimConfig(batch_size=2)).reset(scene=None)
    with pytest.raises(ValueError, match="start must be on cpu"):
        tq.QuadEnv(tq.SimConfig(batch_size=2)).reset(start=torch.zeros(2, 3, **other), scene=None)
    with pytest.raises(ValueError, match="heading must be on cpu"):
        env.step(env.u_hat.detach().clone(), heading=torch.zeros(2, 3, **other))


def test_bench_on_cuda_refuses_the_cpu_only_benchmarks_and_a_missing_gpu(capsys):
    from policies.cli.main import main

    assert main(["bench", "--device", "cuda", "--only", "step,train", "--quiet"]) == 2
    assert "train run on the CPU only" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["bench", "--device", "cuda", "--only", "step", "--quiet"]) == 2
        assert "needs a CUDA device" in capsys.readouterr().err
        assert _ti.arch() == "cpu"


@needs_cuda
def test_cuda_runs_the_same_kernels_on_cuda_tensors(tmp_path):
    cuda = _run_on_cuda(tmp_path)
    assert all(d.startswith("cuda") for d in cuda["devices"].values()), cuda["devices"]
    cpu = scenario()
    assert all(d == "cpu" for d in cpu["devices"].values())
    for name in ("p", "v", "R", "command_grad", "distance"):
        torch.testing.assert_close(cuda[name], cpu[name], rtol=1e-9, atol=1e-9, msg=name)
    # A ray grazing an edge may hit or miss with the last bit of the GPU's arithmetic.
    close = (cuda["depth"] - cpu["depth"]).abs() <= 1e-6 * (1 + cpu["depth"].abs())
    assert close.double().mean().item() > 0.999
    assert (cuda["policy_input"] - cpu["policy_input"]).abs().le(1e-6).double().mean().item() > 0.999


@needs_cuda
def test_init_switches_a_running_process_to_cuda_and_back():
    code = ("import torch, taichi_quad as tq\n"
            "scene = tq.random_scenes(4, torch.Generator().manual_seed(1))[0]\n"
            "pos = torch.tensor([[0.0, 0.0, 1.5]]).repeat(4, 1); R = torch.eye(3).repeat(4, 1, 1)\n"
            "cpu = tq.render_depth(scene, pos, R)\n"
            "tq.init(arch='cuda'); assert tq.device().type == 'cuda'\n"
            "gpu = tq.render_depth(scene, pos.cuda(), R.cuda())\n"
            "assert gpu.is_cuda and torch.allclose(gpu.cpu(), cpu, atol=1e-4)\n"
            "tq.init(arch='cpu'); assert torch.equal(tq.render_depth(scene, pos, R), cpu)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]


@needs_cuda
def test_bench_runs_on_cuda(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "policies.cli.main", "bench", "--device", "cuda", "--only",
                           "step,render", "--json", str(out), "--quiet"], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    import json
    rows = json.loads(out.read_text())
    assert rows["device"] == "cuda" and rows["render_mrays_per_s"] > 0


@needs_cuda
def test_training_on_cuda_matches_the_cpu(tmp_path):
    """Three training iterations on the GPU against the same on the CPU: the same
    episodes, so the loss terms agree to 1e-3 relative, the gradient norms to 1e-2, and
    99.9 % of the weights to 3e-4 (an AdamW step moves a weight by at most lr = 1e-3, a
    sign flip of a near-zero gradient's update included); the GPU's checkpoint holds
    CPU tensors and flies on the CPU."""
    from policies.checkpoint import load_policy

    cuda = _run_on_cuda(tmp_path, "train")
    assert cuda["device"].startswith("cuda")
    cpu = training_scenario()
    torch.testing.assert_close(cuda["losses"], cpu["losses"], rtol=1e-3, atol=1e-6)
    torch.testing.assert_close(cuda["grad_norms"], cpu["grad_norms"], rtol=1e-2, atol=1e-6)
    for name, w in cpu["weights"].items():
        close = ((cuda["weights"][name] - w).abs() <= 3e-4).double().mean().item()
        assert close >= 0.999, (name, close)
    policy, _ = load_policy(str(tmp_path / "cuda.pt.ckpt"))
    assert all(p.device.type == "cpu" for p in policy.parameters())


if __name__ == "__main__":
    if sys.argv[2:] == ["train"]:
        torch.save(training_scenario(checkpoint=sys.argv[1] + ".ckpt"), sys.argv[1])
    else:
        torch.save(scenario(), sys.argv[1])
