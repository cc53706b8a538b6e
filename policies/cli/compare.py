"""`taichi-quad compare`: BPTT with decay, plain BPTT and PPO under one sample budget."""
from __future__ import annotations

import sys

from ..bptt.config import PRESETS, preset


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="BPTT with decay, BPTT without decay and PPO under the same sample budget")
    p.add_argument("--budget", type=int, required=True, metavar="SAMPLES",
                   help="simulated environment steps per method")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (compare.json, compare.png)")
    p.add_argument("--preset", default="quick", choices=list(PRESETS), help="batch, horizon, lr (default quick)")
    p.add_argument("--eval-every", type=int, metavar="SAMPLES",
                   help="evaluate every this many samples (default: budget / 10)")
    p.add_argument("--episodes", type=int, default=32, help="held-out episodes per evaluation (default 32)")
    p.add_argument("--speed", type=float, help="target speed of the evaluation (default: the evaluator's lowest)")
    p.add_argument("--seed", type=int, default=0, help="seed of every method (default 0)")
    p.add_argument("--batch-size", type=int, help="environments per iteration (default: the preset's)")
    p.add_argument("--horizon", type=int, help="steps per rollout and episode (default: the preset's)")
    p.add_argument("--methods", default="bptt_decay,bptt_no_decay,ppo",
                   help="comma-separated subset; a method whose DIR/METHOD/curve.json holds a finished curve of "
                        "the same setup is read, not trained again (so methods can run in separate processes "
                        "into one DIR, and a last call with all of them writes the comparison)")
    p.add_argument("--ppo-lr", type=float, help="PPO's learning rate (default: PPOConfig's, SB3's 3e-4)")
    p.add_argument("--ppo-minibatches", type=int,
                   help="PPO minibatches per epoch (default: PPOConfig's 1, the whole rollout as in Table S2)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..compare import compare
    from ..evaluation.evaluate import DEFAULT_SPEEDS
    from ..runloop import TrainingInterrupted

    try:
        cfg = preset(args.preset).replace(seed=args.seed)
        if args.batch_size is not None:
            cfg = cfg.replace(batch_size=args.batch_size)
        if args.horizon is not None:
            cfg = cfg.replace(horizon=args.horizon)
        samples_per_iter = cfg.batch_size * cfg.horizon
        eval_every = args.eval_every or max(samples_per_iter, args.budget // 10 // samples_per_iter * samples_per_iter)
        speed = args.speed if args.speed is not None else DEFAULT_SPEEDS[0]
        methods = tuple(m for m in args.methods.split(",") if m)
        ppo = None
        if "ppo" in methods:
            from ..ppo.config import PPOConfig
            ppo = PPOConfig()
            if args.ppo_lr is not None:
                ppo = ppo.replace(lr=args.ppo_lr)
            if args.ppo_minibatches is not None:
                ppo = ppo.replace(minibatches=args.ppo_minibatches)
        result = compare(cfg, args.budget, args.out, eval_every, episodes=args.episodes, speed=speed,
                         methods=methods, ppo=ppo)
    except TrainingInterrupted as exc:
        print(f"taichi-quad compare: {exc}", file=sys.stderr)
        return exc.exit_status
    except ValueError as exc:
        print(f"taichi-quad compare: error: {exc}", file=sys.stderr)
        return 2
    print(f"samples to reach PPO's best success rate: {result['samples_to_reach_ppo_best']}; "
          f"{args.out}/compare.json, {args.out}/compare.png")
    return 0
