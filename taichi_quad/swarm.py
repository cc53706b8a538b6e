"""Swarms without communication: environments in groups that share one scene and see
each other (paper, Results B; the published code draws 4 or 8 drones per group).

B environments form B / G groups of G consecutive environments: drones b and i are in
one group when b // G == i // G. Every drone of a group flies in the group's one scene
(a scene batch of B / G, scene g for group g; a batch of 1 is shared by all) and meets
the other G - 1 drones of its group as obstacles: a flattened ellipsoid (a spheroid)
centred on each drone's position,

    ((x - c_x)^2 + (y - c_y)^2) / r^2 + (z - c_z)^2 / (h r)^2 = 1,   semi-axes (r, r, h r),

in its depth image (`render_depth(..., swarm=)`) and in its obstacle distance
(`obstacle_distance(..., swarm=)`, with the gradient to both drones' positions, or, with
`other_drone_gradient=False` as in the published code, to the drone's own only). The
published code draws G in {4, 8} and r ~ U(0.1, 0.15) once per iteration; its ray and
distance kernels use the quadric x^2 + y^2 + 4 z^2 = r^2, i.e. h = 1/2 ("squashed 4x"
is the factor on z^2), with r fixed at 0.15 (the drawn r is passed but unused there).
No drone receives another's state: a drone knows the others only through its camera.
Drones of other groups are invisible to it. G = 1 is the single-agent case.

`group_scenes` draws the training episodes of a swarm: one training scene per group
and a start and goal per drone (the code's 8 crossing patterns, drone b taking pattern
b mod 8: a group of 8 flies all of them, 4 in each direction).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

DRONE_RADIUS_RANGE = (0.1, 0.15)
"""r of a drone seen by the others, drawn per iteration from U(low, high) (m; published code)."""
DRONE_HEIGHT_RATIO = 0.5
"""h, the drone ellipsoid's vertical semi-axis over its radius (published code: the
quadric x^2 + y^2 + 4 z^2 = r^2)."""
GROUP_SIZES = (4, 8)
"""Drones per group, one of these drawn per iteration (published code)."""
MAX_GROUP_SIZE = 64
"""Largest group a kernel accepts (each drone loops over its group)."""


@dataclass(frozen=True)
class Swarm:
    """How the environments of a batch form groups: `group_size` G consecutive
    environments share a scene and see each other as spheroids of radius `radius` (m)
    and vertical semi-axis `height_ratio` x radius. `other_drone_gradient`: the distance
    from drone b to drone i's spheroid is differentiated in both positions (exact; an
    avoidance loss pushes both apart); False: in b's own position only, i's is held
    fixed (the published code)."""
    group_size: int = 1
    radius: float = DRONE_RADIUS_RANGE[1]
    height_ratio: float = DRONE_HEIGHT_RATIO
    other_drone_gradient: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.group_size, bool) or not isinstance(self.group_size, int):
            raise ValueError(f"Swarm.group_size must be an integer, got {self.group_size!r}")
        if not 1 <= self.group_size <= MAX_GROUP_SIZE:
            raise ValueError(f"Swarm.group_size = {self.group_size}: must be in [1, {MAX_GROUP_SIZE}]")
        for name, high in (("radius", 10.0), ("height_ratio", 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"Swarm.{name} must be a finite number, got {value!r}")
            if not 0 < value <= high:
                raise ValueError(f"Swarm.{name} = {value}: must be in (0, {high:g}]")
        if not isinstance(self.other_drone_gradient, bool):
            raise ValueError(f"Swarm.other_drone_gradient must be a bool, got {self.other_drone_gradient!r}")

    def check_batch(self, batch_size: int, scene_batch: int | None = None) -> None:
        """ValueError unless B is a multiple of G and the scene batch is 1, B / G or (for
        G = 1) B."""
        G = self.group_size
        if batch_size % G:
            raise ValueError(f"batch size {batch_size} is not a multiple of the swarm's group size {G}")
        if scene_batch is not None and scene_batch not in (1, batch_size // G):
            raise ValueError(f"scene batch size {scene_batch} matches neither 1 nor B / G = {batch_size // G} "
                             f"(B = {batch_size}, groups of {G})")

    def scenes(self, batch_size: int, generator: torch.Generator, **scene_options):
        """`random_scenes`' signature and returns for B drones in groups of G:
        `group_scenes(B / G, G, ...)`."""
        self.check_batch(batch_size)
        return group_scenes(batch_size // self.group_size, self.group_size, generator, **scene_options)

    def kernel_args(self) -> tuple[int, float, float]:
        """(G, r, h) as the kernels take them."""
        return int(self.group_size), float(self.radius), float(self.height_ratio)


SINGLE = Swarm()
"""Groups of one: every drone alone in its scene."""


def draw_swarm(group_sizes: tuple, radius_range: tuple, height_ratio: float,
               generator: torch.Generator, other_drone_gradient: bool = True) -> Swarm | None:
    """One iteration's swarm: G drawn with equal probability from `group_sizes` (a pair;
    (1, 1) or any pair of ones: the single-agent case, None, drawing nothing), r ~
    U(radius_range)."""
    if all(g == 1 for g in group_sizes):
        return None
    pick = int(torch.randint(0, len(group_sizes), (1,), generator=generator))
    low, high = radius_range
    radius = low + (high - low) * float(torch.rand(1, generator=generator, dtype=torch.float64))
    return Swarm(group_size=int(group_sizes[pick]), radius=radius, height_ratio=float(height_ratio),
                 other_drone_gradient=bool(other_drone_gradient))


def group_scenes(num_groups: int, group_size: int, generator: torch.Generator, dtype=torch.float32,
                 **scene_options):
    """Training episodes of num_groups x group_size drones: B / G scenes of
    `random_scenes(group_size=G)` (its options `scene_options`), each shared by a group
    with one maximum speed, lateral factor and yaw; drone b's start and goal are
    pattern b mod 8 of the code's patterns (`training_scenes.code_start_goal`), with its
    own height and jitter. Obstacles within CODE_START_GOAL_CLEARANCE of any start or goal
    of the group are emptied. Returns (scene [B / G], start [B, 3], goal [B, 3],
    max_speed [B])."""
    from .training_scenes import random_scenes

    return random_scenes(int(num_groups), generator, dtype=dtype, group_size=int(group_size), **scene_options)


def group_of(batch_size: int, swarm: Swarm | None) -> torch.Tensor:
    """[B] the group index b // G of every environment."""
    G = 1 if swarm is None else swarm.group_size
    return torch.arange(batch_size) // G


def pairwise_distances(p: torch.Tensor, group_size: int) -> torch.Tensor:
    """[..., B, G] centre distances |p_b - p_i| from each drone b to the G drones of its
    group (column j: drone (b // G) G + j; its own column is +inf). p [..., B, 3]."""
    B = p.shape[-2]
    G = int(group_size)
    grouped = p.reshape(*p.shape[:-2], B // G, G, 3)
    d = (grouped[..., :, None, :] - grouped[..., None, :, :]).norm(dim=-1)      # [..., B/G, G, G]
    d = d + torch.diag(torch.full((G,), math.inf, dtype=p.dtype, device=p.device))
    return d.reshape(*p.shape[:-2], B, G)
