"""The evaluation protocol (paper, Results D) in one place: what counts as a collision
and as arriving, how long an episode may fly, and which episodes a scene family flies at
a target speed. The evaluator, the swarm tasks (whose goal radius is their own), the
odometry comparison, the video, the figures and `compare` read it.

An episode's draws come from a generator seeded by the evaluation seed, the family's
position in the run's list of families and the target speed (`family_generator`), so
every speed and every run flies the same episodes of a family listed in the same place.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..bptt.config import TrainConfig

FAMILY_SEED_STRIDE = 7919
"""The family generator's seed: seed x this + index x FAMILY_INDEX_STRIDE + speed in mm/s."""
FAMILY_INDEX_STRIDE = 104729


@dataclass(frozen=True)
class EvalProtocol:
    """When an evaluation episode has collided, arrived or run out of time."""
    collision_radius: float = TrainConfig.collision_radius
    """A drone collides when its centre comes closer than this to an obstacle surface (m);
    the training's success metric counts the same."""
    goal_radius: float = 5.0
    """A drone arrives when it comes within this of its goal (m)."""
    time_limit: float | None = None
    """The episode's time limit (s); None: twice the straight-line flight time at the
    target speed, plus 5 s."""

    def steps(self, start: torch.Tensor, goal: torch.Tensor, speed: float, dt: float) -> int:
        """Control steps of a batch of episodes from `start` to `goal` [B, 3] at `speed`:
        the time limit (of the farthest goal when there is none) over the period `dt`,
        at least 2."""
        limit = self.time_limit
        if limit is None:
            limit = 2.0 * (goal - start).norm(dim=1).max().item() / speed + 5.0
        return max(2, int(math.ceil(limit / dt)))


PROTOCOL = EvalProtocol()
"""The published protocol: the defaults of every evaluation."""


def family_generator(seed: int, index: int, speed: float) -> torch.Generator:
    """The generator of the episodes of the `index`-th family of a run at `speed`."""
    return torch.Generator().manual_seed(seed * FAMILY_SEED_STRIDE + index * FAMILY_INDEX_STRIDE
                                         + int(round(speed * 1000)))


def scene_file_generator(seed: int, speed: float) -> torch.Generator:
    """The generator of the start perturbations of a scene file's episodes at `speed`."""
    return torch.Generator().manual_seed(seed + int(round(speed * 1000)))
