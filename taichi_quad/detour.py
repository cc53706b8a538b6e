"""A detour target for training: where to aim when the straight line to the goal is
blocked by a wall or a building (this project's, not the paper's; issue "walls wider
than the view").

In the horizontal plane, from the drone at p towards the goal g: the first obstacle
whose footprint, grown by a clearance c, cuts the segment p -> p + L n(g - p) (L the
look-ahead, the goal's distance if nearer) is the blocker. Footprints: an axis-aligned
box whose height range holds p_z is its rectangle, a vertical cylinder its circle. The
target then turns to the blocker's edge on one side, the corner of the grown rectangle
(or the tangent point of the grown circle) that the drone sees furthest to that side:

    side = the side of the drone's lateral velocity when it moves sideways faster than
           `commit_speed` (it keeps the side it has chosen), else the side whose edge
           needs the smaller turn;
    t' = edge - p, with the plain target's length |g - p|.

The segment p -> edge then touches the grown footprint at most at that corner: it never
passes through the blocker. With no blocker the target is g - p. Computed from the
scene, without gradient; the policy never sees it (the loss does).
"""
from __future__ import annotations

import math

import torch

from .scene import Scene

DETOUR_LOOKAHEAD = 6.0
"""L (m): obstacles further along the line do not bend the target."""
DETOUR_CLEARANCE = 0.5
"""c (m): footprints grow by this before their edges are taken."""
COMMIT_SPEED = 0.3
"""m/s: a drone sliding sideways faster than this keeps to that side."""


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _segment_hits_rectangles(p, d, length, lo, hi):
    """Slab test in 2D: entry parameter t [B, N] of the segment p + t d, t in [0, length],
    into the rectangles [lo, hi] [B, N, 2] (inf where it misses; 0 if p is inside)."""
    inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t1 = (lo - p[:, None]) * inv[:, None]
    t2 = (hi - p[:, None]) * inv[:, None]
    t_near = torch.minimum(t1, t2).amax(dim=-1)
    t_far = torch.maximum(t1, t2).amin(dim=-1)
    hit = (t_near <= t_far) & (t_far >= 0) & (t_near <= length[:, None])
    return torch.where(hit, t_near.clamp(min=0.0), torch.full_like(t_near, math.inf))


def _segment_hits_circles(p, d, length, centre, radius):
    """Entry parameter [B, N] of p + t d into circles (inf where it misses)."""
    m = p[:, None] - centre
    b = (m * d[:, None]).sum(-1)
    c = (m * m).sum(-1) - radius ** 2
    disc = b * b - c
    t = -b - torch.sqrt(disc.clamp(min=0.0))
    inside = c <= 0
    hit = (disc >= 0) & ((t >= 0) | inside) & (t <= length[:, None])
    return torch.where(hit, torch.where(inside, torch.zeros_like(t), t), torch.full_like(t, math.inf))


def detour_target(scene: Scene, p: torch.Tensor, goal: torch.Tensor, velocity: torch.Tensor | None = None,
                  lookahead: float = DETOUR_LOOKAHEAD, clearance: float = DETOUR_CLEARANCE,
                  commit_speed: float = COMMIT_SPEED, plain: torch.Tensor | None = None) -> torch.Tensor:
    """The target vector [B, 3] (see the module docstring) for drones at `p [B, 3]` flying
    to `goal [B, 3]` with `velocity [B, 3]` (None: at rest) in `scene` (batch 1 or B; its
    obstacles where they are now). `plain [B, 3]`: the target where the line is clear
    (default goal - p; e.g. the drifting target of yaw drift)."""
    with torch.no_grad():
        B, dtype = p.shape[0], p.dtype
        p, goal = p.detach().double(), goal.detach().double()
        scene = scene if scene.batch_size == B else scene.repeat(B)
        to_goal = goal - p
        flat = to_goal[:, :2]
        distance = flat.norm(dim=1)
        d = flat / distance.clamp(min=1e-9)[:, None]
        length = torch.minimum(distance, torch.full_like(distance, lookahead))
        p2 = p[:, :2]
        z = p[:, 2:3]

        boxes = scene.boxes.double()
        in_band = ((boxes[..., 2] - boxes[..., 5] - clearance <= z) & (z <= boxes[..., 2] + boxes[..., 5] + clearance)
                   & (boxes[..., 3:6] > 0).all(-1))
        lo = boxes[..., 0:2] - boxes[..., 3:5] - clearance
        hi = boxes[..., 0:2] + boxes[..., 3:5] + clearance
        t_box = torch.where(in_band, _segment_hits_rectangles(p2, d, length, lo, hi), math.inf)
        cylinders = scene.cylinders.double()
        radius = cylinders[..., 2] + clearance
        t_cyl = torch.where(cylinders[..., 2] > 0, _segment_hits_circles(p2, d, length, cylinders[..., :2], radius),
                            math.inf)
        t_all = torch.cat([t_box, t_cyl], dim=1)
        first = t_all.argmin(dim=1)
        blocked = torch.isfinite(t_all.gather(1, first[:, None])[:, 0]) & (distance > 1e-6)
        n_box = boxes.shape[1]

        # Candidate edge points of each env's blocker: 4 corners, or 2 tangent points.
        rows = torch.arange(B, device=p2.device)
        corner_signs = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], dtype=torch.float64,
                                    device=p2.device)
        if n_box:
            b_idx = first.clamp(max=n_box - 1)
            centre = boxes[rows, b_idx, 0:2]
            half = boxes[rows, b_idx, 3:5] + clearance
            corners = centre[:, None] + corner_signs[None] * half[:, None]          # [B, 4, 2]
        else:
            corners = p2[:, None].expand(B, 4, 2)
        if cylinders.shape[1]:
            c_idx = (first - n_box).clamp(min=0, max=cylinders.shape[1] - 1)
            c = cylinders[rows, c_idx, 0:2]
            r = radius[rows, c_idx]
            offset = c - p2
            dist = offset.norm(dim=1).clamp(min=1e-9)
            half_angle = torch.asin((r / dist).clamp(max=1.0))
            base = torch.atan2(offset[:, 1], offset[:, 0])
            tangent_len = torch.sqrt((dist ** 2 - r ** 2).clamp(min=0.0))
            tangents = torch.stack([p2 + tangent_len[:, None] * torch.stack([torch.cos(base + s * half_angle),
                                                                               torch.sin(base + s * half_angle)], -1)
                                    for s in (-1.0, 1.0)], dim=1)             # [B, 2, 2]
            tangents = torch.cat([tangents, tangents], dim=1)                 # 4 candidates, as the corners
        else:
            tangents = corners
        is_box = first < n_box
        candidates = torch.where(is_box[:, None, None], corners, tangents)   # [B, 4, 2]

        # Signed angle of each candidate from the goal direction (left positive).
        rel = candidates - p2[:, None]
        angle = torch.atan2(_cross(d[:, None].expand_as(rel), rel), (rel * d[:, None]).sum(-1))
        left_edge = candidates[rows, angle.argmax(dim=1)]
        right_edge = candidates[rows, angle.argmin(dim=1)]
        left_turn, right_turn = angle.amax(dim=1), -angle.amin(dim=1)
        prefer_left = left_turn <= right_turn
        if velocity is not None:
            lateral = _cross(d, velocity.detach().double()[:, :2])
            moving = lateral.abs() > commit_speed
            prefer_left = torch.where(moving, lateral > 0, prefer_left)
        edge = torch.where(prefer_left[:, None], left_edge, right_edge)
        bent = edge - p2
        bent = bent / bent.norm(dim=1, keepdim=True).clamp(min=1e-9) * to_goal.norm(dim=1, keepdim=True)
        bent3 = torch.cat([bent, bent.new_zeros(B, 1)], dim=1)
        # Keep the plain target's climb: the detour is horizontal, the height still goes to the goal's.
        bent3[:, 2] = to_goal[:, 2]
        clear = to_goal if plain is None else plain.detach().double()
        out = torch.where(blocked[:, None], bent3, clear)
        return out.to(dtype)
