"""The training distribution: `random_scenes`, the published code's distribution
(default) and this project's earlier one ("legacy"), and their helpers (corridor,
start/goal, gate walls, yaw rotation, scaffold)."""
from __future__ import annotations

import math

import torch

from .scene import Scene, TensorOrFloat, _per_env

NUM_SPHERES = 30
NUM_BOXES = 30
NUM_CYLINDERS = 30
NUM_CYLINDERS_H = 2
SPHERE_RADIUS = (0.4, 0.6)
BOX_HALF_SIZE = (0.2, 0.3)
CYLINDER_RADIUS = (0.05, 0.4)
GROUND_Z = -1.0
START_Z = (-0.5, 0.5)
START_GOAL_Y = (-3.0, 3.0)
CEILING_Z = (2.0, 3.0)
"""Roof height when a scene has one (half of them)."""
OBSTACLE_TOP_Z = 3.0
"""Obstacle centres are drawn in z in [GROUND_Z, ceiling or OBSTACLE_TOP_Z]."""
ROOF_PROBABILITY = 0.5
CORRIDOR_LENGTH = 8.0
"""Corridor length (m) at max speed <= 1.5; scaled by max(1, v_max - 0.5) above."""
CORRIDOR_HALF_WIDTH = 9.0
MAX_SPEED_RANGE = (0.75, 3.25)
"""v_max of an episode ~ U(MAX_SPEED_RANGE) x speed multiplier."""
START_CLEARANCE = 1.0
"""Every obstacle surface is at least this far (m) from start and goal."""
MAX_OBSTACLE_EXTENT = 0.6
"""Largest distance from an obstacle's centre (axis) to its surface in the training set
(sphere r 0.6; box half diagonal 0.3 sqrt 3 = 0.52; cylinder r 0.4)."""
GATE_SIZE = (1.0, 1.5)
"""Side (m) of a gate's square opening."""
GATE_WALL_HALF_THICKNESS = 0.1
GATE_OBSTACLE_CLEARANCE = 1.5
"""Random obstacles with centre closer than this to the gate opening are removed."""
BUMP_RADIUS = (0.5, 1.5)
BUMP_SINK = 0.7
"""A ground bump is a sphere of radius r centred BUMP_SINK r below the ground."""


def _uniform(generator, shape, low, high, dtype=torch.float64):
    return low + (high - low) * torch.rand(*shape, generator=generator, dtype=dtype)


def draw_max_speed(batch_size, generator, max_speed=None, speed_multiplier=1.0):
    """[B] v_max per environment: drawn from U(MAX_SPEED_RANGE) x speed_multiplier, or
    `max_speed` (a float or [B]) as given."""
    if max_speed is None:
        return _uniform(generator, (batch_size,), *MAX_SPEED_RANGE) * speed_multiplier
    return _per_env(max_speed, batch_size, torch.float64, 0.0)


def corridor_length(max_speed: torch.Tensor) -> torch.Tensor:
    """[B] corridor length L = CORRIDOR_LENGTH x max(1, v_max - 0.5) (m)."""
    return CORRIDOR_LENGTH * (max_speed - 0.5).clamp_min(1.0)


def _start_goal(batch_size, generator, length):
    """Start at x = 0, goal beyond the corridor [x0, x0 + L], x0 = clearance + extent."""
    x0 = START_CLEARANCE + MAX_OBSTACLE_EXTENT
    start = torch.stack([torch.zeros(batch_size, dtype=torch.float64),
                         _uniform(generator, (batch_size,), *START_GOAL_Y),
                         _uniform(generator, (batch_size,), *START_Z)], dim=1)
    goal = torch.stack([x0 + length + x0,
                        _uniform(generator, (batch_size,), *START_GOAL_Y),
                        _uniform(generator, (batch_size,), *START_Z)], dim=1)
    return start, goal, x0


def _corridor_xy(generator, batch_size, n, x0, length):
    x = x0 + length[:, None] * torch.rand(batch_size, n, generator=generator, dtype=torch.float64)
    y = _uniform(generator, (batch_size, n), -CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_WIDTH)
    return x, y


def _rotate_yaw(scene_parts: dict, start, goal, yaw):
    """Rotate positions about the vertical axis through each start by yaw [B]."""
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]

    def rot(x, y):
        dx, dy = x - start[:, 0:1], y - start[:, 1:2]
        return start[:, 0:1] + c * dx - s * dy, start[:, 1:2] + s * dx + c * dy

    for key in ("spheres", "cylinders", "boxes"):
        rows = scene_parts[key].clone()
        rows[..., 0], rows[..., 1] = rot(rows[..., 0], rows[..., 1])
        scene_parts[key] = rows
    for key in ("sphere_velocities", "cylinder_velocities"):
        if key in scene_parts:
            v = scene_parts[key].clone()
            vx, vy = v[..., 0].clone(), v[..., 1].clone()
            v[..., 0], v[..., 1] = c * vx - s * vy, s * vx + c * vy
            scene_parts[key] = v
    # Horizontal cylinders keep their world-y axis (the layout has no other); the point
    # where each crossed the start's y is rotated. Bars that then pass the start closer
    # (or the goal) than the clearance are removed.
    gx, gy = rot(goal[:, 0:1], goal[:, 1:2])
    goal = torch.cat([gx, gy, goal[:, 2:3]], dim=1)
    hc = scene_parts["cylinders_h"].clone()
    hx, _ = rot(hc[..., 0], start[:, 1:2].expand_as(hc[..., 0]))
    hc[..., 0] = hx
    for point in (start, goal):
        gap = torch.hypot(hx - point[:, 0:1], hc[..., 1] - point[:, 2:3]) - hc[..., 2]
        hc[..., 2] = torch.where(gap < START_CLEARANCE, torch.zeros_like(gap), hc[..., 2])
    scene_parts["cylinders_h"] = hc
    return scene_parts, goal


DISTRIBUTIONS = ("code", "legacy")
"""`random_scenes(distribution=...)`: "code" (default) is the published training code's
distribution, "legacy" this project's earlier, 2.6-5.5x denser one."""


def random_scenes(batch_size: int, generator: torch.Generator | None = None,
                  max_speed: TensorOrFloat | None = None, speed_multiplier: float = 1.0,
                  distribution: str = "code", gates: bool = False, ground_bumps: int = 0,
                  yaw_rotation: bool = False, ground_voxels: bool = False, scaffold: bool = False,
                  roof_probability: float = ROOF_PROBABILITY,
                  num_spheres: int = NUM_SPHERES, num_boxes: int = NUM_BOXES,
                  num_cylinders: int = NUM_CYLINDERS, num_cylinders_h: int = NUM_CYLINDERS_H,
                  dtype: torch.dtype = torch.float32, group_size: int = 1):
    """B scenes of the training distribution (with `group_size` G > 1, the code
    distribution only: each scene shared by a swarm group of G drones, see below).

    Common to both distributions: per scene `num_spheres` spheres, `num_boxes`
    axis-aligned boxes, `num_cylinders` vertical and `num_cylinders_h` horizontal
    cylinders, ground at z = -1, a roof with probability `roof_probability`;
    v_max ~ U(0.75, 3.25) x speed_multiplier unless `max_speed` (float or [B]) is given.

    distribution="code" (default), the published training code's distribution. With
    s = max(v_max - 0.5, 1) (CODE_X_SCALE) and w = (v_max + 4) / s (CODE_Y_STRETCH):
    - centres drawn in x in [0, 8], y in [-9, 9], z in [-1, 5]; sphere r 0.4-0.6, box
      half extents 0.2-0.3, vertical cylinder r 0.05-0.4, horizontal cylinders at
      z in [0, 6] with r 0.05-0.15; every centre then clamped so that its extent along
      x stays 0.3 / s inside [0, 8]; then x scaled by s and y by w (wide at low speed);
    - roof scenes: a ceiling whose underside is at z ~ U(0.5, 3.5) (the code's one huge
      box; box slot 0, which the code turns into it, is left empty); no-roof scenes:
      the first 15 spheres and 15 boxes moved onto vertical cylinders (spheres onto
      cylinders 0-14, boxes onto 15-29), raised 2.5 m and enlarged by 1.5 m (radius and
      half extents): tree canopies;
    - start and goal: the code's (`code_start_goal`): patterns CODE_STARTS and
      CODE_GOALS (drone b takes pattern b mod 8; four fly +x, four -x), x scaled by s,
      y by one U(0.5, 1.5) per scene (NOT by the obstacles' stretch w), both at a height
      z ~ U(-0.5, 0.5), each coordinate jittered by N(0, 0.1^2); z then kept 0.5 m from
      ground and roof (ours: the code does not clamp). With `group_size` G the B G drones
      of the B scenes (drone b in scene b // G) each get their own pattern, height and
      jitter and share their scene's lateral factor, maximum speed and yaw;
    - obstacles with a surface within CODE_START_GOAL_CLEARANCE (0.5 m) of a start or
      goal are emptied (the code does not do this; a start inside an obstacle would be
      a collision at step 0).
    Options: `ground_voxels`: spheres 0 and 1 become 2 huge half-buried spheres (r 8-14,
    cutting the ground in a circle of radius 2-6 kept 0.3 m inside the corridor's x
    range) and 10 flat boxes stand on the ground (half extents 0.1-3 in x and y, 0.1-2
    in z); `gates`: a wall of four boxes (half thickness 0.05, 10 m wide each) with a
    square opening of half-size 0.5-1.0 m centred at x = s U(3, 5), y ~ U(-1, 1),
    z ~ U(0, 1); a gate whose centre has an obstacle surface (ground, roof included)
    within 0.5 m is dropped (its four slots emptied); `yaw_rotation`: spheres, box
    centres, vertical cylinders, start and goal turned about the world z axis by a yaw
    ~ U(-0.75, 0.75) (boxes stay axis-aligned and horizontal cylinders keep their
    place, as in the code); `scaffold`: with probability 0.5 per call (the code's "half
    the iterations") the whole batch gets a grid of 35 thin vertical bars at
    x = k q + b (k = 1..5), y = j q + e (j = -3..3) and 15 horizontal bars along y at
    x = k q + b, z = m q + e' (m = 1..3), radius 0.02-0.03, q ~ U(1, 2), b ~ U(0, v_max),
    e ~ N(0, 1), e' ~ N(0, 0.1^2), per scene; not scaled, stretched or rotated. The
    scene layout has horizontal cylinders along y only, which is what the code's
    horizontal bars are.

    distribution="legacy", this project's earlier distribution: centres uniform over a
    corridor x in [x0, x0 + L] (x0 = 1.6 m, L = 8 m x max(1, v_max - 0.5)),
    y in [-9, 9] (unscaled), z in [ground, roof or 3]; roof at z ~ U(2, 3); start at
    x = 0 and goal at x = 2 x0 + L (always +x), y ~ U(-3, 3), z ~ U(-0.5, 0.5); every
    obstacle surface >= 1 m from both. `gates` adds a wall across the corridor's
    middle with a square opening (1-1.5 m) on the start-goal line (obstacles near the
    opening removed); `yaw_rotation` turns the scene about the start by U(-pi, pi);
    `ground_voxels` and `scaffold` are not available.

    Both: `ground_bumps` adds that many half-sunk spheres (r ~ U(0.5, 1.5), centre
    0.7 r below the ground) over the corridor to the sphere list.

    Returns (scene, start [B G, 3], goal [B G, 3], max_speed [B G]), all in `dtype`;
    the scene also carries start and goal (with G > 1, those of each group's first
    drone). Deterministic given the generator's state.
    """
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"unknown scene distribution {distribution!r}; known: {list(DISTRIBUTIONS)}")
    if distribution == "legacy" and (ground_voxels or scaffold):
        raise ValueError("ground_voxels and scaffold exist only in distribution='code'")
    if isinstance(group_size, bool) or not isinstance(group_size, int) or group_size < 1:
        raise ValueError(f"group_size must be a positive integer, got {group_size!r}")
    if distribution == "legacy" and group_size > 1:
        raise ValueError("swarm groups (group_size > 1) exist only in distribution='code'")
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    B = batch_size
    v_max = draw_max_speed(B, g, max_speed, speed_multiplier)
    counts = (num_spheres, num_boxes, num_cylinders, num_cylinders_h)
    if distribution == "legacy":
        parts, ground, ceiling, start, goal = _legacy_scenes(
            B, g, v_max, gates, ground_bumps, yaw_rotation, roof_probability, *counts)
    else:
        parts, ground, ceiling, start, goal = _code_scenes(
            B, g, v_max, gates, ground_bumps, yaw_rotation, ground_voxels, scaffold, roof_probability, *counts,
            group_size=group_size)
    scene = Scene.create(**parts, ground_z=ground, ceiling_z=ceiling, start=start[::group_size],
                         goal=goal[::group_size], name="random", batch_size=B, dtype=dtype)
    return scene, start.to(dtype), goal.to(dtype), v_max.repeat_interleave(group_size).to(dtype)


def _legacy_scenes(B, g, v_max, gates, ground_bumps, yaw_rotation, roof_probability,
                   num_spheres, num_boxes, num_cylinders, num_cylinders_h):
    """distribution="legacy" (see `random_scenes`). Returns (parts, ground [B],
    ceiling [B], start [B, 3], goal [B, 3]) in float64."""
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    has_roof = torch.rand(B, generator=g, dtype=torch.float64) < roof_probability
    ceiling = torch.where(has_roof, _uniform(g, (B,), *CEILING_Z), torch.full((B,), math.inf, dtype=torch.float64))
    top = torch.where(has_roof, ceiling, torch.full((B,), OBSTACLE_TOP_Z, dtype=torch.float64))[:, None]
    ground = torch.full((B,), GROUND_Z, dtype=torch.float64)

    def z_draw(n):
        return GROUND_Z + (top - GROUND_Z) * torch.rand(B, n, generator=g, dtype=torch.float64)

    x, y = _corridor_xy(g, B, num_spheres, x0, length)
    spheres = torch.stack([x, y, z_draw(num_spheres), _uniform(g, (B, num_spheres), *SPHERE_RADIUS)], -1)
    x, y = _corridor_xy(g, B, num_boxes, x0, length)
    boxes = torch.cat([torch.stack([x, y, z_draw(num_boxes)], -1),
                       _uniform(g, (B, num_boxes, 3), *BOX_HALF_SIZE)], -1)
    x, y = _corridor_xy(g, B, num_cylinders, x0, length)
    cylinders = torch.stack([x, y, _uniform(g, (B, num_cylinders), *CYLINDER_RADIUS)], -1)
    x, _ = _corridor_xy(g, B, num_cylinders_h, x0, length)
    cylinders_h = torch.stack([x, z_draw(num_cylinders_h),
                               _uniform(g, (B, num_cylinders_h), *CYLINDER_RADIUS)], -1)

    if gates:
        gate_x = x0 + 0.5 * length
        frac = (gate_x - start[:, 0]) / (goal[:, 0] - start[:, 0])
        centre = start + frac[:, None] * (goal - start)
        side = _uniform(g, (B,), *GATE_SIZE)
        spheres, boxes, cylinders, cylinders_h = _clear_around(
            centre, GATE_OBSTACLE_CLEARANCE + 0.5 * side, spheres, boxes, cylinders, cylinders_h)
        wall = gate_wall_boxes(gate_x, centre[:, 1], centre[:, 2], side, ground, top[:, 0])
        boxes = torch.cat([boxes, wall], dim=1)
    if ground_bumps > 0:
        x, y = _corridor_xy(g, B, ground_bumps, x0, length)
        r = _uniform(g, (B, ground_bumps), *BUMP_RADIUS)
        bumps = torch.stack([x, y, GROUND_Z - BUMP_SINK * r, r], -1)
        spheres = torch.cat([spheres, bumps], dim=1)

    parts = {"spheres": spheres, "boxes": boxes, "cylinders": cylinders, "cylinders_h": cylinders_h}
    if yaw_rotation:
        yaw = _uniform(g, (B,), -math.pi, math.pi)
        parts, goal = _rotate_yaw(parts, start, goal, yaw)
    return parts, ground, ceiling, start, goal


# ========================= distribution="code" ========================================
CODE_SPHERE_LOW, CODE_SPHERE_HIGH = (0.0, -9.0, -1.0, 0.4), (8.0, 9.0, 5.0, 0.6)
"""Sphere rows (x, y, z, r) ~ U(low, high) before the x scaling and y stretch."""
CODE_BOX_LOW, CODE_BOX_HIGH = (0.0, -9.0, -1.0, 0.2, 0.2, 0.2), (8.0, 9.0, 5.0, 0.3, 0.3, 0.3)
"""Box rows (cx, cy, cz, hx, hy, hz) ~ U(low, high)."""
CODE_CYLINDER_LOW, CODE_CYLINDER_HIGH = (0.0, -9.0, 0.05), (8.0, 9.0, 0.4)
"""Vertical cylinder rows (x, y, r) ~ U(low, high)."""
CODE_CYLINDER_H_LOW, CODE_CYLINDER_H_HIGH = (0.0, 0.0, 0.05), (8.0, 6.0, 0.15)
"""Horizontal cylinder rows (x, z, r) ~ U(low, high)."""
CODE_CORRIDOR_LENGTH = 8.0
"""Obstacles lie in x in [0, 8] before the x scaling."""
CODE_END_MARGIN = 0.3
"""An obstacle's extent along x stays CODE_END_MARGIN / s inside [0, 8] (before scaling)."""
CODE_ROOF_UNDERSIDE_Z = (0.5, 3.5)
"""The roof's underside (our ceiling_z) ~ U(0.5, 3.5) in roof scenes."""
CODE_CANOPIES = 15
"""No-roof scenes: this many spheres and this many boxes become tree canopies."""
CODE_CANOPY_RAISE = 2.5
"""A canopy's centre is raised by this (m)."""
CODE_CANOPY_GROWTH = 1.5
"""A canopy's radius (sphere) or half extents (box) grow by this (m)."""
CODE_STARTS = ((-1.5, -3.0), (9.5, -3.0), (-0.5, 1.0), (8.5, 1.0), (0.0, 3.0), (8.0, 3.0), (-1.0, -1.0),
               (9.0, -1.0))
CODE_GOALS = ((8.0, 3.0), (0.0, 3.0), (8.0, -1.0), (0.0, -1.0), (8.0, -3.0), (0.0, -3.0), (8.0, 1.0),
              (0.0, 1.0))
"""The published code's start (`p_init`) and goal (`p_end`) patterns (x, y), before the
x scale s and the lateral factor; environment b takes pattern b mod 8. Four fly +x,
four -x; each crosses the corridor laterally by 6 or 2 m (times the lateral factor)."""
CODE_START_GOAL_LATERAL = (0.5, 1.5)
"""The patterns' y is multiplied by one U(0.5, 1.5) per scene (shared by a swarm group)."""
CODE_START_GOAL_Z = (-0.5, 0.5)
"""Start and goal share a height ~ U(-0.5, 0.5) (the code: the patterns' z = 1 times
U(0, 1) - 0.5), per drone, before the jitter."""
CODE_START_GOAL_JITTER = 0.1
"""Std (m) of the Gaussian jitter added to each start and goal coordinate."""
CODE_START_GOAL_CLEARANCE = 0.5
"""Obstacle slots with a surface closer than this (m) to the start or goal are emptied;
start and goal heights are kept this far from ground and roof."""
CODE_GROUND_SPHERE_RADIUS = (8.0, 14.0)
CODE_GROUND_SPHERE_FOOTPRINT = (2.0, 6.0)
"""A ground sphere cuts the ground plane in a circle of this radius (m)."""
CODE_GROUND_SPHERE_END_MARGIN = 0.3
"""A ground sphere's footprint stays this far (m) inside [0, 8 s] in x."""
CODE_GROUND_BOXES = 10
CODE_GROUND_BOX_LOW, CODE_GROUND_BOX_HIGH = (0.0, -9.0, 0.1, 0.1, 0.1), (8.0, 9.0, 3.0, 3.0, 2.0)
"""Ground box (cx, cy, hx, hy, hz) ~ U(low, high) before scaling; it stands on the ground."""
CODE_GATE_LOW, CODE_GATE_HIGH = (3.0, -1.0, 0.0, 0.5), (5.0, 1.0, 1.0, 1.0)
"""Gate (centre x before the x scaling, centre y, centre z, opening half-size) ~ U(low, high)."""
CODE_GATE_HALF_THICKNESS = 0.05
CODE_GATE_PANEL_HALF_SIZE = 5.0
"""Each of a gate's four boxes extends this far (m) from its centre in y and z."""
CODE_GATE_DROP_DISTANCE = 0.5
"""A gate is dropped when an obstacle surface is within this (m) of its centre."""
CODE_YAW = 0.75
"""yaw_rotation: yaw ~ U(-CODE_YAW, CODE_YAW) rad."""
CODE_SCAFFOLD_PROBABILITY = 0.5
"""scaffold: the chance that one call (one training iteration) gets a scaffold."""
CODE_SCAFFOLD_X = (1.0, 2.0, 3.0, 4.0, 5.0)
CODE_SCAFFOLD_Y = (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0)
CODE_SCAFFOLD_Z = (1.0, 2.0, 3.0)
"""Grid of the scaffold's bars (m, before the spacing factor)."""
CODE_SCAFFOLD_SPACING = (1.0, 2.0)
"""The grid is scaled by q ~ U(1, 2) per scene."""
CODE_SCAFFOLD_RADIUS = (0.02, 0.03)
CODE_SCAFFOLD_Y_OFFSET_STD = 1.0
CODE_SCAFFOLD_Z_OFFSET_STD = 0.1


def code_x_scale(max_speed: torch.Tensor) -> torch.Tensor:
    """[B] the code's x scale s = max(v_max - 0.5, 1)."""
    return (max_speed - 0.5).clamp_min(1.0)


def code_y_stretch(max_speed: torch.Tensor) -> torch.Tensor:
    """[B] the code's y stretch w = (v_max + 4) / s: lateral spread 18 w m."""
    return (max_speed + 4.0) / code_x_scale(max_speed)


def _uniform_rows(g, B, n, low, high):
    low = torch.tensor(low, dtype=torch.float64)
    high = torch.tensor(high, dtype=torch.float64)
    return low + (high - low) * torch.rand(B, n, len(low), generator=g, dtype=torch.float64)


def _surface_gaps(parts: dict, point: torch.Tensor) -> torch.Tensor:
    """[B, N] distance from `point` [B, 3] to each obstacle slot's surface (0 inside a
    box, negative inside a sphere or cylinder, +inf for empty slots), in the order
    spheres, cylinders, horizontal cylinders, boxes."""
    inf = torch.tensor(math.inf, dtype=torch.float64)
    s, c, h, b = parts["spheres"], parts["cylinders"], parts["cylinders_h"], parts["boxes"]
    gap_s = torch.where(s[..., 3] > 0, (s[..., :3] - point[:, None]).norm(dim=-1) - s[..., 3], inf)
    gap_c = torch.where(c[..., 2] > 0, (c[..., :2] - point[:, None, :2]).norm(dim=-1) - c[..., 2], inf)
    gap_h = torch.where(h[..., 2] > 0, torch.hypot(h[..., 0] - point[:, 0:1], h[..., 1] - point[:, 2:3])
                        - h[..., 2], inf)
    p = point[:, None].expand(-1, b.shape[1], -1)
    inside = torch.minimum(torch.maximum(p, b[..., :3] - b[..., 3:]), b[..., :3] + b[..., 3:])
    gap_b = torch.where((b[..., 3:] > 0).all(dim=-1), (p - inside).norm(dim=-1), inf)
    return torch.cat([gap_s, gap_c, gap_h, gap_b], dim=1)


def _empty_near(parts: dict, point: torch.Tensor, clearance: float) -> dict:
    """The parts with every slot whose surface is within `clearance` of `point` emptied."""
    near = _surface_gaps(parts, point) < clearance
    out, i = {}, 0
    for key, size_cols in (("spheres", slice(3, 4)), ("cylinders", slice(2, 3)),
                           ("cylinders_h", slice(2, 3)), ("boxes", slice(3, 6))):
        rows = parts[key].clone()
        n = rows.shape[1]
        rows[..., size_cols] = torch.where(near[:, i:i + n, None], 0.0, rows[..., size_cols])
        out[key], i = rows, i + n
    return out


def _code_scenes(B, g, v_max, gates, ground_bumps, yaw_rotation, ground_voxels, scaffold,
                 roof_probability, num_spheres, num_boxes, num_cylinders, num_cylinders_h, group_size=1):
    """distribution="code" (see `random_scenes`). Returns (parts, ground [B],
    ceiling [B], start [B G, 3], goal [B G, 3]) in float64."""
    f64 = torch.float64
    s, w = code_x_scale(v_max), code_y_stretch(v_max)
    s_drone = s.repeat_interleave(group_size)
    spheres = _uniform_rows(g, B, num_spheres, CODE_SPHERE_LOW, CODE_SPHERE_HIGH)
    boxes = _uniform_rows(g, B, num_boxes, CODE_BOX_LOW, CODE_BOX_HIGH)
    cylinders = _uniform_rows(g, B, num_cylinders, CODE_CYLINDER_LOW, CODE_CYLINDER_HIGH)
    cylinders_h = _uniform_rows(g, B, num_cylinders_h, CODE_CYLINDER_H_LOW, CODE_CYLINDER_H_HIGH)

    # Roof scenes get a ceiling; the others grow canopies on trunks (cylinders).
    has_roof = torch.rand(B, generator=g, dtype=f64) < roof_probability
    ceiling = torch.where(has_roof, _uniform(g, (B,), *CODE_ROOF_UNDERSIDE_Z), torch.tensor(math.inf, dtype=f64))
    if num_boxes > 0:
        boxes[has_roof, 0, 3:] = 0.0
    no_roof = ~has_roof
    if num_cylinders > 0:
        k = min(CODE_CANOPIES, num_spheres)
        trunk = torch.arange(k) % num_cylinders
        spheres[:, :k, :2] = torch.where(no_roof[:, None, None], cylinders[:, trunk, :2], spheres[:, :k, :2])
        spheres[:, :k, 2:4] += no_roof[:, None, None] * torch.tensor([CODE_CANOPY_RAISE, CODE_CANOPY_GROWTH])
        k = min(CODE_CANOPIES, num_boxes)
        trunk = (CODE_CANOPIES + torch.arange(k)) % num_cylinders
        boxes[:, :k, :2] = torch.where(no_roof[:, None, None], cylinders[:, trunk, :2], boxes[:, :k, :2])
        boxes[:, :k, 2:6] += no_roof[:, None, None] * torch.tensor(
            [CODE_CANOPY_RAISE] + [CODE_CANOPY_GROWTH] * 3)

    # x_c in [e + m / s, 8 - m / s - e], e the extent along x (before the x scaling).
    margin = (CODE_END_MARGIN / s)[:, None]
    for rows, extent in ((spheres, 3), (boxes, 3), (cylinders, 2), (cylinders_h, 2)):
        e = rows[..., extent]
        rows[..., 0] = torch.minimum(torch.maximum(rows[..., 0], e + margin), CODE_CORRIDOR_LENGTH - margin - e)

    footprint = None
    if ground_voxels:
        n = min(2, num_spheres)
        r = _uniform(g, (B, n), *CODE_GROUND_SPHERE_RADIUS)
        footprint = _uniform(g, (B, n), *CODE_GROUND_SPHERE_FOOTPRINT)
        # cap height h = r - sqrt(r^2 - f^2) above the ground: centre z = ground + h - r.
        spheres[:, :n, 2] = GROUND_Z - (r.square() - footprint.square()).sqrt()
        spheres[:, :n, 3] = r
        ground_boxes = _uniform_rows(g, B, CODE_GROUND_BOXES, CODE_GROUND_BOX_LOW, CODE_GROUND_BOX_HIGH)
        cx, cy, half = ground_boxes[..., 0:1], ground_boxes[..., 1:2], ground_boxes[..., 2:5]
        boxes = torch.cat([boxes, torch.cat([cx, cy, GROUND_Z + half[..., 2:3], half], -1)], dim=1)

    for rows in (spheres, boxes, cylinders):
        rows[..., 1] *= w[:, None]
    for rows in (spheres, boxes, cylinders, cylinders_h):
        rows[..., 0] *= s[:, None]
    if footprint is not None:
        n = footprint.shape[1]
        lo = footprint + CODE_GROUND_SPHERE_END_MARGIN
        hi = CODE_CORRIDOR_LENGTH * s[:, None] - CODE_GROUND_SPHERE_END_MARGIN - footprint
        spheres[:, :n, 0] = torch.minimum(torch.maximum(spheres[:, :n, 0], lo), hi)
    if ground_bumps > 0:
        x = CODE_CORRIDOR_LENGTH * s[:, None] * torch.rand(B, ground_bumps, generator=g, dtype=f64)
        y = w[:, None] * _uniform(g, (B, ground_bumps), -CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_WIDTH)
        r = _uniform(g, (B, ground_bumps), *BUMP_RADIUS)
        spheres = torch.cat([spheres, torch.stack([x, y, GROUND_Z - BUMP_SINK * r, r], -1)], dim=1)
    parts = {"spheres": spheres, "boxes": boxes, "cylinders": cylinders, "cylinders_h": cylinders_h}
    ground = torch.full((B,), GROUND_Z, dtype=f64)

    if gates:
        gate = _uniform_rows(g, B, 1, CODE_GATE_LOW, CODE_GATE_HIGH)[:, 0]
        centre = torch.stack([gate[:, 0] * s, gate[:, 1], gate[:, 2]], -1)
        half = gate[:, 3]
        gap = torch.cat([_surface_gaps(parts, centre), (centre[:, 2] - ground)[:, None],
                         (ceiling - centre[:, 2])[:, None]], dim=1).amin(dim=1)
        offset = half + CODE_GATE_PANEL_HALF_SIZE
        zero = torch.zeros_like(half)
        panel_centres = [(zero, offset, zero), (zero, -offset, zero), (zero, zero, offset), (zero, zero, -offset)]
        size = torch.tensor([CODE_GATE_HALF_THICKNESS, CODE_GATE_PANEL_HALF_SIZE, CODE_GATE_PANEL_HALF_SIZE],
                            dtype=f64).expand(B, 3)
        size = torch.where((gap >= CODE_GATE_DROP_DISTANCE)[:, None], size, 0.0)
        wall = torch.stack([torch.cat([centre + torch.stack(d, -1), size], -1) for d in panel_centres], dim=1)
        parts["boxes"] = torch.cat([parts["boxes"], wall], dim=1)

    start, goal = code_start_goal(s_drone, group_size, g)
    drone_ground, drone_ceiling = ground.repeat_interleave(group_size), ceiling.repeat_interleave(group_size)
    for point in (start, goal):
        point[:, 2] = torch.minimum(torch.maximum(point[:, 2], drone_ground + CODE_START_GOAL_CLEARANCE),
                                    drone_ceiling - CODE_START_GOAL_CLEARANCE)

    scaffold_on = scaffold and bool(torch.rand(1, generator=g) < CODE_SCAFFOLD_PROBABILITY)
    if scaffold_on:
        bars = _code_scaffold(g, B, v_max)
    if yaw_rotation:   # drawn last: the rest of the scene is the same with or without it
        yaw = _uniform(g, (B,), -CODE_YAW, CODE_YAW)
        parts, start, goal = _rotate_about_origin(parts, start, goal, yaw, group_size)
    if scaffold_on:
        parts["cylinders"] = torch.cat([parts["cylinders"], bars[0]], dim=1)
        parts["cylinders_h"] = torch.cat([parts["cylinders_h"], bars[1]], dim=1)
    for j in range(group_size):  # the starts and goals of every drone of the scene's group
        for point in (start[j::group_size], goal[j::group_size]):
            parts = _empty_near(parts, point, CODE_START_GOAL_CLEARANCE)
    return parts, ground, ceiling, start, goal


def code_start_goal(x_scale: torch.Tensor, group_size: int, generator: torch.Generator):
    """The published code's start and goal of B = len(x_scale) drones in groups of G:
        start = (x0 s, y0 l, z) + N(0, 0.1^2 I),   goal = (x1 s, y1 l, z) + N(0, 0.1^2 I),
    (x0, y0) = CODE_STARTS[b mod 8], (x1, y1) = CODE_GOALS[b mod 8], s the x scale [B],
    l ~ U(0.5, 1.5) one per group, z ~ U(-0.5, 0.5) per drone (`env_cuda.py`, `reset`:
    `p_init * scale + randn * 0.1`). The obstacles' lateral stretch (v_max + 4) / s does
    not apply. Draws, in this order: l [B / G], z [B], the start's jitter [B, 3], the
    goal's [B, 3]. Returns (start [B, 3], goal [B, 3]) in float64."""
    f64 = torch.float64
    B, G = x_scale.shape[0], int(group_size)
    index = torch.arange(B) % len(CODE_STARTS)
    lateral = _uniform(generator, (B // G,), *CODE_START_GOAL_LATERAL).repeat_interleave(G)
    z = _uniform(generator, (B,), *CODE_START_GOAL_Z)
    factor = torch.stack([x_scale.to(f64), lateral, z], -1)
    one = torch.ones(B, 1, dtype=f64)
    start = torch.cat([torch.tensor(CODE_STARTS, dtype=f64)[index], one], -1) * factor
    goal = torch.cat([torch.tensor(CODE_GOALS, dtype=f64)[index], one], -1) * factor
    start = start + CODE_START_GOAL_JITTER * torch.randn(B, 3, generator=generator, dtype=f64)
    goal = goal + CODE_START_GOAL_JITTER * torch.randn(B, 3, generator=generator, dtype=f64)
    return start, goal


def _code_scaffold(g, B, v_max):
    """([B, 35, 3] vertical bars (x, y, r), [B, 15, 3] horizontal bars along y (x, z, r))."""
    f64 = torch.float64
    q = _uniform(g, (B, 1), *CODE_SCAFFOLD_SPACING)
    x_bias = v_max[:, None] * torch.rand(B, 1, generator=g, dtype=f64)
    gx, gy = torch.meshgrid(torch.tensor(CODE_SCAFFOLD_X, dtype=f64), torch.tensor(CODE_SCAFFOLD_Y, dtype=f64),
                            indexing="ij")
    y_offset = CODE_SCAFFOLD_Y_OFFSET_STD * torch.randn(B, 1, generator=g, dtype=f64)
    r = _uniform(g, (B, 1), *CODE_SCAFFOLD_RADIUS).expand(B, gx.numel())
    vertical = torch.stack([gx.flatten() * q + x_bias, gy.flatten() * q + y_offset, r], -1)
    hx, hz = torch.meshgrid(torch.tensor(CODE_SCAFFOLD_X, dtype=f64), torch.tensor(CODE_SCAFFOLD_Z, dtype=f64),
                            indexing="ij")
    z_offset = CODE_SCAFFOLD_Z_OFFSET_STD * torch.randn(B, 1, generator=g, dtype=f64)
    r = _uniform(g, (B, 1), *CODE_SCAFFOLD_RADIUS).expand(B, hx.numel())
    horizontal = torch.stack([hx.flatten() * q + x_bias, hz.flatten() * q + z_offset, r], -1)
    return vertical, horizontal


def _rotate_about_origin(parts, start, goal, yaw, group_size=1):
    """Spheres, box centres, vertical cylinders (scene b) and the starts and goals of
    scene b's G drones turned by yaw [B] about the world z axis; horizontal cylinders
    unchanged (their axis stays along y)."""
    parts = dict(parts)
    for key in ("spheres", "cylinders", "boxes"):
        rows = parts[key].clone()
        rows[..., 0], rows[..., 1] = _turn(rows[..., 0], rows[..., 1], yaw[:, None])
        parts[key] = rows
    points = []
    for p in (start, goal):
        p = p.clone()
        p[:, 0], p[:, 1] = _turn(p[:, 0], p[:, 1], yaw.repeat_interleave(group_size))
        points.append(p)
    return parts, points[0], points[1]


def _turn(x, y, yaw):
    c, s = torch.cos(yaw), torch.sin(yaw)
    return c * x - s * y, s * x + c * y


def _clear_around(centre, radius, spheres, boxes, cylinders, cylinders_h):
    """Empty the slots of obstacles whose centre (axis) is within `radius` [B] of
    `centre` [B, 3]."""
    r = radius[:, None]
    near = (spheres[..., :3] - centre[:, None]).norm(dim=-1) < r
    spheres = spheres.clone()
    spheres[..., 3][near] = 0.0
    near = (boxes[..., :3] - centre[:, None]).norm(dim=-1) < r
    boxes = boxes.clone()
    boxes[..., 3:][near] = 0.0
    near = (cylinders[..., :2] - centre[:, None, :2]).norm(dim=-1) < r
    cylinders = cylinders.clone()
    cylinders[..., 2][near] = 0.0
    near = torch.hypot(cylinders_h[..., 0] - centre[:, 0:1], cylinders_h[..., 1] - centre[:, 2:3]) < r
    cylinders_h = cylinders_h.clone()
    cylinders_h[..., 2][near] = 0.0
    return spheres, boxes, cylinders, cylinders_h


def gate_wall_boxes(wall_x, hole_y, hole_z, side, ground_z, top_z) -> torch.Tensor:
    """[B, 4, 6]: a wall across the corridor at x = wall_x (each arg [B] or float) from
    y = -9 to 9 and z = ground to top, with a square opening of `side` centred at
    (hole_y, hole_z): boxes left, right, below and above the opening."""
    B = side.shape[0]
    f = lambda v: torch.as_tensor(v, dtype=torch.float64).expand(B)
    wall_x, hole_y, hole_z, ground_z, top_z = map(f, (wall_x, hole_y, hole_z, ground_z, top_z))
    y_lo, y_hi = hole_y - 0.5 * side, hole_y + 0.5 * side
    z_lo, z_hi = hole_z - 0.5 * side, hole_z + 0.5 * side
    w = CORRIDOR_HALF_WIDTH
    t = torch.full((B,), GATE_WALL_HALF_THICKNESS, dtype=torch.float64)

    def box(y0, y1, z0, z1):
        return torch.stack([wall_x, 0.5 * (y0 + y1), 0.5 * (z0 + z1), t,
                            (0.5 * (y1 - y0)).clamp_min(0), (0.5 * (z1 - z0)).clamp_min(0)], -1)

    full_w = torch.full((B,), w, dtype=torch.float64)
    return torch.stack([box(-full_w, y_lo, ground_z, top_z), box(y_hi, full_w, ground_z, top_z),
                        box(y_lo, y_hi, ground_z, z_lo), box(y_lo, y_hi, z_hi, top_z)], dim=1)
