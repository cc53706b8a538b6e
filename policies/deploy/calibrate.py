"""Calibration of the simulator from a flight log (paper, Supplementary S1): the drag
coefficients theta_1 (quadratic) and theta_2 (linear), the latency rate lambda and the
thrust scale s = 1 + eps_thrust, identified by the paper's grid search and by gradient
descent through the differentiable dynamics step (all four at once).

Flight log (CSV with a header row; one row per control step, SI units, world frame
x forward, y left, z up):
- `t`: time (s), increasing;
- the command issued at `t`, either `thrust_x, thrust_y, thrust_z` (the thrust
  acceleration u, gravity not included: hover is (0, 0, 9.80665)) or `acc_x, acc_y, acc_z`
  (the net acceleration command c = u - (0, 0, g): hover is 0);
- `vel_x, vel_y, vel_z`: the measured velocity at `t` (m/s);
- `qw, qx, qy, qz`: the measured attitude at `t`, a unit quaternion rotating body
  coordinates (forward, left, up) into the world.
The log starts with the drone holding its first command (hover is the usual start):
before the first row u_hat = u_delayed = the first command and a = 0.

Model of one log step k -> k+1: the simulator's step (`taichi_quad.dynamics`) with
dt_k = t_{k+1} - t_k, no wind and no disturbance, the drag's body axes from the logged
attitude at k, and the logged command u_k. The fit minimises the mean squared
difference between simulated and logged velocities over the whole log, simulated from
the first row without ever being reset to the log.
"""
from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, field

import torch

from taichi_quad import QuadEnv, SimConfig
from taichi_quad import dynamics as dyn
from taichi_quad.config import GRAVITY

from .. import runfolder

PARAMETERS = ("drag_quadratic", "drag_linear", "latency_lambda", "thrust_scale")
"""The identified parameters: theta_1 (1/m), theta_2 (1/s), lambda (1/s), s = 1 + eps_thrust."""
BOUNDS = {"drag_quadratic": (0.0, 0.05), "drag_linear": (0.05, 1.0),
          "latency_lambda": (3.0, 30.0), "thrust_scale": (0.85, 1.15)}
"""The search box of the grid and of the gradient fit."""
TIME_COLUMN = "t"
THRUST_COLUMNS = ("thrust_x", "thrust_y", "thrust_z")
ACC_COLUMNS = ("acc_x", "acc_y", "acc_z")
VELOCITY_COLUMNS = ("vel_x", "vel_y", "vel_z")
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
QUATERNION_NORM_TOL = 1e-3
MIN_ROWS = 10
MAX_LOGGED_ACCELERATION = 200.0
MAX_LOGGED_SPEED = 100.0
"""A logged command beyond 200 m/s^2 (20 g) or a velocity beyond 100 m/s is no drone's of
this model: such a row is an error in the log, not data to fit."""

GRID_POINTS = 7
"""Values per parameter and level of the grid search (7^4 = 2401 simulator runs a level)."""
GRID_LEVELS = 5
"""Levels of the grid: each next one spans +-GRID_ZOOM of the previous spacing around the best point."""
GRID_ZOOM = 1.0
"""A zoomed level spans +-GRID_ZOOM of the previous level's spacing."""
GRADIENT_MAX_RUNS = 60
"""Most simulator runs (each a forward and a backward pass) of the gradient fit."""


# -- the flight log ------------------------------------------------------------------------
@dataclass
class FlightLog:
    """A flight log as tensors (float64): T rows."""
    t: torch.Tensor          # [T]
    thrust: torch.Tensor     # [T, 3] the commanded thrust acceleration u_k (world)
    velocity: torch.Tensor   # [T, 3] measured velocity
    R: torch.Tensor          # [T, 3, 3] measured attitude, columns forward, left, up (world)

    @property
    def dt(self) -> torch.Tensor:
        return self.t[1:] - self.t[:-1]


def quaternion_to_rotation(q: torch.Tensor) -> torch.Tensor:
    """[T, 4] unit quaternions (w, x, y, z) -> [T, 3, 3] rotation matrices."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def rotation_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """[T, 3, 3] rotation matrices -> [T, 4] unit quaternions (w, x, y, z), w >= 0."""
    m = R
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Largest of 4w^2, 4x^2, 4y^2, 4z^2 picks the numerically safe formula per row.
    candidates = torch.stack([1 + trace, 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                              1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], 1)
    best = candidates.argmax(1)
    q = torch.empty(R.shape[0], 4, dtype=R.dtype)
    for i in range(4):
        rows = best == i
        if not rows.any():
            continue
        r = m[rows]
        s = 2 * torch.sqrt(candidates[rows, i].clamp(min=1e-12))
        w = [s / 4, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s][i]
        x = [(r[:, 2, 1] - r[:, 1, 2]) / s, s / 4, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s][i]
        y = [(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, s / 4, (r[:, 1, 2] + r[:, 2, 1]) / s][i]
        z = [(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, s / 4][i]
        q[rows] = torch.stack([w, x, y, z], 1)
    return q * torch.where(q[:, :1] < 0, -1.0, 1.0)


def read_log(path: str, gravity: float = GRAVITY) -> FlightLog:
    """Read a flight log CSV (format in the module docstring); a bad file raises
    ValueError naming the file and the problem."""
    if os.path.isdir(path):
        raise ValueError(f"flight log {path!r} is a folder, not a CSV file")
    if not os.path.isfile(path):
        raise ValueError(f"flight log {path!r} does not exist")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            rows = list(reader)
    except UnicodeDecodeError as exc:
        raise ValueError(f"flight log {path!r} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except csv.Error as exc:
        raise ValueError(f"flight log {path!r} is not a readable CSV file: {exc}") from None
    except OSError as exc:
        raise ValueError(f"flight log {path!r} cannot be read: {exc.strerror or exc}") from None
    if set(THRUST_COLUMNS) <= set(header):
        command_columns, offset = THRUST_COLUMNS, 0.0
    elif set(ACC_COLUMNS) <= set(header):
        command_columns, offset = ACC_COLUMNS, gravity
    else:
        raise ValueError(f"flight log {path!r} needs the command as columns {','.join(THRUST_COLUMNS)} "
                         f"or {','.join(ACC_COLUMNS)}; its header is {','.join(header)}")
    needed = (TIME_COLUMN, *VELOCITY_COLUMNS, *QUATERNION_COLUMNS)
    missing = [c for c in needed if c not in header]
    if missing:
        raise ValueError(f"flight log {path!r} lacks the column(s) {','.join(missing)}")
    if len(rows) < MIN_ROWS:
        raise ValueError(f"flight log {path!r} has {len(rows)} rows; calibration needs at least {MIN_ROWS}")
    columns = (TIME_COLUMN, *command_columns, *VELOCITY_COLUMNS, *QUATERNION_COLUMNS)
    try:
        data = torch.tensor([[float(row[c]) for c in columns] for row in rows], dtype=torch.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"flight log {path!r} has a value that is not a number: {exc}") from None
    if not torch.isfinite(data).all():
        bad = int(torch.nonzero(~torch.isfinite(data).all(1))[0]) + 2
        raise ValueError(f"flight log {path!r}: line {bad} holds NaN or inf")
    t = data[:, 0]
    if not (t[1:] > t[:-1]).all():
        bad = int(torch.nonzero(t[1:] <= t[:-1])[0]) + 3
        raise ValueError(f"flight log {path!r}: time does not increase at line {bad}")
    q = data[:, 7:11]
    norm_error = (q.norm(dim=1) - 1).abs()
    if (norm_error > QUATERNION_NORM_TOL).any():
        bad = int(torch.nonzero(norm_error > QUATERNION_NORM_TOL)[0]) + 2
        raise ValueError(f"flight log {path!r}: the quaternion of line {bad} is not a unit quaternion")
    thrust = data[:, 1:4] + torch.tensor([0.0, 0.0, offset], dtype=torch.float64)
    for values, limit, what in ((thrust, MAX_LOGGED_ACCELERATION, "command beyond 200 m/s^2"),
                                (data[:, 4:7], MAX_LOGGED_SPEED, "velocity beyond 100 m/s")):
        absurd = values.norm(dim=1) > limit
        if bool(absurd.any()):
            line = int(torch.nonzero(absurd)[0]) + 2
            raise ValueError(f"flight log {path!r}: line {line} holds a {what}, which no drone of this model flies")
    return FlightLog(t=t, thrust=thrust, velocity=data[:, 4:7],
                     R=quaternion_to_rotation(q / q.norm(dim=1, keepdim=True)))


def write_log(path: str, log: FlightLog) -> None:
    """Write `log` as CSV with the thrust-acceleration command columns."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    q = rotation_to_quaternion(log.R)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow((TIME_COLUMN, *THRUST_COLUMNS, *VELOCITY_COLUMNS, *QUATERNION_COLUMNS))
        for k in range(log.t.shape[0]):
            values = [log.t[k], *log.thrust[k], *log.velocity[k], *q[k]]
            writer.writerow([f"{float(x):.9g}" for x in values])


# -- the simulator with parameter gradients --------------------------------------------------
class StepWithParameterGradient(torch.autograd.Function):
    """The simulator's step `dyn.step_kernel`, whose backward (Taichi's autodiff,
    `step_kernel.grad`, no gradient decay) also returns the gradient of the per-step
    parameters: `dyn.DynamicsStep` returns none for them."""

    @staticmethod
    def forward(ctx, state, action, params):
        inputs = torch.cat([state.detach(), action.detach(), params.detach()], dim=1).contiguous()
        out = torch.empty_like(inputs[:, :dyn.STATE_DIM])
        dyn.step_kernel(inputs, out, inputs.shape[0] < dyn.SERIAL_BELOW)
        ctx.save_for_backward(inputs)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        (inputs,) = ctx.saved_tensors
        primal_in = inputs.detach().requires_grad_(True)
        primal_in.grad = torch.zeros_like(inputs)
        primal_out = torch.empty(inputs.shape[0], dyn.STATE_DIM, dtype=inputs.dtype).requires_grad_(True)
        primal_out.grad = grad_out.detach().clone(memory_format=torch.contiguous_format)
        dyn.step_kernel.grad(primal_in, primal_out, inputs.shape[0] < dyn.SERIAL_BELOW)
        g = primal_in.grad
        return g[:, :dyn.IN_ACTION], g[:, dyn.IN_ACTION:dyn.IN_PARAMS], g[:, dyn.IN_PARAMS:]


def simulate(log: FlightLog, theta: torch.Tensor, sim: SimConfig | None = None) -> torch.Tensor:
    """Velocities [T, N, 3] of N simulator runs of the whole log, one per parameter row
    `theta [N, 4]` (PARAMETERS order), differentiable in theta. Row 0 is the logged
    start velocity."""
    sim = sim or SimConfig()
    N, T = theta.shape[0], log.t.shape[0]
    f64 = torch.float64
    quad, lin, lam, scale = theta.unbind(1)
    u0 = log.thrust[0].expand(N, 3)
    state = torch.cat([torch.zeros(N, 3, dtype=f64), log.velocity[0].expand(N, 3), torch.zeros(N, 3, dtype=f64),
                       u0, u0, log.R[0].reshape(1, 9).expand(N, 9)], dim=1)
    constant_head = torch.stack([lam, scale, quad, lin, lin * sim.drag_linear_up_scale], dim=1)
    zeros6 = torch.zeros(N, 6, dtype=f64)       # wind and disturbance
    tail = torch.cat([torch.full((N, 1), sim.yaw_rate, dtype=f64),
                      torch.tensor([0.0, 0.0, -sim.gravity], dtype=f64).expand(N, 3),
                      torch.full((N, 1), sim.yaw_inertia, dtype=f64)], dim=1)
    velocities = [state[:, dyn.V:dyn.V + 3]]
    for k in range(T - 1):
        forward = log.R[k, :, 0].clone()
        forward[2] = 0
        heading = (forward / forward.norm().clamp(min=1e-9)).expand(N, 3)
        params = torch.cat([log.dt[k].expand(N, 1), constant_head, zeros6, heading, tail], dim=1)
        state = torch.cat([state[:, :dyn.ROT], log.R[k].reshape(1, 9).expand(N, 9)], dim=1)
        state = StepWithParameterGradient.apply(state, log.thrust[k].expand(N, 3).contiguous(), params)
        velocities.append(state[:, dyn.V:dyn.V + 3])
    return torch.stack(velocities)


def velocity_mse(log: FlightLog, velocities: torch.Tensor) -> torch.Tensor:
    """[N]: mean over rows 1..T-1 of |v_sim - v_log|^2 ((m/s)^2)."""
    return ((velocities[1:] - log.velocity[1:, None]) ** 2).sum(-1).mean(0)


# -- the two fits ------------------------------------------------------------------------------
@dataclass
class Fit:
    method: str
    parameters: dict                 # name -> value
    rmse: float                      # m/s, velocity RMSE over the log
    runs: int                        # simulator runs (gradient fit: each with a backward pass)
    history: list = field(default_factory=list)   # per run or level: {"runs", "rmse", **parameters}


def _as_dict(theta_row) -> dict:
    return {name: float(x) for name, x in zip(PARAMETERS, theta_row, strict=True)}


def grid_search(log: FlightLog, points: int = GRID_POINTS, levels: int = GRID_LEVELS,
                sim: SimConfig | None = None) -> Fit:
    """The paper's grid search over all four parameters at once: `points`^4 simulator
    runs per level (one batched call), the best kept; each next level is a finer grid
    centred on it, spanning +-GRID_ZOOM of the previous spacing, clipped to BOUNDS."""
    if points < 2 or levels < 1:
        raise ValueError(f"grid search needs points >= 2 and levels >= 1, got {points} and {levels}")
    low = torch.tensor([BOUNDS[n][0] for n in PARAMETERS], dtype=torch.float64)
    high = torch.tensor([BOUNDS[n][1] for n in PARAMETERS], dtype=torch.float64)
    runs, history, best = 0, [], None
    for _ in range(levels):
        axes = [torch.linspace(float(lo), float(hi), points, dtype=torch.float64) for lo, hi in zip(low, high,
                                                                                                   strict=True)]
        theta = torch.cartesian_prod(*axes)
        with torch.no_grad():
            mse = velocity_mse(log, simulate(log, theta, sim))
        runs += theta.shape[0]
        i = int(mse.argmin())
        best = theta[i]
        history.append({"runs": runs, "rmse": math.sqrt(float(mse[i])), **_as_dict(best)})
        spacing = (high - low) / (points - 1)
        bound_low = torch.tensor([BOUNDS[n][0] for n in PARAMETERS], dtype=torch.float64)
        bound_high = torch.tensor([BOUNDS[n][1] for n in PARAMETERS], dtype=torch.float64)
        low = torch.maximum(best - GRID_ZOOM * spacing, bound_low)
        high = torch.minimum(best + GRID_ZOOM * spacing, bound_high)
    return Fit("grid", _as_dict(best), history[-1]["rmse"], runs, history)


def _initial_guess(sim: SimConfig) -> torch.Tensor:
    return torch.tensor([sim.drag_quadratic, sim.drag_linear, sim.latency_lambda, 1.0], dtype=torch.float64)


def gradient_fit(log: FlightLog, sim: SimConfig | None = None, max_runs: int = GRADIENT_MAX_RUNS) -> Fit:
    """All four parameters at once by L-BFGS (strong-Wolfe line search) on the velocity
    MSE, its gradient backpropagated through every simulator step. Starts from `sim`'s
    nominal values (thrust scale 1); the parameters are optimised as z in
    p = low + (high - low) sigmoid(z) so that every trial stays inside BOUNDS."""
    sim = sim or SimConfig()
    low = torch.tensor([BOUNDS[n][0] for n in PARAMETERS], dtype=torch.float64)
    span = torch.tensor([BOUNDS[n][1] - BOUNDS[n][0] for n in PARAMETERS], dtype=torch.float64)
    start = ((_initial_guess(sim) - low) / span).clamp(1e-3, 1 - 1e-3)
    z = torch.logit(start).requires_grad_(True)
    optimizer = torch.optim.LBFGS([z], lr=1.0, max_iter=max_runs, max_eval=max_runs, tolerance_grad=1e-12,
                                  tolerance_change=1e-15, history_size=20, line_search_fn="strong_wolfe")
    history = []

    class RunsSpent(Exception):
        pass

    def closure():
        if len(history) == max_runs:
            raise RunsSpent  # the line search asked for one run more than allowed
        optimizer.zero_grad()
        theta = low + span * torch.sigmoid(z)
        mse = velocity_mse(log, simulate(log, theta[None], sim))[0]
        mse.backward()
        history.append({"runs": len(history) + 1, "rmse": math.sqrt(float(mse.detach())), **_as_dict(theta.detach())})
        return mse

    try:
        optimizer.step(closure)
    except RunsSpent:
        pass
    best = min(history, key=lambda h: h["rmse"])
    return Fit("gradient", {n: best[n] for n in PARAMETERS}, best["rmse"], len(history), history)


def runs_to_reach(fit: Fit, error_of, target: float) -> int | None:
    """Simulator runs after which the fit's best entry so far (smallest RMSE, what the
    fit would report if stopped there) has `error_of(entry) <= target`; None if never."""
    best = None
    for h in fit.history:
        if best is None or h["rmse"] < best["rmse"]:
            best = h
        if error_of(best) <= target:
            return h["runs"]
    return None


def sim_config_snippet(fit: Fit) -> dict:
    """The SimConfig fields the fit sets (thrust scale: see `calibrate`)."""
    return {name: fit.parameters[name] for name in ("drag_quadratic", "drag_linear", "latency_lambda")}


# -- a synthetic flight ------------------------------------------------------------------------
SYNTHETIC_LEG_S = 3.0
"""Each leg of the synthetic flight tracks one reference velocity this long (s)."""
SYNTHETIC_MAX_SPEED = 14.0
SYNTHETIC_GAIN = 1.5
"""Proportional velocity gain (1/s) of the synthetic flight's controller."""
SYNTHETIC_EXCITATION = 2.0
SYNTHETIC_EXCITATION_S = 0.4
"""On top of the controller, a piecewise-constant command of U(-2, 2) m/s^2 per axis, redrawn
every 0.4 s, like stick inputs that make the latency visible."""


def synthesize_log(sim: SimConfig, duration_s: float, velocity_noise_std: float, seed: int = 0):
    """Fly one QuadEnv (batch 1, no wind, no disturbance; its per-episode draws of
    lambda, thrust scale and drag are the truth) for `duration_s` with a proportional
    velocity controller that tracks legs of random reference velocities (up to
    SYNTHETIC_MAX_SPEED) from noisy velocity measurements, plus a random excitation
    (SYNTHETIC_EXCITATION), and log it.
    Returns (FlightLog with velocity noise N(0, std^2) per axis, true parameters)."""
    sim = sim.replace(batch_size=1, wind_std=(0.0, 0.0, 0.0), disturbance_std=0.0, initial_command_std=0.0)
    env = QuadEnv(sim, seed=seed, dtype=torch.float64).reset(scene=None, velocity=torch.zeros(1, 3,
                                                                                              dtype=torch.float64))
    truth = {"drag_quadratic": float(env.drag_quadratic[0]), "drag_linear": float(env.drag_linear[0]),
             "latency_lambda": float(env.latency_lambda[0]), "thrust_scale": float(env.thrust_scale[0])}
    g = torch.Generator().manual_seed(seed)
    hover = torch.tensor([[0.0, 0.0, sim.gravity]], dtype=torch.float64)
    steps = int(round(duration_s / sim.dt))
    leg_steps = int(round(SYNTHETIC_LEG_S / sim.dt))
    t, thrust, velocity, R = [], [], [], []
    excitation_steps = max(1, int(round(SYNTHETIC_EXCITATION_S / sim.dt)))
    reference = torch.zeros(1, 3, dtype=torch.float64)
    excitation = torch.zeros(1, 3, dtype=torch.float64)
    heading = env.R[:, :, 0].clone()
    for k in range(steps):
        measured = env.v + velocity_noise_std * torch.randn(1, 3, generator=g, dtype=torch.float64)
        if k == 0:
            u = hover.clone()
        else:
            if k % leg_steps == 0:
                angle = 2 * math.pi * float(torch.rand(1, generator=g))
                speed = SYNTHETIC_MAX_SPEED * float(torch.rand(1, generator=g))
                climb = 2 * float(torch.rand(1, generator=g)) - 1
                reference = torch.tensor([[speed * math.cos(angle), speed * math.sin(angle), climb]],
                                         dtype=torch.float64)
                if speed > 0.5:
                    heading = torch.tensor([[math.cos(angle), math.sin(angle), 0.0]], dtype=torch.float64)
            if k % excitation_steps == 0:
                excitation = SYNTHETIC_EXCITATION * (2 * torch.rand(1, 3, generator=g, dtype=torch.float64) - 1)
            u = hover + SYNTHETIC_GAIN * (reference - measured) + excitation
        t.append(float(env.time[0]))
        thrust.append(u[0])
        velocity.append(measured[0])
        R.append(env.R[0].clone())
        env.step(u.contiguous(), heading=heading.contiguous())
    log = FlightLog(t=torch.tensor(t, dtype=torch.float64), thrust=torch.stack(thrust),
                    velocity=torch.stack(velocity), R=torch.stack(R))
    return log, truth


EXAMPLE_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "calibration")
EXAMPLE_LOG = os.path.join(EXAMPLE_DIR, "example_log.csv")
EXAMPLE_TRUTH = os.path.join(EXAMPLE_DIR, "example_truth.json")
EXAMPLE_DURATION_S = 30.0
EXAMPLE_VELOCITY_NOISE_STD = 0.05
"""m/s per axis: a GPS or visual-inertial velocity's noise."""
EXAMPLE_SEED = 16
EXAMPLE_THRUST_ERROR_STD = 0.05
"""The example drone's thrust scale is drawn with this std (the default 0.01 is hardly visible)."""


def make_example_log(log_path: str = EXAMPLE_LOG, truth_path: str = EXAMPLE_TRUTH) -> dict:
    """Synthesise the committed example flight log and write its true parameters beside it."""
    sim = SimConfig(thrust_error_std=EXAMPLE_THRUST_ERROR_STD)
    log, truth = synthesize_log(sim, EXAMPLE_DURATION_S, EXAMPLE_VELOCITY_NOISE_STD, seed=EXAMPLE_SEED)
    write_log(log_path, log)
    with open(truth_path, "w") as f:
        json.dump({"parameters": truth, "velocity_noise_std": EXAMPLE_VELOCITY_NOISE_STD,
                   "duration_s": EXAMPLE_DURATION_S, "seed": EXAMPLE_SEED}, f, indent=2)
    return truth


# -- the command ------------------------------------------------------------------------------
def calibrate(log_path: str, out_dir: str, grid_points: int = GRID_POINTS, grid_levels: int = GRID_LEVELS,
              max_runs: int = GRADIENT_MAX_RUNS) -> dict:
    """Fit `log_path` both ways; write `calibration.json` (the SimConfig snippet from the
    gradient fit, both fits, their runs) and `velocity_fit.png` into `out_dir`."""
    log = read_log(log_path)
    sim = SimConfig()
    grid = grid_search(log, grid_points, grid_levels, sim)
    grad = gradient_fit(log, sim, max_runs)
    for fit in (grid, grad):
        if not (math.isfinite(fit.rmse) and all(math.isfinite(v) for v in fit.parameters.values())):
            raise ValueError(f"the {fit.method} fit of {log_path!r} is not finite (velocity RMSE {fit.rmse}); "
                             f"no calibration was written")
    report = {
        "log": os.path.abspath(log_path), "rows": int(log.t.shape[0]),
        "sim_config": sim_config_snippet(grad),
        "thrust_scale": grad.parameters["thrust_scale"],
        "fits": {f.method: {"parameters": f.parameters, "rmse": f.rmse, "runs": f.runs, "history": f.history}
                 for f in (grid, grad)},
        "gradient_runs_to_grid_rmse": runs_to_reach(grad, lambda h: h["rmse"], grid.rmse),
    }
    report["figure"] = os.path.join(out_dir, "velocity_fit.png")
    with runfolder.atomic_folder(out_dir) as stage:  # the calibration and its figure, all or none
        velocity_figure(log, grid, grad, os.path.join(stage, "velocity_fit.png"), sim)
        runfolder.atomic_write_text(os.path.join(stage, "calibration.json"), json.dumps(report, indent=2))
    return report


def velocity_figure(log: FlightLog, grid: Fit, grad: Fit, path: str, sim: SimConfig) -> str:
    """Logged velocity (dots) against the velocity simulated with each fit, per axis and speed."""
    import matplotlib.pyplot as plt

    from ..evaluation.figures import save_figure

    theta = torch.tensor([[f.parameters[n] for n in PARAMETERS] for f in (grid, grad)], dtype=torch.float64)
    with torch.no_grad():
        v = simulate(log, theta, sim)
    t = (log.t - log.t[0]).numpy()
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    series = [(log.velocity[:, i], v[:, 0, i], v[:, 1, i], f"v_{'xyz'[i]} (m/s)") for i in range(3)]
    series.append((log.velocity.norm(dim=1), v[:, 0].norm(dim=1), v[:, 1].norm(dim=1), "speed (m/s)"))
    for ax, (logged, by_grid, by_grad, label) in zip(axes, series, strict=True):
        ax.plot(t, logged.numpy(), ".", ms=2, color="0.5", label="logged")
        ax.plot(t, by_grid.numpy(), lw=1.2, label=f"grid search ({grid.runs} runs, RMSE {grid.rmse:.3f} m/s)")
        ax.plot(t, by_grad.numpy(), lw=1.2, ls="--", label=f"gradient fit ({grad.runs} runs, RMSE {grad.rmse:.3f} m/s)")
        ax.set_ylabel(label)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Simulated against logged velocity")
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


if __name__ == "__main__":
    print(make_example_log())
