"""`taichi_quad.gym.SB3VecEnv`: a Gymnasium vector environment as a Stable-Baselines3
`VecEnv` (SB3 does not take Gymnasium vector environments). Needs Stable-Baselines3
(extra `[gym]`), imported only when `SB3VecEnv` is first used.

SB3 resets finished environments within the step that ended them, Gymnasium's SAME_STEP
autoreset: the adapter passes each finished environment's last observation on as
`info["terminal_observation"]` and marks time-limit ends with `info["TimeLimit.truncated"]`,
so that SB3 bootstraps their value.
"""
from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from stable_baselines3.common.vec_env import VecEnv


class SB3VecEnv(VecEnv):
    """`SB3VecEnv(venv, seed=None)`: `venv` a Gymnasium `VectorEnv` with SAME_STEP autoreset
    (`QuadVectorEnv`, or what `gymnasium.make_vec("taichi_quad/Flight-v0", num_envs=N)`
    returns); `seed` seeds its first reset (later resets continue its draws), None leaves
    it to the environment."""

    def __init__(self, venv: VectorEnv, seed: int | None = None):
        mode = venv.metadata.get("autoreset_mode", getattr(venv, "autoreset_mode", None))
        if mode is not None and AutoresetMode(mode) != AutoresetMode.SAME_STEP:
            raise ValueError(f"SB3 needs the SAME_STEP autoreset mode, got {mode}")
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
            final_info = info.get("final_info")
            extra = final_info[b] if final_info is not None and final_info[b] is not None else {}
            infos[b] = {"terminal_observation": info["final_obs"][b], "TimeLimit.truncated": bool(truncated[b]),
                        **extra}
        return obs, reward.astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name)] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        raise NotImplementedError("the vector environment has no per-environment methods")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(list(self._get_indices(indices)))
