"""Eager-PyTorch twins of the Taichi depth renderer and policy input (tests only):
every ray against every primitive, vectorised, no culling."""
import math

import torch
import torch.nn.functional as F

from taichi_quad.geometry import PARALLEL_EPS
from taichi_quad.render import (
    DEFAULT_FOV_X_HALF_TAN,
    DEFAULT_HEIGHT,
    DEFAULT_WIDTH,
    DEPTH_CLAMP,
    DEPTH_INPUT_OFFSET,
    DEPTH_INPUT_SCALE,
    NO_HIT_DEPTH,
    POLICY_POOL,
    _check_policy_depth,
    check_camera,
)
from taichi_quad.scene import Scene


def pixel_rays(R: torch.Tensor, width: int, height: int, fov_x_half_tan) -> torch.Tensor:
    """[B, H, W, 3] ray directions d (unit component along the optical axis);
    `fov_x_half_tan` one number or one per camera [B]."""
    dtype = R.dtype
    tan_x = torch.as_tensor(fov_x_half_tan, dtype=torch.float64).to(dtype).reshape(-1).expand(R.shape[0])
    tan_y = tan_x * height / width
    slope_up = 1.0 - 2.0 * (torch.arange(height, dtype=dtype) + 0.5) / height         # [H]
    slope_left = 1.0 - 2.0 * (torch.arange(width, dtype=dtype) + 0.5) / width         # [W]
    B = R.shape[0]
    cam = torch.stack([torch.ones(B, height, width, dtype=dtype),
                       (tan_x[:, None, None] * slope_left[None, None, :]).expand(B, height, width),
                       (tan_y[:, None, None] * slope_up[None, :, None]).expand(B, height, width)], dim=-1)
    return torch.einsum("bij,bhwj->bhwi", R, cam)


def _first_positive_root(a, h, k):
    """Eager twin of geometry.ray_quadric (broadcasting tensors)."""
    disc = h * h - a * k
    ok = (a > PARALLEL_EPS * PARALLEL_EPS) & (disc >= 0)
    s = disc.clamp_min(0).sqrt()
    a_safe = torch.where(ok, a, torch.ones_like(a))
    t_near, t_far = (-h - s) / a_safe, (-h + s) / a_safe
    t = torch.where(t_near > 0, t_near, torch.where(t_far > 0, t_far, torch.full_like(t_near, math.inf)))
    return torch.where(ok, t, torch.full_like(t, math.inf))


EAGER_CHUNK = 8


def _slice_scene(scene: Scene, i: int, j: int) -> Scene:
    return Scene.create(spheres=scene.spheres[i:j], cylinders=scene.cylinders[i:j],
                        cylinders_h=scene.cylinders_h[i:j], boxes=scene.boxes[i:j],
                        ground_z=scene.ground_z[i:j], ceiling_z=scene.ceiling_z[i:j],
                        batch_size=scene.spheres[i:j].shape[0], dtype=scene.dtype)


def drone_depth_eager(pos: torch.Tensor, R: torch.Tensor, width: int, height: int, fov_x_half_tan,
                      swarm) -> torch.Tensor:
    """[B, H, W] depth of the other drones of each camera's group alone (inf: none hit):
    the spheroid ((x - c)_x^2 + (x - c)_y^2 + (x - c)_z^2 / h^2) = r^2 as a quadric in t."""
    B, G = pos.shape[0], swarm.group_size
    d = pixel_rays(R, width, height, torch.as_tensor(fov_x_half_tan, dtype=torch.float64).reshape(-1).expand(B))
    d = d.reshape(B, -1, 3)
    w = torch.tensor([1.0, 1.0, 1.0 / swarm.height_ratio ** 2], dtype=pos.dtype)
    t_best = torch.full(d.shape[:2], math.inf, dtype=pos.dtype)
    for j in range(G):
        other = (torch.arange(B) // G) * G + j
        oc = pos - pos[other]                                                      # [B, 3]
        t = _first_positive_root((d * d * w).sum(-1), (d * oc[:, None] * w).sum(-1),
                                 ((oc * oc * w).sum(-1) - swarm.radius ** 2)[:, None])
        t_best = torch.where((other != torch.arange(B))[:, None], torch.minimum(t_best, t), t_best)
    return t_best.reshape(B, height, width)


def render_depth_eager(scene: Scene, pos: torch.Tensor, R: torch.Tensor, width: int = DEFAULT_WIDTH,
                       height: int = DEFAULT_HEIGHT,
                       fov_x_half_tan=DEFAULT_FOV_X_HALF_TAN, swarm=None) -> torch.Tensor:
    """The same images as `render_depth` by vectorised eager PyTorch, every ray against
    every primitive, computed in pos's dtype (EAGER_CHUNK environments at a time, to
    bound memory); `fov_x_half_tan` one number or one per camera [B]; returns [B, H, W].
    `swarm`: the other drones of each group too (`drone_depth_eager`)."""
    if swarm is not None and swarm.group_size > 1:
        B = check_camera(scene, pos, R, swarm)
        rows = torch.arange(B) * scene.batch_size // B
        per_env = Scene.create(spheres=scene.spheres[rows], cylinders=scene.cylinders[rows],
                               cylinders_h=scene.cylinders_h[rows], boxes=scene.boxes[rows],
                               ground_z=scene.ground_z[rows], ceiling_z=scene.ceiling_z[rows],
                               batch_size=B, dtype=scene.dtype)
        alone = render_depth_eager(per_env, pos, R, width, height, fov_x_half_tan)
        return torch.minimum(alone, drone_depth_eager(pos, R, width, height, fov_x_half_tan, swarm).to(alone.dtype))
    B = check_camera(scene, pos, R)
    fov_x_half_tan = torch.as_tensor(fov_x_half_tan, dtype=torch.float64).reshape(-1).expand(B)
    if scene.batch_size == 1 and B > 1:
        scene = Scene.create(spheres=scene.spheres.expand(B, -1, -1), cylinders=scene.cylinders.expand(B, -1, -1),
                             cylinders_h=scene.cylinders_h.expand(B, -1, -1), boxes=scene.boxes.expand(B, -1, -1),
                             ground_z=scene.ground_z.expand(B), ceiling_z=scene.ceiling_z.expand(B),
                             batch_size=B, dtype=scene.dtype)
    if B > EAGER_CHUNK:
        return torch.cat([render_depth_eager(_slice_scene(scene, i, i + EAGER_CHUNK), pos[i:i + EAGER_CHUNK],
                                             R[i:i + EAGER_CHUNK], width, height,
                                             fov_x_half_tan[i:i + EAGER_CHUNK])
                          for i in range(0, B, EAGER_CHUNK)])
    dtype = pos.dtype
    o = pos
    d = pixel_rays(R, width, height, fov_x_half_tan).reshape(B, -1, 3)   # [B, P, 3]
    sc = scene.to(dtype)
    expand = lambda x: x.expand(B, *x.shape[1:]) if x.shape[0] == 1 else x
    spheres, cyl, cyl_h, boxes = map(expand, (sc.spheres, sc.cylinders, sc.cylinders_h, sc.boxes))
    ground, ceiling = expand(sc.ground_z), expand(sc.ceiling_z)
    inf = torch.full(d.shape[:2], math.inf, dtype=dtype)
    t_best = inf.clone()
    for z0 in (ground, ceiling):
        dz = d[..., 2]
        ok = (dz.abs() >= PARALLEL_EPS) & torch.isfinite(z0)[:, None]
        t = (z0[:, None] - o[:, 2:3]) / torch.where(ok, dz, torch.ones_like(dz))
        t_best = torch.minimum(t_best, torch.where(ok & (t > 0), t, inf))
    # Spheres: a t^2 + 2 h t + k = 0.
    oc = o[:, None, :] - spheres[..., :3]                                          # [B, N, 3]
    t = _first_positive_root((d * d).sum(-1)[..., None], torch.einsum("bpi,bni->bpn", d, oc),
                             ((oc * oc).sum(-1) - spheres[..., 3] ** 2)[:, None, :])
    t = torch.where((spheres[..., 3] > 0)[:, None, :], t, torch.full_like(t, math.inf))
    if t.shape[-1]:
        t_best = torch.minimum(t_best, t.amin(-1))
    # Cylinders: the same in the plane normal to the axis.
    for rows, (i, j) in ((cyl, (0, 1)), (cyl_h, (0, 2))):
        d2 = d[..., [i, j]]
        oc = o[:, None, [i, j]] - rows[..., :2]
        t = _first_positive_root((d2 * d2).sum(-1)[..., None], torch.einsum("bpi,bni->bpn", d2, oc),
                                 ((oc * oc).sum(-1) - rows[..., 2] ** 2)[:, None, :])
        t = torch.where((rows[..., 2] > 0)[:, None, :], t, torch.full_like(t, math.inf))
        if t.shape[-1]:
            t_best = torch.minimum(t_best, t.amin(-1))
    # Boxes, slab method.
    if boxes.shape[1]:
        lo = (boxes[..., :3] - boxes[..., 3:])[:, None]                              # [B, 1, N, 3]
        hi = (boxes[..., :3] + boxes[..., 3:])[:, None]
        dd = d[:, :, None, :]                                                        # [B, P, 1, 3]
        oo = o[:, None, None, :]
        parallel = dd.abs() < PARALLEL_EPS
        d_safe = torch.where(parallel, torch.ones_like(dd), dd)
        t0, t1 = (lo - oo) / d_safe, (hi - oo) / d_safe
        t_min = torch.where(parallel, torch.full_like(t0, -math.inf), torch.minimum(t0, t1))
        t_max = torch.where(parallel, torch.full_like(t0, math.inf), torch.maximum(t0, t1))
        missed = (parallel & ((oo < lo) | (oo > hi))).any(-1)
        t_enter, t_exit = t_min.amax(-1), t_max.amin(-1)
        t = torch.where(t_enter > 0, t_enter, torch.where(t_exit > 0, t_exit, torch.full_like(t_exit, math.inf)))
        hit = ~missed & (t_enter <= t_exit) & (boxes[..., 3:] > 0).all(-1)[:, None, :]
        t_best = torch.minimum(t_best, torch.where(hit, t, torch.full_like(t, math.inf)).amin(-1))
    return t_best.clamp_max(NO_HIT_DEPTH).reshape(B, height, width).to(pos.dtype)



def depth_to_policy_input_eager(depth: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
    """Eager twin of `depth_to_policy_input` with explicit per-pixel `noise` (tests)."""
    _check_policy_depth(depth)
    x = DEPTH_INPUT_SCALE / depth.clamp(*DEPTH_CLAMP) - DEPTH_INPUT_OFFSET
    if noise is not None:
        x = x + noise
    return F.max_pool2d(x[:, None], POLICY_POOL)[:, 0]
