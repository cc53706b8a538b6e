"""The `taichi-quad` command line: one entry point, one module per subcommand (each has
`add_parser(subparsers)` and `run(args) -> exit status`).

It lives in `policies` because its jobs use both packages; `taichi_quad` itself never
imports `policies`."""
from __future__ import annotations

import argparse
import sys

from taichi_quad import __version__

from . import bench, demo, evaluate, export, train

COMMANDS = (train, evaluate, demo, bench, export)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="taichi-quad",
        description="Differentiable quadrotor simulation and vision-based agile flight by BPTT.")
    parser.add_argument("--version", action="version", version=f"taichi-quad {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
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
