"""`taichi-quad calibrate`: drag, latency and thrust scale from a flight log (Supplementary S1)."""
from __future__ import annotations

import os
import sys

from .checks import int_in_range, overwrite_error, writable_dir_path

OUTPUTS = ("calibration.json", "velocity_fit.png")
"""The files calibrate writes into --out."""

MAX_GRID_POINTS, MAX_GRID_LEVELS, MAX_RUNS = 12, 10, 1000
"""Bounds of the work options: N^4 simulator runs per grid level (12^4 = 20 736, about
9x the default's), so that no value runs for hours in silence."""


def add_parser(sub) -> None:
    from ..deploy.calibrate import GRADIENT_MAX_RUNS, GRID_LEVELS, GRID_POINTS

    p = sub.add_parser("calibrate", help="fit drag, latency and thrust scale to a flight log (CSV)")
    p.add_argument("log", metavar="LOG.csv",
                   help="flight log: t, thrust_* or acc_*, vel_*, qw..qz (docs/deployment.md)")
    p.add_argument("--out", metavar="DIR", required=True, type=writable_dir_path,
                   help="writes calibration.json and velocity_fit.png")
    p.add_argument("--grid-points", type=int_in_range(2, MAX_GRID_POINTS), default=GRID_POINTS, metavar="N",
                   help=f"grid values per parameter and level, in [2, {MAX_GRID_POINTS}]: N^4 simulator runs "
                        f"per level (default {GRID_POINTS})")
    p.add_argument("--grid-levels", type=int_in_range(1, MAX_GRID_LEVELS), default=GRID_LEVELS, metavar="N",
                   help=f"zoomed grid levels, in [1, {MAX_GRID_LEVELS}] (default {GRID_LEVELS})")
    p.add_argument("--max-runs", type=int_in_range(1, MAX_RUNS), default=GRADIENT_MAX_RUNS, metavar="N",
                   help=f"most simulator runs of the gradient fit, in [1, {MAX_RUNS}] (default {GRADIENT_MAX_RUNS})")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..deploy.calibrate import PARAMETERS, calibrate

    why = overwrite_error({"--out": [os.path.join(args.out, name) for name in OUTPUTS]}, {"LOG.csv": args.log})
    if why:
        print(f"taichi-quad calibrate: error: {why}", file=sys.stderr)
        return 2
    try:
        report = calibrate(args.log, args.out, args.grid_points, args.grid_levels, args.max_runs)
    except ValueError as exc:
        print(f"taichi-quad calibrate: error: {exc}", file=sys.stderr)
        return 2
    print(f"{'fit':>9s} {'runs':>6s} {'rmse m/s':>9s} " + " ".join(f"{n:>15s}" for n in PARAMETERS))
    for name, fit in report["fits"].items():
        print(f"{name:>9s} {fit['runs']:6d} {fit['rmse']:9.4f} "
              + " ".join(f"{fit['parameters'][n]:15.5f}" for n in PARAMETERS))
    print(f"gradient fit reached the grid's RMSE after {report['gradient_runs_to_grid_rmse']} runs")
    print(f"SimConfig snippet (gradient fit): {report['sim_config']}; thrust scale {report['thrust_scale']:.4f}")
    print(f"wrote {args.out}/calibration.json and {report['figure']}")
    return 0
