"""Every seed that a run or an evaluation derives from its own, in one place: the one
bound on a seed (`MAX_SEED`) and one mixer (`derive_seed`) over named streams, one per
use, so that each constant is written once and no two uses share a generator by chance.

A stream's seed is  (seed x multiplier + offset + sum_i index_i x stride_i) mod 2**63,
the range of `torch.Generator.manual_seed`. The constants are those the shipped runs and
evaluations were drawn with: writing them here changed no episode and no weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

MAX_SEED = 2**40
"""Largest seed a run or an evaluation takes (`TrainConfig.seed`, every `--seed`): the
streams multiply it by constants below 2**22, which keeps every derived seed below 2**63
without the modulo (a rank's stream alone wraps, as its base is a drawn 62-bit seed)."""
SEED_MODULUS = 2**63


@dataclass(frozen=True)
class SeedStream:
    """One use of a seed: its name, the multiplier of the base seed, a constant offset
    and one stride per index (an iteration, a task number, a speed in mm/s, a rank)."""
    name: str
    multiplier: int = 1
    offset: int = 0
    strides: tuple[int, ...] = ()


POLICY_WEIGHTS = SeedStream("policy weights")
"""A BPTT run's initial weights (`policies.network.init_weights`): the run's seed itself."""
TRAINING_ITERATION = SeedStream("training iteration", multiplier=1_000_003, strides=(1,))
"""Iteration i's scenes, starts, dynamics and noise: seed x 1 000 003 + i."""
DATA_PARALLEL_RANK = SeedStream("data-parallel rank", multiplier=1_000_033, strides=(1,))
"""Rank r > 0 of a data-parallel run: its environments' seed x 1 000 033 + r."""
PPO_RESUME = SeedStream("PPO resume", strides=(1_000_003,))
"""A PPO run resumed at iteration i starts fresh episodes from seed + 1 000 003 i (SB3
keeps no episode in flight across a save)."""
EVALUATION_TASK = SeedStream("evaluation task", multiplier=7919, strides=(104_729, 1))
"""The episodes of evaluation task (family or swarm task) number n at a speed of s mm/s:
seed x 7919 + n x 104 729 + s."""
SCENE_FILE = SeedStream("scene file", strides=(1,))
"""The start perturbations of a scene file's episodes at s mm/s: seed + s."""
VELOCITY_DRIFT = SeedStream("velocity drift", offset=2**41)
"""The drifting velocity estimate of `eval --velocity-input drift`: seed + 2**41, above
every other stream's seed of a small base seed."""
HELD_OUT_SCENES = SeedStream("held-out scenes", offset=7_777_777)
"""`compare`'s evaluation scenes: seed + 7 777 777."""

EXPLORATION_PUSH = SeedStream("exploration push", multiplier=1_000_003, offset=2**42, strides=(1,))
"""Iteration i's exploration pushes (`--explore-push-std`): seed x 1 000 003 + 2**42 + i,
apart from the iteration's own stream, so that a run with pushes flies the episodes of
the run without them."""

STREAMS = (POLICY_WEIGHTS, TRAINING_ITERATION, DATA_PARALLEL_RANK, PPO_RESUME, EVALUATION_TASK, SCENE_FILE,
           VELOCITY_DRIFT, HELD_OUT_SCENES, EXPLORATION_PUSH)


def derive_seed(stream: SeedStream, seed: int, *indices: int) -> int:
    """The seed of `stream` for the base `seed` and the stream's indices (module
    docstring). ValueError on a wrong number of indices or a non-integer."""
    if len(indices) != len(stream.strides):
        raise ValueError(f"the {stream.name} stream takes {len(stream.strides)} indices, got {len(indices)}")
    for value in (seed, *indices):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"the {stream.name} stream's seed and indices are integers, got {value!r}")
    mixed = seed * stream.multiplier + stream.offset + sum(i * s for i, s in zip(indices, stream.strides, strict=True))
    return mixed % SEED_MODULUS


def derived_generator(stream: SeedStream, seed: int, *indices: int) -> torch.Generator:
    """A CPU generator seeded with `derive_seed(stream, seed, *indices)`."""
    return torch.Generator().manual_seed(derive_seed(stream, seed, *indices))
