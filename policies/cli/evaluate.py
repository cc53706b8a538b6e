"""`taichi-quad eval`: success rate and speed of a checkpoint per scene and speed."""
from __future__ import annotations

import sys

from taichi_quad import scene_family_names


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="success rate and speed of a checkpoint per scene and speed")
    p.add_argument("checkpoint", metavar="CKPT")
    p.add_argument("--scenes", metavar="NAMES",
                   help=f"comma-separated families: {', '.join(scene_family_names())} (default all)")
    p.add_argument("--scene-file", action="append", metavar="F", help="a JSON scene file (repeatable)")
    p.add_argument("--speeds", default="4,7,10,13", help="target speeds in m/s (default 4,7,10,13)")
    p.add_argument("--episodes", type=int, default=64, help="episodes per scene and speed")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--drone-radius", type=float, default=0.15, help="collision radius (m)")
    p.add_argument("--goal-radius", type=float, default=5.0, help="success radius (m)")
    p.add_argument("--time-limit", type=float, help="seconds (default 2 x distance / speed + 5)")
    p.add_argument("--json", metavar="OUT", help="write the results as JSON")
    p.add_argument("--plots", metavar="DIR", help="write figures into DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluation.evaluate import DEFAULT_SCENES, evaluate, format_table, write_json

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
