"""`taichi-quad export`: one policy step of a checkpoint as an ONNX or TorchScript file."""
from __future__ import annotations

import sys


def add_parser(sub) -> None:
    from ..export import FORMATS, MATCH_TOLERANCE
    from .checks import non_negative_int, writable_file_path

    p = sub.add_parser("export", help="write one policy step of a checkpoint as ONNX or TorchScript")
    p.add_argument("checkpoint", metavar="CKPT",
                   help="a checkpoint file, or the name of a shipped policy (taichi-quad list-pretrained)")
    p.add_argument("--format", choices=FORMATS, required=True)
    p.add_argument("--out", metavar="FILE", required=True, type=writable_file_path)
    p.add_argument("--raw-depth", action="store_true",
                   help="take the 64x48 depth image in metres (normalisation and 4x4 max-pool inside the model)")
    p.add_argument("--check-steps", type=non_negative_int, default=40, metavar="N",
                   help=f"compare the file with PyTorch on N steps recorded from a rollout "
                        f"(fails above {MATCH_TOLERANCE:g}; 0 = skip)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..checkpoint import load_policy
    from ..export import MATCH_TOLERANCE, export_policy, max_difference, record_steps

    try:
        policy, cfg = load_policy(args.checkpoint)
        export_policy(policy, args.format, args.out, raw_depth=args.raw_depth)
        print(f"wrote {args.out}")
        if args.check_steps:
            recorded = record_steps(policy, cfg, steps=args.check_steps)
            diff = max_difference(policy, args.out, args.format, recorded, args.raw_depth)
            print(f"max |{args.format} - pytorch| over {recorded.state.shape[0]} recorded steps: {diff:.2e}")
            if diff > MATCH_TOLERANCE:
                print(f"taichi-quad export: error: the exported step differs from PyTorch by {diff:.2e} "
                      f"(> {MATCH_TOLERANCE:g})", file=sys.stderr)
                return 1
    except ValueError as exc:
        print(f"taichi-quad export: error: {exc}", file=sys.stderr)
        return 2
    return 0
