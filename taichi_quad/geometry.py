"""Ray-primitive intersections and nearest surface points as Taichi functions, shared by
the depth renderer (render.py) and the distance queries (distance.py).

Every ray function returns the smallest t > 0 with o + t d on the primitive's surface,
or INF. Surfaces are two-sided: from inside a primitive the ray meets its exit surface.
A ray component with |d_i| < PARALLEL_EPS counts as parallel to that axis (the twins in
tests/reference_geometry.py use the same rules, so results agree to rounding).
"""
import taichi as ti

from .scene import PRIM_BOX, PRIM_CYLINDER, PRIM_CYLINDER_H, PRIM_SPHERE

INF = 1e300
PARALLEL_EPS = 1e-12
vec2 = ti.math.vec2
vec3 = ti.math.vec3


# Sphere |o + t d - c|^2 = r^2:  a t^2 + 2 h t + k = 0, a = d.d, h = d.(o - c),
# k = |o - c|^2 - r^2;  t = (-h -+ sqrt(h^2 - a k)) / a, the first root > 0.
# The same in 2D for cylinders, with (o, d, c) projected on the plane normal to the axis.
@ti.func
def ray_quadric(a, h, k):
    t = INF
    disc = h * h - a * k
    if a > PARALLEL_EPS * PARALLEL_EPS and disc >= 0.0:
        s = ti.sqrt(disc)
        t_near = (-h - s) / a
        t_far = (-h + s) / a
        if t_near > 0.0:
            t = t_near
        elif t_far > 0.0:
            t = t_far
    return t


@ti.func
def ray_sphere(o, d, c, r):
    oc = o - c
    return ray_quadric(d.dot(d), d.dot(oc), oc.dot(oc) - r * r)


@ti.func
def ray_circle(o2, d2, c2, r):
    oc = o2 - c2
    return ray_quadric(d2.dot(d2), d2.dot(oc), oc.dot(oc) - r * r)


# Box, slab method: per axis i the ray is between the planes c_i -+ h_i for
# t in [(c_i - h_i - o_i)/d_i, (c_i + h_i - o_i)/d_i] (sorted); the box is entered at
# t_enter = max over axes, left at t_exit = min; hit if t_enter <= t_exit.
@ti.func
def ray_box(o, d, c, h):
    t_enter = -INF
    t_exit = INF
    missed = False
    for i in ti.static(range(3)):
        lo = c[i] - h[i]
        hi = c[i] + h[i]
        if ti.abs(d[i]) < PARALLEL_EPS:
            if o[i] < lo or o[i] > hi:
                missed = True
        else:
            t0 = (lo - o[i]) / d[i]
            t1 = (hi - o[i]) / d[i]
            t_enter = ti.max(t_enter, ti.min(t0, t1))
            t_exit = ti.min(t_exit, ti.max(t0, t1))
    t = INF
    if not missed and t_enter <= t_exit:
        if t_enter > 0.0:
            t = t_enter
        elif t_exit > 0.0:
            t = t_exit
    return t


# Horizontal plane z = z0: t = (z0 - o_z) / d_z.
@ti.func
def ray_plane_z(o, d, z0):
    t = INF
    if ti.abs(d[2]) >= PARALLEL_EPS and ti.abs(z0) < INF:
        s = (z0 - o[2]) / d[2]
        if s > 0.0:
            t = s
    return t


@ti.func
def ray_primitive(prims: ti.template(), sb, row, o, d):
    """Ray against row `row` of the packed scene `sb` (any PRIM_* type)."""
    kind = ti.cast(prims[sb, row, 0], ti.i32)
    a0 = prims[sb, row, 1]
    a1 = prims[sb, row, 2]
    a2 = prims[sb, row, 3]
    t = INF
    if kind == PRIM_SPHERE:
        t = ray_sphere(o, d, vec3(a0, a1, a2), prims[sb, row, 4])
    elif kind == PRIM_CYLINDER:
        t = ray_circle(vec2(o[0], o[1]), vec2(d[0], d[1]), vec2(a0, a1), a2)
    elif kind == PRIM_CYLINDER_H:
        t = ray_circle(vec2(o[0], o[2]), vec2(d[0], d[2]), vec2(a0, a1), a2)
    elif kind == PRIM_BOX:
        t = ray_box(o, d, vec3(a0, a1, a2), vec3(prims[sb, row, 4], prims[sb, row, 5], prims[sb, row, 6]))
    return t


# Nearest surface point q of each primitive to p, its outward normal n and the signed
# distance s (s < 0 inside); p = q + s n. At a centre/axis, n is +x.
@ti.func
def nearest_on_sphere(p, c, r):
    v = p - c
    length = v.norm()
    n = vec3(1.0, 0.0, 0.0)
    if length > 0.0:
        n = v / length
    return c + r * n, n, length - r


@ti.func
def nearest_on_circle(p2, c2, r):
    """2D: q, n, s in the plane normal to a cylinder's axis."""
    v = p2 - c2
    length = v.norm()
    n = vec2(1.0, 0.0)
    if length > 0.0:
        n = v / length
    return c2 + r * n, n, length - r


# Box: outside (some |p_i - c_i| > h_i) q = clamp(p, c - h, c + h), s = |p - q|;
# inside q is p moved onto the nearest face j = argmin_i (h_i - |p_i - c_i|),
# s = -(h_j - |p_j - c_j|), n = sign(p_j - c_j) e_j.
@ti.func
def nearest_on_box(p, c, h):
    v = p - c
    outside = False
    for i in ti.static(range(3)):
        if ti.abs(v[i]) > h[i]:
            outside = True
    q = p
    n = vec3(0.0, 0.0, 0.0)
    s = 0.0
    if outside:
        q = ti.max(ti.min(p, c + h), c - h)
        s = (p - q).norm()
        n = (p - q) / s
    else:
        j = 0
        depth = h[0] - ti.abs(v[0])
        for i in ti.static(range(1, 3)):
            if h[i] - ti.abs(v[i]) < depth:
                depth = h[i] - ti.abs(v[i])
                j = i
        sign = 1.0
        if v[j] < 0.0:
            sign = -1.0
        q[j] = c[j] + sign * h[j]
        n[j] = sign
        s = -depth
    return q, n, s


@ti.func
def nearest_on_primitive(prims: ti.template(), sb, row, p):
    kind = ti.cast(prims[sb, row, 0], ti.i32)
    a0 = prims[sb, row, 1]
    a1 = prims[sb, row, 2]
    a2 = prims[sb, row, 3]
    q = p
    n = vec3(0.0, 0.0, 1.0)
    s = INF
    if kind == PRIM_SPHERE:
        q, n, s = nearest_on_sphere(p, vec3(a0, a1, a2), prims[sb, row, 4])
    elif kind == PRIM_CYLINDER:
        q2, n2, s2 = nearest_on_circle(vec2(p[0], p[1]), vec2(a0, a1), a2)
        q = vec3(q2[0], q2[1], p[2])
        n = vec3(n2[0], n2[1], 0.0)
        s = s2
    elif kind == PRIM_CYLINDER_H:
        q2, n2, s2 = nearest_on_circle(vec2(p[0], p[2]), vec2(a0, a1), a2)
        q = vec3(q2[0], p[1], q2[1])
        n = vec3(n2[0], 0.0, n2[1])
        s = s2
    elif kind == PRIM_BOX:
        q, n, s = nearest_on_box(p, vec3(a0, a1, a2),
                                 vec3(prims[sb, row, 4], prims[sb, row, 5], prims[sb, row, 6]))
    return q, n, s


# --- drones of a swarm group: spheroids of radius r and vertical semi-axis h r --------------
# Ray: with o' = o - c and z divided by h,
#   a t^2 + 2 b t + k = 0,  a = d_x^2 + d_y^2 + d_z^2 / h^2,  b = d_x o'_x + d_y o'_y + d_z o'_z / h^2,
#   k = o'_x^2 + o'_y^2 + o'_z^2 / h^2 - r^2;  the first root > 0 (ray_quadric).
@ti.func
def ray_spheroid(o, d, c, r, h):
    oc = o - c
    w = 1.0 / (h * h)
    return ray_quadric(d[0] * d[0] + d[1] * d[1] + w * d[2] * d[2],
                       d[0] * oc[0] + d[1] * oc[1] + w * d[2] * oc[2],
                       oc[0] * oc[0] + oc[1] * oc[1] + w * oc[2] * oc[2] - r * r)


SPHEROID_MAX_BISECTIONS = 200
"""Bisection steps of `spheroid_root` at most; it stops earlier, when the midpoint
equals an end of the bracket (about 60 steps in float64)."""


@ti.func
def spheroid_root(r0, z0, z1, g):
    """The root s of G(s) = (r0 z0 / (s + r0))^2 + (z1 / (s + 1))^2 - 1 on the bracket
    [z1 - 1, |(r0 z0, z1)| - 1] (outside, g > 0) or [z1 - 1, 0] (inside, g < 0), by
    bisection to machine precision. G decreases on s > -1, G(z1 - 1) >= 0, G(upper) <= 0."""
    n0 = r0 * z0
    s0 = z1 - 1.0
    s1 = 0.0
    if g > 0.0:
        s1 = ti.sqrt(n0 * n0 + z1 * z1) - 1.0
    s = 0.5 * (s0 + s1)
    for _ in range(SPHEROID_MAX_BISECTIONS):
        s = 0.5 * (s0 + s1)
        if s == s0 or s == s1:
            break
        ratio0 = n0 / (s + r0)
        ratio1 = z1 / (s + 1.0)
        value = ratio0 * ratio0 + ratio1 * ratio1 - 1.0
        if value > 0.0:
            s0 = s
        elif value < 0.0:
            s1 = s
        else:
            break
    return s


# Nearest point of the spheroid ((x - c_x)^2 + (y - c_y)^2) / e0^2 + (z - c_z)^2 / e1^2 = 1,
# e0 = r >= e1 = h r, to p. By symmetry about the vertical axis it is the nearest point
# of the ellipse (x0 / e0)^2 + (x1 / e1)^2 = 1 to y = (rho, |p_z - c_z|) in the meridian
# plane (rho = horizontal distance from the axis), mapped back. The nearest point x is
# where y - x is normal to the ellipse: x_i = e_i^2 y_i / (t + e_i^2) with t the root of
#   F(t) = (e0 y0 / (t + e0^2))^2 + (e1 y1 / (t + e1^2))^2 - 1 = 0,
# i.e. with s = t / e1^2, z_i = y_i / e_i, r0 = (e0 / e1)^2, the root of
# G(s) = (r0 z0 / (s + r0))^2 + (z1 / (s + 1))^2 - 1 (D. Eberly, "Distance from a point
# to an ellipse, an ellipsoid, or a hyperellipsoid"), found by bisection (`spheroid_root`):
# x0 = r0 y0 / (s + r0), x1 = y1 / (s + 1). On the axis (y0 = 0): x = (0, e1). In the
# equatorial plane (y1 = 0): x0 = e0^2 y0 / (e0^2 - e1^2), x1 = e1 sqrt(1 - (x0 / e0)^2)
# while e0 y0 < e0^2 - e1^2, else x = (e0, 0). Signed distance |y - x|, negative
# inside (z0^2 + z1^2 < 1); outward normal along (x0 / e0^2, x1 / e1^2).
@ti.func
def nearest_on_spheroid(p, c, r, h):
    e0 = r
    e1 = h * r
    v = p - c
    rho = ti.sqrt(v[0] * v[0] + v[1] * v[1])
    radial = vec2(1.0, 0.0)
    if rho > 0.0:
        radial = vec2(v[0], v[1]) / rho
    up = 1.0
    if v[2] < 0.0:
        up = -1.0
    y0 = rho
    y1 = ti.abs(v[2])
    x0 = 0.0
    x1 = 0.0
    inside = (y0 / e0) * (y0 / e0) + (y1 / e1) * (y1 / e1) < 1.0
    if y1 > 0.0:
        if y0 > 0.0:
            z0 = y0 / e0
            z1 = y1 / e1
            g = z0 * z0 + z1 * z1 - 1.0
            if g != 0.0:
                r0 = (e0 / e1) * (e0 / e1)
                s = spheroid_root(r0, z0, z1, g)
                x0 = r0 * y0 / (s + r0)
                x1 = y1 / (s + 1.0)
            else:
                x0 = y0
                x1 = y1
        else:
            x1 = e1
    else:
        numer0 = e0 * y0
        denom0 = e0 * e0 - e1 * e1
        if numer0 < denom0:
            xde0 = numer0 / denom0
            x0 = e0 * xde0
            x1 = e1 * ti.sqrt(ti.max(1.0 - xde0 * xde0, 0.0))
        else:
            x0 = e0
    dist = ti.sqrt((x0 - y0) * (x0 - y0) + (x1 - y1) * (x1 - y1))
    n2 = vec2(x0 / (e0 * e0), x1 / (e1 * e1)).normalized()
    q = c + vec3(x0 * radial[0], x0 * radial[1], up * x1)
    n = vec3(n2[0] * radial[0], n2[0] * radial[1], up * n2[1])
    s_signed = dist
    if inside:
        s_signed = -dist
    return q, n, s_signed
