"""The training distribution: `random_scenes` and its helpers (corridor, start/goal,
gate walls, yaw rotation)."""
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


def _draw_max_speed(batch_size, generator, max_speed, speed_multiplier):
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


def random_scenes(batch_size: int, generator: torch.Generator | None = None,
                  max_speed: TensorOrFloat | None = None, speed_multiplier: float = 1.0,
                  gates: bool = False, ground_bumps: int = 0, yaw_rotation: bool = False,
                  roof_probability: float = ROOF_PROBABILITY,
                  num_spheres: int = NUM_SPHERES, num_boxes: int = NUM_BOXES,
                  num_cylinders: int = NUM_CYLINDERS, num_cylinders_h: int = NUM_CYLINDERS_H,
                  dtype: torch.dtype = torch.float32):
    """B scenes of the training distribution (REFERENCE.md "Scenes").

    Per scene: `num_spheres` spheres (r ~ U(0.4, 0.6)), `num_boxes` boxes (each half
    extent ~ U(0.2, 0.3)), `num_cylinders` vertical cylinders and `num_cylinders_h`
    horizontal ones (r ~ U(0.05, 0.4)), ground at z = -1, a roof at z ~ U(2, 3) with
    probability `roof_probability`. Centres are uniform over the corridor
    x in [x0, x0 + L] (x0 = 1.6 m, L = 8 m x max(1, v_max - 0.5)), y in [-9, 9],
    z in [ground, roof or 3]. Start (x = 0) and goal (x = 2 x0 + L) lie on opposite
    sides, y ~ U(-3, 3), z ~ U(-0.5, 0.5); every obstacle surface is >= 1 m from both.
    v_max ~ U(0.75, 3.25) x speed_multiplier unless `max_speed` (float or [B]) is given.

    Options: `gates` adds a wall across the corridor's middle with a square opening
    (1-1.5 m) on the start-goal line, 4 more boxes (obstacles near the opening are
    removed); `ground_bumps` adds that many half-sunk spheres (r ~ U(0.5, 1.5)) to the
    sphere list; `yaw_rotation` rotates the whole scene about the start by a yaw
    ~ U(-pi, pi): box centres rotate but boxes stay axis-aligned; horizontal cylinders
    keep their world-y axis through their rotated crossing point (any then passing
    within 1 m of the start or goal are removed).

    Returns (scene, start [B, 3], goal [B, 3], max_speed [B]), all in `dtype`; the
    scene also carries start and goal. Deterministic given the generator's state.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    B = batch_size
    v_max = _draw_max_speed(B, g, max_speed, speed_multiplier)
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
    scene = Scene.create(**parts, ground_z=ground, ceiling_z=ceiling, start=start, goal=goal,
                         name="random", batch_size=B, dtype=dtype)
    return scene, start.to(dtype), goal.to(dtype), v_max.to(dtype)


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
