"""`make demo`: the main job. Trains the `quick` preset, evaluates the result on the
evaluation scene families, writes the table and the figures."""
from __future__ import annotations

import json
import os
import sys
import time

from taichi_quad import scene_family_names

from .checks import int_in_range, writable_dir_path
from .evaluate import MAX_EPISODES, MAX_SPEED, episodes, scene_names, speeds
from .options import add_command, add_quiet


def add_parser(sub) -> None:
    p = add_command(sub, "demo", help="the main job: train the quick preset, evaluate, plot",
                    description="The main job: train the quick preset (a few minutes on a CPU), evaluate the "
                                "result, write the table and the figures.")
    p.add_argument("--out", default="runs/demo", type=writable_dir_path, metavar="DIR",
                   help="output directory (checkpoint, metrics, eval.json, plots); a demo run already in it "
                        "is replaced; a folder holding another run, or a run still going, is refused")
    p.add_argument("--iters", type=int_in_range(1, 100_000_000), metavar="N",
                   help="training iterations, at least 1 (default: the quick preset's 300)")
    p.add_argument("--episodes", type=episodes, default=32, metavar="N",
                   help=f"evaluation episodes per scene and speed, in [1, {MAX_EPISODES}]")
    p.add_argument("--eval-scenes", type=scene_names, default=["random", "forest", "urban"], metavar="NAMES",
                   help=f"comma-separated scene families to evaluate, of: {', '.join(scene_family_names())}")
    p.add_argument("--eval-speeds", type=speeds, default=[2.0, 4.0], metavar="V1,V2",
                   help=f"comma-separated target speeds to evaluate (m/s), each in (0, {MAX_SPEED:g}]")
    add_quiet(p)
    p.set_defaults(func=run)


DEMO_MARK = ".demo"
"""The file by which `demo` knows a folder's run as its own (and so replaces it)."""


def run(args) -> int:
    from ..bptt.trainer import train
    from ..config import preset
    from ..evaluation.evaluate import format_table, write_json
    from ..runfolder import atomic_write_text, holds_run
    from .evaluate import run_evaluation

    out = args.out
    held = holds_run(out) if os.path.isdir(out) else []
    if held and not os.path.exists(os.path.join(out, DEMO_MARK)):
        print(f"taichi-quad demo: error: {out} holds a training run that demo did not write ({', '.join(held)}); "
              f"choose another --out", file=sys.stderr)
        return 2
    cfg = preset("quick")
    if args.iters is not None:
        cfg.iters = args.iters
    print(f"[1/2] training the quick preset: {cfg.iters} iterations, batch {cfg.batch_size}, "
          f"{cfg.horizon} steps, into {out}", flush=True)
    t0 = time.time()
    try:
        os.makedirs(out, exist_ok=True)
        atomic_write_text(os.path.join(out, DEMO_MARK), "written by taichi-quad demo\n")
        train(cfg, out, progress=not args.quiet, force=True)
    except ValueError as exc:  # the run folder is in use by another run
        print(f"taichi-quad demo: error: {exc}", file=sys.stderr)
        return 2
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
    report = run_evaluation(ckpt, args.eval_scenes, [], args.eval_speeds, args.episodes, 0,
                            os.path.join(out, "plots"), args.quiet)
    print(format_table(report))
    write_json(report, os.path.join(out, "eval.json"))
    print(f"results: {out}/eval.json, figures: {out}/plots, TensorBoard: tensorboard --logdir {out}/tb")
    return 0
