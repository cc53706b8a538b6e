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

    demo = sub.add_parser("demo", help="the main job: train the quick preset, evaluate, plot")
    demo.add_argument("--out", default="runs/demo", help="output directory")
    demo.set_defaults(func=_cmd_demo)

    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
