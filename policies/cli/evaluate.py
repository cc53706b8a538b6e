"""`taichi-quad eval`: success rate and speed of a checkpoint per scene and speed."""
from __future__ import annotations

import argparse
import os
import sys

from taichi_quad import scene_family_names
from taichi_quad.config import DYNAMICS_MODELS
from taichi_quad.eval_scenes import WALLS_HALF_WIDTH, WALLS_HALF_WIDTH_LIMITS

from ..config import MAX_SEED
from ..evaluation.protocol import PROTOCOL
from ..evaluation.state_estimate import BIAS_WALK_STD, SCALE_STD, VELOCITY_INPUTS
from ..evaluation.swarm import SWAP_GATE_SIDE, SWAP_GATE_SIDE_RANGE, SWAP_REFERENCES, SwapOptions
from ..evaluation.swarm import TASKS as SWARM_TASKS
from .checks import float_in_range, float_list, int_in_range, name_list, writable_dir_path, writable_file_path
from .options import add_command, add_device, add_quiet, device_refused
from .pretrained import checkpoint_argument

# The ranges every command that flies episodes accepts.
MAX_SPEED = 50.0
"""m/s: the simulator has no speed limit, but no policy here was trained above 10."""
MAX_EPISODES = 65_536
"""Episodes of one (scene, speed) row are flown as one batch."""
speed = float_in_range(0.0, MAX_SPEED, low_open=True)
speed.__doc__ = f"A target speed in (0, {MAX_SPEED:g}] m/s."
speeds = float_list(speed, unique=True)
episodes = int_in_range(1, MAX_EPISODES)
seed = int_in_range(0, MAX_SEED)
drone_radius = float_in_range(0.0, 5.0, low_open=True)
goal_radius = float_in_range(0.0, 1000.0, low_open=True)
time_limit = float_in_range(0.0, 3600.0, low_open=True)
scene_names = name_list(scene_family_names)
drift_std = float_in_range(0.0, 10.0)


def add_drift_options(p: argparse.ArgumentParser) -> None:
    """--drift-bias-walk, --drift-scale-std: the drifting velocity estimate's parameters
    (policies.evaluation.odometry.DriftModel; None here means its default)."""
    p.add_argument("--drift-bias-walk", type=drift_std, metavar="SIGMA_B",
                   help=f"drift: random-walk intensity of the velocity bias in m/s/sqrt(s), in [0, 10] "
                        f"(default {BIAS_WALK_STD:g})")
    p.add_argument("--drift-scale-std", type=drift_std, metavar="SIGMA_S",
                   help=f"drift: std of the per-episode velocity scale error, in [0, 10] (default {SCALE_STD:g})")


def wind_std(text) -> tuple:
    """Three comma-separated stds (m/s) of the wind per world axis, each in [0, 1000]."""
    values = float_list(float_in_range(0.0, 1000.0))(text)
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected 3 comma-separated values (x, y, z in m/s), got {len(values)}")
    return tuple(values)


def add_weather_options(p: argparse.ArgumentParser) -> None:
    """--wind-std, --disturbance-std: the air the episodes fly in (the checkpoint's
    training draw where not given; policies.evaluation.evaluate.Weather)."""
    p.add_argument("--wind-std", type=wind_std, metavar="VX,VY,VZ",
                   help="std (m/s) per world axis of the constant wind drawn per episode (default: the "
                        "checkpoint's training draw, the published 1,1,0.2); 0,0,0 with --disturbance-std 0 is "
                        "calm air")
    p.add_argument("--disturbance-std", type=float_in_range(0.0, 1e4), metavar="A",
                   help="std (m/s^2) of the disturbance acceleration process, in [0, 10000] (default: the "
                        "checkpoint's, the published 0.2)")


def weather(args):
    """The Weather of --wind-std / --disturbance-std (the checkpoint's own where not given)."""
    from ..evaluation.evaluate import Weather

    return Weather(wind_std=args.wind_std, disturbance_std=args.disturbance_std)


def drift_model(args):
    """The DriftModel of --drift-bias-walk / --drift-scale-std (defaults where not given)."""
    from ..evaluation.state_estimate import DriftModel

    given = {"bias_walk_std": args.drift_bias_walk, "scale_std": args.drift_scale_std}
    return DriftModel(**{k: v for k, v in given.items() if v is not None})


def scene_file(text: str) -> str:
    """argparse `type=`: an existing JSON scene file."""
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"no scene file {text!r}")
    return text


def add_episode_options(p: argparse.ArgumentParser, seed_default: int = 0) -> None:
    """--seed, --drone-radius, --goal-radius, --time-limit (eval and render)."""
    p.add_argument("--seed", type=seed, default=seed_default, metavar="S",
                   help=f"seed of the scenes, starts and dynamics drawn, integer in [0, {MAX_SEED}]")
    p.add_argument("--drone-radius", type=drone_radius, default=PROTOCOL.collision_radius, metavar="M",
                   help="collision radius (m): an episode fails when the drone's centre comes closer than this "
                        "to an obstacle, in (0, 5]")
    p.add_argument("--goal-radius", type=goal_radius, default=PROTOCOL.goal_radius, metavar="M",
                   help="success radius (m) around the goal, in (0, 1000]")
    p.add_argument("--time-limit", type=time_limit, metavar="S",
                   help="episode time limit in seconds, in (0, 3600] (default 2 x distance / speed + 5)")


def add_parser(sub) -> None:
    p = add_command(sub, "eval", help="success rate and speed of a checkpoint per scene and speed",
                    description="Success rate and speed of a checkpoint per scene family and target speed "
                                "(protocol: docs/evaluation.md).")
    p.add_argument("checkpoint", metavar="CKPT", type=checkpoint_argument,
                   help="a checkpoint file, or the name of a shipped policy (taichi-quad list-pretrained)")
    p.add_argument("--scenes", metavar="NAMES", type=scene_names,
                   help=f"comma-separated scene families, of: {', '.join(scene_family_names())} "
                        "(default: all, unless --scene-file is given)")
    p.add_argument("--scene-file", action="append", metavar="F", type=scene_file,
                   help="a JSON scene file with start and goal (repeatable)")
    p.add_argument("--speeds", type=speeds, metavar="V1,V2",
                   help=f"comma-separated target speeds in m/s, each in (0, {MAX_SPEED:g}] "
                        "(default: 4,7,10,13), for --task swap or swarm-forest 2")
    p.add_argument("--episodes", type=episodes, default=64, metavar="N",
                   help=f"episodes per scene and speed, in [1, {MAX_EPISODES}]")
    add_episode_options(p)
    p.add_argument("--task", choices=("single",) + SWARM_TASKS, default="single",
                   help="single: one drone per scene (--scenes, --scene-file); swap: two sides of three swap "
                        "through one narrow gate; swarm-forest: six drones cross a forest abreast "
                        "(docs/swarms.md; goal radius 1.2 m unless --goal-radius)")
    p.set_defaults(goal_radius=None)
    low, high = SWAP_GATE_SIDE_RANGE
    p.add_argument("--gate-side", type=float_in_range(low, high), metavar="M",
                   help=f"--task swap: side (m) of the gate's square opening, in [{low:g}, {high:g}] (default "
                        f"{SWAP_GATE_SIDE:g}, the narrowest gate of the training scenes)")
    p.add_argument("--swap-reference", choices=SWAP_REFERENCES,
                   help="--task swap: what each drone's target points at: goal (default; a straight line "
                        "through the wall, the policy must find the gate) or gate (the opening's centre until "
                        "the drone is across, then its goal; the drones must share the gate)")
    p.add_argument("--velocity-input", choices=VELOCITY_INPUTS, metavar="{" + ",".join(VELOCITY_INPUTS) + "}",
                   help="the state the policy is fed: true (position and velocity), drift (a drifting VIO-like "
                        "estimate of both), none (odometry-free: no velocity, the target frozen at goal - start); "
                        "default true for a policy trained with velocity input, none without (docs/odometry-free.md)")
    add_drift_options(p)
    add_weather_options(p)
    low, high = WALLS_HALF_WIDTH_LIMITS
    p.add_argument("--wall-half-width", type=float_in_range(low, high), metavar="M",
                   help=f"--scenes walls: every wall exactly 2 M wide, M in [{low:g}, {high:g}] (default: "
                        f"half-widths drawn in [{WALLS_HALF_WIDTH[0]:g}, {WALLS_HALF_WIDTH[1]:g}] m)")
    p.add_argument("--dynamics", choices=DYNAMICS_MODELS, default=None,
                   help="the simulator model the episodes fly in: the paper's point mass or the full quadrotor "
                        "with its flight controller (taichi_quad.rigid) (default: the checkpoint's own)")
    p.add_argument("--json", metavar="OUT", type=writable_file_path, help="write the results as JSON")
    p.add_argument("--plots", metavar="DIR", type=writable_dir_path, help="write figures into DIR")
    add_device(p)
    add_quiet(p)
    p.set_defaults(func=run)


class RowBar:
    """A tqdm bar over the rows (scene, speed) of an evaluation, episodes as postfix;
    a callable for `evaluate(progress=...)`, and a context that closes the bar."""

    def __init__(self, rows: int, episodes: int, plots: bool, quiet: bool, desc: str = "eval"):
        from ..progress import progress_bar

        self.episodes, self.plots = episodes, plots
        self.bar = progress_bar(total=rows, unit="row", desc=desc, disable=quiet, dynamic_ncols=True, file=sys.stderr)

    def __call__(self, row_text: str) -> None:
        self.bar.update(1)
        done = self.bar.n
        self.bar.set_postfix_str(f"{done * self.episodes} episodes; last: {' '.join(row_text.split()[:4])}")
        if self.plots and done == self.bar.total:
            self.bar.set_description("eval (writing plots)")

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> RowBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_evaluation(checkpoint, scenes, scene_files, speeds, episodes, seed, plots_dir, quiet, **kwargs) -> dict:
    """`evaluate` with a progress bar (unless quiet); returns the report."""
    from ..evaluation.evaluate import evaluate

    rows = len(speeds) * (len(scenes) + len(scene_files))
    with RowBar(rows, episodes, bool(plots_dir), quiet) as bar:
        return evaluate(checkpoint, scenes=scenes, scene_files=scene_files, speeds=speeds, episodes=episodes,
                        seed=seed, plots_dir=plots_dir, progress=bar, **kwargs)


def run(args) -> int:
    from ..evaluation.evaluate import DEFAULT_SCENES, DEFAULT_SPEEDS, format_table
    from .checks import overwrite_error, same_path

    if device_refused(args, "eval"):
        return 2
    why = overwrite_error({"--json": args.json, "--plots": args.plots},
                          {"CKPT": args.checkpoint, "--scene-file": args.scene_file})
    if why is None and args.json and args.plots and same_path(args.json, args.plots):
        why = f"--json {args.json} is also --plots; the report needs a file of its own"
    if why:
        print(f"taichi-quad eval: error: {why}", file=sys.stderr)
        return 2
    for flag, value in (("--gate-side", args.gate_side), ("--swap-reference", args.swap_reference)):
        if value is not None and args.task != "swap":
            print(f"taichi-quad eval: error: {flag} applies to --task swap, not {args.task}", file=sys.stderr)
            return 2
    if args.velocity_input != "drift" and (args.drift_bias_walk is not None or args.drift_scale_std is not None):
        print("taichi-quad eval: error: --drift-bias-walk and --drift-scale-std apply to --velocity-input drift",
              file=sys.stderr)
        return 2
    if args.task != "single":
        for flag, value in (("--dynamics", args.dynamics), ("--velocity-input", args.velocity_input),
                            ("--wind-std", args.wind_std), ("--disturbance-std", args.disturbance_std),
                            ("--wall-half-width", args.wall_half_width)):
            if value is not None:
                print(f"taichi-quad eval: error: {flag} applies to --task single, not {args.task}", file=sys.stderr)
                return 2
        return run_swarm(args)
    scenes = list(args.scenes or [])
    if args.scenes is None and not args.scene_file:
        scenes = list(DEFAULT_SCENES)
    radius = {} if args.goal_radius is None else {"goal_radius": args.goal_radius}
    if args.wall_half_width is not None and "walls" not in scenes:
        print("taichi-quad eval: error: --wall-half-width applies to --scenes walls", file=sys.stderr)
        return 2
    walls = {} if args.wall_half_width is None else {"wall_half_width": (args.wall_half_width,) * 2}
    try:
        report = run_evaluation(args.checkpoint, scenes, args.scene_file or [], args.speeds or list(DEFAULT_SPEEDS),
                                args.episodes, args.seed, args.plots, args.quiet, drone_radius=args.drone_radius,
                                time_limit=args.time_limit, velocity_input=args.velocity_input,
                                drift=drift_model(args), dynamics=args.dynamics, weather=weather(args),
                                device=args.device, **radius, **walls)
    except ValueError as exc:
        print(f"taichi-quad eval: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(report))
    print(f"velocity input: {report['velocity_input']}")
    return _write_outputs(report, args)


def _write_outputs(report: dict, args) -> int:
    """Write `--json` and name the `--plots` folder; the exit status."""
    from ..evaluation.evaluate import write_json

    if args.json:
        write_json(report, args.json)
        print(f"wrote {args.json}")
    if args.plots:
        print(f"plots in {args.plots}")
    return 0


def run_swarm(args) -> int:
    """`eval --task swap | swarm-forest`: `policies.evaluation.swarm.evaluate_swarm`."""
    from ..evaluation.swarm import DEFAULT_SWARM_SPEEDS, evaluate_swarm, format_swarm_table

    if args.scenes is not None or args.scene_file:
        print(f"taichi-quad eval: error: --task {args.task} brings its own scenes; drop --scenes/--scene-file",
              file=sys.stderr)
        return 2
    speeds = args.speeds or list(DEFAULT_SWARM_SPEEDS)
    options = {} if args.goal_radius is None else {"goal_radius": args.goal_radius}
    if args.task == "swap":
        given = {"gate_side": args.gate_side, "reference": args.swap_reference}
        options["swap"] = SwapOptions(**{k: v for k, v in given.items() if v is not None})
    try:
        with RowBar(len(speeds), args.episodes, bool(args.plots), args.quiet, desc=f"eval {args.task}") as bar:
            report = evaluate_swarm(args.checkpoint, args.task, speeds=speeds, episodes=args.episodes,
                                    seed=args.seed, drone_radius=args.drone_radius, time_limit=args.time_limit,
                                    plots_dir=args.plots, progress=bar, device=args.device, **options)
    except ValueError as exc:
        print(f"taichi-quad eval: error: {exc}", file=sys.stderr)
        return 2
    print(format_swarm_table(report))
    return _write_outputs(report, args)
