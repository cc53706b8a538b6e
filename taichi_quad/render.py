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
per environment, the primitives that can meet a ray of the whole image; a second, per
environment and image tile of TILE x TILE pixels, keeps of those the primitives that
can meet a ray of the tile: the tile's rays lie in a cone (axis through the tile's centre, half-angle
theta to its farthest corner ray); a sphere or box is kept if its bounding sphere
(c, rho) meets the cone, i.e. with V = c - pos, along = V.a, lateral = |V x a|,
    lateral cos(theta) - along sin(theta) <= rho  and  along >= -rho,
and its planar depth V.f - rho <= NO_HIT_DEPTH; an infinite cylinder (axis e) is kept
if its circle meets, in the plane normal to e, the wedge the cone projects to, of
half-angle psi with sin(psi) = sin(theta) / |a - (a.e) e| (all directions when that
exceeds 1). The kept list is sorted by a lower bound on the depth of any hit of the
tile's rays; each ray then walks it nearest first and stops once the next candidate
cannot be nearer than the hit found (ground and ceiling are tested first).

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

_ti.init()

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
def cull_test(prims: ti.template(), sb, row, o, forward, axis, cos_t, sin_t, d_max):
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
        keep = keep and t_near <= NO_HIT_DEPTH and cone_keeps_ball(v, axis, cos_t, sin_t, radius)
    elif kind == PRIM_CYLINDER:
        v2 = vec2(prims[sb, row, 1] - o[0], prims[sb, row, 2] - o[1])
        t_near = (v2.norm() - radius) / d_max
        keep = keep and wedge_keeps_disk(v2, vec2(axis[0], axis[1]), sin_t, radius)
    elif kind == PRIM_CYLINDER_H:
        v2 = vec2(prims[sb, row, 1] - o[0], prims[sb, row, 2] - o[2])
        t_near = (v2.norm() - radius) / d_max
        keep = keep and wedge_keeps_disk(v2, vec2(axis[0], axis[2]), sin_t, radius)
    return keep, t_near


@ti.func
def cull_row(prims: ti.template(), cams: ti.template(), sb, row, o, forward, axis, cos_t, sin_t, d_max,
             drone_radius):
    """`cull_test` of a scene row, or of drone i = row - n_rows (a swarm's other drone,
    culled by its bounding sphere: centre cams[i, 0:3], radius r)."""
    n_rows = prims.shape[1]
    keep = False
    t_near = -INF
    if row < n_rows:
        keep, t_near = cull_test(prims, sb, row, o, forward, axis, cos_t, sin_t, d_max)
    else:
        i = row - n_rows
        v = vec3(cams[i, 0], cams[i, 1], cams[i, 2]) - o
        t_near = v.dot(forward) - drone_radius
        keep = t_near <= NO_HIT_DEPTH and cone_keeps_ball(v, axis, cos_t, sin_t, drone_radius)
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


@ti.kernel
def render_kernel(prims: ti.types.ndarray(), cams: ti.types.ndarray(), lists: ti.types.ndarray(),
                  depth: ti.types.ndarray(), tile: ti.i32, cull: ti.i32, group: ti.i32,
                  drone_radius: ti.f64, drone_height: ti.f64):
    """prims [Bs, 1 + N, 8] packed scene (Bs = 1, B / group or B); cams [B, 13]: pos, R
    row-major, tan_x (see CAM_*); lists [B, T + 1, N + group - 1, 2] float64 scratch: per
    tile the kept (t_near, row), sorted; slot T holds the whole image's kept rows (column
    1; count at [b, T, 0, 0]); depth [B, H, W] out. group, drone_radius, drone_height:
    the swarm's G, r, h (G = 1: no drones)."""
    height = depth.shape[1]
    width = depth.shape[2]
    tiles_u = (height + tile - 1) // tile
    tiles_v = (width + tile - 1) // tile
    n_tiles = tiles_u * tiles_v
    n_prims = prims.shape[1] - 1
    n_rows = prims.shape[1]
    per_scene = depth.shape[0] // prims.shape[0]

    # Pass 1, per environment: the primitives that can meet any ray of the image (the
    # image's cone: axis f, half-angle to the corner rays, |d| <= the corner's).
    for b in range(depth.shape[0]):
        sb = b // per_scene
        o, forward, left, up, tan_x = load_camera(cams, b)
        tan_y = tan_x * height / width
        corner = vec3(1.0, pixel_slope(0, width) * tan_x, pixel_slope(0, height) * tan_y)
        cos_t = 1.0 / corner.norm() - CONE_MARGIN
        sin_t = ti.sqrt(ti.max(1.0 - cos_t * cos_t, 0.0))
        count = 0
        for i in range(n_prims):
            keep, t_near = cull_test(prims, sb, i + 1, o, forward, forward, cos_t, sin_t, corner.norm())
            if keep or (cull == 0 and prims[sb, i + 1, 0] >= 0.0):
                lists[b, n_tiles, count, 1] = i + 1
                count += 1
        first = (b // group) * group
        for j in range(group):
            i = first + j
            if i != b and i < depth.shape[0]:
                keep, t_near = cull_row(prims, cams, sb, n_rows + i, o, forward, forward, cos_t, sin_t,
                                        corner.norm(), drone_radius)
                if keep or cull == 0:
                    lists[b, n_tiles, count, 1] = n_rows + i
                    count += 1
        lists[b, n_tiles, 0, 0] = count

    # Pass 2, per environment and tile: cull the image's list with the tile's cone,
    # sort by t_near, cast the tile's rays.
    for b, tile_id in ti.ndrange(depth.shape[0], n_tiles):
        sb = b // per_scene
        o, forward, left, up, tan_x = load_camera(cams, b)
        tan_y = tan_x * height / width
        ground = prims[sb, 0, HEADER_GROUND]
        ceiling = prims[sb, 0, HEADER_CEILING]
        u0 = (tile_id // tiles_v) * tile
        v0 = (tile_id % tiles_v) * tile
        u1 = ti.min(u0 + tile, height) - 1
        v1 = ti.min(v0 + tile, width) - 1

        # Tile cone in camera coordinates (forward, left, up), then in the world.
        su0 = pixel_slope(u0, height) * tan_y
        su1 = pixel_slope(u1, height) * tan_y
        sv0 = pixel_slope(v0, width) * tan_x
        sv1 = pixel_slope(v1, width) * tan_x
        axis_cam = vec3(1.0, 0.5 * (sv0 + sv1), 0.5 * (su0 + su1)).normalized()
        cos_t = ti.min(ti.min(axis_cam.dot(vec3(1.0, sv0, su0).normalized()),
                              axis_cam.dot(vec3(1.0, sv0, su1).normalized())),
                       ti.min(axis_cam.dot(vec3(1.0, sv1, su0).normalized()),
                              axis_cam.dot(vec3(1.0, sv1, su1).normalized()))) - CONE_MARGIN
        sin_t = ti.sqrt(ti.max(1.0 - cos_t * cos_t, 0.0))
        axis = axis_cam[0] * forward + axis_cam[1] * left + axis_cam[2] * up
        # |d| <= d_max for every ray of the tile (the corners are the longest).
        d_max = ti.sqrt(1.0 + ti.max(sv0 * sv0, sv1 * sv1) + ti.max(su0 * su0, su1 * su1))

        count = 0
        for k in range(ti.cast(lists[b, n_tiles, 0, 0], ti.i32)):
            row = ti.cast(lists[b, n_tiles, k, 1], ti.i32)
            keep, t_near = cull_row(prims, cams, sb, row, o, forward, axis, cos_t, sin_t, d_max, drone_radius)
            if cull == 0:
                keep = True
                t_near = -INF
            if keep:
                # Insertion into the list sorted by t_near.
                slot = count
                while slot > 0 and lists[b, tile_id, slot - 1, 0] > t_near:
                    lists[b, tile_id, slot, 0] = lists[b, tile_id, slot - 1, 0]
                    lists[b, tile_id, slot, 1] = lists[b, tile_id, slot - 1, 1]
                    slot -= 1
                lists[b, tile_id, slot, 0] = t_near
                lists[b, tile_id, slot, 1] = row
                count += 1

        # Cast the tile's rays, nearest candidates first, until the next can only be
        # farther than the hit already found.
        for u in range(u0, u1 + 1):
            su = pixel_slope(u, height) * tan_y
            for v in range(v0, v1 + 1):
                d = forward + su * up + pixel_slope(v, width) * tan_x * left
                t_best = ti.min(ray_plane_z(o, d, ground), ray_plane_z(o, d, ceiling))
                for k in range(count):
                    if lists[b, tile_id, k, 0] >= t_best:
                        break
                    row = ti.cast(lists[b, tile_id, k, 1], ti.i32)
                    t_best = ti.min(t_best, ray_row(prims, cams, sb, row, o, d, drone_radius, drone_height))
                depth[b, u, v] = ti.min(t_best, NO_HIT_DEPTH)


_scratch: dict = {}


def _tile_lists(batch_size: int, num_tiles: int, num_rows: int) -> torch.Tensor:
    key = (batch_size, num_tiles, num_rows, _ti.device())
    if key not in _scratch:
        _scratch.clear()
        _scratch[key] = torch.empty(batch_size, num_tiles, max(num_rows, 1), 2, dtype=torch.float64,
                                    device=_ti.device())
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
                 tile: int = TILE, cull: bool = True, swarm: Swarm | None = None) -> torch.Tensor:
    """Depth images [B, height, width] (dtype of pos) of cameras at pos [B, 3] with axes
    R [B, 3, 3] (columns forward, left, up); a scene batch of 1 is shared by all B.
    `fov_x_half_tan`, tan of half the horizontal field of view: one number for every
    camera or a tensor [B], one per camera (one kernel launch either way).
    `cull=False` casts every ray against every primitive (same image, slower).
    `swarm` (groups of G): each camera also sees the other drones of its group, at their
    positions pos, as spheroids (see the module docstring); the scene batch may be B / G."""
    B = check_camera(scene, pos, R, swarm)
    if width < 1 or height < 1 or tile < 1:
        raise ValueError(f"width, height and tile must be >= 1, got {width}, {height}, {tile}")
    fov = check_fov(fov_x_half_tan, B, pos.dtype).to(pos.device)
    depth = torch.empty(B, height, width, dtype=pos.dtype, device=pos.device)
    if B == 0:
        return depth
    prims = scene.packed().to(pos.device)
    cams = torch.cat([pos.detach(), R.detach().reshape(B, 9), fov[:, None]], dim=1)
    num_tiles = ((height + tile - 1) // tile) * ((width + tile - 1) // tile)
    group, radius, height_ratio = (swarm or SINGLE).kernel_args()
    lists = _tile_lists(B, num_tiles + 1, prims.shape[1] - 1 + group - 1)
    render_kernel(prims, cams, lists, depth, int(tile), int(bool(cull)), group, radius, height_ratio)
    return depth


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
