"""The full quadrotor: a rigid body with four motors and its flight controller in the
loop, as a second dynamics model beside the point mass (`taichi_quad.dynamics`).

The policy's command is the same world-frame thrust acceleration u (gravity excluded)
as for the point mass, so every policy, the Pilot and the exported models keep their
interface. One control step k -> k+1 runs, inside one kernel launch, N substeps of
h = dt / N (default N = 20: a 300 Hz inner loop):

  flight controller (once per control step, from the delayed command u = u_{k-1}):
    desired up axis    z_d = n(u)
    desired heading    the point mass's yaw law (`dynamics.attitude`): forward f of R_k,
                       target t, yaw inertia c, rate r over dt, made orthogonal to z_d
  per substep:
    collective thrust  T_d = m max(u . z, 0)                      (z the body's up axis)
    attitude P loop    e_R = vee(R_d^T R - R^T R_d) / 2,  omega_d = -K_R e_R   (body frame)
    body-rate P loop   tau_d = J K_w (omega_d - omega) + omega x J omega
    mixer (X layout)   f_d = M^{-1} (T_d, tau_d), each clamped to [0, f_max]
    motors             f <- f + (f_d - f) (1 - e^{-h / tau_m})     (first-order lag)
    rigid body         a = (1 + eps) (sum f_i / m) z + g + d + a_drag(v - wind, R)
                       omega_dot = J^{-1} (tau(f) - omega x J omega)   (Euler's equations)
                       p <- p + v h + a h^2 / 2,  v <- v + a h,  omega <- omega + omega_dot h,
                       R <- R exp([omega h]_x)                       (Rodrigues, exact)
  then R is re-orthonormalised (Gram-Schmidt on its columns).

Motors sit at (+-a, +-a), a = arm / sqrt(2), in the body's forward-left plane: motor
i at (x_i, y_i) = a (1, -1), a (-1, 1), a (1, 1), a (-1, -1) with spin s = (1, 1, -1, -1);
thrust f_i gives the body torque (y_i f_i, -x_i f_i, kappa s_i f_i). The rows of that
allocation are orthogonal, so M^{-1} is M^T scaled row by row.

State [B, 31]: the point mass's 24 columns (p, v, a, u_hat, u_delayed, R; here u_hat
is the applied thrust acceleration (1 + eps) (sum f / m) z and `a` the last substep's
acceleration), then omega (24:27, body frame, rad/s) and the four motor thrusts
(27:31, N). The kernel's inputs are [state | action], differentiated, and the constants
[params (dynamics.PARAM_*) | airframe (AF_*)], not; its backward is Taichi's autodiff
(`rigid_step_kernel.grad`), the temporal gradient decay applied per control step to
the state gradient as for the point mass.
"""
import numpy as np
import taichi as ti
import torch

from . import dynamics as dyn
from .dynamics import load3, normalize, store3, vec3

RIGID_STATE_DIM = 31
OMEGA, MOTORS = 24, 27

AF_MASS = 0          # m (kg)
AF_INERTIA = 1       # 3: J_xx, J_yy, J_zz (kg m^2)
AF_ARM = 4           # centre-to-motor distance (m)
AF_KAPPA = 5         # yaw torque per unit thrust (m)
AF_MOTOR_TAU = 6     # motor time constant (s)
AF_MAX_THRUST = 7    # f_max per motor (N)
AF_ATTITUDE_GAIN = 8  # 2: K_R roll/pitch, yaw (1/s)
AF_RATE_GAIN = 10    # 2: K_w roll/pitch, yaw (1/s)
AIRFRAME_DIM = 12

IN_ACTION = RIGID_STATE_DIM
INPUT_DIM = IN_ACTION + 3
"""The kernel's differentiated input [B, 34]: [state | action]."""
C_AIRFRAME = dyn.PARAM_DIM
CONST_DIM = C_AIRFRAME + AIRFRAME_DIM
"""The kernel's constant input [B, 32]: [params (dynamics.PARAM_*) | airframe (AF_*)],
not differentiated (no gradient flows to the parameters), so that the reverse pass
accumulates no adjoint for the 30-odd parameters every substep reads."""

MOTOR_X = (1.0, -1.0, 1.0, -1.0)
MOTOR_Y = (-1.0, 1.0, 1.0, -1.0)
MOTOR_SPIN = (1.0, 1.0, -1.0, -1.0)
"""Motor i's position (x_i, y_i) / a and spin s_i (see the module docstring)."""

SMALL_ANGLE = 1e-8
"""Below this |omega h|^2 the Rodrigues coefficients use their Taylor series."""


@ti.func
def param(consts: ti.template(), b, i):
    return consts[b, i]


@ti.func
def airframe(consts: ti.template(), b, i):
    return consts[b, C_AIRFRAME + i]


@ti.func
def load_rotation(x: ti.template(), b):
    return ti.Matrix([[x[b, dyn.ROT + 3 * i + j] for j in ti.static(range(3))] for i in ti.static(range(3))])


@ti.func
def hat(w):
    return ti.Matrix([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


@ti.func
def rotation_exp(w):
    """exp([w]_x) by Rodrigues: I + A [w]_x + B [w]_x^2, A = sin(q)/q, B = (1 - cos q)/q^2,
    q = |w|, with their Taylor series near q = 0 (so the derivative stays finite)."""
    qq = w.dot(w)
    small = qq < SMALL_ANGLE
    q = ti.sqrt(ti.select(small, 1.0, qq))
    A = ti.select(small, 1.0 - qq / 6.0, ti.sin(q) / q)
    B = ti.select(small, 0.5 - qq / 24.0, (1.0 - ti.cos(q)) / ti.select(small, 1.0, qq))
    K = hat(w)
    K2 = w.outer_product(w) - qq * ti.Matrix.identity(float, 3)   # [w]_x^2 = w w^T - |w|^2 I
    return ti.Matrix.identity(float, 3) + A * K + B * K2


@ti.func
def orthonormalised(R):
    """Gram-Schmidt on the columns (forward first, then left; up = forward x left)."""
    x = normalize(vec3(R[0, 0], R[1, 0], R[2, 0]))
    y = vec3(R[0, 1], R[1, 1], R[2, 1])
    y = normalize(y - y.dot(x) * x)
    z = x.cross(y)
    return ti.Matrix.cols([x, y, z])


@ti.func
def desired_attitude(u, forward, target, yaw_inertia, w):
    """R_d from the command (up along it) and the point mass's yaw law."""
    x, y, z = dyn.attitude(u, forward, target, yaw_inertia, w)
    return ti.Matrix.cols([x, y, z])


TR_P, TR_V, TR_A, TR_THRUST, TR_ROT, TR_OMEGA, TR_MOTORS, TR_DESIRED = 0, 3, 6, 9, 12, 21, 24, 28
TRACE_DIM = 37
"""Columns of one substep's record in the kernel's trace [B, N + 1, 37]: p, v, a, the
thrust acceleration, R (row-major), omega, the motor thrusts; record 0 also holds the
control step's desired attitude R_d (row-major), the same for every substep."""


@ti.func
def load_matrix(x: ti.template(), b, s, j):
    return ti.Matrix([[x[b, s, j + 3 * r + c] for c in ti.static(range(3))] for r in ti.static(range(3))])


@ti.func
def load_trace3(trace: ti.template(), b, s, j):
    return vec3(trace[b, s, j], trace[b, s, j + 1], trace[b, s, j + 2])


@ti.func
def store_trace3(trace: ti.template(), b, s, j, value):
    for i in ti.static(range(3)):
        trace[b, s, j + i] = value[i]


@ti.kernel
def rigid_step_kernel(inputs: ti.types.ndarray(needs_grad=True), consts: ti.types.ndarray(),
                      trace: ti.types.ndarray(needs_grad=True), out: ti.types.ndarray(needs_grad=True),
                      serial: ti.template()):
    """`inputs [B, INPUT_DIM]`, `consts [B, CONST_DIM]` -> `out [B, 31]`, one control step of N substeps, N + 1 =
    `trace.shape[1]` (see the module docstring). Substep s reads its state from
    trace[b, s] and writes the next to trace[b, s + 1], a fresh tensor: every element is
    written once and no local variable is carried from one substep to the next, so
    Taichi's autodiff reverses the substep loop exactly without its autodiff stack (which
    this loop's matrices crash on the CPU), reading the forward's trace."""
    ti.loop_config(serialize=serial)
    for b in range(inputs.shape[0]):
        for i in ti.static(range(9)):
            trace[b, 0, i] = inputs[b, dyn.P + i]          # p, v, a
        for i in ti.static(range(3)):
            trace[b, 0, TR_THRUST + i] = inputs[b, dyn.U_HAT + i]
        for i in ti.static(range(9)):
            trace[b, 0, TR_ROT + i] = inputs[b, dyn.ROT + i]
        for i in ti.static(range(7)):
            trace[b, 0, TR_OMEGA + i] = inputs[b, OMEGA + i]  # omega, motors
        # The desired attitude, from the control step's first attitude and the command:
        # computed once here and read by every substep from this write-once record (a local
        # carried into the substep loop would go on Taichi's autodiff stack, see above).
        R_0 = load_rotation(inputs, b)
        w_yaw = 1.0 - ti.exp(-param(consts, b, dyn.PARAM_YAW_RATE) * param(consts, b, dyn.PARAM_DT))
        R_d = desired_attitude(load3(inputs, b, dyn.U_DELAYED), vec3(R_0[0, 0], R_0[1, 0], R_0[2, 0]),
                               load3(consts, b, dyn.PARAM_HEADING),
                               param(consts, b, dyn.PARAM_YAW_INERTIA), w_yaw)
        for i in ti.static(range(3)):
            for j in ti.static(range(3)):
                trace[b, 0, TR_DESIRED + 3 * i + j] = R_d[i, j]
    ti.loop_config(serialize=serial)
    for b in range(inputs.shape[0]):
        for s in range(trace.shape[1] - 1):   # serial: substep s + 1 needs substep s
            substep(inputs, consts, trace, b, s)
    ti.loop_config(serialize=serial)
    for b in range(inputs.shape[0]):
        n = trace.shape[1] - 1
        R = orthonormalised(load_matrix(trace, b, n, TR_ROT))
        for i in ti.static(range(9)):
            out[b, dyn.P + i] = trace[b, n, i]
        store3(out, b, dyn.U_HAT, load_trace3(trace, b, n, TR_THRUST))
        store3(out, b, dyn.U_DELAYED, load3(inputs, b, IN_ACTION))
        for i in ti.static(range(3)):
            for j in ti.static(range(3)):
                out[b, dyn.ROT + 3 * i + j] = R[i, j]
        for i in ti.static(range(7)):
            out[b, OMEGA + i] = trace[b, n, TR_OMEGA + i]


@ti.func
def substep(inputs: ti.template(), consts: ti.template(), trace: ti.template(), b, s):
    """trace[b, s + 1] from trace[b, s]: the flight controller, the motors and the rigid body."""
    p = load_trace3(trace, b, s, TR_P)
    v = load_trace3(trace, b, s, TR_V)
    R = load_matrix(trace, b, s, TR_ROT)
    omega = load_trace3(trace, b, s, TR_OMEGA)
    f = ti.Vector([trace[b, s, TR_MOTORS + i] for i in ti.static(range(4))])
    u = load3(inputs, b, dyn.U_DELAYED)
    dt = param(consts, b, dyn.PARAM_DT)
    h = dt / (trace.shape[1] - 1)
    m = airframe(consts, b, AF_MASS)
    J = load3(consts, b, C_AIRFRAME + AF_INERTIA)
    arm = airframe(consts, b, AF_ARM) / ti.sqrt(2.0)
    kappa = airframe(consts, b, AF_KAPPA)
    keep = ti.exp(-h / airframe(consts, b, AF_MOTOR_TAU))
    f_max = airframe(consts, b, AF_MAX_THRUST)
    k_R = vec3(airframe(consts, b, AF_ATTITUDE_GAIN), airframe(consts, b, AF_ATTITUDE_GAIN),
               airframe(consts, b, AF_ATTITUDE_GAIN + 1))
    k_w = vec3(airframe(consts, b, AF_RATE_GAIN), airframe(consts, b, AF_RATE_GAIN),
               airframe(consts, b, AF_RATE_GAIN + 1))
    R_d = load_matrix(trace, b, 0, TR_DESIRED)   # the control step's, from the kernel's first loop
    x = vec3(R[0, 0], R[1, 0], R[2, 0])
    y = vec3(R[0, 1], R[1, 1], R[2, 1])
    z = vec3(R[0, 2], R[1, 2], R[2, 2])
    # Flight controller: collective thrust, attitude P, body-rate P, mixer.
    T_d = m * ti.max(u.dot(z), 0.0)
    M = R_d.transpose() @ R   # R_d^T R - R^T R_d = M - M^T
    e_R = 0.5 * vec3(M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1])
    omega_d = -k_R * e_R
    gyroscopic = omega.cross(J * omega)
    tau_d = J * (k_w * (omega_d - omega)) + gyroscopic
    f_d = ti.Vector([ti.min(ti.max(
        0.25 * T_d + (MOTOR_Y[i] * tau_d[0] - MOTOR_X[i] * tau_d[1]) / (4.0 * arm)
        + MOTOR_SPIN[i] * tau_d[2] / (4.0 * kappa), 0.0), f_max) for i in ti.static(range(4))])
    # Motors, then the rigid body under their thrust and torque.
    f = f_d + (f - f_d) * keep
    tau = vec3(arm * (MOTOR_Y[0] * f[0] + MOTOR_Y[1] * f[1] + MOTOR_Y[2] * f[2] + MOTOR_Y[3] * f[3]),
               -arm * (MOTOR_X[0] * f[0] + MOTOR_X[1] * f[1] + MOTOR_X[2] * f[2] + MOTOR_X[3] * f[3]),
               kappa * (MOTOR_SPIN[0] * f[0] + MOTOR_SPIN[1] * f[1] + MOTOR_SPIN[2] * f[2]
                        + MOTOR_SPIN[3] * f[3]))
    thrust_acc = param(consts, b, dyn.PARAM_THRUST_SCALE) * (f[0] + f[1] + f[2] + f[3]) / m * z
    a = (thrust_acc + load3(consts, b, dyn.PARAM_GRAVITY)
         + load3(consts, b, dyn.PARAM_DISTURBANCE)
         + dyn.drag_acc(v - load3(consts, b, dyn.PARAM_WIND), x, y, z,
                        param(consts, b, dyn.PARAM_DRAG_QUAD), param(consts, b, dyn.PARAM_DRAG_LIN),
                        param(consts, b, dyn.PARAM_DRAG_LIN_UP)))
    omega_dot = (tau - gyroscopic) / J
    store_trace3(trace, b, s + 1, TR_P, p + v * h + 0.5 * a * h * h)
    store_trace3(trace, b, s + 1, TR_V, v + a * h)
    store_trace3(trace, b, s + 1, TR_A, a)
    store_trace3(trace, b, s + 1, TR_THRUST, thrust_acc)
    R_next = R @ rotation_exp(omega * h)
    for i in ti.static(range(3)):
        for j in ti.static(range(3)):
            trace[b, s + 1, TR_ROT + 3 * i + j] = R_next[i, j]
    store_trace3(trace, b, s + 1, TR_OMEGA, omega + omega_dot * h)
    for i in ti.static(range(4)):
        trace[b, s + 1, TR_MOTORS + i] = f[i]


def pack_airframe(airframe, gravity: float, mass_scale=1.0, inertia_scale=1.0, motor_tau_scale=1.0,
                  batch_size: int = 1, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The kernel's airframe block `[B, 12]` (layout `AF_*`) of an `Airframe`, its mass,
    inertia and motor time constant multiplied by the given factors (numbers, or
    tensors [B] and [B, 3] for the inertia: the per-environment draws)."""
    f64 = torch.float64
    B = batch_size
    mass = airframe.mass * torch.as_tensor(mass_scale, dtype=f64).expand(B)
    inertia = torch.tensor(airframe.inertia, dtype=f64) * torch.as_tensor(inertia_scale, dtype=f64)
    tau = airframe.motor_time_constant * torch.as_tensor(motor_tau_scale, dtype=f64).expand(B)
    # The motors' largest thrust follows the nominal mass: a heavier draw has less margin.
    f_max = torch.full((B,), airframe.thrust_to_weight * airframe.mass * gravity / 4.0, dtype=f64)
    columns = [mass[:, None], inertia.expand(B, 3), torch.full((B, 1), airframe.arm, dtype=f64),
               torch.full((B, 1), airframe.torque_coefficient, dtype=f64), tau[:, None], f_max[:, None],
               torch.tensor(airframe.attitude_gain, dtype=f64).expand(B, 2),
               torch.tensor(airframe.rate_gain, dtype=f64).expand(B, 2)]
    return torch.cat(columns, dim=1).to(dtype).contiguous()


def rigid_step_vjp(inputs: torch.Tensor, consts: torch.Tensor, trace: torch.Tensor, grad_out: torch.Tensor,
                   decay_alpha: float, decay_mode: int):
    """(grad_state [B, 31], grad_action [B, 3]): Taichi's reverse-mode derivative of
    `rigid_step_kernel` (reading the forward's `trace`), then the temporal gradient decay
    (`dynamics.decay_state_gradient`; "state" scales all 31 columns)."""
    B = inputs.shape[0]

    def zeros(shape):
        return (torch.from_numpy(np.zeros(shape, dtype=dyn.NUMPY_DTYPES[inputs.dtype]))
                if inputs.device.type == "cpu" else torch.zeros(shape, dtype=inputs.dtype, device=inputs.device))

    primal_in = inputs.detach().requires_grad_(True)
    primal_in.grad = zeros(tuple(inputs.shape))
    primal_trace = trace.detach().requires_grad_(True)
    primal_trace.grad = zeros(tuple(trace.shape))
    primal_out = torch.empty(B, RIGID_STATE_DIM, dtype=inputs.dtype, device=inputs.device).requires_grad_(True)
    primal_out.grad = grad_out.detach().clone(memory_format=torch.contiguous_format)
    rigid_step_kernel.grad(primal_in, consts, primal_trace, primal_out, dyn.serial_loop(B))
    grad_in = primal_in.grad
    grad_state = grad_in[:, :RIGID_STATE_DIM]
    dt = consts[:, dyn.PARAM_DT:dyn.PARAM_DT + 1]
    dyn.decay_state_gradient(grad_state, grad_out, dt, decay_alpha, decay_mode)
    return grad_state, grad_in[:, IN_ACTION:INPUT_DIM]


class RigidStep(torch.autograd.Function):
    """state_{k+1} = f(state_k, action_k; params_k, airframe), with a decayed backward."""

    @staticmethod
    def forward(ctx, state, action, params, airframe_params, substeps: int, decay_alpha: float, decay_mode: int):
        inputs = torch.cat([state.detach(), action.detach()], dim=1)
        consts = torch.cat([params.detach(), airframe_params.detach()], dim=1)
        B = inputs.shape[0]
        trace = torch.empty(B, int(substeps) + 1, TRACE_DIM, dtype=inputs.dtype, device=inputs.device)
        out = torch.empty_like(state)
        rigid_step_kernel(inputs, consts, trace, out, dyn.serial_loop(B))
        ctx.save_for_backward(inputs, consts, trace)
        ctx.decay = (float(decay_alpha), int(decay_mode))
        return out

    @staticmethod
    def backward(ctx, grad_out):
        inputs, consts, trace = ctx.saved_tensors
        grad_state, grad_action = rigid_step_vjp(inputs, consts, trace, grad_out, *ctx.decay)
        return grad_state, grad_action, None, None, None, None, None


def rigid_step(state: torch.Tensor, action: torch.Tensor, params: torch.Tensor, airframe_params: torch.Tensor,
               substeps: int = 20, decay_alpha: float = 0.0, decay_mode: str = "state") -> torch.Tensor:
    """Differentiable control step of the full quadrotor on packed tensors: `state [B, 31]`,
    `action [B, 3]`, `params [B, 20]` (`dynamics.pack_params`), `airframe_params [B, 12]`
    (`Airframe.pack`). Inputs are trusted here; `QuadEnv.step` validates user input."""
    return RigidStep.apply(state, action, params, airframe_params, substeps, decay_alpha,
                           dyn.DECAY_MODE_IDS[decay_mode])

