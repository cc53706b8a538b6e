"""`taichi-quad train --algo ppo`: the PPO baseline with Stable-Baselines3, writing the same
outputs as the BPTT trainer (metrics.jsonl, TensorBoard events, checkpoint.pt that
`taichi-quad eval` flies).

One iteration: SB3 collects a rollout of N = `TrainConfig.horizon` steps in each of the
B = `TrainConfig.batch_size` environments (B N simulated steps, the same as one BPTT
iteration), then runs `PPOConfig.n_epochs` epochs of clipped-surrogate updates
(`model.learn` for one rollout at a time, so the loop can log and evaluate in between).
"""
from __future__ import annotations

import json
import math
import os
import time

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecNormalize

from ..bptt.config import TrainConfig
from ..checkpoint import save_checkpoint
from ..network import FEATURE_DIM
from .config import PPOConfig
from .network import HEAD_ACTIVATION, CRNNFeatures, PPOActor, actor_for
from .task import make_vector_env, ppo_train_config
from .vec_env import SB3VecEnv


class CRNNFeaturesExtractor(BaseFeaturesExtractor):
    """SB3's features extractor: `CRNNFeatures` on the observation's depth and state."""

    def __init__(self, observation_space, use_velocity: bool, first_stride: int):
        super().__init__(observation_space, FEATURE_DIM)
        self.net = CRNNFeatures(use_velocity, first_stride, observation_space["depth"].shape)

    def forward(self, observations):
        return self.net(observations["depth"], observations["state"])


class RolloutStats(BaseCallback):
    """Per rollout: mean reward per step, mean speed, and of the episodes that ended,
    the fractions that arrived and that collided."""

    def __init__(self, venv):
        super().__init__()
        self.venv = venv
        self.rewards, self.speeds, self.ended, self.arrived, self.collided = [], [], 0, 0, 0

    def _on_step(self) -> bool:
        env = self.model.get_env()
        rewards = env.get_original_reward() if isinstance(env, VecNormalize) else self.locals["rewards"]
        self.rewards.append(float(np.mean(rewards)))
        self.speeds.append(float(self.venv.env.v.norm(dim=1).mean()))
        for info in self.locals["infos"]:
            if "terminal_observation" in info:
                self.ended += 1
                self.arrived += info["arrived"]
                self.collided += info["collided"]
        return True

    def summary(self) -> dict:
        n = max(self.ended, 1)
        return {"reward": float(np.mean(self.rewards)), "avg_speed": float(np.mean(self.speeds)),
                "episodes": self.ended, "success": self.arrived / n, "collision": self.collided / n}


def make_model(cfg: TrainConfig, ppo: PPOConfig):
    """(SB3 PPO model, its QuadVectorEnv) for a PPO TrainConfig (see `ppo_train_config`)."""
    venv = make_vector_env(cfg, ppo)
    rollout_steps = cfg.batch_size * cfg.horizon
    ppo.validate(rollout_steps)
    policy_kwargs = dict(
        features_extractor_class=CRNNFeaturesExtractor,
        features_extractor_kwargs=dict(use_velocity=cfg.use_velocity, first_stride=cfg.first_stride),
        net_arch=dict(pi=[ppo.hidden], vf=[ppo.hidden]), activation_fn=HEAD_ACTIVATION,
        optimizer_class=torch.optim.AdamW, optimizer_kwargs=dict(weight_decay=ppo.weight_decay))
    env = SB3VecEnv(venv, cfg.seed)
    if ppo.normalize_reward:
        env = VecNormalize(env, norm_obs=False, norm_reward=True, clip_reward=math.inf, gamma=ppo.gamma)
    model = PPO("MultiInputPolicy", env, learning_rate=ppo.lr, n_steps=cfg.horizon,
                batch_size=rollout_steps // ppo.minibatches, n_epochs=ppo.n_epochs, gamma=ppo.gamma,
                gae_lambda=ppo.gae_lambda, clip_range=ppo.clip_range, ent_coef=ppo.ent_coef,
                policy_kwargs=policy_kwargs, seed=cfg.seed, device="cpu", verbose=0)
    return model, venv


def export_actor(model, cfg: TrainConfig, ppo: PPOConfig) -> PPOActor:
    """The deterministic actor (the Gaussian's mean) of an SB3 model as a PPOActor."""
    actor = actor_for(cfg, ppo)
    policy = model.policy
    actor.features.load_state_dict(policy.features_extractor.net.state_dict())
    actor.policy_head[0].load_state_dict(policy.mlp_extractor.policy_net[0].state_dict())
    actor.policy_head[2].load_state_dict(policy.action_net.state_dict())
    return actor.eval()


def ppo_checkpoint_extra(ppo: PPOConfig, samples: int) -> dict:
    """The checkpoint's `extra` that marks a PPO actor (`policies.checkpoint.load_policy`)."""
    return {"algo": "ppo", "ppo": ppo.to_dict(), "samples": samples}


def train_ppo(cfg: TrainConfig, ppo: PPOConfig, out_dir: str, progress: bool = True,
              on_iteration=None) -> dict:
    """Train and write metrics.jsonl, TensorBoard events, config.json and checkpoint.pt
    (the exported actor) to `out_dir`. `on_iteration(iteration, samples, actor)` is
    called after every iteration. Returns the last iteration's metrics."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    cfg = ppo_train_config(cfg)
    cfg.validate()
    ppo.validate()
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model, venv = make_model(cfg, ppo)
    rollout_steps = cfg.batch_size * cfg.horizon
    iters = math.ceil(ppo.total_steps / rollout_steps)
    metrics_path = os.path.join(out_dir, "metrics.jsonl")
    if os.path.exists(metrics_path):
        os.remove(metrics_path)
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump({**cfg.to_dict(), "ppo": ppo.to_dict()}, f, indent=2)
    writer = SummaryWriter(os.path.join(out_dir, "tb"))
    metrics = {}
    t_start = time.time()
    for it in tqdm(range(iters), disable=not progress, dynamic_ncols=True):
        t0 = time.time()
        stats = RolloutStats(venv)
        model.learn(rollout_steps, callback=stats, log_interval=None, reset_num_timesteps=it == 0)
        train_values = {"ppo_" + k.split("/", 1)[1]: float(v) for k, v in model.logger.name_to_value.items()
                        if k.startswith("train/")}
        model.logger.name_to_value.clear()
        metrics = {"iter": it, "samples": (it + 1) * rollout_steps, **stats.summary(), **train_values,
                   "wall_s": time.time() - t0}
        with open(metrics_path, "a") as f:
            f.write(json.dumps(metrics) + "\n")
        for k, v in metrics.items():
            if k != "iter":
                writer.add_scalar(k, v, it)
        if on_iteration is not None:
            on_iteration(it, metrics["samples"], export_actor(model, cfg, ppo))
    save_checkpoint(os.path.join(out_dir, "checkpoint.pt"), cfg, export_actor(model, cfg, ppo), iteration=iters,
                    extra={**ppo_checkpoint_extra(ppo, iters * rollout_steps), "train_wall_s": time.time() - t_start})
    writer.close()
    return metrics
