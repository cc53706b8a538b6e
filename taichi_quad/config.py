"""Every physical and numerical parameter of the simulator, in one dataclass."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .options import Rule, check_config, option

DECAY_MODES = ("state", "position_velocity", "code")
DISTURBANCE_PROCESSES = ("code", "ou")
CAMERA_FOV_DRAWS = ("environment", "batch")
DT_DRAWS = ("batch", "environment")
DYNAMICS_MODELS = ("point-mass", "rigid")
GRAVITY = 9.80665
MAX_BATCH_SIZE = 1 << 20
MAX_DEPTH_SIZE = 4096


@dataclass
class Airframe:
    """The full quadrotor of `dynamics="rigid"` (`taichi_quad.rigid`): a 250-size (5-inch)
    racing quadrotor by default. Mass, arm and thrust-to-weight are typical of that class
    (0.6-0.9 kg with battery, 125 mm from centre to motor, 3-6 times its weight); the
    inertia is a lumped estimate (four 35 g motor-propeller units at the arm's end and a
    0.61 kg central body of 15 x 5 x 5 cm give diag(1.3, 2.4, 3.5) g m^2, rounded up for
    battery and frame to diag(2.5, 2.5, 4.5) g m^2); kappa 0.016 m and the 30 ms motor
    time constant are typical of 5-inch propellers; the gains make the rate loop about 4x
    faster than the attitude loop. Spreads are relative, drawn per environment at reset
    as U(1 - spread, 1 + spread) when `SimConfig.randomize` is on."""
    mass: float = option(0.75, low=0, low_open=True, high=100, unit="kg")
    """m (kg)."""
    inertia: tuple[float, float, float] = option((2.5e-3, 2.5e-3, 4.5e-3), low=0, low_open=True, high=100,
                                                 unit="kg m^2")
    """Diagonal inertia (J_xx, J_yy, J_zz) about the body's forward, left, up axes (kg m^2)."""
    arm: float = option(0.125, low=0, low_open=True, high=100, unit="m")
    """Distance from the centre to each motor (m), motors in an X."""
    torque_coefficient: float = option(0.016, low=0, low_open=True, high=100, unit="m")
    """kappa (m): a motor's reaction torque about the up axis per newton of its thrust."""
    motor_time_constant: float = option(0.03, low=0, low_open=True, high=100, unit="s")
    """tau_m (s) of the motors' first-order thrust response."""
    thrust_to_weight: float = option(4.0, low=1, low_open=True, high=100)
    """The four motors' largest total thrust over m g; each is clamped to [0, this m g / 4]."""
    attitude_gain: tuple[float, float] = option((10.0, 4.0), low=0, low_open=True, high=1e4, unit="1/s")
    """K_R (1/s) of the attitude P loop: roll and pitch, yaw."""
    rate_gain: tuple[float, float] = option((40.0, 15.0), low=0, low_open=True, high=1e4, unit="1/s")
    """K_w (1/s) of the body-rate P loop: roll and pitch, yaw."""
    mass_spread: float = option(0.1, low=0, high=1, high_open=True)
    """Relative spread of the mass (the thrust-to-weight ratio follows the drawn mass)."""
    inertia_spread: float = option(0.2, low=0, high=1, high_open=True)
    """Relative spread of each inertia component."""
    motor_time_constant_spread: float = option(0.2, low=0, high=1, high_open=True)
    """Relative spread of the motor time constant."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """ConfigError (a ValueError) naming the first field its table refuses."""
        check_config(self)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> Airframe:
        if isinstance(d, Airframe):
            return d
        if not isinstance(d, dict):
            raise ValueError(f"airframe must be a dict of Airframe fields, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown Airframe fields: {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


SIM_RULES = (
    Rule("dt_jitter", lambda c: c.dt_jitter <= 0.3 * c.dt, "must be in [0, 0.3 dt] so every step keeps dt > 0"),
    Rule("drag_linear_spread", lambda c: c.drag_linear_spread <= c.drag_linear,
         "must not exceed drag_linear (negative drag)"),
    Rule("disturbance_tau", lambda c: c.disturbance_process != "code" or c.disturbance_tau >= 2 * c.dt,
         "must be >= 2 dt for the code's step sqrt(1 - dt/tau)"),
)
"""The checks that couple `SimConfig`'s fields (each field's own range is in its declaration)."""


@dataclass
class SimConfig:
    """Parameters of the batched point-mass quadrotor (paper: "Differentiable physics
    simulation", Supplementary S1; the published training code).

    Spreads are per-environment randomisation drawn at `QuadEnv.reset()` (the published
    code's randomisation at reset): latency rate, yaw rate, drag, wind,
    disturbance, thrust error, camera pitch and field of view, initial velocity and
    command. A spread of 0 turns that draw off; `randomize=False` turns them all off and
    flies every environment with the nominal values (the generator still advances by the
    same draws, so a seed gives the same scenes either way).
    """

    batch_size: int = option(64, low=1, high=MAX_BATCH_SIZE)
    """B, environments simulated in parallel."""
    dt: float = option(1.0 / 15.0, low=0, low_open=True, high=1, unit="s")
    """Delta t, the control period in seconds (15 Hz)."""
    dt_jitter: float = option(0.1 / 15.0, low=0, high=0.3, unit="s")
    """Std of the per-step time step: dt_k ~ N(dt, dt_jitter^2). 0 = off."""
    dt_draw: str = option("batch", choices=DT_DRAWS)
    """"batch": one dt_k per step for the whole batch, as the published code draws it;
    "environment": one per environment and step (the drones of a swarm group share
    theirs)."""
    decay_alpha: float = option(0.92, low=0, high=1e3, unit="1/s")
    """alpha (1/s), temporal gradient decay: state gradients scaled by e^{-alpha dt} per
    step in the backward pass. 0 = plain backpropagation through time."""
    decay_mode: str = option("state", choices=DECAY_MODES)
    """"state": the paper's formula, every state-to-state Jacobian dx_{k+1}/dx_k is scaled;
    "code": the published code's `g_decay`, only the identity paths dp_{k+1}/dp_k and
    dv_{k+1}/dv_k are scaled (the gradient that v_k gets through p_{k+1} and through the
    drag is not); "position_velocity": the whole gradients of p_k and v_k are scaled, the
    rest of the state's not."""
    latency_lambda: float = option(12.0, low=0, low_open=True, high=1e4, unit="1/s")
    """lambda (1/s), rate of the flight controller's exponential response
    eta(t) = lambda e^{-lambda (t - tau)}; tau is one control step."""
    latency_lambda_std: float = option(1.2, low=0, high=1e4)
    """Std of lambda across environments."""
    drag_quadratic: float = option(0.01, low=0, high=1e4)
    """theta_1 (1/m), quadratic drag a = -theta_1 |v_rel| v_rel."""
    drag_quadratic_spread: float = option(0.005, low=0, high=1e4)
    """theta_1 is drawn from U(theta_1 - spread, theta_1 + spread), clipped at 0."""
    drag_linear: float = option(0.375, low=0, high=1e4)
    """theta_2 (1/s), linear drag along the body's forward and left axes."""
    drag_linear_spread: float = option(0.075, low=0, high=1e4)
    """theta_2 is drawn from U(theta_2 - spread, theta_2 + spread) (code: U(0.3, 0.45))."""
    drag_linear_up_scale: float = option(1.0, low=0, high=1e4)
    """The linear drag along the body's up axis is theta_2 times this factor."""
    wind_std: tuple[float, float, float] = option((1.0, 1.0, 0.2), low=0, high=1e3, unit="m/s")
    """Std (m/s) per world axis of the constant per-episode wind velocity."""
    disturbance_std: float = option(0.2, low=0, high=1e4)
    """sigma, stationary std (m/s^2) of the disturbance acceleration d (per world axis;
    d_0 ~ N(0, sigma^2) at reset)."""
    disturbance_tau: float = option(4.0, low=0, low_open=True, high=1e6, unit="s")
    """tau (s) of the disturbance process (see `disturbance_process`)."""
    disturbance_process: str = option("code", choices=DISTURBANCE_PROCESSES)
    """How d evolves each step, xi ~ N(0, 1) per axis:
    "code" (the published code): d <- d sqrt(1 - dt/tau) + sigma sqrt(dt/tau) xi, whose
    correlation time is about 2 tau (8 s);
    "ou": the exact Ornstein-Uhlenbeck step of correlation time tau (4 s),
    d <- d e^{-dt/tau} + sigma sqrt(1 - e^{-2 dt/tau}) xi. Both keep std sigma."""
    thrust_error_std: float = option(0.01, low=0, high=1)
    """Thrust-estimation error: the applied command is scaled by (1 + N(0, std^2))."""
    yaw_rate: float = option(6.0, low=0, high=1e4)
    """Rate r (1/s) at which the forward axis f turns towards the heading
    h = n(yaw_inertia f + t), t the target vector: f <- f + (1 - e^{-r dt}) (h - f), then
    made orthogonal to the up axis (the published code's `update_state_vec`)."""
    yaw_rate_std: float = option(0.6, low=0, high=1e4)
    """Std of the yaw rate across environments (code: N(6, 0.6^2))."""
    yaw_inertia: float = option(5.0, low=0, high=1e4)
    """c, the weight of the current forward axis in the heading h = n(c f + t) (published
    code: 5): far from the goal (|t| >> c) h points at it, near it the heading holds.
    0: h = n(t)."""
    initial_heading_std: float = option(0.2, low=0, high=1e4)
    """Std of the noise N(0, std^2) per world axis added to the unit direction to the goal
    from which the initial forward axis is built (published code: 0.2)."""
    gravity: float = option(GRAVITY, low=0, high=1e3, unit="m/s^2")
    """|g| (m/s^2); gravity is (0, 0, -gravity) in the world frame (z up)."""
    camera_pitch_deg: float = option(10.0, low=-90, high=90, unit="degrees")
    """The depth camera is mounted pitched up by this angle about the body's left axis
    (paper: about 10 degrees; 20 in the published single-agent config)."""
    camera_pitch_std_deg: float = option(1.0, low=0, high=1e4)
    """Std (degrees) of the per-episode camera pitch: camera_pitch_deg + N(0, std^2),
    per environment (code: N(0, 1))."""
    camera_fov_x_half_tan: float = option(0.82, low=0, low_open=True, high=100)
    """tan of half the horizontal field of view (both published configs: 0.82)."""
    camera_fov_spread: float = option(0.05, low=0, high=1, high_open=True)
    """The per-episode tan(fov_x / 2) is camera_fov_x_half_tan x U(1 - spread, 1 + spread)
    (code: U(0.95, 1.05))."""
    camera_fov_draw: str = option("environment", choices=CAMERA_FOV_DRAWS)
    """"environment": one fov factor per environment; "batch": one for the whole batch
    at each reset, as the published code draws it (once per iteration)."""
    depth_width: int = option(64, low=1, high=MAX_DEPTH_SIZE, unit="pixels")
    """Width (pixels) of the depth image; the policy sees it max-pooled 4x4 (64 -> 16)."""
    depth_height: int = option(48, low=1, high=MAX_DEPTH_SIZE, unit="pixels")
    """Height (pixels) of the depth image; the policy sees it max-pooled 4x4 (48 -> 12)."""
    depth_noise_std: float = option(0.02, low=0, high=100)
    """Gaussian noise added to the normalised depth input (paper code: 0.02)."""
    initial_velocity_std: float = option(0.2, low=0, high=1e4)
    """Std (m/s) per world axis of the velocity at reset, v_0 ~ N(0, std^2) (code: 0.2);
    an explicit `velocity=` given to `QuadEnv.reset` wins."""
    initial_command_std: float = option(0.1, low=0, high=1e4)
    """Std (m/s^2) per world axis of the command at reset: u_hat_0 = u_delayed_0 =
    hover + n, n ~ N(0, std^2) (code: 0.1), a_0 = n and the up axis along u_hat_0."""
    randomize: bool = True
    """Draw the per-environment parameters above; False flies the nominal model."""
    dynamics: str = option("point-mass", choices=DYNAMICS_MODELS)
    """"point-mass": the paper's model (`taichi_quad.dynamics`); "rigid": the full
    quadrotor with its flight controller in the loop (`taichi_quad.rigid`, `airframe`)."""
    rigid_substeps: int = option(20, low=1, high=200)
    """Substeps of the rigid model's inner loop per control step (20 at 15 Hz: 300 Hz)."""
    airframe: Airframe = field(default_factory=Airframe)
    """The rigid model's quadrotor (mass, inertia, motors, flight-controller gains)."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """ConfigError (a ValueError) naming the first invalid field: every field's type
        (an int field takes no float or bool, a bool field only a bool, a float field any
        finite real number, a tuple field finite numbers), its declared range or choices,
        then `SIM_RULES`; the airframe's own table last."""
        check_config(self, SIM_RULES)
        self.airframe.validate()

    def replace(self, **changes) -> SimConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["wind_std"] = list(self.wind_std)
        d["airframe"] = self.airframe.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SimConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown SimConfig fields: {sorted(unknown)}")
        d = dict(d)
        if "wind_std" in d:
            d["wind_std"] = tuple(d["wind_std"])
        if "airframe" in d:
            d["airframe"] = Airframe.from_dict(d["airframe"])
        return cls(**d)
