"""The PPO baseline on the same simulator (paper Supplementary "Training details of the
reinforcement learning baseline", Table S2): Stable-Baselines3's PPO on
`taichi_quad.gym.QuadVectorEnv`, with the policy's observation contract and minus the
trainer's per-step physics loss as the reward. Needs the optional extra `[gym]`.

- `config.py`: `PPOConfig`, the Table S2 hyperparameters;
- `task.py`: the `FlightTask` that wires the observation contract and the reward in;
- `network.py`: the CRNN's convolutional stem and state projection as features, and the
  actor that `taichi-quad eval` flies (plain torch);
- `vec_env.py`: the old home of the Stable-Baselines3 adapter, now `taichi_quad.gym.SB3VecEnv`;
- `trainer.py`: `train_ppo`, one PPO iteration (rollout + update) at a time, writing the
  same outputs as the BPTT trainer.
"""
