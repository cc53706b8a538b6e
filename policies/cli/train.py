"""`taichi-quad train`: train the CRNN policy by BPTT through the simulator."""
from __future__ import annotations

import sys

from ..bptt.config import preset
from ..checkpoint import load_checkpoint
from .options import add_command, add_config_options, add_preset_option, apply_config_options


def add_parser(sub) -> None:
    p = add_command(sub, "train", help="train the CRNN policy by BPTT through the simulator")
    add_preset_option(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--resume", metavar="CKPT", help="continue from a checkpoint (its config)")
    p.add_argument("--stop-at", type=int, metavar="ITER",
                   help="end this run after ITER iterations (resume it later)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..bptt.trainer import TrainingDiverged, train

    try:
        cfg = load_checkpoint(args.resume)["config"] if args.resume else preset(args.preset)
        cfg = apply_config_options(cfg, args)
    except ValueError as exc:
        print(f"taichi-quad train: error: {exc}", file=sys.stderr)
        return 2
    try:
        metrics = train(cfg, args.out, resume=args.resume, progress=not args.no_progress, stop_at=args.stop_at)
    except TrainingDiverged as exc:
        print(f"taichi-quad train: stopped: {exc}; the last good checkpoint is kept in {args.out}",
              file=sys.stderr)
        return 3
    if metrics:
        print(f"done: iteration {metrics['iter']}, loss {metrics['loss']:.4f}, "
              f"success {metrics['success']:.2f}, avg speed {metrics['avg_speed']:.2f} m/s; "
              f"checkpoint in {args.out}/checkpoint.pt")
    return 0
