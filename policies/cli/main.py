"""The `taichi-quad` command line: one entry point, one module per subcommand (each has
`add_parser(subparsers)` and `run(args) -> exit status`).

Every option's value is checked while the command line is parsed (argparse `type=`
validators, `checks.py`; the config fields' from their dataclasses, `options.py`): a bad
value ends the command with one line naming the option and what it allows, exit
status 2, before anything is trained, flown or written.

It lives in `policies` because its jobs use both packages; `taichi_quad` itself never
imports `policies`."""
from __future__ import annotations

import os
import sys

# torch's OpenMP workers (libgomp) busy-wait after each parallel op, by default long
# enough to take a core from the Taichi kernel that follows; a simulation step alternates
# the two. A short spin keeps both fast (a `paper` training iteration on 2 cores:
# 3.9-4.4 s -> 3.2-3.7 s). libgomp reads it when torch loads, so it is set here, before
# the commands' imports load torch; GOMP_SPINCOUNT set by the user wins.
os.environ.setdefault("GOMP_SPINCOUNT", "30000")

from taichi_quad import __version__  # noqa: E402

from . import bench, calibrate, compare, demo, evaluate, export, odometry, pretrained, render, train  # noqa: E402
from .options import CLIParser, HelpFormatter  # noqa: E402

COMMANDS = (train, evaluate, demo, render, pretrained, bench, export, calibrate, compare, odometry)


def build_parser() -> CLIParser:
    parser = CLIParser(
        prog="taichi-quad", formatter_class=HelpFormatter,
        description="Differentiable quadrotor simulation and vision-based agile flight by BPTT. "
                    "`taichi-quad COMMAND --help` explains each command's options.")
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
