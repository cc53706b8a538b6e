"""A thin Stable-Baselines3 `VecEnv` over `taichi_quad.gym.QuadVectorEnv` (SB3 does not
take Gymnasium vector environments). SB3 resets finished environments within the step
that ended them, Gymnasium's SAME_STEP autoreset: the adapter passes each finished
environment's last observation on as `info["terminal_observation"]` and marks time-limit
ends with `info["TimeLimit.truncated"]`, so that SB3 bootstraps their value."""
from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv

from taichi_quad.gym import QuadVectorEnv


class SB3VecEnv(VecEnv):
    def __init__(self, venv: QuadVectorEnv, seed: int):
        if venv.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError(f"SB3 needs the SAME_STEP autoreset mode, got {venv.autoreset_mode}")
        self.venv = venv
        self.first_seed = seed
        self._actions = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    def reset(self):
        seed, self.first_seed = self.first_seed, None   # seeded once; later resets continue the draws
        obs, _ = self.venv.reset(seed=seed)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        done = terminated | truncated
        infos = [{} for _ in range(self.num_envs)]
        for b in np.flatnonzero(done):
            infos[b] = {"terminal_observation": info["final_obs"][b], "TimeLimit.truncated": bool(truncated[b]),
                        **info["final_info"][b]}
        return obs, reward.astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name)] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        raise NotImplementedError("QuadVectorEnv has no per-environment methods")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(list(self._get_indices(indices)))
