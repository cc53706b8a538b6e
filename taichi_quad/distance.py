"""Nearest obstacle points and the differentiable obstacle distance (one Taichi kernel
launch for all points of all environments).

For each query point p the kernel finds, over the ground (the half-space z < ground_z),
the ceiling (z > ceiling_z) and every primitive, the nearest surface point q_i, the
outward normal n_i and the signed distance s_i (p = q_i + s_i n_i, s_i < 0 inside),
and keeps the primitive with the smallest |s_i|:

    q = q_j, n = n_j,  j = argmin_i |s_i|,  |p - q| = |s_j|,
    signed distance = -|p - q| if p is inside any obstacle, else +|p - q|.

So inside an obstacle q is still the nearest surface point (of the union of all
surfaces) and the signed distance is negative.

Gradient (envelope theorem: q moves along the surface, orthogonally to p - q):
    d|p - q|/dp = (p - q) / |p - q| = sign(s_j) n_j,
    d(signed)/dp = -+ sign(s_j) n_j (minus when p is inside some obstacle).
(sign(s_j) is the nearest primitive's own side: a point inside the ceiling may be
outside the cylinder whose surface is nearest.)
"""
import taichi as ti
import torch

from . import _ti
from .geometry import INF, nearest_on_primitive, vec3
from .scene import HEADER_CEILING, HEADER_GROUND, Scene

_ti.init()

OUT_Q, OUT_N, OUT_SIGNED, OUT_SIDE = 0, 3, 6, 7
OUT_WIDTH = 8
EMPTY_SCENE_DISTANCE = 1e6
"""Distance reported when a scene has no obstacle at all (q = p + 1e6 e_z)."""


@ti.kernel
def nearest_kernel(prims: ti.types.ndarray(), points: ti.types.ndarray(), out: ti.types.ndarray()):
    """prims [Bs, 1 + N, 8] (Bs = 1 or B); points [B, K, 3]; out [B, K, 8]:
    q (0:3), outward normal n at q (3:6), signed distance (6), sign(s_j) (7)."""
    n_prims = prims.shape[1] - 1
    for b, k in ti.ndrange(points.shape[0], points.shape[1]):
        sb = ti.select(prims.shape[0] > 1, b, 0)
        p = vec3(points[b, k, 0], points[b, k, 1], points[b, k, 2])
        q_best = p + vec3(0.0, 0.0, EMPTY_SCENE_DISTANCE)
        n_best = vec3(0.0, 0.0, -1.0)
        best = EMPTY_SCENE_DISTANCE
        side = 1.0
        inside = False
        # Ground: surface z = ground_z, outward normal +z, signed distance p_z - ground_z.
        ground = prims[sb, 0, HEADER_GROUND]
        if ti.abs(ground) < INF:
            s = p[2] - ground
            inside = inside or s < 0.0
            if ti.abs(s) < best:
                best = ti.abs(s)
                side = ti.select(s < 0.0, -1.0, 1.0)
                q_best = vec3(p[0], p[1], ground)
                n_best = vec3(0.0, 0.0, 1.0)
        # Ceiling: outward normal -z, signed distance ceiling_z - p_z.
        ceiling = prims[sb, 0, HEADER_CEILING]
        if ti.abs(ceiling) < INF:
            s = ceiling - p[2]
            inside = inside or s < 0.0
            if ti.abs(s) < best:
                best = ti.abs(s)
                side = ti.select(s < 0.0, -1.0, 1.0)
                q_best = vec3(p[0], p[1], ceiling)
                n_best = vec3(0.0, 0.0, -1.0)
        for i in range(n_prims):
            if prims[sb, i + 1, 0] >= 0.0:
                q, n, s = nearest_on_primitive(prims, sb, i + 1, p)
                inside = inside or s < 0.0
                if ti.abs(s) < best:
                    best = ti.abs(s)
                    side = ti.select(s < 0.0, -1.0, 1.0)
                    q_best = q
                    n_best = n
        signed = best
        if inside:
            signed = -best
        for j in ti.static(range(3)):
            out[b, k, OUT_Q + j] = q_best[j]
            out[b, k, OUT_N + j] = n_best[j]
        out[b, k, OUT_SIGNED] = signed
        out[b, k, OUT_SIDE] = side


def _query(scene: Scene, pos: torch.Tensor) -> torch.Tensor:
    """Validate and run the kernel: [B, K, 8] for pos [B, 3] or [B, K, 3]."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a taichi_quad.Scene, got {type(scene).__name__}")
    if not isinstance(pos, torch.Tensor) or pos.dim() not in (2, 3) or pos.shape[-1] != 3:
        raise ValueError(f"pos must be a tensor of shape [B, 3] or [B, K, 3], got "
                         f"{list(pos.shape) if isinstance(pos, torch.Tensor) else type(pos).__name__}")
    if pos.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"pos must be float32 or float64, got {pos.dtype}")
    B = pos.shape[0]
    if scene.batch_size not in (1, B):
        raise ValueError(f"scene batch size {scene.batch_size} matches neither 1 nor B = {B}")
    if not bool(torch.isfinite(pos).all()):
        raise ValueError("pos contains NaN or inf")
    points = pos.detach().reshape(B, -1, 3).contiguous()
    out = torch.empty(B, points.shape[1], OUT_WIDTH, dtype=pos.dtype)
    if out.numel():
        nearest_kernel(scene.packed(), points, out)
    return out


def nearest_point(scene: Scene, pos: torch.Tensor) -> torch.Tensor:
    """Nearest point on the union of obstacle surfaces (ground and ceiling included):
    pos [B, 3] -> [B, 3], or pos [B, K, 3] -> [B, K, 3]. No gradient."""
    out = _query(scene, pos)
    return out[..., OUT_Q:OUT_Q + 3].reshape(pos.shape)


def signed_obstacle_distance_and_normal(scene: Scene, pos: torch.Tensor):
    """(signed distance [B] or [B, K], outward normal at the nearest point [..., 3]); no gradient."""
    out = _query(scene, pos)
    return out[..., OUT_SIGNED].reshape(pos.shape[:-1]), out[..., OUT_N:OUT_N + 3].reshape(pos.shape)


class ObstacleDistance(torch.autograd.Function):
    """|p - q| (or the signed distance) with the exact gradient (p - q) / |p - q|."""

    @staticmethod
    def forward(ctx, pos, scene, signed):
        out = _query(scene, pos)
        s = out[..., OUT_SIGNED]
        n = out[..., OUT_N:OUT_N + 3]
        # d|p - q|/dp = sign(s_j) n_j;  d(signed)/dp = sign(signed) sign(s_j) n_j.
        direction = n * out[..., OUT_SIDE:OUT_SIDE + 1]
        if signed:
            direction = direction * torch.where(s < 0, -1.0, 1.0).to(n.dtype)[..., None]
        ctx.save_for_backward(direction.reshape(pos.shape))
        value = s if signed else s.abs()
        return value.reshape(pos.shape[:-1])

    @staticmethod
    def backward(ctx, grad):
        (direction,) = ctx.saved_tensors
        return grad[..., None] * direction, None, None


def obstacle_distance(scene: Scene, pos: torch.Tensor, signed: bool = False) -> torch.Tensor:
    """Differentiable distance to the nearest obstacle surface, |p - q|:
    pos [B, 3] -> [B], or pos [B, K, 3] -> [B, K] (K sub-samples per environment, one
    kernel launch). `signed=True`: negative inside an obstacle. Gradient w.r.t. pos only."""
    return ObstacleDistance.apply(pos, scene, bool(signed))
