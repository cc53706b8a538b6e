"""The Stable-Baselines3 adapter now lives in the simulator's Gymnasium module:
`taichi_quad.gym.SB3VecEnv`. This name stays for code that imported it from here."""
from taichi_quad.gym import SB3VecEnv

__all__ = ["SB3VecEnv"]
