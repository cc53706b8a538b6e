"""`taichi-quad odometry-compare`: the paper's Fig. 5 comparison of odometry with true
state, odometry with drift and odometry-free flight (`policies.evaluation.odometry`)."""
from __future__ import annotations

import os
import sys

from ..evaluation.odometry import DEFAULT_COMPARE_SCENES, DEFAULT_COMPARE_SPEEDS, SITE_HALF_WIDTH
from .checks import float_in_range, overwrite_error, writable_dir_path
from .evaluate import (
    add_drift_options,
    add_episode_options,
    add_weather_options,
    drift_model,
    episodes,
    scene_names,
    speeds,
    weather,
)
from .options import add_command, add_device, add_quiet, device_refused
from .pretrained import checkpoint_argument

OUTPUTS = ("odometry.json", "odometry_success_speed.png", "velocity_error.png")
"""The files odometry-compare writes into --out."""


def add_parser(sub) -> None:
    p = add_command(sub, "odometry-compare",
                    help="success rate and maximum speed with true odometry, drifting odometry and odometry-free",
                    description="Fly a policy trained with velocity input fed the true state and a drifting "
                                "estimate, and an odometry-free policy, on the same episodes at each target speed "
                                "(paper Fig. 5; docs/odometry-free.md). Writes DIR/odometry.json, "
                                "DIR/odometry_success_speed.png and DIR/velocity_error.png.")
    p.add_argument("--odometry", metavar="CKPT", type=checkpoint_argument,
                   help="a policy trained with velocity input (flown with true and drifting state): a checkpoint "
                        "file, or the name of a shipped policy (taichi-quad list-pretrained)")
    p.add_argument("--no-odometry", metavar="CKPT", type=checkpoint_argument,
                   help="a policy trained without velocity input (odometry-free): a checkpoint file, or the name of "
                        "a shipped policy (taichi-quad list-pretrained)")
    p.add_argument("--speeds", type=speeds, default=list(DEFAULT_COMPARE_SPEEDS), metavar="V1,V2",
                   help="comma-separated target speeds in m/s")
    p.add_argument("--episodes", type=episodes, default=32, metavar="N", help="episodes per mode, scene and speed")
    p.add_argument("--scenes", type=scene_names, default=list(DEFAULT_COMPARE_SCENES), metavar="NAMES",
                   help="comma-separated evaluation scene families (default fig5: the paper's Fig. 5 site, an "
                        "open run-up then trunks and blocks; forest and the others are options)")
    add_episode_options(p)
    add_drift_options(p)
    add_weather_options(p)
    p.add_argument("--site-half-width", type=float_in_range(0.0, 1000.0, low_open=True), default=SITE_HALF_WIDTH,
                   metavar="M", help="half-width (m) of the test site of the paper's criterion, reached the area "
                                     "behind the obstacles (reached_behind_rate): a drone farther than this from "
                                     "the start-goal line has left the site; in (0, 1000]")
    p.add_argument("--out", required=True, metavar="DIR", type=writable_dir_path, help="output folder")
    add_device(p)
    add_quiet(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluation.odometry import compare_odometry, format_compare_table, load_compared
    from .evaluate import RowBar

    if device_refused(args, "odometry-compare"):
        return 2
    why = overwrite_error({"--out": [os.path.join(args.out, name) for name in OUTPUTS]},
                          {"--odometry": args.odometry, "--no-odometry": args.no_odometry})
    if why:
        print(f"taichi-quad odometry-compare: error: {why}", file=sys.stderr)
        return 2
    try:
        load_compared(args.odometry, args.no_odometry)
    except ValueError as exc:
        print(f"taichi-quad odometry-compare: error: {exc}", file=sys.stderr)
        return 2
    modes = (2 if args.odometry else 0) + (1 if args.no_odometry else 0)
    try:
        with RowBar(modes * len(args.speeds) * len(args.scenes), args.episodes, True, args.quiet,
                    desc="odometry-compare") as bar:
            report = compare_odometry(args.odometry, args.no_odometry, args.out, speeds=args.speeds,
                                      episodes=args.episodes, scenes=args.scenes, seed=args.seed,
                                      drone_radius=args.drone_radius, goal_radius=args.goal_radius,
                                      time_limit=args.time_limit, drift=drift_model(args),
                                      site_half_width=args.site_half_width, weather=weather(args), progress=bar,
                                      device=args.device)
    except ValueError as exc:
        print(f"taichi-quad odometry-compare: error: {exc}", file=sys.stderr)
        return 2
    print(format_compare_table(report))
    print(f"wrote {args.out}/odometry.json, " + ", ".join(report["figures"]))
    return 0
