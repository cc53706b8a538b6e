"""One step of the batched point-mass quadrotor: a fused Taichi forward kernel, its
hand-written backward kernel (where the temporal gradient decay lives), and the
`torch.autograd.Function` that joins them to PyTorch.

Packed layouts (one row per environment; the kernels see [state | action | params] as
one tensor, so a step launches one kernel with two tensor arguments forward and three
backward):

state  [B, 24]: p(0:3) v(3:6) a(6:9) u_hat(9:12) u_delayed(12:15) R(15:24, row-major;
                columns are the body's forward, left and up axes in world coordinates)
action [B, 3]:  desired thrust acceleration u_k (world frame, m/s^2, gravity NOT
                included: hovering is u = (0, 0, +g))
params [B, 19]: exogenous per-step inputs, without gradient: see `PARAM_*` below.

One step k -> k+1, with e_lambda = e^{-lambda dt} (paper: delay tau = one step, then
the impulse response lambda e^{-lambda (t - tau)}):
    u_hat_{k+1} = (1 + eps_thrust) u_delayed_k (1 - e_lambda) + u_hat_k e_lambda
    a_drag_k    = -theta_1 |v_rel| v_rel - sum_i c_i (e_i . v_rel) e_i,
                  v_rel = v_k - wind, e_i the body axes of R_k, c = theta_2 (1, 1, s_up)
    a_{k+1}     = u_hat_{k+1} + g + d_{k+1} + a_drag_k
    v_{k+1}     = v_k + (a_k + a_{k+1}) / 2 dt
    p_{k+1}     = p_k + v_k dt + a_k dt^2 / 2
    R_{k+1}     = attitude(u_hat_{k+1}, forward(R_k), heading_k)
    u_delayed_{k+1} = u_k
"""

import taichi as ti
import torch

from . import _ti

_ti.init()

STATE_DIM = 24
P, V, A, U_HAT, U_DELAYED, ROT = 0, 3, 6, 9, 12, 15

PARAM_DT = 0             # dt_k (s)
PARAM_LAMBDA = 1         # lambda (1/s)
PARAM_THRUST_SCALE = 2   # 1 + eps_thrust
PARAM_DRAG_QUAD = 3      # theta_1
PARAM_DRAG_LIN = 4       # theta_2 (forward, left)
PARAM_DRAG_LIN_UP = 5    # theta_2 * s_up (up axis)
PARAM_WIND = 6           # 3: wind velocity (m/s)
PARAM_DISTURBANCE = 9    # 3: disturbance acceleration d_{k+1} (m/s^2)
PARAM_HEADING = 12       # 3: desired forward direction h_k (unit, horizontal)
PARAM_YAW_RATE = 15      # yaw rate (1/s)
PARAM_GRAVITY = 16       # 3: gravity vector g (m/s^2)
PARAM_DIM = 19

IN_ACTION = STATE_DIM               # offsets in the packed kernel input [state | action | params]
IN_PARAMS = STATE_DIM + 3

DECAY_MODE_STATE = 0
DECAY_MODE_POSITION_VELOCITY = 1
DECAY_MODE_IDS = {"state": DECAY_MODE_STATE, "position_velocity": DECAY_MODE_POSITION_VELOCITY}

SERIAL_BELOW = 2048
"""Batches smaller than this run the step on one thread: a few microseconds of work per
environment do not pay for the thread pool's dispatch (~0.13 ms per launch here)."""

NORM_EPS = 1e-12
"""Regulariser inside every normalisation: n(w) = w / sqrt(w.w + NORM_EPS)."""

vec3 = ti.math.vec3


@ti.func
def load3(x: ti.template(), b, j):
    return vec3(x[b, j], x[b, j + 1], x[b, j + 2])


@ti.func
def store3(x: ti.template(), b, j, value):
    for i in ti.static(range(3)):
        x[b, j + i] = value[i]


@ti.func
def load_axis(x: ti.template(), b, column):
    """Column `column` of the row-major rotation stored at ROT."""
    return vec3(x[b, ROT + column], x[b, ROT + 3 + column], x[b, ROT + 6 + column])


@ti.func
def store_axis(x: ti.template(), b, column, value):
    for i in ti.static(range(3)):
        x[b, ROT + 3 * i + column] = value[i]


@ti.func
def normalize(w):
    return w / ti.sqrt(w.dot(w) + NORM_EPS)


@ti.func
def normalize_vjp(w, g):
    """g^T d n(w)/dw for n(w) = w / s, s = sqrt(w.w + eps): g/s - w (w.g)/s^3."""
    s = ti.sqrt(w.dot(w) + NORM_EPS)
    return g / s - w * (w.dot(g) / (s * s * s))


@ti.func
def speed_of(v):
    """|v|, with the derivative v / |v| for v != 0 and 0 at v = 0: the square root's own
    derivative is infinite at 0, so it only sees a safe argument (1) there and the
    outer select hands it a zero gradient."""
    vv = v.dot(v)
    moving = vv > 0.0
    return ti.select(moving, ti.sqrt(ti.select(moving, vv, 1.0)), 0.0)


# Drag, relative to the wind, quadratic (paper) plus linear per body axis (code):
#   a_drag = -theta_1 |v_rel| v_rel - sum_i c_i (e_i . v_rel) e_i
@ti.func
def drag_acc(v_rel, e0, e1, e2, quad, lin, lin_up):
    speed = speed_of(v_rel)
    return (-quad * speed * v_rel
            - lin * e0.dot(v_rel) * e0
            - lin * e1.dot(v_rel) * e1
            - lin_up * e2.dot(v_rel) * e2)


# Attitude from the thrust direction, yaw following the desired heading h:
#   z = n(u_hat); f_b = f + w (h - f), w = 1 - e^{-yaw_rate dt};
#   x = n(f_b - (f_b . z) z); y = z x x.
@ti.func
def attitude(u_hat, forward, heading, w):
    z = normalize(u_hat)
    f_blend = forward + w * (heading - forward)
    x = normalize(f_blend - f_blend.dot(z) * z)
    y = z.cross(x)
    return x, y, z


@ti.func
def param(inputs: ti.template(), b, i):
    return inputs[b, IN_PARAMS + i]


@ti.func
def step_rates(inputs: ti.template(), b):
    """(dt, e^{-lambda dt}, w = 1 - e^{-yaw_rate dt}) of environment b."""
    dt = param(inputs, b, PARAM_DT)
    return dt, ti.exp(-param(inputs, b, PARAM_LAMBDA) * dt), 1.0 - ti.exp(-param(inputs, b, PARAM_YAW_RATE) * dt)


# u_hat_{k+1} = (1 + eps_thrust) u_delayed_k (1 - e_lambda) + u_hat_k e_lambda
@ti.func
def filtered_thrust(inputs: ti.template(), b, e_lambda):
    return (param(inputs, b, PARAM_THRUST_SCALE) * load3(inputs, b, U_DELAYED) * (1.0 - e_lambda)
            + load3(inputs, b, U_HAT) * e_lambda)


@ti.kernel
def step_kernel(inputs: ti.types.ndarray(needs_grad=True), out: ti.types.ndarray(needs_grad=True),
                serial: ti.template()):
    """`inputs [B, 46]` = [state | action | params] (one tensor argument: launches are
    paid per argument), `out [B, 24]` the next state. `serial`: run the loop on the
    calling thread (a parallel launch costs ~0.13 ms more here; see SERIAL_BELOW)."""
    ti.loop_config(serialize=serial)
    for b in range(inputs.shape[0]):
        p = load3(inputs, b, P)
        v = load3(inputs, b, V)
        a = load3(inputs, b, A)
        e0 = load_axis(inputs, b, 0)
        dt, e_lambda, w_yaw = step_rates(inputs, b)

        u_hat_next = filtered_thrust(inputs, b, e_lambda)
        v_rel = v - load3(inputs, b, IN_PARAMS + PARAM_WIND)
        a_drag = drag_acc(v_rel, e0, load_axis(inputs, b, 1), load_axis(inputs, b, 2),
                          param(inputs, b, PARAM_DRAG_QUAD), param(inputs, b, PARAM_DRAG_LIN),
                          param(inputs, b, PARAM_DRAG_LIN_UP))
        a_next = (u_hat_next + load3(inputs, b, IN_PARAMS + PARAM_GRAVITY)
                  + load3(inputs, b, IN_PARAMS + PARAM_DISTURBANCE) + a_drag)
        v_next = v + 0.5 * (a + a_next) * dt
        p_next = p + v * dt + 0.5 * a * dt * dt
        x, y, z = attitude(u_hat_next, e0, load3(inputs, b, IN_PARAMS + PARAM_HEADING), w_yaw)

        store3(out, b, P, p_next)
        store3(out, b, V, v_next)
        store3(out, b, A, a_next)
        store3(out, b, U_HAT, u_hat_next)
        store3(out, b, U_DELAYED, load3(inputs, b, IN_ACTION))
        store_axis(out, b, 0, x)
        store_axis(out, b, 1, y)
        store_axis(out, b, 2, z)


@ti.kernel
def step_backward_kernel(inputs: ti.types.ndarray(), grad_out: ti.types.ndarray(),
                         grad_in: ti.types.ndarray(), decay_alpha: ti.f64,
                         decay_mode: ti.i32, serial: ti.template()):
    """Vector-Jacobian product of `step_forward_kernel`, reverse line by line; then the
    temporal gradient decay (paper: dx_{k+1}/dx_k scaled by e^{-alpha dt}).
    `grad_in [B, 27]` receives the state gradient (0:24) and the action gradient (24:27)
    in one tensor: one argument fewer per launch."""
    ti.loop_config(serialize=serial)
    for b in range(inputs.shape[0]):
        # Recompute the forward's intermediates.
        v = load3(inputs, b, V)
        e0 = load_axis(inputs, b, 0)
        e1 = load_axis(inputs, b, 1)
        e2 = load_axis(inputs, b, 2)
        dt, e_lambda, w_yaw = step_rates(inputs, b)
        thrust_scale = param(inputs, b, PARAM_THRUST_SCALE)
        quad = param(inputs, b, PARAM_DRAG_QUAD)
        lin = param(inputs, b, PARAM_DRAG_LIN)
        lin_up = param(inputs, b, PARAM_DRAG_LIN_UP)
        heading = load3(inputs, b, IN_PARAMS + PARAM_HEADING)
        u_hat_next = filtered_thrust(inputs, b, e_lambda)
        v_rel = v - load3(inputs, b, IN_PARAMS + PARAM_WIND)

        g_p_next = load3(grad_out, b, P)
        g_v_next = load3(grad_out, b, V)
        g_a_next = load3(grad_out, b, A)
        g_u_hat_next = load3(grad_out, b, U_HAT)
        g_x = load_axis(grad_out, b, 0)
        g_y = load_axis(grad_out, b, 1)
        g_z = load_axis(grad_out, b, 2)

        # u_delayed_{k+1} = u_k
        store3(grad_in, b, STATE_DIM, load3(grad_out, b, U_DELAYED))

        # Attitude: y = z x x; x = n(f_p); f_p = f_b - (f_b.z) z; f_b = f + w (h - f); z = n(u_hat').
        z = normalize(u_hat_next)
        f_blend = e0 + w_yaw * (heading - e0)
        f_perp = f_blend - f_blend.dot(z) * z
        x = normalize(f_perp)
        g_z += x.cross(g_y)
        g_x += g_y.cross(z)
        g_f_perp = normalize_vjp(f_perp, g_x)
        g_f_blend = g_f_perp - z * z.dot(g_f_perp)
        g_z -= f_blend.dot(z) * g_f_perp + z.dot(g_f_perp) * f_blend
        g_e0 = (1.0 - w_yaw) * g_f_blend
        g_u_hat_next += normalize_vjp(u_hat_next, g_z)

        # p_{k+1} = p_k + v_k dt + a_k dt^2 / 2
        g_p = g_p_next
        g_v = g_p_next * dt
        g_a = g_p_next * (0.5 * dt * dt)
        # v_{k+1} = v_k + (a_k + a_{k+1}) dt / 2
        g_v += g_v_next
        g_a += g_v_next * (0.5 * dt)
        g_a_next += g_v_next * (0.5 * dt)
        # a_{k+1} = u_hat_{k+1} + g + d + a_drag(v_rel, R_k)
        g_u_hat_next += g_a_next
        g_drag = g_a_next
        speed = ti.sqrt(v_rel.dot(v_rel))
        g_v_rel = -quad * speed * g_drag
        if speed > 0.0:
            g_v_rel -= quad * (g_drag.dot(v_rel) / speed) * v_rel
        g_v_rel -= (lin * g_drag.dot(e0) * e0 + lin * g_drag.dot(e1) * e1
                    + lin_up * g_drag.dot(e2) * e2)
        g_e0 -= lin * (e0.dot(v_rel) * g_drag + g_drag.dot(e0) * v_rel)
        g_e1 = -lin * (e1.dot(v_rel) * g_drag + g_drag.dot(e1) * v_rel)
        g_e2 = -lin_up * (e2.dot(v_rel) * g_drag + g_drag.dot(e2) * v_rel)
        g_v += g_v_rel
        # u_hat_{k+1} = s u_delayed (1 - e_lambda) + u_hat e_lambda
        g_u_hat = g_u_hat_next * e_lambda
        g_u_delayed = g_u_hat_next * (thrust_scale * (1.0 - e_lambda))

        # Temporal gradient decay on the carried-over state gradients.
        decay = ti.exp(-decay_alpha * dt)
        decay_pv = decay
        decay_rest = 1.0
        if decay_mode == DECAY_MODE_STATE:
            decay_rest = decay
        store3(grad_in, b, P, g_p * decay_pv)
        store3(grad_in, b, V, g_v * decay_pv)
        store3(grad_in, b, A, g_a * decay_rest)
        store3(grad_in, b, U_HAT, g_u_hat * decay_rest)
        store3(grad_in, b, U_DELAYED, g_u_delayed * decay_rest)
        store_axis(grad_in, b, 0, g_e0 * decay_rest)
        store_axis(grad_in, b, 1, g_e1 * decay_rest)
        store_axis(grad_in, b, 2, g_e2 * decay_rest)


# Temporal gradient decay (paper): the gradient carried back through one transition is
# scaled, dL/dx_k <- e^{-alpha dt_k} (dx_{k+1}/dx_k)^T dL/dx_{k+1}; the action's is not.
# decay_mode "state" scales the whole state gradient, "position_velocity" (published
# code) only p and v.
def decay_state_gradient(grad_state: torch.Tensor, dt: torch.Tensor, decay_alpha: float, decay_mode: int) -> None:
    """Scale `grad_state [B, 24]` in place by e^{-alpha dt} (`dt [B, 1]`)."""
    if decay_alpha == 0.0:
        return
    decayed = grad_state if decay_mode == DECAY_MODE_STATE else grad_state[:, P:V + 3]
    decayed.mul_(torch.exp(-decay_alpha * dt))


def step_vjp(inputs: torch.Tensor, grad_out: torch.Tensor, decay_alpha: float, decay_mode: int):
    """(grad_state [B, 24], grad_action [B, 3]) for the packed `inputs [B, 46]` of a step
    and the gradient `grad_out [B, 24]` of its next state: Taichi's reverse-mode
    derivative of `step_kernel`, then the decay.

    `kernel.grad` reads the output's gradient from `out.grad` (and zeroes it) and
    accumulates the inputs' gradient into `inputs.grad`, both torch tensors bound
    zero-copy: so both are fresh tensors here, the seed a copy of `grad_out`."""
    B = inputs.shape[0]
    primal_in = inputs.detach().requires_grad_(True)
    primal_in.grad = torch.zeros_like(inputs)
    primal_out = torch.empty(B, STATE_DIM, dtype=inputs.dtype).requires_grad_(True)
    primal_out.grad = grad_out.detach().clone(memory_format=torch.contiguous_format)
    step_kernel.grad(primal_in, primal_out, B < SERIAL_BELOW)
    grad_in = primal_in.grad
    grad_state = grad_in[:, :STATE_DIM]
    decay_state_gradient(grad_state, inputs[:, IN_PARAMS + PARAM_DT:IN_PARAMS + PARAM_DT + 1], decay_alpha, decay_mode)
    return grad_state, grad_in[:, IN_ACTION:IN_PARAMS]


def step_vjp_hand_written(inputs, grad_out, decay_alpha, decay_mode):
    grad_in = torch.empty(inputs.shape[0], STATE_DIM + 3, dtype=inputs.dtype)
    step_backward_kernel(inputs, grad_out.contiguous(), grad_in, decay_alpha, decay_mode,
                         inputs.shape[0] < SERIAL_BELOW)
    return grad_in[:, :STATE_DIM], grad_in[:, STATE_DIM:]


class DynamicsStep(torch.autograd.Function):
    """state_{k+1} = f(state_k, action_k; params_k), with a decayed backward."""

    @staticmethod
    def forward(ctx, state, action, params, decay_alpha: float, decay_mode: int):
        inputs = torch.cat([state.detach(), action.detach(), params.detach()], dim=1)
        out = torch.empty_like(state)
        step_kernel(inputs, out, inputs.shape[0] < SERIAL_BELOW)
        ctx.save_for_backward(inputs)
        ctx.decay = (float(decay_alpha), int(decay_mode))
        return out

    @staticmethod
    def backward(ctx, grad_out):
        (inputs,) = ctx.saved_tensors
        grad_state, grad_action = step_vjp(inputs, grad_out, *ctx.decay)
        return grad_state, grad_action, None, None, None


def dynamics_step(state: torch.Tensor, action: torch.Tensor, params: torch.Tensor,
                  decay_alpha: float = 0.0, decay_mode: str = "state") -> torch.Tensor:
    """Differentiable step on packed tensors (see the module docstring for layouts).
    Inputs are trusted here; `QuadEnv.step` validates user input."""
    return DynamicsStep.apply(state, action, params, decay_alpha, DECAY_MODE_IDS[decay_mode])
