"""A Gymnasium vector environment over `QuadEnv` (the optional extra `[gym]`).

`QuadVectorEnv` flies B drones as one batched `QuadEnv`, without gradients, one episode
per environment over fresh training scenes (`random_scenes`, with the keywords
`scene_options`: distribution, ground voxels, scene yaw, gates, ...):

- observation: a `Dict` of `depth`, the policy's depth input `Box(H/4, W/4)` (12 x 16 for
  the default camera: `QuadEnv.depth_input`), and `state`, a vector of the task's size;
- action: a `Box(3)` command that the task turns into the environment's thrust;
- reward: the task's function of the episode so far;
- `terminated` when an environment's centre comes closer than `collision_radius` to an
  obstacle (collision) or within `goal_radius` of its goal (arrival), `truncated` after
  `max_steps` steps; finished environments are reset as Gymnasium's `autoreset_mode`
  says: SAME_STEP (the default: reset within the step that ended the episode, the last
  observation in `info["final_obs"]`, which is what Stable-Baselines3 needs), NEXT_STEP,
  or DISABLED (`reset(options={"reset_mask": mask})` resets some environments).

The observation's state vector, the meaning of the action and the reward are a
`FlightTask`: three functions of the vector environment. This package knows nothing
of the learning side, so its default task (`goal_task`) is built from the simulator's
state alone (world-frame goal offset, velocity and up axis; the command is the world-frame
net acceleration; the reward is the progress towards the goal). The learning side
passes its own: `policies.ppo.task` wires in the policy's observation contract and minus
the trainer's per-step physics loss, so that `taichi_quad` never imports `policies`.

Every episode quantity the reward may need is kept per environment in `history`
(`[max_steps, B, ...]`, row k = the state after the episode's step k) with
`episode_step [B]` (steps flown in the current episode), `max_speed [B]` (the scene's
speed limit) and `margin [B]` (the drone's radius r_q, drawn per episode from
`margin_range`).

By name: `import taichi_quad.gym` registers `taichi_quad/Flight-v0` (`FLIGHT_ID`), so that
`gymnasium.make(FLIGHT_ID)` and `gymnasium.make_vec(FLIGHT_ID, num_envs=N)` give the
paper's navigation task as the shipped policies see it: the observation contract, minus
the trainer's per-step loss as the reward, the evaluator's radii, the `single-agent`
preset's training scenes. That task is defined on the learning side
(`policies.gym_task`), which Gymnasium imports only when the id is made: this module
names it by string and never imports `policies`. `render_mode="rgb_array"` renders the
first-person view (`first_person_frame`). `SB3VecEnv` (needs Stable-Baselines3) adapts a
SAME_STEP vector environment to Stable-Baselines3.
"""
from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _ti
from .config import SimConfig
from .env import QuadEnv
from .render import POLICY_POOL, render_depth, shade_depth
from .training_scenes import random_scenes

FLIGHT_ID = "taichi_quad/Flight-v0"
"""The registered id of the paper's navigation task (see the module docstring)."""
EPISODE_STEPS = 150
"""Default episode length (steps of 1/15 s: 10 s), the paper's T = 150 (Table S1)."""
COLLISION_RADIUS = 0.15
"""Default collision radius (m): the evaluator's `--drone-radius`, the trainer's `collision_radius`."""
GOAL_RADIUS = 5.0
"""Default arrival radius (m): the evaluator's `--goal-radius`."""
FRAME_SIZE = (320, 240)
"""(width, height) of the first-person frame that `render()` returns."""

COMMAND_LIMIT = 20.0
"""Bound (m/s^2, about 2 g) of each component of the action box."""
START_GOAL_PATTERNS = 8
"""`random_scenes` gives environment b the start/goal pattern b mod 8: an environment reset
on its own takes a random row of a batch of this many, so that every pattern stays drawn."""
VECTOR_FIELDS = ("p_observed", "v_observed", "p", "v", "a", "action")
"""Per-step [T, B, 3] records in `QuadVectorEnv.history`: position and velocity of the
state the command was chosen in, position, velocity and acceleration after the step, the
thrust sent to the simulator. Besides them: `sample_distance [T, B, S]` (obstacle distance
at the step's S samples) and `dt [T, B]`."""
SCENE_OPTIONS = frozenset(inspect.signature(random_scenes).parameters) - {
    "batch_size", "generator", "max_speed", "speed_multiplier", "dtype", "group_size"}
"""The `random_scenes` keywords that `scene_options` may set."""


def check_scene_options(scene_options: dict | None) -> dict:
    """`scene_options` as a dict, or ValueError for an unknown `random_scenes` keyword or
    the scaffold (drawn in half of the draws, it changes the number of obstacles between
    the episodes one batched environment holds)."""
    if scene_options is not None and not isinstance(scene_options, dict):
        raise ValueError(f"scene_options must be a dict of random_scenes keywords or None, "
                         f"got {type(scene_options).__name__}")
    scene_options = dict(scene_options or {})
    unknown = sorted(set(scene_options) - SCENE_OPTIONS)
    if unknown:
        raise ValueError(f"scene_options: unknown random_scenes keyword(s) {unknown}; known: {sorted(SCENE_OPTIONS)}")
    if scene_options.get("scaffold"):
        raise ValueError("scene_options: scaffold is drawn in half of the draws and changes the number of "
                         "obstacles between them, which one batched environment cannot hold")
    return scene_options


def check_reset_arguments(seed, options, mask: bool = True) -> None:
    """ValueError naming the argument unless `seed` is None or an integer in [0, 2^63)
    and `options` None or a dict of known keys ("reset_mask" where `mask`)."""
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))
                             or not 0 <= int(seed) < 2**63):
        raise ValueError(f"seed must be None or an integer in [0, 2^63), got {seed!r}")
    if options is None:
        return
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
    known = {"reset_mask"} if mask else set()
    unknown = sorted(map(str, set(options) - known))
    if unknown:
        raise ValueError(f"options: unknown key(s) {unknown}; known: {sorted(known) or 'none'}")


DISTANCE_SAMPLINGS = ("chord", "velocity")
"""Where a step's S distance samples lie: "chord", on the flown segment p_{k-1} -> p_k
(fractions 1/S .. 1); "velocity", at p_k + v_k tau, tau evenly in [0, dt]."""


@dataclass(frozen=True)
class FlightTask:
    """What a learner observes, commands and is rewarded for in a `QuadVectorEnv`.
    Every function takes the vector environment (its `env: QuadEnv` and episode records)
    and works on torch tensors of the batch."""
    state_dim: int
    observe_state: Callable[[QuadVectorEnv], torch.Tensor]
    """-> [B, state_dim], the observation's state vector now."""
    command_to_thrust: Callable[[QuadVectorEnv, torch.Tensor], torch.Tensor]
    """(venv, command [B, 3]) -> the thrust acceleration [B, 3] that `QuadEnv.step` takes."""
    reward: Callable[[QuadVectorEnv], torch.Tensor]
    """-> [B], the reward of the step just flown (called after the history holds it,
    before any environment is reset)."""
    command_limit: float = COMMAND_LIMIT


def goal_task() -> FlightTask:
    """The simulator-side default: state = (goal - p, v, body up axis) in the world frame;
    command = the net acceleration in the world frame (thrust = command + (0, 0, g));
    reward = progress towards the goal, |goal - p_{k-1}| - |goal - p_k| (m)."""
    def observe_state(venv):
        env = venv.env
        return torch.cat([env.goal - env.p, env.v, env.R[:, :, 2]], dim=1)

    def command_to_thrust(venv, command):
        gravity = torch.tensor([0.0, 0.0, venv.env.config.gravity], dtype=command.dtype, device=command.device)
        return (command + gravity).contiguous()

    def reward(venv):
        rows, cols = venv.episode_step - 1, torch.arange(venv.num_envs, device=venv.device)
        goal = venv.env.goal
        before, after = venv.history["p_observed"][rows, cols], venv.history["p"][rows, cols]
        return (goal - before).norm(dim=1) - (goal - after).norm(dim=1)

    return FlightTask(state_dim=9, observe_state=observe_state, command_to_thrust=command_to_thrust, reward=reward)


def _splice_rows(full, part, rows: torch.Tensor):
    """`full` with `part`'s rows written at `rows`; both tensors with a leading batch axis."""
    out = full.clone()
    out[rows] = part.to(full.device, full.dtype)
    return out


def first_person_frame(env: QuadEnv, view: int = 0, width: int = FRAME_SIZE[0],
                       height: int = FRAME_SIZE[1]) -> np.ndarray:
    """uint8 RGB [height, width, 3]: what drone `view` of `env` sees now, rendered by the
    policy camera's ray caster (its pitch and field of view) and depth-shaded
    (`shade_depth`: near = bright, no hit = dark blue)."""
    scene = env.scene.index(view) if env.scene.batch_size > 1 else env.scene
    fov = torch.as_tensor(env.camera_fov_x_half_tan, dtype=env.dtype, device=env.device).expand(env.batch_size)
    depth = render_depth(scene, env.p.detach()[view:view + 1].contiguous(),
                         env.camera_rotation()[view:view + 1].contiguous(), width=width, height=height,
                         fov_x_half_tan=fov[view:view + 1].contiguous())
    return shade_depth(depth[0])


class QuadVectorEnv(VectorEnv):
    """`num_envs` quadrotors in training scenes as a Gymnasium vector environment (see
    the module docstring). Deterministic given the seed of the first `reset` and the
    actions."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, num_envs: int, max_steps: int = EPISODE_STEPS, *, collision_radius: float = COLLISION_RADIUS,
                 goal_radius: float = GOAL_RADIUS, sim: SimConfig | None = None, task: FlightTask | None = None,
                 substeps: int = 1, distance_sampling: str = "chord",
                 speed_multiplier: float = 1.0, margin_range: tuple[float, float] = (0.0, 0.0),
                 scene_options: dict | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP, render_mode: str | None = None):
        """`QuadVectorEnv(8)` flies 8 drones with these defaults:

        - `max_steps` (150, `EPISODE_STEPS`): episode length in control steps of `sim.dt`
          (1/15 s), after which an episode is truncated;
        - `collision_radius` (0.15 m) and `goal_radius` (5 m): an episode terminates when
          the drone's centre comes closer than `collision_radius` to an obstacle or within
          `goal_radius` of its goal (the evaluator's rule);
        - `sim`: the `SimConfig` (default `SimConfig()`, randomised dynamics; its
          `batch_size` is set to `num_envs`);
        - `task`: what is observed, commanded and rewarded (default `goal_task()`, built
          from the simulator alone; `gymnasium.make(FLIGHT_ID)` passes the policies'
          contract instead);
        - `substeps` (1) distance samples per step, placed as `distance_sampling` says
          ("chord": on the flown segment; "velocity": at p + v tau);
        - `speed_multiplier` (1) scales the scenes' speed limits; `margin_range` ((0, 0) m)
          the drone margin r_q drawn per episode; `scene_options`: `random_scenes`
          keywords (e.g. `{"ground_voxels": True}`);
        - `autoreset_mode` (SAME_STEP, what Stable-Baselines3 needs; NEXT_STEP; DISABLED);
        - `render_mode` (None or "rgb_array": `render()` returns each environment's
          first-person frame, uint8 [num_envs, 240, 320, 3]).
        """
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not isinstance(max_steps, int) or max_steps < 2:
            raise ValueError(f"max_steps must be an integer >= 2, got {max_steps!r}")
        for name, value, low in (("collision_radius", collision_radius, 0.0), ("goal_radius", goal_radius, None),
                                 ("speed_multiplier", speed_multiplier, None)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or (value < low if low is not None else value <= 0):
                bound = f">= {low:g}" if low is not None else "> 0"
                raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")
        if sim is not None and not isinstance(sim, SimConfig):
            raise ValueError(f"sim must be a SimConfig (or None for the defaults), got {type(sim).__name__}")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if distance_sampling not in DISTANCE_SAMPLINGS:
            raise ValueError(f"distance_sampling must be one of {DISTANCE_SAMPLINGS}, got {distance_sampling!r}")
        if (not isinstance(margin_range, (tuple, list)) or len(margin_range) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                           for x in margin_range)
                or not 0 <= margin_range[0] <= margin_range[1]):
            raise ValueError(f"margin_range must be (low, high) with 0 <= low <= high, got {margin_range}")
        scene_options = check_scene_options(scene_options)
        if task is not None and not isinstance(task, FlightTask):
            raise ValueError(f"task must be a FlightTask (or None for goal_task()), got {type(task).__name__}")
        self.num_envs = num_envs
        self.max_steps = max_steps
        self.collision_radius = float(collision_radius)
        self.goal_radius = float(goal_radius)
        self.sim = (sim if sim is not None else SimConfig()).replace(batch_size=num_envs)
        self.sim.validate()
        self.task = task if task is not None else goal_task()
        self.substeps = substeps
        self.distance_sampling = distance_sampling
        self.sample_dt = self.sim.dt / max(substeps - 1, 1)
        self.speed_multiplier = speed_multiplier
        self.margin_range = tuple(float(x) for x in margin_range)
        self.scene_options = scene_options
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        h, w = self.sim.depth_height // POLICY_POOL, self.sim.depth_width // POLICY_POOL
        self.single_observation_space = spaces.Dict({
            "depth": spaces.Box(-np.inf, np.inf, (h, w), np.float32),
            "state": spaces.Box(-np.inf, np.inf, (self.task.state_dim,), np.float32)})
        limit = self.task.command_limit
        self.single_action_space = spaces.Box(-limit, limit, (3,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.env: QuadEnv | None = None
        self.generator: torch.Generator | None = None
        self.device = _ti.device()  # the simulator's: every tensor here lives there, numpy at the API
        self._needs_reset = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self.collided = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self.arrived = torch.zeros(num_envs, dtype=torch.bool, device=self.device)

    # -- episodes ------------------------------------------------------------------------
    def _draw(self, n: int):
        """n fresh episodes: a reset QuadEnv of batch n, its max speeds and margins."""
        g = self.generator
        if n == self.num_envs:
            scene, start, goal, max_speed = random_scenes(n, g, speed_multiplier=self.speed_multiplier,
                                                          **self.scene_options)
        else:
            m = START_GOAL_PATTERNS * -(-n // START_GOAL_PATTERNS)
            scene, start, goal, max_speed = random_scenes(m, g, speed_multiplier=self.speed_multiplier,
                                                          **self.scene_options)
            pick = torch.randperm(m, generator=g)[:n]
            scene = scene.map_rows(lambda x: x[pick].clone())
            start, goal, max_speed = start[pick], goal[pick], max_speed[pick]
        low, high = self.margin_range
        margin = low + (high - low) * torch.rand(n, generator=g)
        env = QuadEnv(self.sim.replace(batch_size=n), seed=int(torch.randint(0, 2**62, (1,), generator=g)))
        dev = env.device
        env.reset(start=start.float().to(dev).contiguous(), goal=goal.float().to(dev).contiguous(), scene=scene)
        return env, max_speed.float().to(dev), margin.float().to(dev)

    def _reset_all(self) -> torch.Tensor:
        self.env, self.max_speed, self.margin = self._draw(self.num_envs)
        B, T = self.num_envs, self.max_steps
        dev = self.device
        self.history = {name: torch.zeros(T, B, 3, device=dev) for name in VECTOR_FIELDS}
        self.history["sample_distance"] = torch.zeros(T, B, self.substeps, device=dev)
        self.history["dt"] = torch.zeros(T, B, device=dev)
        self.episode_step = torch.zeros(B, dtype=torch.long, device=dev)
        self._needs_reset[:] = False
        return self.env.depth_input(self.generator)

    def _reset_rows(self, rows: torch.Tensor) -> torch.Tensor:
        """Start new episodes in environments `rows` (the others fly on untouched);
        returns their depth input."""
        n = int(rows.numel())
        fresh, max_speed, margin = self._draw(n)
        env = self.env
        # Every per-environment tensor of the QuadEnv (state, goal, dynamics parameters, ...).
        for name, value in vars(fresh).items():
            if isinstance(value, torch.Tensor) and value.dim() >= 1 and value.shape[0] == n:
                setattr(env, name, _splice_rows(getattr(env, name), value, rows))
        scene = env.scene
        env.scene = dataclasses.replace(scene, **{
            f.name: _splice_rows(getattr(scene, f.name), getattr(fresh.scene, f.name), rows)
            for f in dataclasses.fields(scene) if isinstance(getattr(scene, f.name), torch.Tensor)})
        self.max_speed[rows] = max_speed
        self.margin[rows] = margin
        for record in self.history.values():
            record[:, rows] = 0
        self.episode_step[rows] = 0
        self._needs_reset[rows] = False
        return fresh.depth_input(self.generator)

    def _observation(self, depth: torch.Tensor) -> dict:
        state = self.task.observe_state(self)
        return {"depth": depth.detach().cpu().numpy().astype(np.float32),
                "state": state.detach().cpu().numpy().astype(np.float32)}

    # -- the Gymnasium API ---------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset every environment, or with `options={"reset_mask": bool array [B]}` only
        those marked. `seed` reseeds every random draw (scenes, dynamics, noise)."""
        check_reset_arguments(seed, options)
        super().reset(seed=seed)
        if seed is not None or self.generator is None:
            self.generator = torch.Generator().manual_seed(int(self.np_random.integers(0, 2**62)))
        mask = None if options is None else options.get("reset_mask")
        with torch.no_grad():
            if mask is None or self.env is None:
                depth = self._reset_all()
            else:
                mask = np.asarray(mask)
                if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                    raise ValueError(f"reset_mask must be a bool array of shape ({self.num_envs},)")
                if not mask.any():
                    raise ValueError("reset_mask marks no environment: give at least one True (or no mask: all)")
                rows = torch.from_numpy(np.flatnonzero(mask)).to(self.device)
                depth = self.env.depth_input(self.generator)
                depth[rows] = self._reset_rows(rows)
            return self._observation(depth), {}

    def render(self):
        """First-person frames of every environment, uint8 [num_envs, 240, 320, 3]
        (`render_mode="rgb_array"`), else None."""
        if self.render_mode != "rgb_array":
            return None
        if self.env is None:
            raise RuntimeError("call reset() before render()")
        return np.stack([first_person_frame(self.env, b) for b in range(self.num_envs)])

    def step(self, actions):
        if self.env is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, 3):
            raise ValueError(f"actions must have shape ({self.num_envs}, 3), got {actions.shape}")
        limit = self.task.command_limit
        command = torch.from_numpy(np.clip(actions, -limit, limit)).to(self.device)
        with torch.no_grad():
            return self._step(command)

    def _step(self, command: torch.Tensor):
        B, env = self.num_envs, self.env
        cols = torch.arange(B, device=self.device)
        restart = self._needs_reset.clone() if self.autoreset_mode == AutoresetMode.NEXT_STEP else None
        thrust = self.task.command_to_thrust(self, command)
        p_prev, v_prev = env.p.clone(), env.v.clone()
        env.step(thrust)
        if self.distance_sampling == "chord":
            fractions = torch.arange(1, self.substeps + 1, dtype=env.dtype, device=self.device) / self.substeps
            points = p_prev[:, None, :] + (env.p - p_prev)[:, None, :] * fractions[None, :, None]
        else:
            tau = torch.arange(self.substeps, dtype=env.dtype, device=self.device) * self.sample_dt
            points = env.p[:, None, :] + env.v[:, None, :] * tau[None, :, None]
        sample_distance = env.obstacle_distance(points.contiguous())
        # The collision test reads where the drone has been: the flown segment, or p_k.
        distance = sample_distance.min(dim=1).values if self.distance_sampling == "chord" else sample_distance[:, 0]
        rows = self.episode_step.clamp(max=self.max_steps - 1)
        for name, value in (("p_observed", p_prev), ("v_observed", v_prev), ("p", env.p), ("v", env.v),
                            ("a", env.a), ("action", thrust), ("sample_distance", sample_distance),
                            ("dt", env.last_dt)):
            self.history[name][rows, cols] = value.float()
        self.episode_step = self.episode_step + 1
        self.collided = distance < self.collision_radius
        self.arrived = (env.p - env.goal).norm(dim=1) < self.goal_radius
        terminated = self.collided | self.arrived
        truncated = ~terminated & (self.episode_step >= self.max_steps)
        reward = self.task.reward(self).float()
        depth = env.depth_input(self.generator)
        done = terminated | truncated
        infos = {}
        if restart is not None and restart.any():  # NEXT_STEP: this step only resets them
            reward[restart], terminated[restart], truncated[restart] = 0.0, False, False
            depth[restart] = self._reset_rows(torch.nonzero(restart)[:, 0])
            done &= ~restart
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            final = self._observation(depth)
            final_obs = np.empty(B, dtype=object)
            final_info = np.empty(B, dtype=object)
            for b in torch.nonzero(done)[:, 0].tolist():
                final_obs[b] = {k: v[b] for k, v in final.items()}
                final_info[b] = {"collided": bool(self.collided[b]), "arrived": bool(self.arrived[b]),
                                 "episode_steps": int(self.episode_step[b])}
            mask = done.cpu().numpy().copy()
            infos = {"final_obs": final_obs, "_final_obs": mask, "final_info": final_info, "_final_info": mask}
            depth[done] = self._reset_rows(torch.nonzero(done)[:, 0])
        elif self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = done
        obs = self._observation(depth)
        return (obs, reward.cpu().numpy().astype(np.float64), terminated.cpu().numpy(), truncated.cpu().numpy(),
                infos)


class QuadSingleEnv(gymnasium.Env):
    """One environment of a `QuadVectorEnv` as a `gymnasium.Env` (no autoreset): the
    single-environment view that `gymnasium.utils.env_checker.check_env` checks."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, max_steps: int = EPISODE_STEPS, *, render_mode: str | None = None,
                 vector: QuadVectorEnv | None = None, **vector_kwargs):
        """The keywords are `QuadVectorEnv`'s (same defaults), or `vector`: a
        `QuadVectorEnv` of one environment with autoreset DISABLED to wrap.
        `render_mode="rgb_array"`: `render()` returns the first-person frame, uint8
        [240, 320, 3]."""
        if vector is None:
            vector = QuadVectorEnv(1, max_steps, autoreset_mode=AutoresetMode.DISABLED, **vector_kwargs)
        elif vector_kwargs or vector.num_envs != 1 or vector.autoreset_mode != AutoresetMode.DISABLED:
            raise ValueError("vector= takes a QuadVectorEnv of one environment with autoreset DISABLED, "
                             "and no other keywords")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.vector = vector
        self.render_mode = render_mode
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space

    def render(self):
        """The first-person frame, uint8 [240, 320, 3] (`render_mode="rgb_array"`), else None."""
        if self.render_mode != "rgb_array":
            return None
        if self.vector.env is None:
            raise RuntimeError("call reset() before render()")
        return first_person_frame(self.vector.env)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        check_reset_arguments(seed, options, mask=False)
        super().reset(seed=seed)
        vector_seed = None if seed is None else int(self.np_random.integers(0, 2**62))
        obs, _ = self.vector.reset(seed=vector_seed)
        return {k: v[0] for k, v in obs.items()}, {}

    def step(self, action):
        obs, reward, terminated, truncated, _ = self.vector.step(np.asarray(action, dtype=np.float32)[None])
        info = {"collided": bool(self.vector.collided[0]), "arrived": bool(self.vector.arrived[0])}
        return ({k: v[0] for k, v in obs.items()}, float(reward[0]), bool(terminated[0]), bool(truncated[0]), info)


def __getattr__(name):
    # SB3VecEnv needs Stable-Baselines3, an optional dependency: imported on first use.
    if name == "SB3VecEnv":
        from ._sb3 import SB3VecEnv
        return SB3VecEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def register() -> None:
    """Register `FLIGHT_ID` with Gymnasium (done on import; again is a no-op)."""
    if FLIGHT_ID not in gymnasium.registry:
        gymnasium.register(FLIGHT_ID, entry_point="policies.gym_task:make_flight_env",
                           vector_entry_point="policies.gym_task:make_flight_vector_env")


register()
