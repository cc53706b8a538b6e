"""The registered Gymnasium task `taichi_quad/Flight-v0` (`taichi_quad.gym.FLIGHT_ID`):
the paper's navigation task as the shipped policies see it, on
`taichi_quad.gym.QuadVectorEnv`. `import taichi_quad.gym` registers the id with these
entry points; Gymnasium imports this module when the id is made.

- observation: the policy's 16x12 depth input and `policy_state` (target velocity, up
  axis, margin, velocity: 10 numbers), depth and state of the same step;
- action: the net acceleration in the yaw-aligned frame, u = Y c + (0, 0, g), the CRNN's
  command;
- reward: minus the trainer's per-step physics loss (`policies.ppo.task.contract_task`,
  the PPO baseline's task), a crash paying its loss until the time limit;
- episodes of the preset's horizon (150 steps), ended by the evaluator's rule: the centre
  within `COLLISION_RADIUS` (0.15 m) of an obstacle, or within `GOAL_RADIUS` (5 m) of
  the goal;
- scenes, speeds, margins and dynamics randomisation of the preset's training
  (`single-agent` by default: the published `single_agent.args`, the shipped
  `single_agent` policy's task).

Keywords: `preset` (a `policies.config.PRESETS` name), `render_mode`
(None or "rgb_array"), `goal_radius`, `collision_radius`, and any `TrainConfig` field
(`horizon=90`, `speed_multiplier=2.0`, ...).
"""
from __future__ import annotations

from gymnasium.vector import AutoresetMode

from taichi_quad.gym import COLLISION_RADIUS, GOAL_RADIUS, QuadSingleEnv, QuadVectorEnv

from .config import preset as preset_config
from .ppo.config import PPOConfig
from .ppo.task import make_vector_env, ppo_train_config

DEFAULT_PRESET = "single-agent"
"""The preset whose training task the registered environment flies."""


def flight_config(num_envs: int, preset: str = DEFAULT_PRESET, **fields):
    """The TrainConfig of the registered task: `preset` with `fields` changed, for
    `num_envs` environments, as the gym observation has it (`ppo_train_config`)."""
    return ppo_train_config(preset_config(preset).replace(batch_size=num_envs, **fields))


def make_flight_vector_env(num_envs: int = 1, preset: str = DEFAULT_PRESET, render_mode: str | None = None,
                           goal_radius: float = GOAL_RADIUS, collision_radius: float = COLLISION_RADIUS,
                           autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
                           **fields) -> QuadVectorEnv:
    """`gymnasium.make_vec("taichi_quad/Flight-v0", num_envs=N)`: see the module docstring."""
    cfg = flight_config(num_envs, preset, collision_radius=collision_radius, **fields)
    return make_vector_env(cfg, PPOConfig(goal_radius=goal_radius), render_mode=render_mode,
                           autoreset_mode=autoreset_mode)


def make_flight_env(preset: str = DEFAULT_PRESET, render_mode: str | None = None, **kwargs) -> QuadSingleEnv:
    """`gymnasium.make("taichi_quad/Flight-v0")`: one environment of the same task."""
    vector = make_flight_vector_env(1, preset, autoreset_mode=AutoresetMode.DISABLED, **kwargs)
    return QuadSingleEnv(vector=vector, render_mode=render_mode)
