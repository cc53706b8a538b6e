"""The evaluation protocol (paper, Results D) in one place: what counts as a collision
and as arriving, how long an episode may fly, and which episodes a scene family flies at
a target speed. The evaluator, the swarm tasks (whose goal radius is their own), the
odometry comparison, the video, the figures and `compare` read it.

An episode's draws come from a generator seeded by the evaluation seed, the family's
name and the target speed (`family_generator`), so every run flies the same episodes of
a family at a speed whichever other families it flies: `eval --scenes urban` and the
urban rows of `eval --scenes forest,urban` are the same episodes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from taichi_quad.eval_scenes import SCENE_FAMILIES

from ..config import TrainConfig
from ..seeds import EVALUATION_TASK, SCENE_FILE, derived_generator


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


def family_number(name: str) -> int:
    """A scene family's fixed number: its place in the registry
    (`taichi_quad.eval_scenes.SCENE_FAMILIES`: random 0, forest 1, urban 2, dynamic 3,
    gate 4, fig5 5; a new family is appended, so no family's episodes change). The
    default families in their default order keep the episodes that the shipped
    evaluations flew when the position in `--scenes` seeded them."""
    families = list(SCENE_FAMILIES)
    if name not in families:
        raise ValueError(f"unknown scene family {name!r}; one of {', '.join(families)}")
    return families.index(name)


def family_generator(seed: int, family: str, speed: float) -> torch.Generator:
    """The generator of the episodes of the scene family named `family` at `speed`."""
    return numbered_generator(seed, family_number(family), speed)


def numbered_generator(seed: int, number: int, speed: float) -> torch.Generator:
    """The generator of the episodes of task `number` at `speed` (a family's number, or a
    swarm task's place in `policies.evaluation.swarm.TASKS`)."""
    return derived_generator(EVALUATION_TASK, seed, number, int(round(speed * 1000)))


def scene_file_generator(seed: int, speed: float) -> torch.Generator:
    """The generator of the start perturbations of a scene file's episodes at `speed`."""
    return derived_generator(SCENE_FILE, seed, int(round(speed * 1000)))
