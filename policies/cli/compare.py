"""`taichi-quad compare`: BPTT with decay, plain BPTT and PPO under one sample budget."""
from __future__ import annotations

import sys

from ..config import PRESETS, TrainConfig, preset


def add_parser(sub) -> None:
    from ..evaluation.compare import METHODS
    from ..ppo.config import PPOConfig
    from .checks import float_in_range, int_in_range, name_list, positive_int, writable_dir_path
    from .options import add_device, add_field_options

    p = sub.add_parser("compare", help="BPTT with decay, BPTT without decay and PPO under the same sample budget")
    p.add_argument("--budget", type=positive_int, required=True, metavar="SAMPLES",
                   help="simulated environment steps per method")
    p.add_argument("--out", required=True, metavar="DIR", type=writable_dir_path,
                   help="output directory (compare.json, compare.png)")
    p.add_argument("--preset", default="quick", choices=list(PRESETS), help="batch, horizon, lr (default quick)")
    p.add_argument("--eval-every", type=positive_int, metavar="SAMPLES",
                   help="evaluate every this many samples (default: budget / 10)")
    p.add_argument("--episodes", type=int_in_range(1, 65536), default=32,
                   help="held-out episodes per evaluation, in [1, 65536] (default 32)")
    p.add_argument("--speed", type=float_in_range(0, 50, low_open=True),
                   help="target speed of the evaluation, in (0, 50] m/s (default: the evaluator's lowest)")
    add_field_options(p, TrainConfig, ("seed", "batch_size", "horizon"), default_text="the preset's")
    p.add_argument("--methods", type=name_list(METHODS), default=list(METHODS),
                   help="comma-separated subset; a method whose DIR/METHOD/curve.json holds a finished curve of "
                        "the same setup is read, not trained again (so methods can run in separate processes "
                        "into one DIR, and a last call with all of them writes the comparison)")
    add_field_options(p, PPOConfig, ("lr", "minibatches"), prefix="ppo-", dest_prefix="ppo_",
                      default_text="PPOConfig's {}")
    add_device(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluation.compare import compare
    from ..evaluation.evaluate import DEFAULT_SPEEDS
    from ..runloop import TrainingInterrupted

    try:
        cfg = preset(args.preset)
        if args.seed is not None:
            cfg = cfg.replace(seed=args.seed)
        if args.batch_size is not None:
            cfg = cfg.replace(batch_size=args.batch_size)
        if args.horizon is not None:
            cfg = cfg.replace(horizon=args.horizon)
        samples_per_iter = cfg.batch_size * cfg.horizon
        eval_every = args.eval_every or max(samples_per_iter, args.budget // 10 // samples_per_iter * samples_per_iter)
        speed = args.speed if args.speed is not None else DEFAULT_SPEEDS[0]
        methods = tuple(args.methods)
        ppo = None
        if "ppo" in methods:
            from ..ppo.config import PPOConfig
            ppo = PPOConfig()
            if args.ppo_lr is not None:
                ppo = ppo.replace(lr=args.ppo_lr)
            if args.ppo_minibatches is not None:
                ppo = ppo.replace(minibatches=args.ppo_minibatches)
        result = compare(cfg, args.budget, args.out, eval_every, episodes=args.episodes, speed=speed,
                         methods=methods, ppo=ppo, device=args.device)
    except TrainingInterrupted as exc:
        print(f"taichi-quad compare: {exc}", file=sys.stderr)
        return exc.exit_status
    except ValueError as exc:
        print(f"taichi-quad compare: error: {exc}", file=sys.stderr)
        return 2
    print(f"samples to reach PPO's best success rate: {result['samples_to_reach_ppo_best']}; "
          f"{args.out}/compare.json, {args.out}/compare.png")
    return 0
