"""`taichi-quad train --algo ppo`: the PPO baseline with Stable-Baselines3, writing the same
outputs as the BPTT trainer (metrics.jsonl, TensorBoard events, checkpoint.pt that
`taichi-quad eval` flies).

One iteration: SB3 collects a rollout of N = `TrainConfig.horizon` steps in each of the
B = `TrainConfig.batch_size` environments (B N simulated steps, the same as one BPTT
iteration), then runs `PPOConfig.n_epochs` epochs of clipped-surrogate updates
(`model.learn` for one rollout at a time, so the loop can log and evaluate in between).
"""
from __future__ import annotations

import math
import os
import time

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecNormalize

from taichi_quad.gym import SB3VecEnv

from .. import runfolder
from ..checkpoint import save_checkpoint
from ..config import TrainConfig
from ..device import use_device
from ..network import FEATURE_DIM
from ..runloop import Checkpointer, MetricsLog, RunLoop, StopSignals
from ..seeds import PPO_RESUME, derive_seed
from .config import PPOConfig
from .network import HEAD_ACTIVATION, CRNNFeatures, PPOActor, actor_for
from .task import make_vector_env, ppo_scene_options, ppo_train_config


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


def make_model(cfg: TrainConfig, ppo: PPOConfig, env_seed: int | None = None, device: str = "cpu"):
    """(SB3 PPO model, its QuadVectorEnv) for a PPO TrainConfig (see `ppo_train_config`);
    the environments' first episodes are drawn from `env_seed` (default cfg.seed); SB3's
    networks on `device` (the simulator runs on Taichi's, set by `policies.device`)."""
    venv = make_vector_env(cfg, ppo)
    rollout_steps = cfg.batch_size * cfg.horizon
    ppo.validate(rollout_steps)
    policy_kwargs = dict(
        features_extractor_class=CRNNFeaturesExtractor,
        features_extractor_kwargs=dict(use_velocity=cfg.use_velocity, first_stride=cfg.first_stride),
        net_arch=dict(pi=[ppo.hidden], vf=[ppo.hidden]), activation_fn=HEAD_ACTIVATION,
        optimizer_class=torch.optim.AdamW, optimizer_kwargs=dict(weight_decay=ppo.weight_decay))
    env = SB3VecEnv(venv, cfg.seed if env_seed is None else env_seed)
    if ppo.normalize_reward:
        env = VecNormalize(env, norm_obs=False, norm_reward=True, clip_reward=math.inf, gamma=ppo.gamma)
    model = PPO("MultiInputPolicy", env, learning_rate=ppo.lr, n_steps=cfg.horizon,
                batch_size=rollout_steps // ppo.minibatches, n_epochs=ppo.n_epochs, gamma=ppo.gamma,
                gae_lambda=ppo.gae_lambda, clip_range=ppo.clip_range, ent_coef=ppo.ent_coef,
                policy_kwargs=policy_kwargs, seed=cfg.seed, device=device, verbose=0)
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




def ppo_training_state(model) -> dict:
    """What a resume needs beyond the exported actor: SB3's whole policy (actor, critic,
    log std) and its optimiser, the step count, the reward scaling's running statistics
    and numpy's RNG (SB3 shuffles minibatches with it; torch's is the checkpoint's own).
    Tensors and numbers only, so that the checkpoint loads with `weights_only`."""
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"policy": model.policy.state_dict(), "optimizer": model.policy.optimizer.state_dict(),
             "num_timesteps": int(model.num_timesteps),
             "numpy_rng": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                           "has_gauss": int(has_gauss), "gauss": float(gauss)}}
    env = model.get_env()
    if isinstance(env, VecNormalize):
        rms = env.ret_rms
        state["return_rms"] = {"mean": float(rms.mean), "var": float(rms.var), "count": float(rms.count)}
    return state


def restore_ppo_training_state(model, state: dict, path: str) -> None:
    """Load `ppo_training_state`'s dict into a fresh model of the same run; a state that
    does not fit raises ValueError naming the checkpoint."""
    try:
        model.policy.load_state_dict(state["policy"])
        model.policy.optimizer.load_state_dict(state["optimizer"])
        model.num_timesteps = int(state["num_timesteps"])
        rng = state["numpy_rng"]
        np.random.set_state(("MT19937", rng["keys"].numpy().astype(np.uint32), int(rng["pos"]),
                             int(rng["has_gauss"]), float(rng["gauss"])))
        env = model.get_env()
        if isinstance(env, VecNormalize) != ("return_rms" in state):
            raise ValueError("its reward scaling (normalize_reward) differs from this run's")
        if isinstance(env, VecNormalize):
            rms = state["return_rms"]
            env.ret_rms.mean, env.ret_rms.var = np.float64(rms["mean"]), np.float64(rms["var"])
            env.ret_rms.count = float(rms["count"])
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
        detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"checkpoint {path!r} does not fit this PPO run: {detail}") from None


def load_ppo_checkpoint(path: str) -> tuple[dict, PPOConfig]:
    """(checkpoint payload, its PPOConfig) of a PPO run's checkpoint that can be resumed;
    ValueError (one line, naming the file) otherwise."""
    from ..checkpoint import is_ppo, load_checkpoint

    payload = load_checkpoint(path)
    if not is_ppo(payload):
        raise ValueError(f"checkpoint {path!r} is not a PPO run's (resume a BPTT run without --algo ppo)")
    if not payload.get("trainer_state"):
        raise ValueError(f"checkpoint {path!r} cannot be resumed: it holds the actor alone, not PPO's "
                         f"training state (written before PPO runs could resume); start a new run")
    return payload, PPOConfig.from_dict(payload["extra"]["ppo"])


def train_ppo(cfg: TrainConfig, ppo: PPOConfig, out_dir: str, progress: bool = True, on_iteration=None,
              resume: str | None = None, stop_at: int | None = None, force: bool = False,
              preset: str | None = None, device: str = "cpu") -> dict:
    """Train and write metrics.jsonl, TensorBoard events, config.json (recording `preset`,
    the package version and git commit) and checkpoint.pt
    (the exported actor, which `eval` flies, and the training state) to `out_dir`.
    `on_iteration(iteration, samples, actor)` is called after every iteration. Returns
    the last iteration's metrics.

    As BPTT's `train`: the run folder is locked, and one that holds a run needs `resume`
    (its own checkpoint.pt) or `force`; a checkpoint is written every
    `cfg.checkpoint_every_s`, at the end, at `stop_at` and after the iteration in which
    a SIGINT/SIGTERM came (then TrainingInterrupted). A resumed run continues the
    weights, optimiser, reward scaling and RNG states, with fresh episodes.

    `device` ("cpu" or "cuda"): the simulator and SB3's networks; SB3 exchanges numpy
    observations and actions with its environment, so on a GPU each step copies them
    between host and device (SB3's design; the BPTT trainer copies nothing per step)."""
    torch_device = use_device(device)
    cfg = ppo_train_config(cfg)
    cfg.validate()
    ppo.validate()
    if cfg.init_from:
        raise ValueError("--init-from starts a BPTT run from a CRNN policy; PPO trains its own actor-critic "
                         "from scratch")
    if cfg.mixed_families():
        raise ValueError("--extra-family mixes evaluation scenes into BPTT training; PPO's environment "
                         "(taichi_quad.gym) draws the training distribution only")
    ppo_scene_options(cfg)   # ValueError for gates in a share of the scenes, or a scaffold
    rollout_steps = cfg.batch_size * cfg.horizon
    iters = math.ceil(ppo.total_steps / rollout_steps)
    start_iter, payload = 0, None
    if resume:
        payload, _ = load_ppo_checkpoint(resume)
        start_iter = payload["iteration"]
    if isinstance(stop_at, bool) or (stop_at is not None and not isinstance(stop_at, int)):
        raise ValueError(f"--stop-at must be an integer, got {stop_at!r}")
    end_iter = iters if stop_at is None else stop_at
    if start_iter > iters:
        raise ValueError(f"the checkpoint is at iteration {start_iter}, past the run's {iters} iterations "
                         f"(raise --iters)")
    if not start_iter <= end_iter <= iters:
        raise ValueError(f"--stop-at {stop_at} is outside the iteration range [{start_iter}, {iters}]")
    with runfolder.prepare(out_dir, resume, force), StopSignals() as signals:
        return _train_ppo_locked(cfg, ppo, out_dir, payload, resume, start_iter, end_iter, progress,
                                 on_iteration, signals, preset, torch_device)


def _train_ppo_locked(cfg, ppo, out_dir, payload, resume, start_iter, end_iter, progress, on_iteration,
                      signals, preset=None, device="cpu") -> dict:
    rollout_steps = cfg.batch_size * cfg.horizon
    # SB3 builds the networks (its orthogonal initialisation) and samples the actions
    # from torch's global RNG, which its `seed=` seeds; a resumed run restores it below
    torch.manual_seed(cfg.seed)
    model, venv = make_model(cfg, ppo, env_seed=derive_seed(PPO_RESUME, cfg.seed, start_iter), device=str(device))
    if payload is not None:
        restore_ppo_training_state(model, payload["trainer_state"], resume)
        torch.set_rng_state(payload["torch_rng"])
    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    t_start = time.time()
    wall_before = payload["extra"].get("train_wall_s", 0.0) if payload is not None else 0.0

    def write(iteration: int, _extra) -> None:
        extra = {**ppo_checkpoint_extra(ppo, iteration * rollout_steps),
                 "train_wall_s": wall_before + time.time() - t_start}
        save_checkpoint(ckpt_path, cfg, export_actor(model, cfg, ppo), iteration=iteration, extra=extra,
                        trainer_state=ppo_training_state(model))

    checkpoint = Checkpointer(ckpt_path, write, cfg.checkpoint_every_s, resume, start_iter)
    log = MetricsLog(out_dir, start_iter, resumed=bool(resume))
    runfolder.write_config(out_dir, {**cfg.to_dict(), "ppo": ppo.to_dict()}, preset)
    metrics = {}
    with RunLoop(range(start_iter, end_iter), signals, checkpoint, log, progress=progress, total=end_iter) as loop:
        for it in loop:
            t0 = time.time()
            stats = RolloutStats(venv)
            model.learn(rollout_steps, callback=stats, log_interval=None, reset_num_timesteps=it == 0)
            train_values = {"ppo_" + k.split("/", 1)[1]: float(v) for k, v in model.logger.name_to_value.items()
                            if k.startswith("train/")}
            model.logger.name_to_value.clear()
            metrics = {"iter": it, "samples": (it + 1) * rollout_steps, **stats.summary(), **train_values,
                       "wall_s": time.time() - t0}
            loop.record(metrics)
            if on_iteration is not None:
                on_iteration(it, metrics["samples"], export_actor(model, cfg, ppo))
        loop.stop_if_signalled(lambda name, done: f"stopped by {name} after PPO iteration {done - 1}; "
                                                  f"continue with --algo ppo --resume {ckpt_path}")
        log.hparams({**cfg.to_dict(), "ppo": ppo.to_dict()}, metrics)
        checkpoint.save(loop.done)
    return metrics
