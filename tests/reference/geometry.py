"""Plain NumPy twins of the scene kernels, used only by tests, written independently of
the kernels' formulas where that is cheap (boxes by their six face rectangles, spheres
with unit ray directions), all in float64.

Conventions they share with the kernels (taichi_quad/render.py, distance.py): rows with
radius <= 0 (boxes: a half extent <= 0) are empty; surfaces are two-sided; depth is the
smallest t > 0 along d (unit component along forward), clamped to NO_HIT_DEPTH.
"""
import numpy as np

from taichi_quad.render import NO_HIT_DEPTH


def _np(x):
    return x.detach().double().numpy() if hasattr(x, "detach") else np.asarray(x, dtype=np.float64)


def reference_rays(R, width, height, tan_x):
    """[B, H, W, 3] pixel rays d = f + s_u tan_y up + s_v tan_x left; `tan_x` one number
    or one per camera [B]."""
    R = _np(R)
    tan_x = np.broadcast_to(_np(tan_x).reshape(-1), (R.shape[0],))
    tan_y = tan_x * height / width
    su = (1 - 2 * (np.arange(height) + 0.5) / height)[None, :] * tan_y[:, None]     # [B, H]
    sv = (1 - 2 * (np.arange(width) + 0.5) / width)[None, :] * tan_x[:, None]       # [B, W]
    forward, left, up = R[:, None, None, :, 0], R[:, None, None, :, 1], R[:, None, None, :, 2]
    return forward + su[:, :, None, None] * up + sv[:, None, :, None] * left


def _sphere_t(o, d, c, r):
    """Geometric method with unit directions: t along d of the first surface point ahead."""
    length = np.linalg.norm(d, axis=-1)
    w = d / length[..., None]
    oc = c - o
    along = w @ oc
    perp2 = oc @ oc - along ** 2
    half = np.sqrt(np.clip(r * r - perp2, 0, None))
    near, far = along - half, along + half
    s = np.where(near > 0, near, np.where(far > 0, far, np.inf))
    s = np.where(perp2 <= r * r, s, np.inf)
    return s / length


def _circle_t(o2, d2, c2, r):
    a = (d2 * d2).sum(-1)
    oc = o2 - c2
    h = d2 @ oc
    k = oc @ oc - r * r
    disc = h * h - a * k
    ok = (a > 1e-24) & (disc >= 0)
    a_safe = np.where(ok, a, 1.0)
    s = np.sqrt(np.clip(disc, 0, None))
    near, far = (-h - s) / a_safe, (-h + s) / a_safe
    t = np.where(near > 0, near, np.where(far > 0, far, np.inf))
    return np.where(ok, t, np.inf)


def _box_t(o, d, c, h):
    """Each of the 6 faces: the plane crossing, kept if it lies within the face."""
    t_best = np.full(d.shape[:-1], np.inf)
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        for sign in (-1.0, 1.0):
            plane = c[i] + sign * h[i]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (plane - o[i]) / d[..., i]
            x = o + t[..., None] * d
            tol = 1e-12 * (1 + np.abs(c).max() + h.max())
            inside = (np.abs(x[..., j] - c[j]) <= h[j] + tol) & (np.abs(x[..., k] - c[k]) <= h[k] + tol)
            ok = (np.abs(d[..., i]) >= 1e-12) & (t > 0) & inside
            t_best = np.where(ok, np.minimum(t_best, t), t_best)
    return t_best


def _spheroid_t(o, d, c, r, h):
    """A drone's spheroid (semi-axes r, r, h r): the linear map x -> (x - c) / (r, r, h r)
    takes it to the unit sphere and keeps t, so the sphere's geometric method applies."""
    scale = np.array([r, r, h * r])
    return _sphere_t((o - c) / scale, d / scale, np.zeros(3), 1.0)


def _scene_row(x, b, B):
    """Scene row of environment b: batch 1 shared, B one each, B / G one per group."""
    return _np(x[b * x.shape[0] // B])


def _group_others(b, B, swarm):
    """The other environments of b's group (none without a swarm)."""
    if swarm is None:
        return []
    G = swarm.group_size
    return [i for i in range((b // G) * G, (b // G) * G + G) if i != b and i < B]


def reference_depth(scene, pos, R, width=64, height=48, tan_x=0.82, swarm=None):
    """[B, H, W] depth by looping over primitives, vectorised over pixels; `tan_x` one
    number or one per camera [B]; with `swarm`, each camera also sees the other drones
    of its group as spheroids at their positions pos."""
    pos = _np(pos)
    d = reference_rays(R, width, height, tan_x)
    B = pos.shape[0]
    pick = lambda x, b: _scene_row(x, b, B)
    out = np.empty((B, height, width))
    for b in range(B):
        o, db = pos[b], d[b]
        t = np.full((height, width), np.inf)
        for z0 in (float(pick(scene.ground_z, b)), float(pick(scene.ceiling_z, b))):
            if np.isfinite(z0):
                with np.errstate(divide="ignore", invalid="ignore"):
                    tz = (z0 - o[2]) / db[..., 2]
                t = np.where((np.abs(db[..., 2]) >= 1e-12) & (tz > 0), np.minimum(t, tz), t)
        for x, y, z, r in pick(scene.spheres, b):
            if r > 0:
                t = np.minimum(t, _sphere_t(o, db, np.array([x, y, z]), r))
        for x, y, r in pick(scene.cylinders, b):
            if r > 0:
                t = np.minimum(t, _circle_t(o[[0, 1]], db[..., [0, 1]], np.array([x, y]), r))
        for x, z, r in pick(scene.cylinders_h, b):
            if r > 0:
                t = np.minimum(t, _circle_t(o[[0, 2]], db[..., [0, 2]], np.array([x, z]), r))
        for row in pick(scene.boxes, b):
            if (row[3:] > 0).all():
                t = np.minimum(t, _box_t(o, db, row[:3], row[3:]))
        for i in _group_others(b, B, swarm):
            t = np.minimum(t, _spheroid_t(o, db, pos[i], swarm.radius, swarm.height_ratio))
        out[b] = np.minimum(t, NO_HIT_DEPTH)
    return out


SPHEROID_SAMPLES = 4001
SPHEROID_REFINEMENTS = 60


def reference_spheroid_nearest(p, c, r, h):
    """(q, signed distance) of the spheroid (semi-axes r, r, h r) centred at c nearest to p,
    independently of the kernel's root solve: the meridian quarter-ellipse
    (r cos a, h r sin a), a in [0, pi/2], sampled densely, then the best sample's
    neighbourhood narrowed by golden-section search; the sign from the implicit equation."""
    p, c = np.asarray(p, dtype=np.float64), np.asarray(c, dtype=np.float64)
    v = p - c
    rho = np.hypot(v[0], v[1])
    radial = v[:2] / rho if rho > 0 else np.array([1.0, 0.0])
    y = np.array([rho, abs(v[2])])
    e = np.array([r, h * r])

    def dist(a):
        return np.hypot(e[0] * np.cos(a) - y[0], e[1] * np.sin(a) - y[1])

    grid = np.linspace(0.0, np.pi / 2, SPHEROID_SAMPLES)
    j = int(np.argmin(dist(grid)))
    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, SPHEROID_SAMPLES - 1)]
    ratio = (np.sqrt(5) - 1) / 2
    for _ in range(SPHEROID_REFINEMENTS):
        a1, a2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
        if dist(a1) < dist(a2):
            hi = a2
        else:
            lo = a1
    a = 0.5 * (lo + hi)
    x = np.array([e[0] * np.cos(a), e[1] * np.sin(a)])
    up = 1.0 if v[2] >= 0 else -1.0
    q = c + np.array([x[0] * radial[0], x[0] * radial[1], up * x[1]])
    inside = (y[0] / e[0]) ** 2 + (y[1] / e[1]) ** 2 < 1
    return q, (-1.0 if inside else 1.0) * float(dist(a))


def _nearest_candidates(scene, b, p, B=None):
    """(q, signed distance) of the nearest point of each surface of scene b to p [3]
    (B: the camera batch, for a scene batch of B / G)."""
    pick = lambda x: _scene_row(x, b, B if B is not None else x.shape[0])
    cands = []
    g, c = float(pick(scene.ground_z)), float(pick(scene.ceiling_z))
    if np.isfinite(g):
        cands.append((np.array([p[0], p[1], g]), p[2] - g))
    if np.isfinite(c):
        cands.append((np.array([p[0], p[1], c]), c - p[2]))
    for x, y, z, r in pick(scene.spheres):
        if r > 0:
            v = p - [x, y, z]
            n = np.linalg.norm(v)
            cands.append((np.array([x, y, z]) + r * v / n, n - r))
    for x, y, r in pick(scene.cylinders):
        if r > 0:
            v = p[:2] - [x, y]
            n = np.linalg.norm(v)
            q2 = np.array([x, y]) + r * v / n
            cands.append((np.array([q2[0], q2[1], p[2]]), n - r))
    for x, z, r in pick(scene.cylinders_h):
        if r > 0:
            v = p[[0, 2]] - [x, z]
            n = np.linalg.norm(v)
            q2 = np.array([x, z]) + r * v / n
            cands.append((np.array([q2[0], p[1], q2[1]]), n - r))
    for row in pick(scene.boxes):
        centre, half = row[:3], row[3:]
        if (half > 0).all():
            lo, hi = centre - half, centre + half
            q = np.clip(p, lo, hi)
            if (q != p).any():
                cands.append((q, np.linalg.norm(p - q)))
            else:
                # Inside: the nearest of the six faces.
                best = None
                for i in range(3):
                    for face in (lo[i], hi[i]):
                        qf = p.copy()
                        qf[i] = face
                        dist = abs(p[i] - face)
                        if best is None or dist < best[1]:
                            best = (qf, dist)
                cands.append((best[0], -best[1]))
    return cands


def reference_nearest(scene, pos, swarm=None):
    """(q [..., 3], signed distance [...]) for pos [B, 3] or [B, K, 3]; with `swarm`,
    the other drones of each group at their own points pos[i, k] are surfaces too."""
    pos = _np(pos)
    pts = pos.reshape(pos.shape[0], -1, 3)
    q_out = np.empty_like(pts)
    s_out = np.empty(pts.shape[:2])
    B = pts.shape[0]
    for b in range(B):
        for k in range(pts.shape[1]):
            cands = _nearest_candidates(scene, b, pts[b, k], B)
            cands += [reference_spheroid_nearest(pts[b, k], pts[i, k], swarm.radius, swarm.height_ratio)
                      for i in _group_others(b, B, swarm)]
            q, s = min(cands, key=lambda c: abs(c[1]))
            inside = any(c[1] < 0 for c in cands)
            q_out[b, k] = q
            s_out[b, k] = -abs(s) if inside else abs(s)
    return q_out.reshape(pos.shape), s_out.reshape(pos.shape[:-1])
