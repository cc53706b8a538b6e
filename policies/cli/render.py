"""`taichi-quad render`: a video of one episode (first-person view, the policy's input,
a top-down map, speed and clearance); see `policies.evaluation.video`."""
from __future__ import annotations

import argparse
import os
import sys

from taichi_quad import scene_family_names
from taichi_quad.config import DYNAMICS_MODELS

from .checks import int_in_range, overwrite_error, writable_file_path
from .evaluate import MAX_SPEED, add_episode_options, speed
from .options import add_command, add_device, add_quiet
from .pretrained import checkpoint_argument

MAX_DRONES = 16
IMAGE_LIMITS = (32, 1920)


def video_path(text: str) -> str:
    """argparse `type=` of --out: a writable .mp4 or .gif path (.mp4 needs imageio-ffmpeg)."""
    from ..evaluation.video import VIDEO_SUFFIXES, mp4_available

    suffix = os.path.splitext(text)[1].lower()
    if suffix not in VIDEO_SUFFIXES:
        raise argparse.ArgumentTypeError(f"must end in .mp4 or .gif, got {text!r}")
    if suffix == ".mp4" and not mp4_available():
        raise argparse.ArgumentTypeError("an .mp4 needs imageio-ffmpeg (pip install 'taichi-quad[video]'); "
                                         "a .gif needs nothing more")
    return writable_file_path(text)


def scene_argument(text: str) -> str:
    """argparse `type=` of --scene: a family name or a JSON scene file."""
    if text in scene_family_names() or os.path.isfile(text):
        return text
    raise argparse.ArgumentTypeError(f"{text!r} is neither a scene family ({', '.join(scene_family_names())}) "
                                     "nor a scene file")


def even_size(low: int, high: int):
    check = int_in_range(low, high)

    def even(text):
        n = check(text)
        if n % 2:
            raise argparse.ArgumentTypeError(f"must be even (video frames), got {n}")
        return n
    even.__name__ = "integer"
    return even


def add_parser(sub) -> None:
    p = add_command(sub, "render", help="a video of one episode: first-person view, policy input, map",
                    description="Fly one episode and write it as a video (.mp4 or .gif): the first-person view "
                                "rendered by the Taichi ray caster, the 16x12 input the policy saw, a top-down "
                                "map with the path so far, speed and clearance, time from the episode's dt.")
    p.add_argument("checkpoint", metavar="CKPT", type=checkpoint_argument,
                   help="a checkpoint file, or the name of a shipped policy (taichi-quad list-pretrained)")
    p.add_argument("--scene", type=scene_argument, default="forest", metavar="NAME|FILE",
                   help=f"scene family ({', '.join(scene_family_names())}) or a JSON scene file with start and goal")
    p.add_argument("--speed", type=speed, default=7.0, metavar="V",
                   help=f"target speed in m/s, in (0, {MAX_SPEED:g}]")
    add_episode_options(p)
    p.add_argument("--out", type=video_path, default="flight.mp4", metavar="FILE",
                   help="the video, .mp4 (needs imageio-ffmpeg) or .gif")
    p.add_argument("--drones", type=int_in_range(1, MAX_DRONES), default=1, metavar="N",
                   help=f"drones flown in the same scene from nearby starts, each its own colour, in [1, {MAX_DRONES}]")
    p.add_argument("--width", type=even_size(*IMAGE_LIMITS), default=320, metavar="PX",
                   help=f"first-person view width in pixels, even, in [{IMAGE_LIMITS[0]}, {IMAGE_LIMITS[1]}]")
    p.add_argument("--height", type=even_size(IMAGE_LIMITS[0] * 3 // 4, IMAGE_LIMITS[1]), default=240, metavar="PX",
                   help="first-person view height in pixels, even, in [24, 1920]")
    p.add_argument("--dynamics", choices=DYNAMICS_MODELS, default=None,
                   help="the simulator model to fly in: the point mass or the full quadrotor (default: the "
                        "checkpoint's own)")
    add_device(p)
    add_quiet(p)
    p.set_defaults(func=run)


def episode_starts(name_or_file: str, drones: int, speed: float, seed: int):
    """(scene of batch 1, start [N, 3], goal [N, 3], scene name) of the episode: the
    family's first scene for `seed` (or the file's), drone 0 from its start, the others
    from starts perturbed by up to about 1 m sideways."""
    import torch

    from taichi_quad import load_scene, scene_family

    if name_or_file in scene_family_names():
        g = torch.Generator().manual_seed(seed)
        scene, start, goal, _ = scene_family(name_or_file, 1, g, max_speed=speed)
        name = name_or_file
    else:
        scene = load_scene(name_or_file)
        if scene.start is None or scene.goal is None:
            raise ValueError(f"scene file {name_or_file!r} needs 'start' and 'goal'")
        scene = scene.to(torch.float32)
        start, goal = scene.start.float().reshape(1, 3), scene.goal.float().reshape(1, 3)
        name = scene.name or os.path.splitext(os.path.basename(name_or_file))[0]
    g = torch.Generator().manual_seed(seed + 1)
    offsets = torch.randn(drones, 3, generator=g) * torch.tensor([0.0, 0.5, 0.2])
    offsets[0] = 0
    start = (start[:1] + offsets).contiguous()
    goal = goal[:1].expand(drones, 3).contiguous()
    return scene.index(0) if scene.batch_size > 1 else scene, start, goal, name


def run(args) -> int:
    from ..checkpoint import load_policy
    from ..device import use_device
    from ..evaluation.evaluate import check_episodes
    from ..evaluation.video import fly, write_video
    from ..progress import progress_bar

    why = overwrite_error({"--out": args.out}, {"CKPT": args.checkpoint, "--scene": args.scene})
    if why:
        print(f"taichi-quad render: error: {why}", file=sys.stderr)
        return 2
    try:
        device = use_device(args.device)
        policy, cfg = load_policy(args.checkpoint)
        policy = policy.to(device)
        if args.dynamics is not None:
            cfg = cfg.replace(sim=cfg.sim.replace(dynamics=args.dynamics))
        scene, start, goal, name = episode_starts(args.scene, args.drones, args.speed, args.seed)
        check_episodes(name, scene, start, goal, args.drone_radius, args.goal_radius, unit="drone")
        if not args.quiet:
            print(f"flying {args.drones} drone(s) in {name} at {args.speed:g} m/s ...", file=sys.stderr, flush=True)
        flight = fly(policy, cfg, scene, start, goal, args.speed, args.seed, args.drone_radius, args.goal_radius,
                     args.time_limit, args.width, args.height)
        bar = progress_bar(total=flight.frames, unit="frame", desc=f"writing {args.out}", disable=args.quiet,
                   dynamic_ncols=True, file=sys.stderr)
        write_video(args.out, flight, cfg.sim.dt, progress=lambda: bar.update(1))
        bar.close()
    except ValueError as exc:
        print(f"taichi-quad render: error: {exc}", file=sys.stderr)
        return 2
    b = flight.view
    outcome = "reached the goal" if flight.success[b] else "collided" if flight.collision[b] else "timed out"
    end = int(flight.end_step[b])
    print(f"{name} at {args.speed:g} m/s, seed {args.seed}: drone {b} {outcome} after "
          f"{flight.time[min(end, flight.frames - 1), b]:.2f} s; {flight.frames} frames "
          f"({flight.fpv.shape[2]}x{flight.fpv.shape[1]} first-person view) in {args.out}")
    return 0
