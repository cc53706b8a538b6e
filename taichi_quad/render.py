"""Ray-cast depth images of a scene batch: a culled, fused Taichi kernel
(`render_depth`) and the camera helpers the environment uses (`camera_rotation`,
`depth_to_policy_input`). The tests' eager-PyTorch twins live in `tests/reference/render.py`.

Camera model (paper, "Sensor"; the published code): R's columns are the camera's forward f, left l
and up u axes in the world. Pixel (row u from the top, column v from the left) of an
H x W image casts
    d = f + (1 - 2 (u + 1/2) / H) tan_y u + (1 - 2 (v + 1/2) / W) tan_x l,
    tan_x = fov_x_half_tan (one per camera, or one for all), tan_y = tan_x H / W,
and reports the smallest t > 0 with pos + t d on an obstacle surface. d has unit
component along f, so t is the planar depth along the optical axis. No hit, or a hit
beyond NO_HIT_DEPTH: NO_HIT_DEPTH.

Inside an obstacle, surfaces are two-sided: the ray reports the exit surface of the
obstacle it starts in (or a nearer surface of another one); below the ground looking
up, the ground plane. It does not report 0.

Culling (exact: never changes a pixel), all in one kernel launch: a first pass keeps,
per camera, the rows that can meet a ray of the whole image (the image's cone, axis f,
half-angle theta to the corner rays: a sphere or box is kept if its bounding sphere
(c, rho) meets the cone, i.e. with V = c - pos, along = V.f, lateral = |V x f|,
    lateral cos(theta) - along sin(theta) <= rho  and  along >= -rho,
an infinite cylinder (axis e) if its circle meets the wedge the cone projects to in the
plane normal to e), with a lower bound on the depth of any hit (balls: V.f - rho;
cylinders: (|V_2d| - r) / |d|_max), drops those whose bound exceeds `max_depth`, sorts
the rest by it and gives each a screen bound: the slopes of the rays that can meet it
(see BOUND_*). A second pass, per camera and image tile of TILE x TILE pixels, keeps of
the sorted list the rows whose screen bound meets the tile's slopes; each ray then walks
the tile's list nearest first and stops once the next candidate cannot be nearer than
the hit found (ground and ceiling are tested first). `max_depth` (default NO_HIT_DEPTH)
clamps the image: the policy input clamps depth at 24 m, so it is rendered to 24 m
(`QuadEnv.depth_input`), which culls everything farther.

Swarms (`swarm=`, taichi_quad/swarm.py): camera b also sees the other cameras of its
group (b // G == i // G, i != b) as spheroids of radius r and vertical semi-axis h r
centred on their positions (`geometry.ray_spheroid`), and reads scene b // G of a
scene batch of B / G. They join the culling lists as rows n_rows + i (n_rows = the
packed scene's rows), culled by their bounding sphere (centre, r) like spheres; with
groups of one there are no such rows.
"""
import math

import taichi as ti
import torch

from . import _ti
from .geometry import INF, ray_plane_z, ray_primitive, ray_spheroid, vec2, vec3
from .scene import (
    HEADER_CEILING,
    HEADER_GROUND,
    PRIM_BOX,
    PRIM_CYLINDER,
    PRIM_CYLINDER_H,
    PRIM_SPHERE,
    ROW_BOUND,
    Scene,
)
from .swarm import SINGLE, Swarm

NO_HIT_DEPTH = 100.0
"""Depth (m) of a pixel whose ray meets nothing within this planar depth."""
DEFAULT_WIDTH = 64
DEFAULT_HEIGHT = 48
DEFAULT_FOV_X_HALF_TAN = 0.82
"""tan of half the horizontal field of view (both published configs)."""
TILE = 8
"""Side in pixels of a culling tile."""
CONE_MARGIN = 1e-9
"""Widening of each tile cone's cos(theta) and of the cull thresholds, far above the
rounding of the tests, so culling is conservative."""
ORTHONORMAL_TOL = 1e-3
"""max |R^T R - I| accepted for a camera rotation."""

DEPTH_CLAMP = (0.3, 24.0)
DEPTH_INPUT_SCALE = 3.0
DEPTH_INPUT_OFFSET = 0.6
"""Policy input x = DEPTH_INPUT_SCALE / clamp(depth, 0.3, 24) - DEPTH_INPUT_OFFSET."""
DEPTH_NOISE_STD = 0.02
POLICY_POOL = 4
"""Max-pool window: 64 x 48 -> the policy's 16 x 12."""


@ti.func
def pixel_slope(i, n):
    """1 - 2 (i + 1/2) / n: the pixel's offset on the image plane, in units of tan."""
    return 1.0 - 2.0 * (ti.cast(i, ti.f64) + 0.5) / ti.cast(n, ti.f64)


@ti.func
def cone_keeps_ball(v, axis, cos_t, sin_t, radius):
    """Does the ball (centre offset v from the apex, radius) meet the cone?"""
    along = v.dot(axis)
    lateral = ti.sqrt(ti.max(v.dot(v) - along * along, 0.0))
    slack = CONE_MARGIN * (1.0 + v.norm())
    return along >= -radius - slack and lateral * cos_t - along * sin_t <= radius + slack


@ti.func
def wedge_keeps_disk(v2, axis2, sin_t, radius):
    """Does the disk (centre v2 from the apex in the plane normal to a cylinder axis)
    meet the cone's projection, with axis2 the cone axis projected on that plane?"""
    m = axis2.norm()
    keep = True
    if sin_t < m:
        sin_w = sin_t / m
        cos_w = ti.sqrt(1.0 - sin_w * sin_w)
        a2 = axis2 / m
        along = v2.dot(a2)
        lateral = ti.abs(v2[0] * a2[1] - v2[1] * a2[0])
        slack = CONE_MARGIN * (1.0 + v2.norm())
        keep = along >= -radius - slack and lateral * cos_w - along * sin_w <= radius + slack
    return keep


@ti.func
def cull_test(prims: ti.template(), sb, row, o, forward, axis, cos_t, sin_t, d_max, max_depth):
    """(keep, t_near) of packed row `row` for the cone (axis, theta) of rays from o:
    keep = the primitive may meet a ray of the cone; t_near = a lower bound on the
    depth of any hit of a ray with |d| <= d_max (balls: V.f - rho; cylinders: a hit at
    depth t is t |d_2d| <= t d_max from o in the plane normal to the axis, so
    t >= (|V_2d| - r) / d_max)."""
    kind = ti.cast(prims[sb, row, 0], ti.i32)
    keep = kind >= 0
    radius = prims[sb, row, ROW_BOUND]
    t_near = -INF
    if kind == PRIM_SPHERE or kind == PRIM_BOX:
        v = vec3(prims[sb, row, 1], prims[sb, row, 2], prims[sb, row, 3]) - o
        t_near = v.dot(forward) - radius
        keep = keep and t_near <= max_depth and cone_keeps_ball(v, axis, cos_t, sin_t, radius)
    elif kind == PRIM_CYLINDER:
        v2 = vec2(prims[sb, row, 1] - o[0], prims[sb, row, 2] - o[1])
        t_near = (v2.norm() - radius) / d_max
        keep = keep and t_near <= max_depth and wedge_keeps_disk(v2, vec2(axis[0], axis[1]), sin_t, radius)
    elif kind == PRIM_CYLINDER_H:
        v2 = vec2(prims[sb, row, 1] - o[0], prims[sb, row, 2] - o[2])
        t_near = (v2.norm() - radius) / d_max
        keep = keep and t_near <= max_depth and wedge_keeps_disk(v2, vec2(axis[0], axis[2]), sin_t, radius)
    return keep, t_near


@ti.func
def cull_row(prims: ti.template(), cams: ti.template(), sb, row, o, forward, axis, cos_t, sin_t, d_max,
             drone_radius, max_depth):
    """`cull_test` of a scene row, or of drone i = row - n_rows (a swarm's other drone,
    culled by its bounding sphere: centre cams[i, 0:3], radius r)."""
    n_rows = prims.shape[1]
    keep = False
    t_near = -INF
    if row < n_rows:
        keep, t_near = cull_test(prims, sb, row, o, forward, axis, cos_t, sin_t, d_max, max_depth)
    else:
        i = row - n_rows
        v = vec3(cams[i, 0], cams[i, 1], cams[i, 2]) - o
        t_near = v.dot(forward) - drone_radius
        keep = t_near <= max_depth and cone_keeps_ball(v, axis, cos_t, sin_t, drone_radius)
    return keep, t_near


@ti.func
def ray_row(prims: ti.template(), cams: ti.template(), sb, row, o, d, drone_radius, drone_height):
    """`ray_primitive` of a scene row, or the ray against drone i = row - n_rows."""
    n_rows = prims.shape[1]
    t = INF
    if row < n_rows:
        t = ray_primitive(prims, sb, row, o, d)
    else:
        i = row - n_rows
        t = ray_spheroid(o, d, vec3(cams[i, 0], cams[i, 1], cams[i, 2]), drone_radius, drone_height)
    return t


CAM_POS, CAM_ROT, CAM_TAN_X, CAM_DIM = 0, 3, 12, 13
"""Packed camera row: position (3), R row-major (9), tan_x (1)."""


@ti.func
def load_camera(cams: ti.template(), b):
    """(o, forward, left, up, tan_x) of camera b."""
    o = vec3(cams[b, 0], cams[b, 1], cams[b, 2])
    forward = vec3(cams[b, 3], cams[b, 6], cams[b, 9])
    left = vec3(cams[b, 4], cams[b, 7], cams[b, 10])
    up = vec3(cams[b, 5], cams[b, 8], cams[b, 11])
    return o, forward, left, up, cams[b, CAM_TAN_X]


# Screen bounds. A ray d = f + s_u u + s_v l is known by its slopes (s_u, s_v); a row's
# screen bound is a set of slopes that holds every ray that can meet it (BOUND_ALL: no
# bound). BOUND_RECT, a ball (c, rho) wholly in front of the camera, V = c - o with
# a = V.f > rho: for b = V.l, the rays' s_v lie between the slopes of the tangents from
# the apex to the disk the ball projects to in the (f, l) plane, the roots of
#     s^2 (a^2 - rho^2) - 2 a b s + b^2 - rho^2 = 0,
# and likewise s_u with b = V.u. BOUND_WEDGE, an infinite cylinder seen from outside:
# the rays' projections d2 on the plane normal to its axis point into the wedge of the
# tangents to its circle (centre V2 from the apex, radius r), i.e.
#     g1 x d2 >= 0 and g2 x d2 >= 0,  g1 = q V2 - r V2_perp,  g2 = -(q V2 + r V2_perp),
# q = sqrt(|V2|^2 - r^2), V2_perp = V2 turned by +90 deg; with d2 = f2 + s_u u2 + s_v l2,
# each is a half-plane c0 + c_u s_u + c_v s_v >= 0. A tile (slopes in a rectangle) keeps
# a row if its bound meets the rectangle (a wedge: if both half-planes do).
BOUND_ALL, BOUND_RECT, BOUND_WEDGE = 0, 1, 2
BOUND_MIN_GAP = 1e-4
"""Bounds only where a^2 - rho^2 (|V2|^2 - r^2) exceeds this fraction of a^2 (|V2|^2), so
their rounding stays far below CONE_MARGIN; nearer rows get BOUND_ALL."""

# The lists of camera b: lists[b, column, entry]. Tile t owns columns TILE_COLUMNS t +
# (KEY, TILE_KEY, ROW): its kept entries in the image's order. The image list owns the
# LIST_COLUMNS columns from TILE_COLUMNS T on: sorted by key, KEY (lower bound on the
# depth of any hit) and SRC (where its entry lies); entry k unsorted: ROW, KIND, P0..P5
# (the bound), NUMER (cylinders: |V2| - r, the tile's key is then NUMER / d_max if
# larger than KEY; balls: -INF, their KEY holds for every tile). The next column holds
# the image list's count.
KEY, SRC, ROW, KIND, P0, NUMER = 0, 1, 2, 3, 4, 10
TILE_KEY = 1
LIST_COLUMNS = 11
TILE_COLUMNS = 3


@ti.func
def slope_range(a, b, radius):
    """(lo, hi): the slopes of the tangents from the apex to the disk of `radius` centred
    (a, b) in a plane (a: along the axis), widened by CONE_MARGIN."""
    gap = a * a - radius * radius
    root = radius * ti.sqrt(a * a + b * b - radius * radius)
    lo = (a * b - root) / gap
    hi = (a * b + root) / gap
    return lo - CONE_MARGIN * (1.0 + ti.abs(lo)), hi + CONE_MARGIN * (1.0 + ti.abs(hi))


@ti.func
def half_plane(g, f2, u2, l2):
    """(c0, c_u, c_v) of g x d2 for d2 = f2 + s_u u2 + s_v l2."""
    return (g[0] * f2[1] - g[1] * f2[0], g[0] * u2[1] - g[1] * u2[0], g[0] * l2[1] - g[1] * l2[0])


@ti.func
def screen_bound(prims: ti.template(), cams: ti.template(), lists: ti.template(), b, at, slot, sb, row, o,
                 forward, left, up, drone_radius):
    """Write row `row`'s screen bound (KIND, P0..P5) and NUMER into entry `slot` of
    camera b's list whose first column is `at`."""
    n_rows = prims.shape[1]
    kind = PRIM_SPHERE
    centre = vec3(0.0, 0.0, 0.0)
    radius = drone_radius
    if row < n_rows:
        kind = ti.cast(prims[sb, row, 0], ti.i32)
        centre = vec3(prims[sb, row, 1], prims[sb, row, 2], prims[sb, row, 3])
        radius = prims[sb, row, ROW_BOUND]
    else:
        i = row - n_rows
        centre = vec3(cams[i, 0], cams[i, 1], cams[i, 2])
    bound = BOUND_ALL
    p = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    numer = -INF
    if kind == PRIM_SPHERE or kind == PRIM_BOX:
        v = centre - o
        a = v.dot(forward)
        if a > radius and a * a - radius * radius > BOUND_MIN_GAP * a * a:
            bound = BOUND_RECT
            p[0], p[1] = slope_range(a, v.dot(left), radius)
            p[2], p[3] = slope_range(a, v.dot(up), radius)
    else:
        # Vertical cylinders in the (x, y) plane, horizontal ones (axis y) in (x, z).
        j = 1 if kind == PRIM_CYLINDER else 2
        v2 = vec2(centre[0] - o[0], centre[1] - o[j])
        f2, u2, l2 = vec2(forward[0], forward[j]), vec2(up[0], up[j]), vec2(left[0], left[j])
        dist2 = v2.dot(v2)
        numer = ti.sqrt(dist2) - radius
        if dist2 - radius * radius > BOUND_MIN_GAP * dist2:
            bound = BOUND_WEDGE
            q = ti.sqrt(dist2 - radius * radius)
            perp = vec2(-v2[1], v2[0])
            g1 = (q * v2 - radius * perp) / dist2
            g2 = -(q * v2 + radius * perp) / dist2
            p[0], p[1], p[2] = half_plane(g1, f2, u2, l2)
            p[3], p[4], p[5] = half_plane(g2, f2, u2, l2)
    lists[b, at + KIND, slot] = bound
    for c in ti.static(range(6)):
        lists[b, at + P0 + c, slot] = p[c]
    lists[b, at + NUMER, slot] = numer


@ti.func
def bound_meets_tile(lists: ti.template(), b, at, k, su_lo, su_hi, sv_lo, sv_hi, slack):
    """Does entry k's screen bound meet the tile's slope rectangle?"""
    bound = ti.cast(lists[b, at + KIND, k], ti.i32)
    keep = True
    if bound == BOUND_RECT:
        keep = (lists[b, at + P0 + 1, k] >= sv_lo and lists[b, at + P0, k] <= sv_hi
                and lists[b, at + P0 + 3, k] >= su_lo and lists[b, at + P0 + 2, k] <= su_hi)
    elif bound == BOUND_WEDGE:
        for h in ti.static(range(2)):
            c0 = lists[b, at + P0 + 3 * h, k]
            cu = lists[b, at + P0 + 3 * h + 1, k]
            cv = lists[b, at + P0 + 3 * h + 2, k]
            if c0 + ti.max(cu * su_lo, cu * su_hi) + ti.max(cv * sv_lo, cv * sv_hi) < -slack:
                keep = False
    return keep


@ti.func
def image_list(prims: ti.template(), cams: ti.template(), lists: ti.template(), b, n_tiles, height, width, group,
               cull, drone_radius, max_depth):
    """Pass 1 for camera b: the rows that can meet a ray of the image (the image's cone:
    axis f, half-angle to the corner rays, |d| <= the corner's), their screen bounds,
    and their order by the lower bound on the depth of a hit (insertion sort of (KEY,
    SRC) pairs, once per image), into slot n_tiles; the count into [b, n_tiles + 1, 0, 0]."""
    n_prims = prims.shape[1] - 1
    n_rows = prims.shape[1]
    img = n_tiles * TILE_COLUMNS  # the image list's first column
    sb = b // (cams.shape[0] // prims.shape[0])
    o, forward, left, up, tan_x = load_camera(cams, b)
    tan_y = tan_x * height / width
    corner = vec3(1.0, pixel_slope(0, width) * tan_x, pixel_slope(0, height) * tan_y)
    cos_t = 1.0 / corner.norm() - CONE_MARGIN
    sin_t = ti.sqrt(ti.max(1.0 - cos_t * cos_t, 0.0))
    first = (b // group) * group
    count = 0
    for k in range(n_prims + group):
        row = k + 1
        if k >= n_prims:
            row = n_rows + first + k - n_prims  # drone first + j of this group
        drone = row - n_rows
        if k < n_prims or (drone != b and drone < cams.shape[0]):
            keep, t_near = cull_row(prims, cams, sb, row, o, forward, forward, cos_t, sin_t, corner.norm(),
                                    drone_radius, max_depth)
            if cull == 0:
                keep = True
                if row < n_rows:
                    keep = prims[sb, row, 0] >= 0.0  # not a padding row
                t_near = -INF
            if keep:
                lists[b, img + ROW, count] = row
                screen_bound(prims, cams, lists, b, img, count, sb, row, o, forward, left, up, drone_radius)
                if cull == 0:  # the reference: every ray tests every row
                    lists[b, img + KIND, count] = BOUND_ALL
                    lists[b, img + NUMER, count] = -INF
                slot = count
                while slot > 0 and lists[b, img + KEY, slot - 1] > t_near:
                    lists[b, img + KEY, slot] = lists[b, img + KEY, slot - 1]
                    lists[b, img + SRC, slot] = lists[b, img + SRC, slot - 1]
                    slot -= 1
                lists[b, img + KEY, slot] = t_near
                lists[b, img + SRC, slot] = count
                count += 1
    lists[b, img + LIST_COLUMNS, 0] = count


@ti.func
def tile_pixels(tile_id, tile, height, width):
    """(u0, u1, v0, v1): the first and last rows and columns of tile `tile_id`."""
    tiles_v = (width + tile - 1) // tile
    u0 = (tile_id // tiles_v) * tile
    v0 = (tile_id % tiles_v) * tile
    return u0, ti.min(u0 + tile, height) - 1, v0, ti.min(v0 + tile, width) - 1


@ti.func
def tile_list(cams: ti.template(), lists: ti.template(), b, tile_id, n_tiles, u0, u1, v0, v1, height, width):
    """Pass 2's culling for camera b's tile: keep of the image's sorted list the rows whose
    screen bound meets the tile's slopes (order kept) in slot tile_id; returns the count."""
    img, own = n_tiles * TILE_COLUMNS, tile_id * TILE_COLUMNS  # the image's and the tile's first columns
    tan_x = cams[b, CAM_TAN_X]
    tan_y = tan_x * height / width
    # The tile's slopes (pixel_slope falls along rows and columns).
    su_hi, su_lo = pixel_slope(u0, height) * tan_y, pixel_slope(u1, height) * tan_y
    sv_hi, sv_lo = pixel_slope(v0, width) * tan_x, pixel_slope(v1, width) * tan_x
    slack = CONE_MARGIN * (1.0 + ti.max(-su_lo, su_hi) + ti.max(-sv_lo, sv_hi))
    # |d| <= d_max for every ray of the tile (the corners are the longest).
    d_max = ti.sqrt(1.0 + ti.max(sv_lo * sv_lo, sv_hi * sv_hi) + ti.max(su_lo * su_lo, su_hi * su_hi))
    count = 0
    for k in range(ti.cast(lists[b, img + LIST_COLUMNS, 0], ti.i32)):
        src = ti.cast(lists[b, img + SRC, k], ti.i32)
        if bound_meets_tile(lists, b, img, src, su_lo, su_hi, sv_lo, sv_hi, slack):
            key = lists[b, img + KEY, k]
            lists[b, own + KEY, count] = key
            lists[b, own + TILE_KEY, count] = ti.max(key, lists[b, img + NUMER, src] / d_max)
            lists[b, own + ROW, count] = lists[b, img + ROW, src]
            count += 1
    return count


@ti.func
def tile_camera(prims: ti.template(), cams: ti.template(), b, height, width):
    """What every ray of camera b needs, loaded once per tile: (scene index, o, forward,
    left, up, tan_x, tan_y, ground, ceiling)."""
    sb = b // (cams.shape[0] // prims.shape[0])
    o, forward, left, up, tan_x = load_camera(cams, b)
    return (sb, o, forward, left, up, tan_x, tan_x * height / width, prims[sb, 0, HEADER_GROUND],
            prims[sb, 0, HEADER_CEILING])


@ti.func
def cast_ray(prims: ti.template(), cams: ti.template(), lists: ti.template(), b, tile_id, count, sb, o, d, ground,
             ceiling, bound, drone_radius, drone_height):
    """Depth along ray d from o of camera b, or `bound` if nothing is nearer: the tile's
    candidates nearest first, until the next (whose key bounds all later ones) can only
    be farther than the hit already found; a candidate whose tile key already says so is
    skipped. Ground and ceiling first."""
    own = tile_id * TILE_COLUMNS
    t_best = ti.min(ray_plane_z(o, d, ground), ray_plane_z(o, d, ceiling), bound)
    for k in range(count):
        if lists[b, own + KEY, k] >= t_best:
            break
        if lists[b, own + TILE_KEY, k] < t_best:
            row = ti.cast(lists[b, own + ROW, k], ti.i32)
            t_best = ti.min(t_best, ray_row(prims, cams, sb, row, o, d, drone_radius, drone_height))
    return t_best


@ti.kernel
def render_kernel(prims: ti.types.ndarray(), cams: ti.types.ndarray(), lists: ti.types.ndarray(),
                  depth: ti.types.ndarray(), tile: ti.i32, cull: ti.i32, group: ti.i32,
                  drone_radius: ti.f64, drone_height: ti.f64, max_depth: ti.f64):
    """prims [Bs, 1 + N, 8] packed scene (Bs = 1, B / group or B); cams [B, 13]: pos, R
    row-major, tan_x (see CAM_*); lists [B, TILE_COLUMNS T + LIST_COLUMNS + 1, N + group
    - 1] float64 scratch for the T tiles' and the image's lists (see KEY...); depth
    [B, H, W] out. group,
    drone_radius, drone_height: the swarm's G, r, h (G = 1: no drones). Depths beyond
    max_depth are reported as max_depth."""
    height, width = depth.shape[1], depth.shape[2]
    n_tiles = ((height + tile - 1) // tile) * ((width + tile - 1) // tile)
    for b in range(depth.shape[0]):
        image_list(prims, cams, lists, b, n_tiles, height, width, group, cull, drone_radius, max_depth)
    for b, tile_id in ti.ndrange(depth.shape[0], n_tiles):
        u0, u1, v0, v1 = tile_pixels(tile_id, tile, height, width)
        count = tile_list(cams, lists, b, tile_id, n_tiles, u0, u1, v0, v1, height, width)
        sb, o, forward, left, up, tan_x, tan_y, ground, ceiling = tile_camera(prims, cams, b, height, width)
        for u in range(u0, u1 + 1):
            su = pixel_slope(u, height) * tan_y
            for v in range(v0, v1 + 1):
                d = forward + su * up + pixel_slope(v, width) * tan_x * left
                depth[b, u, v] = cast_ray(prims, cams, lists, b, tile_id, count, sb, o, d, ground, ceiling,
                                          max_depth, drone_radius, drone_height)


_scratch: dict = {}


def _tile_lists(batch_size: int, num_tiles: int, num_rows: int) -> torch.Tensor:
    key = (batch_size, num_tiles, num_rows, _ti.device())
    if key not in _scratch:
        _scratch.clear()
        _scratch[key] = torch.empty(batch_size, TILE_COLUMNS * num_tiles + LIST_COLUMNS + 1, max(num_rows, 1),
                                    dtype=torch.float64, device=_ti.device())
    return _scratch[key]


def check_camera(scene: Scene, pos: torch.Tensor, R: torch.Tensor, swarm: Swarm | None = None) -> int:
    """Validate a camera batch against a scene batch (of 1, B, or B / G with a swarm of
    groups of G); returns B. ValueError otherwise."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a taichi_quad.Scene, got {type(scene).__name__}")
    if not isinstance(pos, torch.Tensor) or pos.dim() != 2 or pos.shape[1] != 3:
        raise ValueError(f"pos must be a tensor of shape [B, 3], got "
                         f"{list(pos.shape) if isinstance(pos, torch.Tensor) else type(pos).__name__}")
    B = pos.shape[0]
    if not isinstance(R, torch.Tensor) or tuple(R.shape) != (B, 3, 3):
        raise ValueError(f"R must be a tensor of shape [{B}, 3, 3], got "
                         f"{list(R.shape) if isinstance(R, torch.Tensor) else type(R).__name__}")
    if pos.dtype not in (torch.float32, torch.float64) or R.dtype != pos.dtype:
        raise ValueError(f"pos and R must share a float dtype, got {pos.dtype} and {R.dtype}")
    _ti.check_device("pos", pos)
    _ti.check_device("R", R)
    if swarm is not None and swarm.group_size > 1:
        swarm.check_batch(B, scene.batch_size)
    elif scene.batch_size not in (1, B):
        raise ValueError(f"scene batch size {scene.batch_size} matches neither 1 nor B = {B}")
    if not bool(torch.isfinite(pos).all()):
        raise ValueError("pos contains NaN or inf")
    if not bool(torch.isfinite(R).all()):
        raise ValueError("R contains NaN or inf")
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    err = (R.transpose(1, 2) @ R - eye).abs().amax().item() if B else 0.0
    if err > ORTHONORMAL_TOL:
        raise ValueError(f"R is not orthonormal: max |R^T R - I| = {err:.3g} > {ORTHONORMAL_TOL}")
    # det R = forward . (left x up), the triple product of the columns (torch.linalg.det
    # of a batch of 3 x 3 matrices is an LU per matrix, slower than the render it guards).
    det = (R[:, :, 0].double() * torch.linalg.cross(R[:, :, 1].double(), R[:, :, 2].double(), dim=1)).sum(dim=1)
    if B and bool((det < 0).any()):
        b = int((det < 0).nonzero()[0, 0])
        raise ValueError(f"R[{b}] has det -1: a reflection, not a rotation (columns forward, left, up "
                         f"must be right-handed)")
    return B


def check_fov(fov_x_half_tan, batch_size: int, dtype: torch.dtype) -> torch.Tensor:
    """tan(fov_x / 2) as a tensor [B] of `dtype`: a positive number shared by every
    camera, or a tensor [B] (or of one element) of positive numbers, one per camera.
    ValueError otherwise."""
    if isinstance(fov_x_half_tan, torch.Tensor):
        fov = fov_x_half_tan.detach()
        if fov.numel() == 1:
            fov = fov.reshape(1).expand(batch_size)
        if tuple(fov.shape) != (batch_size,):
            raise ValueError(f"fov_x_half_tan must be a number or a tensor of shape [{batch_size}], "
                             f"got shape {list(fov_x_half_tan.shape)}")
        if not fov.dtype.is_floating_point:
            raise ValueError(f"fov_x_half_tan must be a float tensor, got {fov.dtype}")
    else:
        if isinstance(fov_x_half_tan, bool) or not isinstance(fov_x_half_tan, (int, float)):
            raise ValueError(f"fov_x_half_tan must be a number or a tensor of shape [{batch_size}], "
                             f"got {type(fov_x_half_tan).__name__}")
        fov = torch.full((batch_size,), float(fov_x_half_tan), dtype=torch.float64)
    if not bool(torch.isfinite(fov).all() and (fov > 0).all()):
        raise ValueError(f"fov_x_half_tan must be positive and finite, got {fov_x_half_tan}")
    return fov.to(dtype)


def render_depth(scene: Scene, pos: torch.Tensor, R: torch.Tensor, width: int = DEFAULT_WIDTH,
                 height: int = DEFAULT_HEIGHT, fov_x_half_tan: float | torch.Tensor = DEFAULT_FOV_X_HALF_TAN,
                 tile: int = TILE, cull: bool = True, swarm: Swarm | None = None,
                 max_depth: float = NO_HIT_DEPTH) -> torch.Tensor:
    """Depth images [B, height, width] (dtype of pos) of cameras at pos [B, 3] with axes
    R [B, 3, 3] (columns forward, left, up); a scene batch of 1 is shared by all B.
    `fov_x_half_tan`, tan of half the horizontal field of view: one number for every
    camera or a tensor [B], one per camera (one kernel launch either way).
    `cull=False` casts every ray against every primitive (same image, slower).
    `swarm` (groups of G): each camera also sees the other drones of its group, at their
    positions pos, as spheroids (see the module docstring); the scene batch may be B / G.
    `max_depth`: depths beyond it read max_depth (exactly `render_depth(...).clamp(max=
    max_depth)`, faster: what lies beyond is culled)."""
    B, fov = _check_render(scene, pos, R, width, height, tile, fov_x_half_tan, swarm)
    depth = torch.empty(B, height, width, dtype=pos.dtype, device=pos.device)
    if B:
        render_kernel(*_kernel_inputs(scene, pos, R, fov, width, height, tile, swarm, depth), int(tile),
                      int(bool(cull)), *(swarm or SINGLE).kernel_args(), float(max_depth))
    return depth


def _check_render(scene, pos, R, width, height, tile, fov_x_half_tan, swarm) -> tuple[int, torch.Tensor]:
    """(B, fov [B]) of a valid render call; ValueError naming the problem otherwise."""
    B = check_camera(scene, pos, R, swarm)
    if width < 1 or height < 1 or tile < 1:
        raise ValueError(f"width, height and tile must be >= 1, got {width}, {height}, {tile}")
    return B, check_fov(fov_x_half_tan, B, pos.dtype).to(pos.device)


def _kernel_inputs(scene, pos, R, fov, width, height, tile, swarm, out) -> tuple:
    """(prims, cams, lists, out): the render kernels' packed scene, cameras and scratch."""
    B = pos.shape[0]
    prims = scene.packed().to(pos.device)
    cams = torch.cat([pos.detach(), R.detach().reshape(B, 9), fov[:, None]], dim=1)
    num_tiles = ((height + tile - 1) // tile) * ((width + tile - 1) // tile)
    group = (swarm or SINGLE).group_size
    return prims, cams, _tile_lists(B, num_tiles, prims.shape[1] - 1 + group - 1), out


def camera_rotation(R: torch.Tensor, pitch_deg: float | torch.Tensor) -> torch.Tensor:
    """Camera axes [..., 3, 3] of a camera mounted pitched up by pitch_deg about the
    body's left axis: forward_c = cos(p) f + sin(p) u, left_c = l, up_c = -sin(p) f + cos(p) u,
    i.e. R_cam = R R_pitch. `pitch_deg`: one angle, or a tensor of R's batch shape
    (`[B]` for R [B, 3, 3]), one per camera."""
    p = torch.as_tensor(pitch_deg, dtype=torch.float64).detach() * (math.pi / 180.0)
    c, s = torch.cos(p).to(R.device, R.dtype), torch.sin(p).to(R.device, R.dtype)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    pitch = torch.stack([c, zero, -s, zero, one, zero, s, zero, c], dim=-1).reshape(*p.shape, 3, 3)
    return R @ pitch


# Counter-based Gaussian noise: pixel (b, u, v) of a frame drawn with `seed` gets
#   n = G[hash32(seed ^ hash32(c)) >> (32 - NOISE_TABLE_BITS)],   c = (b H + u) W + v,
# where G is a fixed table of 2^NOISE_TABLE_BITS standard normal draws: one integer hash
# and one load per pixel (for a frame of 64 x 48 x 64 pixels on 2 cores, 0.9 ms; a log
# and a cos per pixel, Box-Muller, took 5.6 ms). Deterministic whatever the thread
# schedule; the seed comes from a torch.Generator.
NOISE_TABLE_BITS = 16
NOISE_TABLE_SEED = 20240402
_noise_table = None


def _build_noise_table() -> None:
    """The table G as a Taichi field (rebuilt when Taichi is re-initialised on another arch)."""
    global _noise_table
    _noise_table = ti.field(ti.f32, shape=1 << NOISE_TABLE_BITS)
    _noise_table.from_torch(torch.randn(1 << NOISE_TABLE_BITS,
                                        generator=torch.Generator().manual_seed(NOISE_TABLE_SEED)))


_ti.on_init(_build_noise_table)


@ti.func
def hash32(x: ti.u32) -> ti.u32:
    """A 32-bit integer mixer (Wellons' lowbias32)."""
    x ^= x >> 16
    x *= ti.u32(0x7FEB352D)
    x ^= x >> 15
    x *= ti.u32(0x846CA68B)
    x ^= x >> 16
    return x


@ti.func
def gaussian_noise(seed: ti.u32, counter: ti.u32) -> ti.f64:
    index = hash32(seed ^ hash32(counter)) >> ti.u32(32 - NOISE_TABLE_BITS)
    return ti.cast(_noise_table[ti.cast(index, ti.i32)], ti.f64)


@ti.kernel
def pixel_noise_kernel(out: ti.types.ndarray(), seed: ti.u32):
    H, W = out.shape[1], out.shape[2]
    for b, u, v in out:
        out[b, u, v] = gaussian_noise(seed, ti.cast((b * H + u) * W + v, ti.u32))


def pixel_noise(batch_size: int, height: int, width: int, seed: int) -> torch.Tensor:
    """The standard normal noise [B, H, W] that `depth_to_policy_input` adds (times its
    std) to a frame drawn with `seed`."""
    out = torch.empty(batch_size, height, width, dtype=torch.float64, device=_ti.device())
    pixel_noise_kernel(out, int(seed))
    return out


@ti.kernel
def policy_input_kernel(depth: ti.types.ndarray(), out: ti.types.ndarray(), seed: ti.u32,
                        noise_std: ti.f64):
    """out[b, i, j] = max over the 4 x 4 block of 3 / clamp(depth, 0.3, 24) - 0.6 + noise."""
    H, W = depth.shape[1], depth.shape[2]
    for b, i, j in ti.ndrange(out.shape[0], out.shape[1], out.shape[2]):
        best = -INF
        for di, dj in ti.static(ti.ndrange(POLICY_POOL, POLICY_POOL)):
            u, v = i * POLICY_POOL + di, j * POLICY_POOL + dj
            d = ti.min(ti.max(ti.cast(depth[b, u, v], ti.f64), DEPTH_CLAMP[0]), DEPTH_CLAMP[1])
            x = DEPTH_INPUT_SCALE / d - DEPTH_INPUT_OFFSET
            if noise_std > 0.0:
                x += noise_std * gaussian_noise(seed, ti.cast((b * H + u) * W + v, ti.u32))
            best = ti.max(best, x)
        out[b, i, j] = best


def depth_to_policy_input(depth: torch.Tensor, noise_std: float = DEPTH_NOISE_STD,
                          generator: torch.Generator = None) -> torch.Tensor:
    """[B, H, W] depth -> [B, H/4, W/4] policy input (64 x 48 -> 16 x 12):
    x = 3 / clamp(depth, 0.3, 24) - 0.6 + N(0, noise_std^2), then max-pool 4 x 4.
    One fused kernel; the noise is counter-based, seeded by one draw from `generator`."""
    _check_policy_depth(depth)
    seed = int(torch.randint(0, 2**32 - 1, (1,), generator=generator)) if noise_std > 0 else 0
    depth = depth.detach().contiguous()
    out = torch.empty(depth.shape[0], depth.shape[1] // POLICY_POOL, depth.shape[2] // POLICY_POOL,
                      dtype=depth.dtype, device=depth.device)
    policy_input_kernel(depth, out, seed, float(noise_std))
    return out


def _check_policy_depth(depth: torch.Tensor) -> None:
    _ti.check_device("depth", depth)
    if depth.dim() != 3 or depth.shape[1] % POLICY_POOL or depth.shape[2] % POLICY_POOL:
        raise ValueError(f"depth must be [B, H, W] with H and W multiples of {POLICY_POOL}, "
                         f"got {list(depth.shape)}")


SHADE_NEAR, SHADE_FAR = 0.3, 30.0
"""Depth shading for people (`shade_depth`): brightest at SHADE_NEAR m, darkest at
SHADE_FAR m and beyond (log scale)."""
SHADE_SKY = (22, 26, 52)
"""Colour of rays that hit nothing."""


def shade_depth(depth):
    """Planar depth [H, W] (m, a tensor or array) -> uint8 RGB [H, W, 3]: grey from white
    at SHADE_NEAR to black at SHADE_FAR (log scale), rays that hit nothing in SHADE_SKY.
    For videos and `render()` frames, not the policy's input."""
    import numpy as np

    d = np.asarray(depth.detach().cpu().numpy() if hasattr(depth, "detach") else depth, dtype=np.float64)
    t = np.clip(np.log(np.clip(d, SHADE_NEAR, None) / SHADE_NEAR) / math.log(SHADE_FAR / SHADE_NEAR), 0.0, 1.0)
    grey = np.round(255.0 * (1.0 - t) ** 1.3).astype(np.uint8)
    out = np.repeat(grey[..., None], 3, axis=2)
    out[d >= 0.999 * NO_HIT_DEPTH] = SHADE_SKY
    return out
