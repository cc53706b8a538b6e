"""The device a command runs on: `--device cpu|cuda` and `device=` in the Python API.

One device per process, for everything: the Taichi kernels (`taichi_quad.init(arch=...)`),
the simulator's state, the scenes and depth images, the policy, its optimiser, the rollout
and the loss. Taichi reads and writes the torch tensors in place (zero-copy) on that
device. What must match across devices (scenes, starts, goals, dynamics parameters, the
steps' random draws) is drawn on the CPU from the same generators and moved once per
episode (`QuadEnv.reset`, `QuadEnv.draw_ahead`); a step copies nothing between host and
device.

Ordering on CUDA: Taichi 1.7 launches its kernels on the legacy default stream, the one
torch uses unless told otherwise, so torch's work and Taichi's run in program order with
no synchronisation of ours; work on another torch stream would race with the kernels, so
a kernel launch refuses it (`taichi_quad._ti.check_stream`). Host reads (`.item()`, a
NaN check) synchronise as usual: one per simulator step (`QuadEnv.step`), none per
kernel.

Under torchrun each rank runs on its own GPU: `use_device` restricts the process to the
GPU of its LOCAL_RANK (CUDA_VISIBLE_DEVICES, before CUDA starts), so Taichi's device and
torch's `cuda:0` are the same card, and the ranks all-reduce over NCCL
(`policies.bptt.distributed`).
"""
from __future__ import annotations

import os

import torch

DEVICES = ("cpu", "cuda")


class DeviceError(ValueError):
    """A device that does not exist here (the message names it)."""


def check_device_name(name) -> str:
    """`name` if it is one of DEVICES, else DeviceError."""
    if not isinstance(name, str) or name not in DEVICES:
        raise DeviceError(f"device must be one of {', '.join(DEVICES)}, got {name!r}")
    return name


def _own_gpu_under_torchrun() -> None:
    """Under torchrun with several ranks on this machine, show each rank only the GPU of
    its LOCAL_RANK (the k-th of CUDA_VISIBLE_DEVICES when that is set)."""
    if "LOCAL_RANK" not in os.environ or int(os.environ.get("LOCAL_WORLD_SIZE", "1")) <= 1:
        return
    local_rank = int(os.environ["LOCAL_RANK"])
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    cards = [c for c in visible.split(",") if c.strip()] if visible else [str(i) for i in range(local_rank + 1)]
    if local_rank >= len(cards):
        raise DeviceError(f"LOCAL_RANK {local_rank} has no GPU of its own (CUDA_VISIBLE_DEVICES={visible!r})")
    os.environ["CUDA_VISIBLE_DEVICES"] = cards[local_rank]


def use_device(name: str = "cpu") -> torch.device:
    """Run this process on `name` ("cpu" or "cuda"): Taichi's kernels there, and the torch
    device everything else must live on. DeviceError (one line naming the device) for
    an unknown name or a CUDA that this machine does not have."""
    import taichi_quad

    name = check_device_name(name)
    if name == "cuda":
        _own_gpu_under_torchrun()
        if not torch.cuda.is_available():
            raise DeviceError("device cuda needs a CUDA device, and this machine has none that torch can use "
                              "(torch.cuda.is_available() is False: a CPU build of torch, or no GPU); "
                              "use --device cpu")
    try:
        taichi_quad.init(arch=name)
    except RuntimeError as exc:
        raise DeviceError(f"device {name}: {exc}") from None
    return taichi_quad.device()
