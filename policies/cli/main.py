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


class Terminated(BaseException):
    """SIGTERM, raised where the command was (as SIGINT raises KeyboardInterrupt). A
    BaseException as KeyboardInterrupt is, so that no library's `except Exception` takes
    it for its own error (Taichi turns one raised while it compiles a kernel into a
    TaichiCompilationError)."""


def _raise_terminated(signum, frame):
    raise Terminated()


INTERRUPTED_STATUS = {KeyboardInterrupt: (130, "SIGINT"), Terminated: (143, "SIGTERM")}
"""Exit status and signal name of a command ended by Ctrl-C or SIGTERM (128 + signal)."""


def main(argv=None) -> int:
    import matplotlib
    matplotlib.use("Agg")  # files only, no display
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return run_command(args)


def run_command(args) -> int:
    """Run the parsed command. Ctrl-C or SIGTERM that the command does not handle itself
    (`train` stops after the iteration and writes its checkpoint) ends it with one line
    on stderr and exit status 130 or 143, never a traceback; so does a write failure,
    with exit status 4, and a training that diverged inside any command (`demo`,
    `compare`), with exit status 3. Every output is written atomically, so none is left
    half written."""
    import signal
    import threading

    from ..runloop import TrainingDiverged, TrainingInterrupted

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        return int(args.func(args) or 0)
    except (KeyboardInterrupt, Terminated) as exc:
        status, name = INTERRUPTED_STATUS[type(exc)]
        print(f"taichi-quad {args.command}: stopped by {name}", file=sys.stderr)
        return status
    except TrainingDiverged as exc:
        print(f"taichi-quad {args.command}: diverged: {exc}", file=sys.stderr)
        return 3
    except TrainingInterrupted as exc:  # a training inside the command stopped by a signal, its checkpoint kept
        print(f"taichi-quad {args.command}: {exc}", file=sys.stderr)
        return exc.exit_status
    except OSError as exc:  # an output that could not be written (a full disk, a vanished folder)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"taichi-quad {args.command}: error: {where}{exc.strerror or exc}; outputs are written whole or "
              f"not at all", file=sys.stderr)
        return 4
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
