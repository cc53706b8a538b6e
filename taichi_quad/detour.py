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

`around` says what the edge is the edge of:
    "blocker": the first blocker alone (the rule of `single_agent_detour`'s first two stages);
    "cluster": the blocker's cluster, passed as one: buildings (boxes) side by side,
        less than c apart (no way between them), directly or through a chain of such
        buildings; a trunk or pole is a cluster of its own (a metre between trunks is a
        way through). The edge is the cluster's, seen furthest to the chosen side. While
        the way to that edge (and c past it) enters another footprint, the edge moves to
        that footprint's cluster's edge on the same side (further out, every time); the
        way is tested against footprints grown by c/2, so that a gap of c between two
        (a 1 m gate) is a way, as the clusters' rule says.
        Each footprint grows by c, or by 0.9 of the drone's distance to it when nearer,
        so that the drone is never inside one: a wall the drone flies beside, parallel
        to the line, does not block it. A box counts where the drone's height is within
        HEIGHT_MARGIN (0.2 m) of its height range (not c: a drone at a gate's height
        sees the opening, not the boxes below and above it).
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
DETOUR_AROUND = ("blocker", "cluster")
"""What the "detour" target goes around (module docstring)."""
NEAR_FRACTION = 0.9
"""("cluster") A footprint nearer than c grows by this fraction of the drone's distance to it."""
HEIGHT_MARGIN = 0.2
"""(m) ("cluster") A box stands in the drone's way when the drone's height is within this
of the box's height range (a drone at a gate's height sees the opening, not the boxes
below and above it)."""
TOUCH = 1e-6
"""(m) Footprints shrink by this when the way to an edge is tested: touching one at its
edge is not entering it."""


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
                  commit_speed: float = COMMIT_SPEED, plain: torch.Tensor | None = None,
                  around: str = "blocker", view_half_angle: float | None = None) -> torch.Tensor:
    """The target vector [B, 3] (see the module docstring) for drones at `p [B, 3]` flying
    to `goal [B, 3]` with `velocity [B, 3]` (None: at rest) in `scene` (batch 1 or B; its
    obstacles where they are now). `plain [B, 3]`: the target where the line is clear
    (default goal - p; e.g. the drifting target of yaw drift). `around`: "blocker" or
    "cluster" (`DETOUR_AROUND`). `view_half_angle` (rad; None: off): a drone not sliding
    whose blocker's edges both turn further than this from the line to the goal (neither
    in view of a camera facing the goal) takes the left edge, a side it can learn to
    take; which edge is nearer it cannot see."""
    if around not in DETOUR_AROUND:
        raise ValueError(f"around must be one of {', '.join(DETOUR_AROUND)}, got {around!r}")
    if around == "cluster":
        return _cluster_detour(scene, p, goal, velocity, lookahead, clearance, commit_speed, plain,
                               view_half_angle)
    with torch.no_grad():
        B, dtype = p.shape[0], p.dtype
        p, goal = p.detach().double(), goal.detach().double()
        scene = scene.per_drone(B)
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
        return _bend(p2, d, to_goal, blocked, (left_edge, left_turn), (right_edge, right_turn), velocity,
                     commit_speed, plain, view_half_angle).to(dtype)


def _bend(p2, d, to_goal, blocked, left, right, velocity, commit_speed, plain, view_half_angle=None):
    """The target: towards the (edge, turn) `left` or `right` of the blocked drones (the
    smaller turn, the left one where both turn further than `view_half_angle`, or the side
    they slide to faster than `commit_speed`), with the plain target's length and climb
    (the detour is horizontal); the plain target elsewhere."""
    (left_edge, left_turn), (right_edge, right_turn) = left, right
    prefer_left = left_turn <= right_turn
    if view_half_angle is not None:
        prefer_left |= torch.minimum(left_turn, right_turn) > view_half_angle
    if velocity is not None:
        lateral = _cross(d, velocity.detach().double()[:, :2])
        moving = lateral.abs() > commit_speed
        prefer_left = torch.where(moving, lateral > 0, prefer_left)
    edge = torch.where(prefer_left[:, None], left_edge, right_edge)
    bent = edge - p2
    bent = bent / bent.norm(dim=1, keepdim=True).clamp(min=1e-9) * to_goal.norm(dim=1, keepdim=True)
    bent3 = torch.cat([bent, to_goal[:, 2:3]], dim=1)
    clear = to_goal if plain is None else plain.detach().double()
    return torch.where(blocked[:, None], bent3, clear)


def _in_height_band(boxes: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """[B, Nb] bool: the non-empty boxes whose height range, widened by HEIGHT_MARGIN,
    holds the drone's height."""
    z = p[:, 2:3]
    return ((boxes[..., 2] - boxes[..., 5] - HEIGHT_MARGIN <= z) & (z <= boxes[..., 2] + boxes[..., 5] + HEIGHT_MARGIN)
            & (boxes[..., 3:6] > 0).all(-1))


def _footprints(boxes, cylinders, p2, in_band, clearance: float):
    """The horizontal footprints of `boxes` [B, Nb, 6] in the drones' height band
    (`_in_height_band`) and of the vertical `cylinders` [B, Nc, 3], each grown by the
    clearance or, where the drone is nearer, by NEAR_FRACTION of its distance: (lo, hi)
    [B, Nb, 2] of the boxes (empty ones and those out of the band collapsed to a far
    point), centres [B, Nc, 2] and radii [B, Nc] of the cylinders (0 where absent)."""
    centre, half = boxes[..., 0:2], boxes[..., 3:5]
    gap = (p2[:, None] - p2[:, None].clamp(centre - half, centre + half)).norm(dim=-1)
    grow = torch.minimum(torch.full_like(gap, clearance), NEAR_FRACTION * gap)[..., None]
    far = torch.full_like(centre, 1e9)
    lo = torch.where(in_band[..., None], centre - half - grow, far)
    hi = torch.where(in_band[..., None], centre + half + grow, far)
    present = cylinders[..., 2] > 0
    gap = ((p2[:, None] - cylinders[..., :2]).norm(dim=-1) - cylinders[..., 2]).clamp(min=0.0)
    radius = torch.where(present, cylinders[..., 2] + torch.minimum(torch.full_like(gap, clearance),
                                                                     NEAR_FRACTION * gap), 0.0)
    return lo, hi, cylinders[..., :2], radius


def _first_entry(p2, d, length, lo, hi, centre, radius, shrink=0.0):
    """(t, index) of the first footprint [B] the segment p2 + t d, t in [0, length], enters
    (t inf where none); boxes first, then cylinders, in one index."""
    t_box = _segment_hits_rectangles(p2, d, length, lo + shrink, hi - shrink)
    t_cyl = torch.where(radius > 0, _segment_hits_circles(p2, d, length, centre, (radius - shrink).clamp(min=0.0)),
                        math.inf)
    t = torch.cat([t_box, t_cyl], dim=1)
    first = t.argmin(dim=1)
    return t.gather(1, first[:, None])[:, 0], first


def _extreme_edges(p2, d, lo, hi, centre, radius):
    """Each footprint's edge point seen furthest left and furthest right of the direction
    d [B, 2] from p2: corners of the rectangles, tangent points of the circles.
    Returns (left, right) [B, N, 2] and their signed angles from d [B, N] (left positive)."""
    signs = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], dtype=p2.dtype, device=p2.device)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    corners = mid[:, :, None] + signs[None, None] * half[:, :, None]               # [B, Nb, 4, 2]
    offset = centre - p2[:, None]
    dist = offset.norm(dim=-1).clamp(min=1e-9)
    half_angle = torch.asin((radius / dist).clamp(max=1.0))
    base = torch.atan2(offset[..., 1], offset[..., 0])
    reach = torch.sqrt((dist ** 2 - radius ** 2).clamp(min=0.0))
    tangents = torch.stack([p2[:, None] + reach[..., None] * torch.stack([torch.cos(base + s * half_angle),
                                                                          torch.sin(base + s * half_angle)], -1)
                            for s in (-1.0, 1.0)], dim=2)                          # [B, Nc, 2, 2]
    points = torch.cat([corners, torch.cat([tangents, tangents], dim=2)], dim=1)  # [B, N, 4, 2]
    rel = points - p2[:, None, None]
    dd = d[:, None, None].expand_as(rel)
    angle = torch.atan2(_cross(dd, rel), (rel * dd).sum(-1))                       # [B, N, 4]
    left_angle, left_i = angle.max(dim=-1)
    right_angle, right_i = angle.min(dim=-1)
    pick = lambda i: points.gather(2, i[..., None, None].expand(*i.shape, 1, 2))[:, :, 0]
    return pick(left_i), pick(right_i), left_angle, right_angle


def _joined(boxes: torch.Tensor, in_band: torch.Tensor, clearance: float, n_cylinders: int) -> torch.Tensor:
    """[B, N, N] bool: footprints i and j are in one cluster (boxes first, then the
    cylinders, as in `_first_entry`). Boxes in the drone's height band join when their
    bare footprints are less than `clearance` apart (no way between them), directly or
    through a chain of such boxes; a cylinder is a cluster of its own (trunks a metre
    apart are a way through a forest)."""
    lo = boxes[..., 0:2] - boxes[..., 3:5] - 0.5 * clearance
    hi = boxes[..., 0:2] + boxes[..., 3:5] + 0.5 * clearance
    touch = ((lo[:, :, None] <= hi[:, None]) & (lo[:, None] <= hi[:, :, None])).all(-1)
    touch &= in_band[:, :, None] & in_band[:, None]
    B, n_box = boxes.shape[:2]
    touch |= torch.eye(n_box, dtype=torch.bool, device=boxes.device)
    joined = touch.float()
    for _ in range(math.ceil(math.log2(max(n_box, 2)))):   # chains of up to n_box links
        joined = ((joined @ joined) > 0).float()
    n = n_box + n_cylinders
    out = torch.eye(n, dtype=torch.bool, device=boxes.device).expand(B, n, n).clone()
    out[:, :n_box, :n_box] = joined > 0
    return out


def _cluster_detour(scene, p, goal, velocity, lookahead, clearance, commit_speed, plain, view_half_angle):
    """`detour_target` with around="cluster"."""
    with torch.no_grad():
        B, dtype = p.shape[0], p.dtype
        p, goal = p.detach().double(), goal.detach().double()
        scene = scene.per_drone(B)
        to_goal = goal - p
        distance = to_goal[:, :2].norm(dim=1)
        d = to_goal[:, :2] / distance.clamp(min=1e-9)[:, None]
        p2 = p[:, :2]
        boxes, cylinders = scene.boxes.double(), scene.cylinders.double()
        in_band = _in_height_band(boxes, p)
        lo, hi, centre, radius = _footprints(boxes, cylinders, p2, in_band, clearance)
        narrow = _footprints(boxes, cylinders, p2, in_band, 0.5 * clearance)   # a gap of c is a way
        reach = torch.minimum(distance, torch.full_like(distance, lookahead))
        t_block, blocker = _first_entry(p2, d, reach, lo, hi, centre, radius)
        blocked = torch.isfinite(t_block) & (distance > 1e-6)
        left, right, left_angle, right_angle = _extreme_edges(p2, d, lo, hi, centre, radius)
        joined = _joined(boxes, in_band, clearance, centre.shape[1])
        rows = torch.arange(B, device=p.device)
        turns = []
        for points, angles, sign in ((left, left_angle, 1.0), (right, right_angle, -1.0)):
            # Each footprint's cluster's edge on this side: the member seen furthest out.
            outermost = torch.where(joined, sign * angles[:, None, :], -math.inf).argmax(dim=2)   # [B, N]
            index = outermost[rows, blocker]
            for _ in range(points.shape[1]):    # each step moves to another cluster, further out
                edge = points[rows, index]
                way = edge - p2
                length = way.norm(dim=1)
                # The way to the edge and a clearance past it (an edge on another footprint is no way out).
                t, other = _first_entry(p2, way / length.clamp(min=1e-9)[:, None], length + clearance, *narrow,
                                        shrink=TOUCH)
                out = outermost[rows, other]
                move = torch.isfinite(t) & (sign * angles[rows, out] > sign * angles[rows, index]) & blocked
                if not bool(move.any()):
                    break
                index = torch.where(move, out, index)
            turns.append((points[rows, index], sign * angles[rows, index]))
        return _bend(p2, d, to_goal, blocked, *turns, velocity, commit_speed, plain, view_half_angle).to(dtype)
