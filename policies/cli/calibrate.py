"""`taichi-quad calibrate`: drag, latency and thrust scale from a flight log (Supplementary S1)."""
from __future__ import annotations

import sys

from .checks import positive_int, writable_dir_path


def add_parser(sub) -> None:
    from ..calibrate import GRADIENT_MAX_RUNS, GRID_LEVELS, GRID_POINTS

    p = sub.add_parser("calibrate", help="fit drag, latency and thrust scale to a flight log (CSV)")
    p.add_argument("log", metavar="LOG.csv",
                   help="flight log: t, thrust_* or acc_*, vel_*, qw..qz (docs/deployment.md)")
    p.add_argument("--out", metavar="DIR", required=True, type=writable_dir_path,
                   help="writes calibration.json and velocity_fit.png")
    p.add_argument("--grid-points", type=positive_int, default=GRID_POINTS, metavar="N",
                   help=f"grid values per parameter and level (default {GRID_POINTS})")
    p.add_argument("--grid-levels", type=positive_int, default=GRID_LEVELS, metavar="N",
                   help=f"zoomed grid levels (default {GRID_LEVELS})")
    p.add_argument("--max-runs", type=positive_int, default=GRADIENT_MAX_RUNS, metavar="N",
                   help=f"most simulator runs of the gradient fit (default {GRADIENT_MAX_RUNS})")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..calibrate import PARAMETERS, calibrate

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
