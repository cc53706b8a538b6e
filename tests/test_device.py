"""The device as a parameter (`policies.device`, `--device`): what the CPU can check of
the code path a GPU takes. The steps' random draws made ahead in one block are the
draws made step by step; a simulator step reads the host once; scenes move to the
environment's device once and keep what they computed; a missing CUDA is refused in
one line by every command that takes `--device`; torchrun's ranks each get their own
GPU; Taichi's kernels refuse a torch stream they would race with. The CUDA side
itself (a training run on the GPU against the CPU's) is in tests/test_gpu.py."""
import os
import subprocess
import sys
import types

import pytest
import torch

import taichi_quad as tq
from policies import device as devices
from taichi_quad import _ti

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")


def _env(dt_draw="batch", swarm=None, batch=8):
    sim = tq.SimConfig(batch_size=batch, dt_jitter=0.01, dt_draw=dt_draw, disturbance_std=0.5)
    env = tq.QuadEnv(sim, seed=11)
    scene, start, goal, _ = tq.random_scenes(batch // (swarm.group_size if swarm else 1),
                                             torch.Generator().manual_seed(3),
                                             group_size=swarm.group_size if swarm else 1)
    return env.reset(start=start.float(), goal=goal.float(), scene=scene, swarm=swarm)


def _fly(env, steps, ahead=None):
    if ahead:
        env.draw_ahead(ahead)
    action = env.u_hat.detach().clone() + torch.tensor([0.3, -0.2, 0.1])
    out = []
    for _ in range(steps):
        env.step(action)
        out.append(torch.cat([env.state, env.last_dt[:, None].float(), env.disturbance.float()], dim=1))
    return torch.stack(out)


@pytest.mark.parametrize("dt_draw", ["batch", "environment"])
def test_draws_made_ahead_are_the_draws_made_step_by_step(dt_draw):
    """The block of `draw_ahead` (shorter than the flight, so the steps past it draw as
    they go) gives the same time steps, disturbances and states, bit for bit."""
    swarm = tq.swarm.Swarm(group_size=4) if dt_draw == "environment" else None
    plain = _fly(_env(dt_draw, swarm), 12)
    ahead = _fly(_env(dt_draw, swarm), 12, ahead=5)
    assert torch.equal(plain, ahead)
    assert plain[:, :, -4].std() > 0  # the time steps do vary (the test would pass on constants)


def test_draw_ahead_refuses_a_bad_length():
    env = _env()
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="steps must be a positive integer"):
            env.draw_ahead(bad)


def test_a_step_reads_the_host_once(monkeypatch):
    """On a GPU each read of a tensor's value by the host waits for the device: a step of
    the simulator (in a scene with moving obstacles) reads one, the NaN check."""
    env = _env()
    moving = tq.scene_family("dynamic", 8, torch.Generator().manual_seed(0), max_speed=4.0)
    env.reset(start=moving[1].float(), goal=moving[2].float(), scene=moving[0])
    env.draw_ahead(4)
    action = env.u_hat.detach().clone()
    env.step(action)
    reads = []
    for name in ("__bool__", "item", "tolist", "__int__", "__float__"):
        original = getattr(torch.Tensor, name)

        def counted(self, *args, _original=original, _name=name, **kwargs):
            reads.append(_name)
            return _original(self, *args, **kwargs)
        monkeypatch.setattr(torch.Tensor, name, counted)
    env.step(action)
    env.step(action)
    monkeypatch.undo()
    assert env.scene.has_motion
    assert reads == ["__bool__", "__bool__"], reads


def test_a_step_still_names_a_nan_action_and_a_nan_heading():
    env = _env()
    action = env.u_hat.detach().clone()
    action[5, 1] = float("nan")
    with pytest.raises(tq.env.NonFiniteStateError, match="the action of environment 5 contains NaN"):
        env.step(action)
    with pytest.raises(ValueError, match="heading contains NaN or inf"):
        env.step(env.u_hat.detach().clone(), heading=torch.full((8, 3), float("inf")))


def test_a_scene_moves_once_and_keeps_what_it_computed():
    scene = tq.scene_family("dynamic", 4, torch.Generator().manual_seed(0), max_speed=4.0)[0]
    assert scene.to(device="cpu") is scene and scene.to(scene.dtype, "cpu") is scene  # nothing to move
    assert scene.has_motion and scene.__dict__["_has_motion"] is True
    later = scene.advance(0.1)
    assert later.__dict__["_has_motion"] is True  # the velocities are the same
    double = scene.to(torch.float64)
    assert double.dtype == torch.float64 and double.device == scene.device and double.has_motion
    assert torch.equal(double.spheres, scene.spheres.double())
    packed = scene.packed()
    assert packed.device == scene.device
    env = tq.QuadEnv(tq.SimConfig(batch_size=4))
    start, goal = tq.scene_family("forest", 4, torch.Generator().manual_seed(1), max_speed=4.0)[1:3]
    env.reset(start=start.float(), goal=goal.float(), scene=scene.to(torch.float32))
    assert env.scene.device == env.device


def test_use_device_names_what_is_wrong():
    with pytest.raises(devices.DeviceError, match="device must be one of cpu, cuda, got 'tpu'"):
        devices.use_device("tpu")
    assert devices.use_device("cpu") == torch.device("cpu") == tq.device()


@no_cuda
def test_use_device_refuses_a_missing_cuda_and_keeps_the_cpu():
    with pytest.raises(devices.DeviceError, match="device cuda needs a CUDA device"):
        devices.use_device("cuda")
    assert _ti.arch() == "cpu"


@no_cuda
@pytest.mark.slow
@pytest.mark.parametrize("command", [
    ["train", "--preset", "tiny", "--out", "{tmp}/run"],
    ["train", "--algo", "ppo", "--preset", "tiny", "--out", "{tmp}/ppo"],
    ["eval", "single_agent", "--scenes", "forest", "--speeds", "4", "--episodes", "2"],
    ["eval", "swarm", "--task", "swap", "--episodes", "1"],
    ["compare", "--budget", "200", "--out", "{tmp}/compare", "--preset", "tiny"],
    ["odometry-compare", "--odometry", "single_agent", "--out", "{tmp}/odo", "--episodes", "2"],
    ["render", "single_agent", "--out", "{tmp}/flight.gif"],
    ["bench", "--only", "step"],
])
def test_every_command_refuses_a_missing_cuda_in_one_line(command, tmp_path):
    argv = [a.format(tmp=tmp_path) for a in command] + ["--device", "cuda"]
    cli = [sys.executable, "-c", "import sys; from policies.cli.main import main; sys.exit(main())"]
    proc = subprocess.run([*cli, *argv], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "cuda" in lines[0] and "needs a CUDA device" in lines[0], proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_each_torchrun_rank_sees_its_own_gpu(monkeypatch):
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,6")
    devices._own_gpu_under_torchrun()
    assert os.environ["CUDA_VISIBLE_DEVICES"] == "6"
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    devices._own_gpu_under_torchrun()
    assert os.environ["CUDA_VISIBLE_DEVICES"] == "1"
    monkeypatch.setenv("LOCAL_RANK", "2")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    with pytest.raises(devices.DeviceError, match="LOCAL_RANK 2 has no GPU of its own"):
        devices._own_gpu_under_torchrun()
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")  # one rank here: the user's choice stands
    devices._own_gpu_under_torchrun()
    assert os.environ["CUDA_VISIBLE_DEVICES"] == "0,1"


class _Stream:
    def __init__(self, name: str):
        self.name, self.device = name, 0

    def __eq__(self, other) -> bool:
        return self.name == other.name

    def __repr__(self) -> str:
        return f"<stream {self.name}>"


def test_kernels_refuse_a_torch_stream_they_would_race_with():
    def fake_cuda(current, default):
        return types.SimpleNamespace(current_stream=lambda: _Stream(current),
                                     default_stream=lambda device: _Stream(default))
    _ti.check_stream(fake_cuda("s0", "s0"))
    with pytest.raises(RuntimeError, match="kernels run on CUDA's default stream.*<stream s7>"):
        _ti.check_stream(fake_cuda("s7", "s0"))


def test_a_checkpoint_holds_cpu_tensors_only(tmp_path):
    from policies.bptt.iteration import initial_policy, make_optimizer, train_iteration
    from policies.checkpoint import on_cpu, save_checkpoint
    from policies.config import preset

    cfg = preset("tiny")
    policy = initial_policy(cfg)
    optimizer, scheduler = make_optimizer(cfg, policy)
    train_iteration(cfg, policy, optimizer, 0)
    state = on_cpu(optimizer.state_dict())
    assert state["param_groups"] == optimizer.state_dict()["param_groups"]
    moments = [v for s in state["state"].values() for v in s.values() if isinstance(v, torch.Tensor)]
    assert moments and all(t.device.type == "cpu" for t in moments)
    path = tmp_path / "c.pt"
    save_checkpoint(str(path), cfg, policy, optimizer, scheduler, iteration=1)
    payload = torch.load(path, weights_only=True)  # no map_location: nothing in it needs one
    assert all(v.device.type == "cpu" for v in payload["model"].values())
