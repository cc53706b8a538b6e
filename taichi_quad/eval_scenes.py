"""Evaluation scene families: scenes that differ from the training distribution on
purpose (forest, urban, dynamic, gate), "random" (the training distribution), "fig5"
(the paper's odometry-free test site) and "walls" (one wall across the line, as wide as
asked: the wall curriculum's scenes). The registry `SCENE_FAMILIES` is the one list of
family names; `EVALUATION_FAMILIES`, the README's evaluation protocol, is all but fig5
and walls."""
from __future__ import annotations

import dataclasses
import math

import torch

from .scene import Scene, TensorOrFloat
from .training_scenes import (
    CEILING_Z,
    CORRIDOR_HALF_WIDTH,
    GATE_SIZE,
    GROUND_Z,
    NUM_BOXES,
    NUM_CYLINDERS,
    NUM_SPHERES,
    OBSTACLE_TOP_Z,
    ROOF_PROBABILITY,
    START_CLEARANCE,
    START_Z,
    _corridor_xy,
    _start_goal,
    _uniform,
    corridor_length,
    draw_max_speed,
    gate_wall_boxes,
    random_scenes,
)

FOREST_TRUNKS = 45
FOREST_TRUNK_RADIUS = (0.1, 0.3)
FOREST_HALF_WIDTH = 6.0
FOREST_BRANCHES = 30
FOREST_BRANCH_RADIUS = (0.2, 0.35)
FOREST_BRANCH_Z = (-0.6, 1.0)
URBAN_BUILDINGS = 12
URBAN_BUILDING_HALF_XY = (0.8, 2.0)
URBAN_BUILDING_HALF_Z = (2.0, 5.0)
URBAN_POLES = 20
URBAN_POLE_RADIUS = (0.05, 0.12)
URBAN_BARS = 6
URBAN_BAR_RADIUS = (0.05, 0.15)
URBAN_BAR_Z = (0.8, 2.0)
DYNAMIC_MOVERS = 10
DYNAMIC_MOVER_RADIUS = (0.3, 0.6)
DYNAMIC_MOVER_SPEED = (0.5, 1.5)
DYNAMIC_CROSSING_TIME = (0.3, 1.0)
"""A mover crosses the start-goal line at this fraction of the nominal flight time
distance / v_max."""
FIG5_RUN_UP = 20.0
"""Open ground (m) from the start to the obstacles: room to reach 10 m/s."""
FIG5_BAND = 15.0
"""Depth (m) of the band of trunks and blocks."""
FIG5_BEHIND = 10.0
"""From the band's far edge to the goal (m): the area behind the obstacles."""
FIG5_HALF_WIDTH = 6.0
"""Half-width (m) of the site, obstacles and all; a drone farther than this from the
start-goal line has left it (`policies.evaluation.odometry.reached_behind`)."""
FIG5_TRUNKS = 16
FIG5_TRUNK_RADIUS = (0.15, 0.35)
FIG5_BLOCKS = 6
FIG5_BLOCK_HALF_XY = (0.4, 0.9)
FIG5_BLOCK_HALF_Z = (1.0, 2.0)
FIG5_START_Y = (-1.0, 1.0)
WALLS_HALF_WIDTH = (1.0, 10.0)
"""Half-width (m) of the "walls" family's wall, drawn uniformly: 2 m (a sideways step
clears it) to 20 m across (at 4 m from it the camera's view, tan(fov_x / 2) = 0.82,
spans 6.6 m)."""
WALLS_HALF_WIDTH_LIMITS = (0.5, 30.0)
"""What `scene_family("walls", wall_half_width=(low, high))` accepts (m)."""
WALLS_HALF_DEPTH = (0.2, 1.0)
WALLS_INSIDE = 0.3
"""The start-goal line meets the wall at least this far (m) inside its nearer edge."""
WALLS_AT = (0.3, 0.6)
"""The wall stands at this fraction of the corridor."""


def _forest(B, g, v_max, dtype):
    """Dense vertical trunks (45 in 8 m x 12 m, r 0.1-0.3: twice the training density)
    and low branches (30 spheres hugging the trunks at z -0.6..1.0); no boxes, no roof."""
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    x = x0 + length[:, None] * torch.rand(B, FOREST_TRUNKS, generator=g, dtype=torch.float64)
    y = _uniform(g, (B, FOREST_TRUNKS), -FOREST_HALF_WIDTH, FOREST_HALF_WIDTH)
    trunk_r = _uniform(g, (B, FOREST_TRUNKS), *FOREST_TRUNK_RADIUS)
    cylinders = torch.stack([x, y, trunk_r], -1)
    host = torch.randint(0, FOREST_TRUNKS, (B, FOREST_BRANCHES), generator=g)
    r = _uniform(g, (B, FOREST_BRANCHES), *FOREST_BRANCH_RADIUS)
    angle = _uniform(g, (B, FOREST_BRANCHES), -math.pi, math.pi)
    offset = trunk_r.gather(1, host) + 0.5 * r
    bx = x.gather(1, host) + offset * torch.cos(angle)
    by = y.gather(1, host) + offset * torch.sin(angle)
    spheres = torch.stack([bx, by, _uniform(g, (B, FOREST_BRANCHES), *FOREST_BRANCH_Z), r], -1)
    # Branches may hang out of the corridor towards the start: keep the clearance.
    gap = (spheres[..., :3] - start[:, None]).norm(dim=-1) - r
    spheres[..., 3] = torch.where(gap < START_CLEARANCE, torch.zeros_like(r), r)
    scene = Scene.create(spheres=spheres, cylinders=cylinders, ground_z=GROUND_Z, start=start,
                         goal=goal, name="forest", batch_size=B, dtype=dtype)
    return scene, start, goal


def _urban(B, g, v_max, dtype):
    """Large box buildings standing on the ground (half extents 0.8-2 m, 4-10 m tall),
    thin poles (r 0.05-0.12) and overhead bars (horizontal cylinders at z 0.8-2):
    obstacles far larger and far thinner than in training."""
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    half_xy = _uniform(g, (B, URBAN_BUILDINGS, 2), *URBAN_BUILDING_HALF_XY)
    half_z = _uniform(g, (B, URBAN_BUILDINGS, 1), *URBAN_BUILDING_HALF_Z)
    x = START_CLEARANCE + half_xy[..., 0] + length[:, None] * torch.rand(B, URBAN_BUILDINGS, generator=g,
                                                                        dtype=torch.float64)
    y = _uniform(g, (B, URBAN_BUILDINGS), -CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_WIDTH)
    boxes = torch.cat([torch.stack([x, y], -1), GROUND_Z + half_z, half_xy, half_z], -1)
    # The goal must stay clear: drop buildings within the clearance of it.
    lo, hi = boxes[..., :3] - boxes[..., 3:], boxes[..., :3] + boxes[..., 3:]
    goal_gap = (goal[:, None] - goal[:, None].clamp(lo, hi)).norm(dim=-1)
    boxes[..., 3:][goal_gap < START_CLEARANCE] = 0.0
    x, y = _corridor_xy(g, B, URBAN_POLES, x0, length)
    cylinders = torch.stack([x, y, _uniform(g, (B, URBAN_POLES), *URBAN_POLE_RADIUS)], -1)
    x, _ = _corridor_xy(g, B, URBAN_BARS, x0, length)
    cylinders_h = torch.stack([x, _uniform(g, (B, URBAN_BARS), *URBAN_BAR_Z),
                               _uniform(g, (B, URBAN_BARS), *URBAN_BAR_RADIUS)], -1)
    scene = Scene.create(boxes=boxes, cylinders=cylinders, cylinders_h=cylinders_h, ground_z=GROUND_Z,
                         start=start, goal=goal, name="urban", batch_size=B, dtype=dtype)
    return scene, start, goal


def _dynamic(B, g, v_max, dtype):
    """Half the legacy training obstacles, static, plus 10 moving spheres (r 0.3-0.6) that
    cross the start-goal line sideways (along +-y at 0.5-1.5 m/s) at 30-100 % of the
    nominal flight time: the path is blocked at times, not places. Needs
    `Scene.advance(dt)` every step."""
    static, start, goal, _ = random_scenes(B, g, max_speed=v_max, distribution="legacy",
                                           num_spheres=NUM_SPHERES // 2,
                                           num_boxes=NUM_BOXES // 2, num_cylinders=NUM_CYLINDERS // 2,
                                           dtype=torch.float64)
    start, goal = start.double(), goal.double()
    flight_time = (goal - start).norm(dim=1) / v_max
    frac = _uniform(g, (B, DYNAMIC_MOVERS), 0.2, 0.9)
    crossing = start[:, None] + frac[..., None] * (goal - start)[:, None]
    t_cross = flight_time[:, None] * _uniform(g, (B, DYNAMIC_MOVERS), *DYNAMIC_CROSSING_TIME)
    direction = torch.where(torch.rand(B, DYNAMIC_MOVERS, generator=g) < 0.5, -1.0, 1.0).double()
    speed = direction * _uniform(g, (B, DYNAMIC_MOVERS), *DYNAMIC_MOVER_SPEED)
    velocity = torch.zeros(B, DYNAMIC_MOVERS, 3, dtype=torch.float64)
    velocity[..., 1] = speed
    centre = crossing - velocity * t_cross[..., None]
    movers = torch.cat([centre, _uniform(g, (B, DYNAMIC_MOVERS, 1), *DYNAMIC_MOVER_RADIUS)], -1)
    spheres = torch.cat([static.spheres, movers], dim=1)
    velocities = torch.cat([static.sphere_velocities, velocity], dim=1)
    scene = dataclasses.replace(static, spheres=spheres, sphere_velocities=velocities, name="dynamic").to(dtype)
    return scene, start, goal


def _gate(B, g, v_max, dtype):
    """One wall across the corridor (y -9..9, ground to roof or 3 m) with a single
    square opening of 1-1.5 m on the start-goal line, nothing else: everything but one
    hole is blocked, unlike the scattered training obstacles."""
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    has_roof = torch.rand(B, generator=g, dtype=torch.float64) < ROOF_PROBABILITY
    ceiling = torch.where(has_roof, _uniform(g, (B,), *CEILING_Z), torch.full((B,), math.inf, dtype=torch.float64))
    top = torch.where(has_roof, ceiling, torch.full((B,), OBSTACLE_TOP_Z, dtype=torch.float64))
    wall_x = x0 + length * _uniform(g, (B,), 0.3, 0.7)
    frac = (wall_x - start[:, 0]) / (goal[:, 0] - start[:, 0])
    centre = start + frac[:, None] * (goal - start)
    side = _uniform(g, (B,), *GATE_SIZE)
    boxes = gate_wall_boxes(wall_x, centre[:, 1], centre[:, 2], side, GROUND_Z, top)
    scene = Scene.create(boxes=boxes, ground_z=GROUND_Z, ceiling_z=ceiling, start=start, goal=goal,
                         name="gate", batch_size=B, dtype=dtype)
    return scene, start, goal


def _walls(B, g, v_max, dtype, half_width=WALLS_HALF_WIDTH):
    """One building across the start-goal line, standing on the ground (4-10 m tall,
    0.4-2 m deep), of half-width U(`half_width`) m, placed so that the line meets it
    between `WALLS_INSIDE` of its nearer edge and its middle; nothing else. The draws do
    not depend on `half_width` (the wall curriculum changes only the width)."""
    low, high = half_width
    if not WALLS_HALF_WIDTH_LIMITS[0] <= low <= high <= WALLS_HALF_WIDTH_LIMITS[1]:
        raise ValueError(f"walls: wall_half_width = ({low:g}, {high:g}) m, needs "
                         f"{WALLS_HALF_WIDTH_LIMITS[0]:g} <= low <= high <= {WALLS_HALF_WIDTH_LIMITS[1]:g}")
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    half_y = low + (high - low) * torch.rand(B, generator=g, dtype=torch.float64)
    half_x = _uniform(g, (B,), *WALLS_HALF_DEPTH)
    half_z = _uniform(g, (B,), *URBAN_BUILDING_HALF_Z)
    wall_x = x0 + length * _uniform(g, (B,), *WALLS_AT)
    line_y = start[:, 1] + (wall_x - start[:, 0]) / (goal[:, 0] - start[:, 0]) * (goal[:, 1] - start[:, 1])
    # The line meets the wall at an offset u in [-(h - inside), h - inside] from its middle.
    offset = _uniform(g, (B,), -1.0, 1.0) * (half_y - WALLS_INSIDE)
    boxes = torch.stack([wall_x, line_y - offset, GROUND_Z + half_z, half_x, half_y, half_z], -1)[:, None]
    scene = Scene.create(boxes=boxes, ground_z=GROUND_Z, start=start, goal=goal, name="walls",
                         batch_size=B, dtype=dtype)
    return scene, start, goal


def _fig5(B, g, v_max, dtype):
    """The paper's Fig. 5 site ("a relatively open area at the front designed to enable
    the drone to achieve high speeds, along with obstacles of cubes and trees at the
    rear"): 20 m of open ground, then a 15 m band 12 m wide of 16 trunks (r 0.15-0.35)
    and 6 blocks standing on the ground (half extents 0.4-0.9 m, 2-4 m tall), the goal
    10 m behind it; the same site at every speed (the corridors of the other families
    lengthen with it)."""
    start = torch.stack([torch.zeros(B, dtype=torch.float64), _uniform(g, (B,), *FIG5_START_Y),
                         _uniform(g, (B,), *START_Z)], dim=1)
    goal = torch.stack([torch.full((B,), FIG5_RUN_UP + FIG5_BAND + FIG5_BEHIND, dtype=torch.float64),
                        _uniform(g, (B,), *FIG5_START_Y), _uniform(g, (B,), *START_Z)], dim=1)
    x = FIG5_RUN_UP + FIG5_BAND * torch.rand(B, FIG5_TRUNKS, generator=g, dtype=torch.float64)
    y = _uniform(g, (B, FIG5_TRUNKS), -FIG5_HALF_WIDTH, FIG5_HALF_WIDTH)
    cylinders = torch.stack([x, y, _uniform(g, (B, FIG5_TRUNKS), *FIG5_TRUNK_RADIUS)], -1)
    half_xy = _uniform(g, (B, FIG5_BLOCKS, 2), *FIG5_BLOCK_HALF_XY)
    half_z = _uniform(g, (B, FIG5_BLOCKS, 1), *FIG5_BLOCK_HALF_Z)
    bx = FIG5_RUN_UP + half_xy[..., 0] + (FIG5_BAND - 2 * half_xy[..., 0]) * torch.rand(
        B, FIG5_BLOCKS, generator=g, dtype=torch.float64)
    by = _uniform(g, (B, FIG5_BLOCKS), -FIG5_HALF_WIDTH, FIG5_HALF_WIDTH)
    boxes = torch.cat([torch.stack([bx, by], -1), GROUND_Z + half_z, half_xy, half_z], -1)
    scene = Scene.create(boxes=boxes, cylinders=cylinders, ground_z=GROUND_Z, start=start, goal=goal,
                         name="fig5", batch_size=B, dtype=dtype)
    return scene, start, goal


def _random_family(B, g, v_max, dtype):
    """The training distribution (`random_scenes`' defaults)."""
    scene, start, goal, _ = random_scenes(B, g, max_speed=v_max, dtype=dtype)
    return scene, start, goal


SCENE_FAMILIES = {"random": _random_family, "forest": _forest, "urban": _urban,
                  "dynamic": _dynamic, "gate": _gate, "fig5": _fig5, "walls": _walls}
"""Family name -> generator (B, generator, v_max [B], dtype) -> (scene, start, goal).
The one list of family names: the CLI and the evaluator read it via `scene_family_names`."""
EVALUATION_FAMILIES = ("random", "forest", "urban", "dynamic", "gate")
"""`taichi-quad eval`'s default families (the README's protocol, the shipped tables);
fig5 is `odometry-compare`'s site, walls the wall curriculum's."""


def scene_family_names() -> tuple[str, ...]:
    """The evaluation families' names, in registry order ("random" first)."""
    return tuple(SCENE_FAMILIES)


def scene_family(name: str, batch_size: int, generator: torch.Generator | None = None,
                 max_speed: TensorOrFloat | None = None, speed_multiplier: float = 1.0,
                 dtype: torch.dtype = torch.float32, wall_half_width: tuple[float, float] | None = None):
    """B evaluation scenes of family `name` (see SCENE_FAMILIES; each generator's
    docstring says how it differs from training). Returns the same as `random_scenes`:
    (scene, start [B, 3], goal [B, 3], max_speed [B]). Deterministic given the generator.
    `wall_half_width` (walls only): (low, high), its walls' half-widths ~ U(low, high) m,
    default `WALLS_HALF_WIDTH`; (h, h) makes every wall 2 h wide."""
    if name not in SCENE_FAMILIES:
        raise ValueError(f"unknown scene family {name!r}; known: {sorted(SCENE_FAMILIES)}")
    if wall_half_width is not None and name != "walls":
        raise ValueError(f"wall_half_width is the walls family's; family {name!r} has no such option")
    options = {} if wall_half_width is None else {"half_width": tuple(map(float, wall_half_width))}
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    v_max = draw_max_speed(batch_size, g, max_speed, speed_multiplier)
    scene, start, goal = SCENE_FAMILIES[name](batch_size, g, v_max, dtype, **options)
    return scene.to(dtype), start.to(dtype), goal.to(dtype), v_max.to(dtype)
