"""`make demo`: the main job. Trains the `quick` preset, evaluates the result on the
evaluation scene families, writes the table and the figures."""
from __future__ import annotations

import json
import os
import time


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="the main job: train the quick preset, evaluate, plot")
    p.add_argument("--out", default="runs/demo", help="output directory")
    p.add_argument("--iters", type=int, help="override the quick preset's iterations")
    p.add_argument("--episodes", type=int, default=32, help="evaluation episodes per scene and speed")
    p.add_argument("--eval-scenes", default="random,forest,urban", help="scene families to evaluate")
    p.add_argument("--eval-speeds", default="2,4", help="target speeds to evaluate (m/s)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..bptt.config import preset
    from ..bptt.trainer import train
    from ..evaluation.evaluate import evaluate, format_table, write_json

    out = args.out
    cfg = preset("quick")
    if args.iters:
        cfg.iters = args.iters
    print(f"[1/2] training the quick preset: {cfg.iters} iterations, batch {cfg.batch_size}, "
          f"{cfg.horizon} steps, into {out}", flush=True)
    t0 = time.time()
    train(cfg, out, progress=True)
    train_s = time.time() - t0
    with open(os.path.join(out, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    k = max(1, min(10, len(rows) // 5))
    mean = lambda rs, key: sum(r[key] for r in rs) / len(rs)
    print(f"      {train_s / 60:.1f} min; first {k} iterations: loss {mean(rows[:k], 'loss'):.3f}, "
          f"success {mean(rows[:k], 'success'):.2f}, speed {mean(rows[:k], 'avg_speed'):.2f} m/s; "
          f"last {k}: loss {mean(rows[-k:], 'loss'):.3f}, success {mean(rows[-k:], 'success'):.2f}, "
          f"speed {mean(rows[-k:], 'avg_speed'):.2f} m/s", flush=True)
    ckpt = os.path.join(out, "checkpoint.pt")
    print(f"[2/2] evaluating {ckpt}", flush=True)
    report = evaluate(ckpt, scenes=args.eval_scenes.split(","), speeds=[float(s) for s in args.eval_speeds.split(",")],
                      episodes=args.episodes, seed=0, plots_dir=os.path.join(out, "plots"), progress=None)
    print(format_table(report))
    write_json(report, os.path.join(out, "eval.json"))
    print(f"results: {out}/eval.json, figures: {out}/plots, TensorBoard: tensorboard --logdir {out}/tb")
    return 0
