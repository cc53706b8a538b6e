"""`taichi-quad train --algo ppo`: the PPO baseline (`policies.ppo`) with the same outputs
as BPTT training (metrics.jsonl, TensorBoard, config.json, checkpoint.pt for `eval`).

The preset and the config options set what both methods share (environments, steps per
rollout and episode, seed, simulator, loss weights); `--iters` PPO iterations fly the
same number of samples as that many BPTT iterations (batch_size x horizon each). The PPO
hyperparameters are `PPOConfig`'s (paper Table S2). `--resume`, `--stop-at` and `--force`
work as for BPTT (a resumed run keeps its checkpoint's PPOConfig; `--iters` may rise)."""
from __future__ import annotations

from ..config import preset
from .options import apply_config_options


def run_ppo(args, fail) -> int:
    try:
        from ..ppo.config import PPOConfig
        from ..ppo.trainer import load_ppo_checkpoint, train_ppo
    except ImportError as exc:
        return fail(f"error: the PPO baseline needs the [gym] extra (pip install -e '.[gym]'): {exc}", 2)
    from ..runfolder import OutputWriteError
    from ..runloop import TrainingInterrupted
    from .options import run_preset

    try:
        if args.resume:
            payload, ppo = load_ppo_checkpoint(args.resume)
            cfg = apply_config_options(payload["config"], args)
        else:
            cfg, ppo = apply_config_options(preset(args.preset), args), PPOConfig()
        ppo = ppo.replace(total_steps=cfg.iters * cfg.batch_size * cfg.horizon)
        metrics = train_ppo(cfg, ppo, args.out, progress=not args.no_progress, resume=args.resume,
                            stop_at=args.stop_at, force=args.force, preset=run_preset(args),
                            device=args.device)
    except TrainingInterrupted as exc:
        return fail(str(exc), exc.exit_status)
    except OutputWriteError as exc:
        return fail(f"error: {exc.strerror or exc}", 4)
    except ValueError as exc:   # bad config, run folder refused, checkpoint does not fit
        return fail(f"error: {exc}", 2)
    if not metrics:
        print(f"done: nothing to train (the checkpoint is at --stop-at); checkpoint in {args.out}/checkpoint.pt")
        return 0
    print(f"done: PPO iteration {metrics['iter']}, {metrics['samples']} samples, reward per step "
          f"{metrics['reward']:.4f}, success {metrics['success']:.2f}; checkpoint in {args.out}/checkpoint.pt")
    return 0
