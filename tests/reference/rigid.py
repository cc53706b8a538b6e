"""NumPy twin of `taichi_quad.rigid` (float64, one environment at a time), written from
the module docstring's equations. Used only by the tests."""
import math

import numpy as np

from taichi_quad import dynamics as dyn
from taichi_quad import rigid

EPS = dyn.NORM_EPS


def normalize(w):
    return w / math.sqrt(w @ w + EPS)


def hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_exp(w):
    qq = w @ w
    if qq < rigid.SMALL_ANGLE:
        A, B = 1.0 - qq / 6.0, 0.5 - qq / 24.0
    else:
        q = math.sqrt(qq)
        A, B = math.sin(q) / q, (1.0 - math.cos(q)) / qq
    K = hat(w)
    return np.eye(3) + A * K + B * K @ K


def attitude(u, forward, target, yaw_inertia, w):
    """The point mass's yaw law (`dynamics.attitude`)."""
    z = normalize(u)
    h = normalize(yaw_inertia * forward + target)
    f = forward + w * (h - forward)
    if z[2] > dyn.MIN_UP_Z:
        f = np.array([f[0], f[1], -(f[0] * z[0] + f[1] * z[1]) / z[2]])
    else:
        f = f - (f @ z) * z
    x = normalize(f)
    return np.stack([x, np.cross(z, x), z], axis=1)


def drag(v_rel, R, quad, lin, lin_up):
    speed = math.sqrt(v_rel @ v_rel)
    e0, e1, e2 = R[:, 0], R[:, 1], R[:, 2]
    return -quad * speed * v_rel - lin * (e0 @ v_rel) * e0 - lin * (e1 @ v_rel) * e1 - lin_up * (e2 @ v_rel) * e2


def rigid_step_twin(state, action, params, airframe, substeps):
    """state [31], action [3], params [20], airframe [12] (NumPy) -> the next state [31]."""
    P = params
    p, v, a = state[0:3].copy(), state[3:6].copy(), state[6:9].copy()
    u = state[dyn.U_DELAYED:dyn.U_DELAYED + 3]
    R = state[dyn.ROT:dyn.ROT + 9].reshape(3, 3).copy()
    omega = state[rigid.OMEGA:rigid.OMEGA + 3].copy()
    f = state[rigid.MOTORS:rigid.MOTORS + 4].copy()
    thrust_acc = state[dyn.U_HAT:dyn.U_HAT + 3].copy()
    dt = P[dyn.PARAM_DT]
    h = dt / substeps
    m = airframe[rigid.AF_MASS]
    J = airframe[rigid.AF_INERTIA:rigid.AF_INERTIA + 3]
    arm = airframe[rigid.AF_ARM] / math.sqrt(2.0)
    kappa = airframe[rigid.AF_KAPPA]
    keep = math.exp(-h / airframe[rigid.AF_MOTOR_TAU])
    f_max = airframe[rigid.AF_MAX_THRUST]
    kr, kr_yaw = airframe[rigid.AF_ATTITUDE_GAIN:rigid.AF_ATTITUDE_GAIN + 2]
    kw, kw_yaw = airframe[rigid.AF_RATE_GAIN:rigid.AF_RATE_GAIN + 2]
    k_R, k_w = np.array([kr, kr, kr_yaw]), np.array([kw, kw, kw_yaw])
    w_yaw = 1.0 - math.exp(-P[dyn.PARAM_YAW_RATE] * dt)
    R_d = attitude(u, R[:, 0].copy(), P[dyn.PARAM_HEADING:dyn.PARAM_HEADING + 3], P[dyn.PARAM_YAW_INERTIA], w_yaw)
    mx, my, spin = (np.array(c) for c in (rigid.MOTOR_X, rigid.MOTOR_Y, rigid.MOTOR_SPIN))
    for _ in range(substeps):
        z = R[:, 2]
        T_d = m * max(u @ z, 0.0)
        E = R_d.T @ R - R.T @ R_d
        e_R = 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]])
        omega_d = -k_R * e_R
        tau_d = J * (k_w * (omega_d - omega)) + np.cross(omega, J * omega)
        f_d = 0.25 * T_d + (my * tau_d[0] - mx * tau_d[1]) / (4 * arm) + spin * tau_d[2] / (4 * kappa)
        f_d = np.clip(f_d, 0.0, f_max)
        f = f_d + (f - f_d) * keep
        tau = np.array([arm * (my @ f), -arm * (mx @ f), kappa * (spin @ f)])
        thrust_acc = P[dyn.PARAM_THRUST_SCALE] * f.sum() / m * z
        a = (thrust_acc + P[dyn.PARAM_GRAVITY:dyn.PARAM_GRAVITY + 3]
             + P[dyn.PARAM_DISTURBANCE:dyn.PARAM_DISTURBANCE + 3]
             + drag(v - P[dyn.PARAM_WIND:dyn.PARAM_WIND + 3], R, P[dyn.PARAM_DRAG_QUAD], P[dyn.PARAM_DRAG_LIN],
                    P[dyn.PARAM_DRAG_LIN_UP]))
        omega_dot = (tau - np.cross(omega, J * omega)) / J
        p = p + v * h + 0.5 * a * h * h
        v = v + a * h
        R = R @ rotation_exp(omega * h)
        omega = omega + omega_dot * h
    x = normalize(R[:, 0])
    y = R[:, 1] - (R[:, 1] @ x) * x
    y = normalize(y)
    R = np.stack([x, y, np.cross(x, y)], axis=1)
    return np.concatenate([p, v, a, thrust_acc, action, R.reshape(9), omega, f])
