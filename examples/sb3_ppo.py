"""Stable-Baselines3's PPO on the registered Gymnasium environment: the paper's
navigation task with the shipped policies' observation contract (depth input and state
vector in, net acceleration in the yaw-aligned frame out, minus the physics loss as the
reward).

    python examples/sb3_ppo.py --timesteps 4096
"""
import argparse

import gymnasium
from stable_baselines3 import PPO

import taichi_quad.gym  # noqa: F401  (registers taichi_quad/Flight-v0)
from taichi_quad.gym import SB3VecEnv

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--timesteps", type=int, default=4096)
parser.add_argument("--num-envs", type=int, default=8)
parser.add_argument("--horizon", type=int, default=150, help="control steps per episode")
args = parser.parse_args()

venv = gymnasium.make_vec("taichi_quad/Flight-v0", num_envs=args.num_envs, horizon=args.horizon)
env = SB3VecEnv(venv, seed=0)
model = PPO("MultiInputPolicy", env, n_steps=64, batch_size=128, n_epochs=4, seed=0, verbose=0)
model.learn(total_timesteps=args.timesteps)

obs = env.reset()
action, _ = model.predict(obs, deterministic=True)
obs, reward, done, info = env.step(action)
print(f"trained {model.num_timesteps} steps; mean reward of one step {reward.mean():.3f}")
