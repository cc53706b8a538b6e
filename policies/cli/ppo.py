"""`taichi-quad train --algo ppo`: the PPO baseline (`policies.ppo`) with the same outputs
as BPTT training (metrics.jsonl, TensorBoard, config.json, checkpoint.pt for `eval`).

The preset and the config options set what both methods share (environments, steps per
rollout and episode, seed, simulator, loss weights); `--iters` PPO iterations fly the
same number of samples as that many BPTT iterations (batch_size x horizon each). The PPO
hyperparameters are `PPOConfig`'s (paper Table S2)."""
from __future__ import annotations

from ..bptt.config import preset
from .options import apply_config_options


def run_ppo(args, fail) -> int:
    if args.resume or args.stop_at:
        return fail("error: --resume and --stop-at are for BPTT runs; a PPO run starts afresh", 2)
    try:
        from ..ppo.config import PPOConfig
        from ..ppo.trainer import train_ppo
    except ImportError as exc:
        return fail(f"error: the PPO baseline needs the [gym] extra (pip install -e '.[gym]'): {exc}", 2)
    try:
        cfg = apply_config_options(preset(args.preset), args)
        ppo = PPOConfig(total_steps=cfg.iters * cfg.batch_size * cfg.horizon)
        metrics = train_ppo(cfg, ppo, args.out, progress=not args.no_progress)
    except ValueError as exc:
        return fail(f"error: {exc}", 2)
    print(f"done: PPO iteration {metrics['iter']}, {metrics['samples']} samples, reward per step "
          f"{metrics['reward']:.4f}, success {metrics['success']:.2f}; checkpoint in {args.out}/checkpoint.pt")
    return 0
