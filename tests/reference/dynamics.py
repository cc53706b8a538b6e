"""Plain-PyTorch twin of `taichi_quad.dynamics`, differentiated by autograd.
Used only by the tests, to check the Taichi forward, its autodiff backward and the decay."""
import torch

from taichi_quad import dynamics as dyn

EPS = dyn.NORM_EPS


def normalize(w):
    return w / torch.sqrt((w * w).sum(-1, keepdim=True) + EPS)


def dot(a, b):
    return (a * b).sum(-1, keepdim=True)


def speed(v):
    """|v| with derivative 0 at v = 0 (as `dyn.speed_of`)."""
    vv = dot(v, v)
    moving = vv > 0
    return torch.where(moving, torch.sqrt(torch.where(moving, vv, torch.ones_like(vv))), torch.zeros_like(vv))


class ScaleGrad(torch.autograd.Function):
    """Identity forward; backward multiplies the gradient by `scale [B, 1]`."""

    @staticmethod
    def forward(ctx, x, scale):
        ctx.save_for_backward(scale)
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        (scale,) = ctx.saved_tensors
        return g * scale, None


def reference_step(state, action, params, decay_alpha=0.0, decay_mode="state"):
    """The same step as `dyn.dynamics_step`, written with torch ops."""
    pr = params
    dt = pr[:, dyn.PARAM_DT:dyn.PARAM_DT + 1]
    p_carried = v_carried = None
    if decay_alpha > 0:
        decay = torch.exp(-decay_alpha * dt)
        if decay_mode == "state":
            state = ScaleGrad.apply(state, decay)
        elif decay_mode == "position_velocity":
            pv = ScaleGrad.apply(state[:, :6], decay)
            state = torch.cat([pv, state[:, 6:]], dim=1)
        else:  # "code": g_decay on the carried-over p and v only
            p_carried = ScaleGrad.apply(state[:, 0:3], decay)
            v_carried = ScaleGrad.apply(state[:, 3:6], decay)
    p, v, a = state[:, 0:3], state[:, 3:6], state[:, 6:9]
    p_carried = p if p_carried is None else p_carried
    v_carried = v if v_carried is None else v_carried
    u_hat, u_delayed = state[:, 9:12], state[:, 12:15]
    R = state[:, 15:24].reshape(-1, 3, 3)
    e0, e1, e2 = R[:, :, 0], R[:, :, 1], R[:, :, 2]
    lam = pr[:, dyn.PARAM_LAMBDA:dyn.PARAM_LAMBDA + 1]
    e_lambda = torch.exp(-lam * dt)
    w_yaw = 1 - torch.exp(-pr[:, dyn.PARAM_YAW_RATE:dyn.PARAM_YAW_RATE + 1] * dt)
    s = pr[:, dyn.PARAM_THRUST_SCALE:dyn.PARAM_THRUST_SCALE + 1]
    quad = pr[:, dyn.PARAM_DRAG_QUAD:dyn.PARAM_DRAG_QUAD + 1]
    lin = pr[:, dyn.PARAM_DRAG_LIN:dyn.PARAM_DRAG_LIN + 1]
    lin_up = pr[:, dyn.PARAM_DRAG_LIN_UP:dyn.PARAM_DRAG_LIN_UP + 1]
    wind = pr[:, dyn.PARAM_WIND:dyn.PARAM_WIND + 3]
    dist = pr[:, dyn.PARAM_DISTURBANCE:dyn.PARAM_DISTURBANCE + 3]
    target = pr[:, dyn.PARAM_HEADING:dyn.PARAM_HEADING + 3]
    gravity = pr[:, dyn.PARAM_GRAVITY:dyn.PARAM_GRAVITY + 3]
    yaw_inertia = pr[:, dyn.PARAM_YAW_INERTIA:dyn.PARAM_YAW_INERTIA + 1]

    u_hat_next = s * u_delayed * (1 - e_lambda) + u_hat * e_lambda
    v_rel = v - wind
    drag = (-quad * speed(v_rel) * v_rel - lin * dot(e0, v_rel) * e0 - lin * dot(e1, v_rel) * e1
            - lin_up * dot(e2, v_rel) * e2)
    a_next = u_hat_next + gravity + dist + drag
    v_next = v_carried + 0.5 * (a + a_next) * dt
    p_next = p_carried + v * dt + 0.5 * a * dt * dt
    z = normalize(u_hat_next)
    heading = normalize(yaw_inertia * e0 + target)
    f_blend = e0 + w_yaw * (heading - e0)
    upright = z[:, 2:3] > dyn.MIN_UP_Z
    z_z = torch.where(upright, z[:, 2:3], torch.ones_like(z[:, 2:3]))
    corrected = torch.cat([f_blend[:, :2], -dot(f_blend[:, :2], z[:, :2]) / z_z], dim=1)
    x = normalize(torch.where(upright, corrected, f_blend - dot(f_blend, z) * z))
    y = torch.cross(z, x, dim=-1)
    R_next = torch.stack([x, y, z], dim=2).reshape(-1, 9)
    return torch.cat([p_next, v_next, a_next, u_hat_next, action, R_next], dim=1)
