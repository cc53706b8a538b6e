"""Every physical and numerical parameter of the simulator, in one dataclass."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

DECAY_MODES = ("state", "position_velocity", "code")
DISTURBANCE_PROCESSES = ("code", "ou")
CAMERA_FOV_DRAWS = ("environment", "batch")
DT_DRAWS = ("batch", "environment")
DYNAMICS_MODELS = ("point-mass", "rigid")
GRAVITY = 9.80665
MAX_BATCH_SIZE = 1 << 20
MAX_DEPTH_SIZE = 4096


def type_error(value, default) -> str | None:
    """Why `value` cannot stand in a config field whose default is `default` (None if it
    can): bools only for bool fields, ints (not floats, not bools) for int fields, finite
    real numbers for float fields, tuples of finite numbers of the default's length."""
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "must be a bool (true or false)"
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            return "must be an integer"
        return None
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return "must be a number"
        return None if math.isfinite(value) else "must be finite"
    if isinstance(default, tuple):
        if not isinstance(value, tuple) or len(value) != len(default):
            return f"must be a tuple of {len(default)} numbers"
        for x in value:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                return f"must be a tuple of {len(default)} numbers"
            if not math.isfinite(x):
                return "must hold finite numbers (no NaN or inf)"
        return None
    if isinstance(default, str):
        return None if isinstance(value, str) else "must be a string"
    return None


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
    mass: float = 0.75
    """m (kg)."""
    inertia: tuple[float, float, float] = (2.5e-3, 2.5e-3, 4.5e-3)
    """Diagonal inertia (J_xx, J_yy, J_zz) about the body's forward, left, up axes (kg m^2)."""
    arm: float = 0.125
    """Distance from the centre to each motor (m), motors in an X."""
    torque_coefficient: float = 0.016
    """kappa (m): a motor's reaction torque about the up axis per newton of its thrust."""
    motor_time_constant: float = 0.03
    """tau_m (s) of the motors' first-order thrust response."""
    thrust_to_weight: float = 4.0
    """The four motors' largest total thrust over m g; each is clamped to [0, this m g / 4]."""
    attitude_gain: tuple[float, float] = (10.0, 4.0)
    """K_R (1/s) of the attitude P loop: roll and pitch, yaw."""
    rate_gain: tuple[float, float] = (40.0, 15.0)
    """K_w (1/s) of the body-rate P loop: roll and pitch, yaw."""
    mass_spread: float = 0.1
    """Relative spread of the mass (the thrust-to-weight ratio follows the drawn mass)."""
    inertia_spread: float = 0.2
    """Relative spread of each inertia component."""
    motor_time_constant_spread: float = 0.2
    """Relative spread of the motor time constant."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """ValueError naming the first invalid field."""
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"Airframe.{name} = {getattr(self, name)!r}: {why}")

        defaults = {f.name: f.default for f in dataclasses.fields(Airframe)}
        for name, default in defaults.items():
            why = type_error(getattr(self, name), default)
            if why:
                raise bad(name, why)
        for name in ("mass", "arm", "torque_coefficient", "motor_time_constant"):
            if not 0 < getattr(self, name) <= 100:
                raise bad(name, "must be > 0 and <= 100")
        if any(not 0 < j <= 100 for j in self.inertia):
            raise bad("inertia", "must be three numbers in (0, 100] kg m^2")
        if not 1 < self.thrust_to_weight <= 100:
            raise bad("thrust_to_weight", "must be > 1 (it must hover) and <= 100")
        for name in ("attitude_gain", "rate_gain"):
            if any(not 0 < k <= 1e4 for k in getattr(self, name)):
                raise bad(name, "must be two gains in (0, 10000] 1/s")
        for name in ("mass_spread", "inertia_spread", "motor_time_constant_spread"):
            if not 0 <= getattr(self, name) < 1:
                raise bad(name, "must be in [0, 1) (a relative spread)")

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

    batch_size: int = 64
    """B, environments simulated in parallel."""
    dt: float = 1.0 / 15.0
    """Delta t, the control period in seconds (15 Hz)."""
    dt_jitter: float = 0.1 / 15.0
    """Std of the per-step time step: dt_k ~ N(dt, dt_jitter^2). 0 = off."""
    dt_draw: str = "batch"
    """"batch": one dt_k per step for the whole batch, as the published code draws it;
    "environment": one per environment and step (the drones of a swarm group share
    theirs)."""
    decay_alpha: float = 0.92
    """alpha (1/s), temporal gradient decay: state gradients scaled by e^{-alpha dt} per
    step in the backward pass. 0 = plain backpropagation through time."""
    decay_mode: str = "state"
    """"state": the paper's formula, every state-to-state Jacobian dx_{k+1}/dx_k is scaled;
    "code": the published code's `g_decay`, only the identity paths dp_{k+1}/dp_k and
    dv_{k+1}/dv_k are scaled (the gradient that v_k gets through p_{k+1} and through the
    drag is not); "position_velocity": the whole gradients of p_k and v_k are scaled, the
    rest of the state's not."""
    latency_lambda: float = 12.0
    """lambda (1/s), rate of the flight controller's exponential response
    eta(t) = lambda e^{-lambda (t - tau)}; tau is one control step."""
    latency_lambda_std: float = 1.2
    """Std of lambda across environments."""
    drag_quadratic: float = 0.01
    """theta_1 (1/m), quadratic drag a = -theta_1 |v_rel| v_rel."""
    drag_quadratic_spread: float = 0.005
    """theta_1 is drawn from U(theta_1 - spread, theta_1 + spread), clipped at 0."""
    drag_linear: float = 0.375
    """theta_2 (1/s), linear drag along the body's forward and left axes."""
    drag_linear_spread: float = 0.075
    """theta_2 is drawn from U(theta_2 - spread, theta_2 + spread) (code: U(0.3, 0.45))."""
    drag_linear_up_scale: float = 1.0
    """The linear drag along the body's up axis is theta_2 times this factor."""
    wind_std: tuple[float, float, float] = (1.0, 1.0, 0.2)
    """Std (m/s) per world axis of the constant per-episode wind velocity."""
    disturbance_std: float = 0.2
    """sigma, stationary std (m/s^2) of the disturbance acceleration d (per world axis;
    d_0 ~ N(0, sigma^2) at reset)."""
    disturbance_tau: float = 4.0
    """tau (s) of the disturbance process (see `disturbance_process`)."""
    disturbance_process: str = "code"
    """How d evolves each step, xi ~ N(0, 1) per axis:
    "code" (the published code): d <- d sqrt(1 - dt/tau) + sigma sqrt(dt/tau) xi, whose
    correlation time is about 2 tau (8 s);
    "ou": the exact Ornstein-Uhlenbeck step of correlation time tau (4 s),
    d <- d e^{-dt/tau} + sigma sqrt(1 - e^{-2 dt/tau}) xi. Both keep std sigma."""
    thrust_error_std: float = 0.01
    """Thrust-estimation error: the applied command is scaled by (1 + N(0, std^2))."""
    yaw_rate: float = 6.0
    """Rate r (1/s) at which the forward axis f turns towards the heading
    h = n(yaw_inertia f + t), t the target vector: f <- f + (1 - e^{-r dt}) (h - f), then
    made orthogonal to the up axis (the published code's `update_state_vec`)."""
    yaw_rate_std: float = 0.6
    """Std of the yaw rate across environments (code: N(6, 0.6^2))."""
    yaw_inertia: float = 5.0
    """c, the weight of the current forward axis in the heading h = n(c f + t) (published
    code: 5): far from the goal (|t| >> c) h points at it, near it the heading holds.
    0: h = n(t)."""
    initial_heading_std: float = 0.2
    """Std of the noise N(0, std^2) per world axis added to the unit direction to the goal
    from which the initial forward axis is built (published code: 0.2)."""
    gravity: float = GRAVITY
    """|g| (m/s^2); gravity is (0, 0, -gravity) in the world frame (z up)."""
    camera_pitch_deg: float = 10.0
    """The depth camera is mounted pitched up by this angle about the body's left axis
    (paper: about 10 degrees; 20 in the published single-agent config)."""
    camera_pitch_std_deg: float = 1.0
    """Std (degrees) of the per-episode camera pitch: camera_pitch_deg + N(0, std^2),
    per environment (code: N(0, 1))."""
    camera_fov_x_half_tan: float = 0.82
    """tan of half the horizontal field of view (both published configs: 0.82)."""
    camera_fov_spread: float = 0.05
    """The per-episode tan(fov_x / 2) is camera_fov_x_half_tan x U(1 - spread, 1 + spread)
    (code: U(0.95, 1.05))."""
    camera_fov_draw: str = "environment"
    """"environment": one fov factor per environment; "batch": one for the whole batch
    at each reset, as the published code draws it (once per iteration)."""
    depth_width: int = 64
    """Width (pixels) of the depth image; the policy sees it max-pooled 4x4 (64 -> 16)."""
    depth_height: int = 48
    """Height (pixels) of the depth image; the policy sees it max-pooled 4x4 (48 -> 12)."""
    depth_noise_std: float = 0.02
    """Gaussian noise added to the normalised depth input (paper code: 0.02)."""
    initial_velocity_std: float = 0.2
    """Std (m/s) per world axis of the velocity at reset, v_0 ~ N(0, std^2) (code: 0.2);
    an explicit `velocity=` given to `QuadEnv.reset` wins."""
    initial_command_std: float = 0.1
    """Std (m/s^2) per world axis of the command at reset: u_hat_0 = u_delayed_0 =
    hover + n, n ~ N(0, std^2) (code: 0.1), a_0 = n and the up axis along u_hat_0."""
    randomize: bool = True
    """Draw the per-environment parameters above; False flies the nominal model."""
    dynamics: str = "point-mass"
    """"point-mass": the paper's model (`taichi_quad.dynamics`); "rigid": the full
    quadrotor with its flight controller in the loop (`taichi_quad.rigid`, `airframe`)."""
    rigid_substeps: int = 20
    """Substeps of the rigid model's inner loop per control step (20 at 15 Hz: 300 Hz)."""
    airframe: Airframe = field(default_factory=Airframe)
    """The rigid model's quadrotor (mass, inertia, motors, flight-controller gains)."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first invalid field: every field's type (an int
        field takes no float or bool, a bool field only a bool, a float field any finite
        real number, a tuple field finite numbers) and its range."""
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"SimConfig.{name} = {getattr(self, name)!r}: {why}")

        defaults = SimConfig.__dataclass_fields__
        for f in dataclasses.fields(self):
            value, default = getattr(self, f.name), defaults[f.name].default
            why = type_error(value, default)
            if why:
                raise bad(f.name, why)
        if self.batch_size < 1:
            raise bad("batch_size", "must be a positive integer")
        if self.batch_size > MAX_BATCH_SIZE:
            raise bad("batch_size", f"must be <= {MAX_BATCH_SIZE}")
        if not 0 < self.dt <= 1.0:
            raise bad("dt", "must be > 0 and <= 1 s")
        if self.dt_jitter < 0 or self.dt_jitter > 0.3 * self.dt:
            raise bad("dt_jitter", "must be in [0, 0.3 dt] so every step keeps dt > 0")
        if self.dt_draw not in DT_DRAWS:
            raise bad("dt_draw", f"must be one of {DT_DRAWS}")
        if not 0 <= self.decay_alpha <= 1e3:
            raise bad("decay_alpha", "must be >= 0 (0 = plain BPTT) and <= 1000")
        if self.decay_mode not in DECAY_MODES:
            raise bad("decay_mode", f"must be one of {DECAY_MODES}")
        if not 0 < self.latency_lambda <= 1e4:
            raise bad("latency_lambda", "must be > 0 (it is a rate, 1/s) and <= 10000")
        for name in ("latency_lambda_std", "drag_quadratic", "drag_quadratic_spread",
                     "drag_linear", "drag_linear_spread", "drag_linear_up_scale",
                     "disturbance_std", "thrust_error_std", "yaw_rate", "yaw_rate_std", "yaw_inertia",
                     "initial_heading_std",
                     "camera_pitch_std_deg", "initial_velocity_std", "initial_command_std"):
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
            if getattr(self, name) > 1e4:
                raise bad(name, "must be <= 10000")
        if self.thrust_error_std > 1:
            raise bad("thrust_error_std", "must be in [0, 1] (a relative error)")
        if self.drag_linear_spread > self.drag_linear:
            raise bad("drag_linear_spread", "must not exceed drag_linear (negative drag)")
        if not 0 < self.disturbance_tau <= 1e6:
            raise bad("disturbance_tau", "must be > 0 (s) and <= 1e6")
        if self.disturbance_process not in DISTURBANCE_PROCESSES:
            raise bad("disturbance_process", f"must be one of {DISTURBANCE_PROCESSES}")
        if self.disturbance_process == "code" and self.disturbance_tau < 2 * self.dt:
            raise bad("disturbance_tau", "must be >= 2 dt for the code's step sqrt(1 - dt/tau)")
        if len(self.wind_std) != 3 or any(w < 0 or w > 1e3 for w in self.wind_std):
            raise bad("wind_std", "must be three numbers in [0, 1000] (m/s)")
        for name in ("depth_width", "depth_height"):
            if not 1 <= getattr(self, name) <= MAX_DEPTH_SIZE:
                raise bad(name, f"depth image size must be in [1, {MAX_DEPTH_SIZE}] pixels")
        if not -90 <= self.camera_pitch_deg <= 90:
            raise bad("camera_pitch_deg", "must be in [-90, 90] degrees")
        if not 0 < self.camera_fov_x_half_tan <= 100:
            raise bad("camera_fov_x_half_tan", "must be > 0 and <= 100")
        if not 0 <= self.camera_fov_spread < 1:
            raise bad("camera_fov_spread", "must be in [0, 1) (a relative spread)")
        if self.camera_fov_draw not in CAMERA_FOV_DRAWS:
            raise bad("camera_fov_draw", f"must be one of {CAMERA_FOV_DRAWS}")
        if not 0 <= self.depth_noise_std <= 100:
            raise bad("depth_noise_std", "must be in [0, 100]")
        if not 0 <= self.gravity <= 1e3:
            raise bad("gravity", "must be in [0, 1000] m/s^2")
        if self.dynamics not in DYNAMICS_MODELS:
            raise bad("dynamics", f"must be one of {DYNAMICS_MODELS}")
        if not 1 <= self.rigid_substeps <= 200:
            raise bad("rigid_substeps", "must be in [1, 200]")
        if not isinstance(self.airframe, Airframe):
            raise bad("airframe", "must be an Airframe")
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
