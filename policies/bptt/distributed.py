"""Data-parallel BPTT training under torchrun (`torch.distributed`, one process per rank).

`torchrun --nproc_per_node=N -m policies.cli.main train ...` starts N ranks; `train`
finds them through `setup` (torchrun's RANK / WORLD_SIZE / MASTER_ADDR variables):
- the iteration's B environments are split across the ranks: every rank draws the
  whole iteration's swarm, scenes, starts, goals, maximum speeds, margins and yaw drifts
  from the (seed, iteration) generator as a single process does, and keeps its share of
  the M = B / G groups of G drones (G = 1 without a swarm): groups [r M / N, (r + 1) M / N)
  (`policies.bptt.iteration.episode_env` with the rank's Share); its environments'
  dynamics, time steps and depth noise come from seeds of its own (`Share.own_draws`;
  rank 0 keeps the single process's), so on
  a config without those draws (`randomize=False`, `dt_jitter=0`, `depth_noise_std=0`)
  N ranks x B/N compute the gradient of 1 rank x B (tested);
- after the backward and the stem replay, one all-reduce sums the ranks' gradients
  weighted by their shares n_r / B (`Share.all_reduce_gradients`): every loss term is a
  mean over environments, so the sum is the gradient of the mean over all B. Every rank
  then holds the same gradient, clips it the same way and takes the same AdamW step, so
  the parameters stay identical (tested) without being broadcast;
- every rank runs `train`'s loop (`policies.runloop`); rank 0 alone with its outputs
  (run folder, metrics, TensorBoard, checkpoints, progress), with the ranks' metrics
  averaged (`Share.mean_metrics`); the other ranks fly the same iterations with none;
- a SIGINT/SIGTERM seen by any rank stops every rank after the same iteration
  (`Share.agreed_signal`), and rank 0 writes the final checkpoint;
- `--resume` and `--init-from`: rank 0 reads the checkpoint and sends it to the other
  ranks (`load_shared`), so only rank 0's machine needs the file.

Why an explicit all-reduce and not `DistributedDataParallel`'s hooks: the rollout calls
the policy once per step (T forward calls before one backward), which DDP's reducer does
not allow without `static_graph`; and with the batched stem the CNN stem's gradients
only appear in `replay_stem`, after `loss.backward()` has returned, where DDP's hooks
would already have reduced the buckets without them (or waited forever for them). One
flat all-reduce after `replay_stem` covers every parameter, once per iteration.

A rank that fails (divergence, a bad state, a full disk) exits with its status and
torchrun stops the other ranks. Backend: gloo on the CPU, NCCL with `--device cuda`,
where each rank sees only the GPU of its LOCAL_RANK (`policies.device.use_device`).
"""
from __future__ import annotations

import atexit
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from ..seeds import DATA_PARALLEL_RANK, derived_generator


def backend_for(device: torch.device) -> str:
    """The collective backend for gradients on `device`: nccl for CUDA, gloo otherwise."""
    return "nccl" if device.type == "cuda" else "gloo"


@dataclass
class Share:
    """This process's part of a data-parallel run: rank `rank` of `world_size`; `size`,
    the number of environments it flies in the current iteration (set by `claim`)."""
    rank: int
    world_size: int
    size: int = 0
    device: torch.device = torch.device("cpu")
    """Where the collectives' tensors live (NCCL takes CUDA tensors only)."""

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def bounds(self, batch_size: int, group_size: int = 1) -> tuple[int, int]:
        """[lo, hi): this rank's environments among the iteration's `batch_size`, whole
        groups of `group_size`."""
        groups = batch_size // group_size
        return (group_size * (self.rank * groups // self.world_size),
                group_size * ((self.rank + 1) * groups // self.world_size))

    def weight(self, batch_size: int) -> float:
        """n_r / B: this rank's share of the current iteration's environments."""
        return self.size / batch_size

    def claim(self, batch_size: int, group_size: int, iteration: int) -> tuple[int, int]:
        """This rank's environments [lo, hi) of `iteration` (`bounds`), which it then flies
        (`size`); ValueError if whole groups leave it none."""
        lo, hi = self.bounds(batch_size, group_size)
        if hi == lo:
            raise ValueError(f"iteration {iteration}: {batch_size // group_size} groups of {group_size} drones "
                             f"leave rank {self.rank} of {self.world_size} without one (raise batch_size or use "
                             f"fewer ranks)")
        self.size = hi - lo
        return lo, hi

    def own_draws(self, generator: torch.Generator, env_seed: int) -> tuple[torch.Generator, int]:
        """(generator, environment seed) for this rank's dynamics, time steps and depth
        noise: rank 0 keeps the single process's, rank r > 0 derives its own from
        (env_seed, r)."""
        if self.is_main:
            return generator, env_seed
        generator = derived_generator(DATA_PARALLEL_RANK, env_seed, self.rank)
        return generator, int(torch.randint(0, 2**62, (1,), generator=generator))

    def all_reduce_gradients(self, policy, batch_size: int) -> None:
        """Replace every parameter's gradient by sum_r (n_r / B) g_r over the ranks (one
        flat all-reduce; a parameter without a gradient counts as zero)."""
        params = [p for p in policy.parameters() if p.requires_grad]
        flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params])
        flat.mul_(self.weight(batch_size))
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        offset = 0
        for p in params:
            p.grad = flat[offset:offset + p.numel()].view_as(p)
            offset += p.numel()

    def mean_metrics(self, metrics: dict, batch_size: int) -> dict:
        """The ranks' metrics as one run's: means over all B environments (each rank's
        weighted by its share), `max_speed` the maximum; `grad_norm` is already global."""
        keys = sorted(k for k in metrics if k not in ("max_speed", "grad_norm"))
        values = torch.tensor([metrics[k] for k in keys], dtype=torch.float64,
                              device=self.device) * self.weight(batch_size)
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        out = dict(metrics)
        out.update(zip(keys, values.tolist(), strict=True))
        if "max_speed" in metrics:
            top = torch.tensor([metrics["max_speed"]], dtype=torch.float64, device=self.device)
            dist.all_reduce(top, op=dist.ReduceOp.MAX)
            out["max_speed"] = top.item()
        return out

    def agreed_signal(self, signals) -> int | None:
        """The stop signal any rank has received (the same answer on every rank; it is
        also recorded in `signals`), or None."""
        signum = torch.tensor([signals.signum or 0], dtype=torch.int64, device=self.device)
        dist.all_reduce(signum, op=dist.ReduceOp.MAX)
        if signum.item() == 0:
            return None
        signals.signum = signals.signum or int(signum.item())
        return int(signum.item())


def setup(cfg, device: torch.device | None = None) -> Share | None:
    """This process's Share when it runs as one of several ranks (torchrun's WORLD_SIZE > 1,
    or a process group initialised by the caller), else None. Initialises the default
    process group from torchrun's variables (env://) when none is, with the backend of
    `device` (default the CPU: gloo; CUDA: NCCL, each rank on the GPU that
    `policies.device.use_device` gave it); ValueError if the iteration's environments
    cannot give every rank at least one."""
    device = torch.device("cpu") if device is None else torch.device(device)
    if dist.is_available() and dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
    elif int(os.environ.get("WORLD_SIZE", "1")) > 1:
        if not dist.is_available():
            raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
        if device.type == "cuda":
            torch.cuda.set_device(0)  # the rank's own GPU, the only one it sees
        dist.init_process_group(backend_for(device), init_method="env://")
        global _OWN_GROUP
        _OWN_GROUP = True
        atexit.register(_destroy_own_group)   # runs that end by an exception
        rank, world = dist.get_rank(), dist.get_world_size()
    else:
        return None
    if world == 1:
        return None
    groups = cfg.batch_size // max(cfg.group_sizes)
    if groups < world:
        raise ValueError(f"batch_size {cfg.batch_size} in groups of up to {max(cfg.group_sizes)} gives some of the "
                         f"{world} ranks no environment (it needs at least one group per rank)")
    return Share(rank, world, device=device)


_OWN_GROUP = False
"""Whether `setup` initialised the default process group (then this module destroys it)."""


def _destroy_own_group() -> None:
    if _OWN_GROUP and dist.is_initialized():
        dist.destroy_process_group()


def finish(share: Share | None) -> None:
    """The ranks of a finished run leave together: a barrier (rank 0 may still be writing
    its checkpoint), then the process group that `setup` made is destroyed while the
    interpreter is whole. Left to interpreter exit, about one run in four aborted in a
    gloo thread ("terminate called without an active exception", SIGABRT)."""
    if share is None:
        return
    dist.barrier()
    _destroy_own_group()


def load_shared(load, share: Share | None) -> dict:
    """`load()` (a checkpoint loader that raises ValueError on a bad file); with several
    ranks, rank 0 alone calls it and sends the checkpoint (or its error) to the others."""
    if share is None:
        return load()
    box = [None]
    if share.is_main:
        try:
            box[0] = load()
        except ValueError as exc:
            box[0] = str(exc)
    dist.broadcast_object_list(box, src=0)
    if isinstance(box[0], str):
        raise ValueError(box[0])
    return box[0]
