"""The PPO baseline's `FlightTask`: the BPTT policy's observation contract and minus the
trainer's per-step physics loss as the reward, on `taichi_quad.gym.QuadVectorEnv`.

- state vector: `policies.observation.policy_state` (target velocity, up axis, margin,
  velocity), with v_set = (goal - p) clipped to the episode's maximum speed;
- action: the net acceleration command c in the yaw-aligned frame, u = Y c + (0, 0, g)
  (`thrust_action`), as the CRNN's command;
- reward r_k = -l_k, `policies.bptt.losses.step_loss` on the episode so far (the same
  term functions and weights as the trainer), with the trailing 2 s velocity window
  (the forward window is not causal; `ppo_train_config` sets it) and no velocity-estimate
  term (PPO's actor has no estimate head). A collision ends the episode with
  r_k = -l_k (1 + steps left until the time limit): the drone pays the loss of its crash
  step for the rest of the episode, so that ending an episode early by crashing never
  costs less than flying on.
"""
from __future__ import annotations

import torch

from taichi_quad.gym import FlightTask, QuadVectorEnv, check_scene_options

from ..bptt.losses import step_loss
from ..config import TrainConfig
from ..observation import policy_state, state_dim, target_velocity, thrust_action, yaw_frame
from ..rollout import Trajectory
from .config import PPOConfig


def ppo_train_config(cfg: TrainConfig) -> TrainConfig:
    """`cfg` as the PPO baseline uses it: causal velocity window, no velocity-estimate
    term, depth and state of the same step (the gym observation), the target towards the
    goal (no yaw drift)."""
    return cfg.replace(velocity_window="trailing", loss_velocity_estimate=0.0, depth_timing="same",
                       yaw_drift=False)


def history_trajectory(venv: QuadVectorEnv, steps: int) -> Trajectory:
    """The first `steps` rows of every environment's current episode as a Trajectory
    (rows past an environment's own episode length hold stale values that no earlier
    row's loss reads)."""
    h = {k: v[:steps] for k, v in venv.history.items()}
    gravity = torch.tensor([0.0, 0.0, venv.env.config.gravity], device=venv.device)
    v_set = target_velocity(h["p_observed"], venv.env.goal, venv.max_speed)
    return Trajectory(p=h["p"], v=h["v"], a=h["a"], action=h["action"], command=h["action"] - gravity,
                      v_estimate=torch.zeros_like(h["v"]), v_observed=h["v_observed"], v_set=v_set,
                      sample_distance=h["sample_distance"], distance=h["sample_distance"].min(dim=2).values,
                      dt=h["dt"], goal=venv.env.goal, max_speed=venv.max_speed, margin=venv.margin,
                      start=h["p_observed"][0], sample_dt=venv.sample_dt)


def physics_reward(cfg: TrainConfig, venv: QuadVectorEnv) -> torch.Tensor:
    """-l_k [B] of the step each environment just flew."""
    last = venv.episode_step - 1
    traj = history_trajectory(venv, int(last.max()) + 1)
    return -step_loss(cfg, traj, horizon=venv.max_steps)[last, torch.arange(venv.num_envs, device=venv.device)]


def contract_task(cfg: TrainConfig) -> FlightTask:
    """The FlightTask of a (PPO) TrainConfig; see the module docstring."""
    def observe_state(venv):
        env = venv.env
        v_set = target_velocity(env.p, env.goal, venv.max_speed)
        return policy_state(env, yaw_frame(env.R), v_set, venv.margin, cfg.use_velocity)

    def command_to_thrust(venv, command):
        return thrust_action(yaw_frame(venv.env.R), command, venv.env.config.gravity)

    def reward(venv):
        r = physics_reward(cfg, venv)
        steps_left = (venv.max_steps - venv.episode_step).clamp(min=0)
        return torch.where(venv.collided, r * (1 + steps_left), r)

    return FlightTask(state_dim=state_dim(cfg.use_velocity), observe_state=observe_state,
                      command_to_thrust=command_to_thrust, reward=reward)


def ppo_scene_options(cfg: TrainConfig) -> dict:
    """The `random_scenes` keywords of `cfg`'s training scenes (`TrainConfig.scene_options`,
    as the BPTT trainer draws them); gates in every scene or none. ValueError for what one
    batched environment cannot hold: gates in a share of the scenes, or a scaffold
    (`taichi_quad.gym.check_scene_options`); both change the number of obstacles between draws."""
    if cfg.gate_probability not in (0.0, 1.0):
        raise ValueError(f"gate_probability {cfg.gate_probability}: PPO's environment draws gates in every "
                         "scene (1) or none (0); a share in between changes the number of obstacles between "
                         "the episodes one batched environment holds")
    return check_scene_options({**cfg.scene_options(), "gates": cfg.gate_probability == 1.0})


def make_vector_env(cfg: TrainConfig, ppo: PPOConfig, **kwargs) -> QuadVectorEnv:
    """`cfg.batch_size` environments, episodes of `cfg.horizon` steps, the contract task,
    the training scenes of `cfg` (`ppo_scene_options`)."""
    return QuadVectorEnv(cfg.batch_size, cfg.horizon, collision_radius=cfg.collision_radius,
                         goal_radius=ppo.goal_radius, sim=cfg.sim, task=contract_task(cfg),
                         substeps=cfg.substeps, speed_multiplier=cfg.speed_multiplier,
                         distance_sampling="chord" if cfg.obstacle_loss == "chord" else "velocity",
                         margin_range=(cfg.margin_min, cfg.margin_max), scene_options=ppo_scene_options(cfg),
                         **kwargs)
