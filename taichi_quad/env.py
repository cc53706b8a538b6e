"""`QuadEnv`: the batched, differentiable quadrotor environment (state as torch tensors)."""
from __future__ import annotations

import torch

from . import _ti, rigid
from . import dynamics as dyn
from .config import SimConfig

FAR_DISTANCE = 100.0
"""Distance reported in empty space (no scene)."""


def check_tensor(name: str, x, shape: tuple, dtype: torch.dtype, finite: bool = True) -> torch.Tensor:
    """Raise ValueError naming what is wrong with a user-supplied tensor (`finite=False`:
    all but NaN and inf, which the caller checks later in one synchronisation)."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    _ti.check_device(name, x)
    if x.dtype != dtype:
        raise ValueError(f"{name} must have dtype {dtype}, got {x.dtype}")
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(x.shape)}")
    if not x.is_contiguous():
        raise ValueError(f"{name} must be contiguous (call .contiguous() first)")
    if finite and not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x


def orthogonal_forward(f: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """The unit forward axis from `f [B, 3]` made orthogonal to the unit `up [B, 3]` as the
    dynamics does it (`dynamics.attitude`): f's vertical part replaced by
    -(f_x up_x + f_y up_y) / up_z, or a projection where up_z <= MIN_UP_Z."""
    upright = up[:, 2:3] > dyn.MIN_UP_Z
    z_z = torch.where(upright, up[:, 2:3], torch.ones_like(up[:, 2:3]))
    corrected = torch.cat([f[:, :2], -(f[:, :2] * up[:, :2]).sum(dim=1, keepdim=True) / z_z], dim=1)
    projected = f - (f * up).sum(dim=1, keepdim=True) * up
    x = torch.where(upright, corrected, projected)
    return x / x.norm(dim=1, keepdim=True).clamp(min=1e-12)


class NonFiniteStateError(ValueError):
    """An environment's action or simulated state is NaN or inf (the message names the
    environment, the step and the input)."""


def _first_nonfinite_row(x: torch.Tensor) -> int | None:
    bad = ~torch.isfinite(x.detach()).all(dim=1)
    return int(bad.nonzero()[0, 0]) if bool(bad.any()) else None


class QuadEnv:
    """B point-mass quadrotors with latency, drag, wind and disturbances.

    `step(action)` takes `action [B, 3]`: the desired thrust acceleration u_k in the
    world frame (m/s^2), the specific force the rotors should produce, gravity NOT
    included (hover: u = (0, 0, +9.80665)). It reaches the vehicle one step later
    (latency tau = dt) through the exponential response with rate lambda.

    After `step`, `p`, `v`, `a` (and `u_hat`, `R`) carry autograd history back to every
    earlier action; the backward applies the temporal gradient decay of `config`.
    Everything is deterministic given `seed` and the actions.
    """

    def __init__(self, config: SimConfig | None = None, seed: int = 0,
                 dtype: torch.dtype = torch.float32):
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        if config is not None and not isinstance(config, SimConfig):
            raise ValueError(f"config must be a SimConfig (or None for the defaults), got {type(config).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise ValueError(f"seed must be an integer in [0, 2^63), got {seed!r}")
        self.config = config if config is not None else SimConfig()
        self.config.validate()
        self.dtype = dtype
        self.device = _ti.device()
        self.batch_size = self.config.batch_size
        self.generator = torch.Generator().manual_seed(int(seed))
        self.state: torch.Tensor | None = None
        self.swarm = None

    # -- random draws, all from self.generator -------------------------------------------
    def _randn(self, *shape) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generator, dtype=torch.float64)

    def _rand(self, *shape) -> torch.Tensor:
        return torch.rand(*shape, generator=self.generator, dtype=torch.float64)

    def _randomize_dynamics(self) -> None:
        """Per-environment parameters of the episode (SimConfig's spreads; all nominal
        when `randomize` is off, the same draws consumed either way)."""
        c, B = self.config, self.batch_size
        on = 1.0 if c.randomize else 0.0
        self.latency_lambda = (c.latency_lambda + on * c.latency_lambda_std * self._randn(B)).clamp(
            min=0.25 * c.latency_lambda)
        self.thrust_scale = 1.0 + on * c.thrust_error_std * self._randn(B)
        self.drag_quadratic = (c.drag_quadratic + on * c.drag_quadratic_spread * (2 * self._rand(B) - 1)).clamp(min=0.0)
        self.drag_linear = c.drag_linear + on * c.drag_linear_spread * (2 * self._rand(B) - 1)
        self.wind = on * self._randn(B, 3) * torch.tensor(c.wind_std, dtype=torch.float64)
        self.disturbance = (on * c.disturbance_std * self._randn(B, 3)).to(self.device)
        self.yaw_rate = (c.yaw_rate + on * c.yaw_rate_std * self._randn(B)).clamp(min=0.25 * c.yaw_rate)
        # The camera's parameters live on the device: every depth image reads them.
        self.camera_pitch_deg = (c.camera_pitch_deg + on * c.camera_pitch_std_deg * self._randn(B)).to(self.device)
        fov_factor = 2 * self._rand(B if c.camera_fov_draw == "environment" else 1) - 1
        self.camera_fov_x_half_tan = (c.camera_fov_x_half_tan * (1 + on * c.camera_fov_spread * fov_factor)).expand(
            B).to(self.device)
        # The episode's parameter block; `step` writes its per-step columns (dt,
        # disturbance, heading) into a copy.
        self._params = dyn.pack_params(
            dt=c.dt, latency_lambda=self.latency_lambda, thrust_scale=self.thrust_scale,
            drag_quadratic=self.drag_quadratic, drag_linear=self.drag_linear,
            drag_linear_up=self.drag_linear * c.drag_linear_up_scale, wind=self.wind,
            disturbance=self.disturbance, heading=(1.0, 0.0, 0.0), yaw_rate=self.yaw_rate,
            gravity=(0.0, 0.0, -c.gravity), yaw_inertia=c.yaw_inertia, batch_size=B,
            dtype=self.dtype).to(self.device)
        self._airframe = None
        if c.dynamics == "rigid":  # drawn only for the rigid model: the point mass's draws stay as they were
            af = c.airframe
            self.mass_scale = 1.0 + on * af.mass_spread * (2 * self._rand(B) - 1)
            self.inertia_scale = 1.0 + on * af.inertia_spread * (2 * self._rand(B, 3) - 1)
            self.motor_tau_scale = 1.0 + on * af.motor_time_constant_spread * (2 * self._rand(B) - 1)
            self._airframe = rigid.pack_airframe(af, c.gravity, self.mass_scale, self.inertia_scale,
                                                 self.motor_tau_scale, batch_size=B, dtype=self.dtype).to(self.device)

    # -- episode --------------------------------------------------------------------------
    def reset(self, start: torch.Tensor | None = None, goal: torch.Tensor | None = None,
              velocity: torch.Tensor | None = None, scene="random", swarm=None) -> QuadEnv:
        """Start a new episode: hover at `start [B, 3]` facing `goal [B, 3]` among the
        obstacles of `scene`:
        - "random" (default): a fresh training scene per environment (`random_scenes`,
          drawn from this env's generator), with its start, goal and maximum speed
          (`self.max_speed [B]`) unless `start`/`goal` are given;
        - a `Scene` of batch 1 or B;
        - None: empty space (start default origin, goal 20 m ahead along x).
        `swarm` (a `taichi_quad.swarm.Swarm` of groups of G): the G consecutive
        environments of a group share one scene (a batch of 1 or B / G) and see each
        other in depth and distance; the drones of a group share each step's dt.
        Per environment (SimConfig's spreads; nominal with `randomize=False`): the
        dynamics parameters, `yaw_rate [B]`, the camera's `camera_pitch_deg [B]` and
        `camera_fov_x_half_tan [B]`; the initial velocity N(0, initial_velocity_std^2)
        per axis unless `velocity [B, 3]` is given; the initial command
        u_hat = u_delayed = hover + n, n ~ N(0, initial_command_std^2) per axis, with
        a = n and the up axis along u_hat; the forward axis n(goal - start) plus
        N(0, initial_heading_std^2) per axis, made orthogonal to up (`orthogonal_forward`)."""
        B, dt = self.batch_size, self.dtype
        from .scene import Scene
        from .swarm import Swarm
        if not (scene is None or isinstance(scene, (str, Scene))):
            raise ValueError(f"scene must be a Scene, None or 'random', got {type(scene).__name__}")
        if swarm is not None and not isinstance(swarm, Swarm):
            raise ValueError(f"swarm must be a taichi_quad.swarm.Swarm or None, got {type(swarm).__name__}")
        self.max_speed = None
        if isinstance(scene, str):
            if scene != "random":
                raise ValueError(f"scene must be a Scene, None or 'random', got {scene!r}")
            from .training_scenes import random_scenes
            scene, scene_start, scene_goal, self.max_speed = random_scenes(B, self.generator, dtype=dt)
            start = scene_start.to(self.device) if start is None else start
            goal = scene_goal.to(self.device) if goal is None else goal
        self.swarm = None if swarm is None or swarm.group_size == 1 else swarm
        groups = B
        if self.swarm is not None:
            self.swarm.check_batch(B, None if scene is None else scene.batch_size)
            groups = B // self.swarm.group_size
            if scene is None:  # empty space: the drones still see each other
                scene = Scene.create(batch_size=1, dtype=dt)
        elif scene is not None and scene.batch_size not in (1, B):
            raise ValueError(f"scene has a batch of {scene.batch_size}: must be 1 (shared) or B = {B}")
        if scene is not None:
            scene = scene.to(device=self.device)  # once per episode: no copy inside a step
        if scene is not None and scene.has_motion and scene.batch_size == 1 and groups > 1:
            scene = scene.repeat(groups)  # each group's dt differs: its obstacles move on their own
        self.scene = scene
        start = (torch.zeros(B, 3, dtype=dt, device=self.device) if start is None
                 else check_tensor("start", start, (B, 3), dt))
        if goal is None:
            goal = start + torch.tensor([20.0, 0.0, 0.0], dtype=dt, device=self.device)
        goal = check_tensor("goal", goal, (B, 3), dt)
        if velocity is not None:
            velocity = check_tensor("velocity", velocity, (B, 3), dt)
        self._randomize_dynamics()
        c = self.config
        on = 1.0 if c.randomize else 0.0
        drawn_velocity = (on * c.initial_velocity_std * self._randn(B, 3)).to(self.device, dt)
        velocity = drawn_velocity if velocity is None else velocity
        command_noise = (on * c.initial_command_std * self._randn(B, 3)).to(self.device, dt)
        self.goal = goal.detach().clone()
        heading_noise = (on * c.initial_heading_std * self._randn(B, 3)).to(self.device, dt)
        u_hat = torch.tensor([0.0, 0.0, c.gravity], dtype=dt, device=self.device) + command_noise
        # Attitude as the dynamics sets it (published code: `update_state_vec` from a zero
        # forward axis): up along the thrust; forward n(n(goal - start) + noise) with its
        # vertical part corrected so that it is orthogonal to up; left = up x forward.
        up = u_hat / u_hat.norm(dim=1, keepdim=True)
        to_goal = goal - start
        heading = to_goal / to_goal.norm(dim=1, keepdim=True).clamp(min=1e-9) + heading_noise
        forward = orthogonal_forward(heading, up)
        rotation = torch.stack([forward, torch.cross(up, forward, dim=1), up], dim=2)
        columns = [start, velocity, command_noise, u_hat, u_hat, rotation.reshape(B, 9)]
        if self._airframe is not None:  # at rest, each motor holding a quarter of the command
            mass = self._airframe[:, rigid.AF_MASS:rigid.AF_MASS + 1]
            share = mass * u_hat.norm(dim=1, keepdim=True) / (4 * self.thrust_scale[:, None].to(self.device, dt))
            columns += [torch.zeros(B, 3, dtype=dt, device=self.device), share.expand(B, 4)]
        self.state = torch.cat(columns, dim=1).contiguous()
        self.step_count = 0
        self.time = torch.zeros(B, dtype=torch.float64, device=self.device)
        self.last_dt = torch.full((B,), self.config.dt, dtype=torch.float64, device=self.device)
        self._ahead = None
        return self

    def heading_to_goal(self, p: torch.Tensor) -> torch.Tensor:
        """The heading target t = goal - p, the raw target vector (no gradient)."""
        return (self.goal - p.detach()).contiguous()

    def _draw_step(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The per-step randomness of one step, from the env's generator: the time step's
        draw (one for the batch, or one per environment with `dt_draw="environment"`) and
        the disturbance's N(0, 1) push [B, 3]."""
        return self._randn(1 if self.config.dt_draw == "batch" else self.batch_size), self._randn(self.batch_size, 3)

    def draw_ahead(self, steps: int) -> QuadEnv:
        """Draw the per-step randomness of the next `steps` steps now, in the order `step`
        draws it (so the same numbers), and move it to the device in one copy: on a GPU
        no step then copies between host and device. A rollout of known length calls it
        once (`policies.rollout`); steps beyond it draw as they go."""
        self._require_reset("draw_ahead()")
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        draws = [self._draw_step() for _ in range(steps)]
        dt_draws = torch.stack([d for d, _ in draws]).expand(steps, self.batch_size)
        pushes = torch.stack([x for _, x in draws])
        packed = torch.cat([dt_draws[..., None], pushes], dim=2).to(self.device)  # [steps, B, 4]
        self._ahead = [packed, 0]
        return self

    def _next_draws(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(dt draw [B], push [B, 3]) of this step on the device: from `draw_ahead` while
        it lasts, else drawn now."""
        if self._ahead is not None:
            packed, k = self._ahead
            if k < packed.shape[0]:
                self._ahead[1] = k + 1
                return packed[k, :, 0], packed[k, :, 1:]
            self._ahead = None
        dt_draw, push = self._draw_step()
        return dt_draw.expand(self.batch_size).to(self.device), push.to(self.device)

    def _step_dt(self, dt_draw: torch.Tensor) -> torch.Tensor:
        """dt [B] = dt + jitter x draw; with a swarm and per-environment draws, one clock
        per group (the draw of its first drone)."""
        c = self.config
        dt = c.dt + c.dt_jitter * dt_draw
        if c.dt_draw == "environment" and self.swarm is not None:
            dt = dt[::self.swarm.group_size].repeat_interleave(self.swarm.group_size)
        return dt

    def _advance_disturbance(self, dt: torch.Tensor, push: torch.Tensor) -> None:
        """d <- d keep + sigma push xi, xi ~ N(0, 1) per axis (stationary std sigma):
        "code": keep = sqrt(1 - dt/tau), push = sqrt(dt/tau) (the published code);
        "ou":   keep = e^{-dt/tau},      push = sqrt(1 - e^{-2 dt/tau})."""
        c = self.config
        if not c.randomize:
            return
        ratio = (dt / c.disturbance_tau).clamp(0.0, 1.0)[:, None]
        if c.disturbance_process == "code":
            keep, spread = torch.sqrt(1 - ratio), torch.sqrt(ratio)
        else:
            keep = torch.exp(-ratio)
            spread = torch.sqrt(1 - keep ** 2)
        self.disturbance = self.disturbance * keep + c.disturbance_std * spread * push

    def step(self, action: torch.Tensor, heading: torch.Tensor | None = None) -> QuadEnv:
        """Advance every environment one control step with thrust command `action [B, 3]`.
        `heading [B, 3]` is the target vector t the forward axis turns towards (any
        length: the heading is n(yaw_inertia f + t); default goal - p).

        On the device, a step copies nothing between host and device (with `draw_ahead`)
        and synchronises once: the NaN/inf check of the action, the heading and the new
        state together."""
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        check_tensor("action", action, (self.batch_size, 3), self.dtype, finite=False)
        if heading is None:
            heading = self.heading_to_goal(self.p)
        else:
            heading = check_tensor("heading", heading, (self.batch_size, 3), self.dtype, finite=False)
        dt_draw, push = self._next_draws()
        dt = self._step_dt(dt_draw)
        self._advance_disturbance(dt, push)
        params = self._params.clone()
        params[:, dyn.PARAM_DT] = dt
        params[:, dyn.PARAM_DISTURBANCE:dyn.PARAM_DISTURBANCE + 3] = self.disturbance
        params[:, dyn.PARAM_HEADING:dyn.PARAM_HEADING + 3] = heading.detach()
        c = self.config
        if self._airframe is None:
            state = dyn.dynamics_step(self.state, action, params, c.decay_alpha, c.decay_mode)
        else:
            state = rigid.rigid_step(self.state, action, params, self._airframe, c.rigid_substeps,
                                     c.decay_alpha, c.decay_mode)
        finite = torch.isfinite(action.detach()).all() & torch.isfinite(heading.detach()).all() \
            & torch.isfinite(state.detach()).all()
        if not bool(finite):  # the step's one synchronisation
            self._raise_nonfinite(action, heading, state)
        self.state = state
        self.step_count += 1
        if self.scene is not None and self.scene.has_motion:
            self.scene = self.scene.advance(dt[::self.batch_size // self.scene.batch_size], check_finite=False)
        self.time = self.time + dt
        self.last_dt = dt
        return self

    def _raise_nonfinite(self, action: torch.Tensor, heading: torch.Tensor, state: torch.Tensor) -> None:
        """NonFiniteStateError naming the environment, the step and the input; the
        action first, then the heading, then the state it led to."""
        i = _first_nonfinite_row(action)
        if i is not None:
            raise NonFiniteStateError(f"step {self.step_count}: the action of environment {i} contains "
                                      f"NaN or inf: {action[i].detach().tolist()}")
        if _first_nonfinite_row(heading) is not None:
            raise ValueError("heading contains NaN or inf")
        i = _first_nonfinite_row(state)
        parts = [name for name, lo in (("position", dyn.P), ("velocity", dyn.V), ("acceleration", dyn.A),
                                       ("filtered command", dyn.U_HAT), ("attitude", dyn.ROT))
                 if not bool(torch.isfinite(state[i, lo:lo + (9 if lo == dyn.ROT else 3)].detach()).all())]
        raise NonFiniteStateError(
            f"step {self.step_count}: the state of environment {i} became NaN or inf "
            f"({', '.join(parts) or 'state'}) from its input action {action[i].detach().tolist()}")

    def _require_reset(self, what: str) -> None:
        if self.state is None:
            raise RuntimeError(f"call reset() before {what}")

    # -- sensing ------------------------------------------------------------------------
    def camera_rotation(self) -> torch.Tensor:
        """Camera axes [B, 3, 3] (forward, left, up): the body pitched up by this
        episode's `camera_pitch_deg [B]` about its left axis."""
        self._require_reset("camera_rotation()")
        from .render import camera_rotation
        return camera_rotation(self.R.detach(), self.camera_pitch_deg)

    def render_depth(self, max_depth: float | None = None) -> torch.Tensor:
        """The depth image `[B, H, W]` (planar depth, m) the camera sees now, with this
        episode's pitch and `camera_fov_x_half_tan [B]`; no gradient. `max_depth`:
        clamp it there (and cull what lies beyond; default NO_HIT_DEPTH)."""
        self._require_reset("render_depth()")
        from .render import NO_HIT_DEPTH, render_depth
        c = self.config
        if max_depth is not None and (isinstance(max_depth, bool) or not isinstance(max_depth, (int, float))
                                      or not max_depth > 0):
            raise ValueError(f"max_depth must be a number > 0 (m) or None, got {max_depth!r}")
        max_depth = NO_HIT_DEPTH if max_depth is None else min(float(max_depth), NO_HIT_DEPTH)
        if self.scene is None:
            return torch.full((self.batch_size, c.depth_height, c.depth_width), max_depth, dtype=self.dtype,
                              device=self.device)
        return render_depth(self.scene, self.p.detach().contiguous(), self.camera_rotation().contiguous(),
                            width=c.depth_width, height=c.depth_height,
                            fov_x_half_tan=self.camera_fov_x_half_tan, swarm=self.swarm,
                            max_depth=max_depth)

    def depth_input(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """The policy's depth input `[B, 12, 16]`: normalised, noised, max-pooled. The
        input clamps depth at 24 m, so the image is rendered only that far (exact)."""
        from .render import DEPTH_CLAMP, depth_to_policy_input
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        return depth_to_policy_input(self.render_depth(max_depth=DEPTH_CLAMP[1]), self.config.depth_noise_std,
                                     generator if generator is not None else self.generator)

    def obstacle_distance(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance from `points [B, K, 3]` to the nearest obstacle surface,
        `[B, K]` (negative inside an obstacle, so the avoidance loss pushes outwards),
        differentiable in the points (exact derivative)."""
        self._require_reset("obstacle_distance()")
        if not isinstance(points, torch.Tensor) or points.dim() != 3 or points.shape[0] != self.batch_size \
                or points.shape[2] != 3:
            shape = list(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
            raise ValueError(f"points must be a tensor of shape [B = {self.batch_size}, K, 3], got {shape}")
        if self.scene is None:
            return torch.full(points.shape[:2], FAR_DISTANCE, dtype=points.dtype, device=points.device)
        from .distance import obstacle_distance
        return obstacle_distance(self.scene, points, signed=True, swarm=self.swarm)

    # -- views of the packed state (they carry autograd history) -------------------------
    @property
    def p(self) -> torch.Tensor:
        self._require_reset("reading the state")
        return self.state[:, dyn.P:dyn.P + 3]

    @property
    def v(self) -> torch.Tensor:
        self._require_reset("reading the state")
        return self.state[:, dyn.V:dyn.V + 3]

    @property
    def a(self) -> torch.Tensor:
        self._require_reset("reading the state")
        return self.state[:, dyn.A:dyn.A + 3]

    @property
    def u_hat(self) -> torch.Tensor:
        """Filtered thrust command applied by the flight controller."""
        self._require_reset("reading the state")
        return self.state[:, dyn.U_HAT:dyn.U_HAT + 3]

    @property
    def u_delayed(self) -> torch.Tensor:
        """The command issued last step, applied (through the filter) this step."""
        self._require_reset("reading the state")
        return self.state[:, dyn.U_DELAYED:dyn.U_DELAYED + 3]

    @property
    def R(self) -> torch.Tensor:
        """Attitude [B, 3, 3]: columns are the forward, left and up axes (world frame)."""
        self._require_reset("reading the state")
        return self.state[:, dyn.ROT:dyn.ROT + 9].reshape(-1, 3, 3)

    @property
    def omega(self) -> torch.Tensor:
        """Body rates [B, 3] (rad/s, body frame) of the rigid model."""
        self._need_rigid("omega")
        return self.state[:, rigid.OMEGA:rigid.OMEGA + 3]

    @property
    def motor_thrusts(self) -> torch.Tensor:
        """The four motors' thrusts [B, 4] (N) of the rigid model."""
        self._need_rigid("motor_thrusts")
        return self.state[:, rigid.MOTORS:rigid.MOTORS + 4]

    def _need_rigid(self, name: str) -> None:
        if self.config.dynamics != "rigid":
            raise AttributeError(f"{name} exists only for SimConfig(dynamics='rigid'), not {self.config.dynamics!r}")
