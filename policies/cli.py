"""The `taichi-quad` command line: one entry point, one subcommand per job.

It lives in `policies` because its jobs (train, eval, bench) use both packages;
`taichi_quad` itself never imports `policies`."""
from __future__ import annotations

import argparse
import sys

from taichi_quad import __version__


def _cmd_bench(args) -> int:
    from .bench import run_bench
    run_bench(json_out=args.json, only=args.only)
    return 0


def _cmd_train(args) -> int:
    from .config_cli import apply_config_options
    from .train import TrainingDiverged, load_checkpoint, preset, train

    try:
        if args.resume:
            cfg = load_checkpoint(args.resume)["config"]
        else:
            cfg = preset(args.preset)
        cfg = apply_config_options(cfg, args)
    except ValueError as exc:
        print(f"taichi-quad train: error: {exc}", file=sys.stderr)
        return 2
    try:
        metrics = train(cfg, args.out, resume=args.resume, progress=not args.no_progress,
                        stop_at=args.stop_at)
    except TrainingDiverged as exc:
        print(f"taichi-quad train: stopped: {exc}; the last good checkpoint is kept in {args.out}",
              file=sys.stderr)
        return 3
    if metrics:
        print(f"done: iteration {metrics['iter']}, loss {metrics['loss']:.4f}, "
              f"success {metrics['success']:.2f}, avg speed {metrics['avg_speed']:.2f} m/s; "
              f"checkpoint in {args.out}/checkpoint.pt")
    return 0


def _cmd_eval(args) -> int:
    from .evaluate import DEFAULT_SCENES, evaluate, format_table, write_json

    try:
        speeds = [float(s) for s in args.speeds.split(",") if s.strip()]
        scenes = [s.strip() for s in args.scenes.split(",") if s.strip()] if args.scenes else []
        if args.scenes is None and not args.scene_file:
            scenes = list(DEFAULT_SCENES)
        report = evaluate(args.checkpoint, scenes=scenes, scene_files=args.scene_file or [],
                          speeds=speeds, episodes=args.episodes, seed=args.seed,
                          drone_radius=args.drone_radius, goal_radius=args.goal_radius,
                          time_limit=args.time_limit, plots_dir=args.plots, progress=None)
    except ValueError as exc:
        print(f"taichi-quad eval: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(report))
    if args.json:
        write_json(report, args.json)
        print(f"wrote {args.json}")
    if args.plots:
        print(f"plots in {args.plots}")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo
    return run_demo(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="taichi-quad",
        description="Differentiable quadrotor simulation and vision-based agile flight by BPTT.")
    parser.add_argument("--version", action="version", version=f"taichi-quad {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    bench = sub.add_parser("bench", help="run the project's benchmarks and print one row each")
    bench.add_argument("--json", metavar="OUT", help="write all rows as one flat JSON object")
    bench.add_argument("--only", metavar="NAMES", help="comma-separated subset of benchmarks")
    bench.set_defaults(func=_cmd_bench)

    from .config_cli import add_config_options
    from .train import PRESETS

    trainp = sub.add_parser("train", help="train the CRNN policy by BPTT through the simulator")
    trainp.add_argument("--preset", default="quick", help=f"one of {', '.join(PRESETS)} (default quick)")
    trainp.add_argument("--out", required=True, metavar="DIR", help="output directory")
    trainp.add_argument("--resume", metavar="CKPT", help="continue from a checkpoint (its config)")
    trainp.add_argument("--stop-at", type=int, metavar="ITER",
                        help="end this run after ITER iterations (resume it later)")
    trainp.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_options(trainp)
    trainp.set_defaults(func=_cmd_train)

    evalp = sub.add_parser("eval", help="success rate and speed of a checkpoint per scene and speed")
    evalp.add_argument("checkpoint", metavar="CKPT")
    evalp.add_argument("--scenes", metavar="NAMES",
                       help="comma-separated families: random, forest, urban, dynamic, gate (default all)")
    evalp.add_argument("--scene-file", action="append", metavar="F", help="a JSON scene file (repeatable)")
    evalp.add_argument("--speeds", default="4,7,10,13", help="target speeds in m/s (default 4,7,10,13)")
    evalp.add_argument("--episodes", type=int, default=64, help="episodes per scene and speed")
    evalp.add_argument("--seed", type=int, default=0)
    evalp.add_argument("--drone-radius", type=float, default=0.15, help="collision radius (m)")
    evalp.add_argument("--goal-radius", type=float, default=5.0, help="success radius (m)")
    evalp.add_argument("--time-limit", type=float, help="seconds (default 2 x distance / speed + 5)")
    evalp.add_argument("--json", metavar="OUT", help="write the results as JSON")
    evalp.add_argument("--plots", metavar="DIR", help="write figures into DIR")
    evalp.set_defaults(func=_cmd_eval)

    demo = sub.add_parser("demo", help="the main job: train the quick preset, evaluate, plot")
    demo.add_argument("--out", default="runs/demo", help="output directory")
    demo.add_argument("--iters", type=int, help="override the quick preset's iterations")
    demo.add_argument("--episodes", type=int, default=32, help="evaluation episodes per scene and speed")
    demo.add_argument("--eval-scenes", default="random,forest,urban", help="scene families to evaluate")
    demo.add_argument("--eval-speeds", default="2,4", help="target speeds to evaluate (m/s)")
    demo.set_defaults(func=_cmd_demo)

    return parser


def main(argv=None) -> int:
    import matplotlib
    matplotlib.use("Agg")  # files only, no display
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
