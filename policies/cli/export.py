"""`taichi-quad export`: one policy step of a checkpoint as an ONNX or TorchScript file."""
from __future__ import annotations

import sys

MAX_CHECK_STEPS = 1000
"""The export check replays at most this many recorded steps (a rollout of that length)."""
OTHER_FORMATS_SUFFIXES = {"onnx": (".pt", ".pth", ".ts", ".torchscript"), "torchscript": (".onnx",)}
"""--out suffixes that name the other format: `--format torchscript --out policy.onnx`
would write a file that every ONNX reader rejects."""


def add_parser(sub) -> None:
    from ..deploy.export import FORMATS, MATCH_TOLERANCE
    from .checks import int_in_range, writable_file_path

    p = sub.add_parser("export", help="write one policy step of a checkpoint as ONNX or TorchScript")
    p.add_argument("checkpoint", metavar="CKPT",
                   help="a checkpoint file, or the name of a shipped policy (taichi-quad list-pretrained)")
    p.add_argument("--format", choices=FORMATS, required=True)
    p.add_argument("--out", metavar="FILE", required=True, type=writable_file_path)
    p.add_argument("--raw-depth", action="store_true",
                   help="take the 64x48 depth image in metres (normalisation and 4x4 max-pool inside the model)")
    p.add_argument("--check-steps", type=int_in_range(0, MAX_CHECK_STEPS), default=40, metavar="N",
                   help=f"compare the file with PyTorch on N steps recorded from a rollout, in [0, "
                        f"{MAX_CHECK_STEPS}] (fails above {MATCH_TOLERANCE:g}; 0 = skip)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Export to a temporary file beside `--out`, check it, and only then move it into
    place: a failed or interrupted export leaves no partial file and never replaces a
    good one."""
    import os

    from ..checkpoint import is_ppo, load_checkpoint, load_policy
    from ..deploy.export import MATCH_TOLERANCE, export_policy, max_difference, record_steps
    from ..shipped import resolve_checkpoint

    def fail(message: str, status: int) -> int:
        print(f"taichi-quad export: error: {message}", file=sys.stderr)
        return status

    partial = None
    try:
        source = resolve_checkpoint(args.checkpoint)
        if os.path.realpath(source) == os.path.realpath(args.out):
            return fail(f"--out {args.out} is the checkpoint being exported; choose another file", 2)
        suffix = os.path.splitext(args.out)[1].lower()
        if suffix in OTHER_FORMATS_SUFFIXES[args.format]:
            return fail(f"--out {args.out} ends in {suffix}, the suffix of the other format, but --format is "
                        f"{args.format}; choose a matching name", 2)
        if is_ppo(load_checkpoint(source)):
            return fail(f"{args.checkpoint} is a PPO actor's checkpoint; export takes a CRNN policy's "
                        f"(a BPTT run's or a shipped policy)", 2)
        policy, cfg = load_policy(source)
        folder, name = os.path.split(os.path.abspath(args.out))
        partial = os.path.join(folder, f".{name}.partial-{os.getpid()}")
        export_policy(policy, args.format, partial, raw_depth=args.raw_depth)
        if args.check_steps:
            recorded = record_steps(policy, cfg, steps=args.check_steps)
            diff = max_difference(policy, partial, args.format, recorded, args.raw_depth)
            print(f"max |{args.format} - pytorch| over {recorded.state.shape[0]} recorded steps: {diff:.2e}")
            if not diff <= MATCH_TOLERANCE:  # NaN fails too
                return fail(f"the exported step differs from PyTorch by {diff:.2e} (> {MATCH_TOLERANCE:g}); "
                            f"{args.out} was not written", 1)
        os.replace(partial, args.out)
        partial = None
        print(f"wrote {args.out}")
    except ValueError as exc:
        return fail(str(exc), 2)
    except OSError as exc:
        return fail(f"cannot write {args.out}: {exc.strerror or exc}; nothing was written", 4)
    except KeyboardInterrupt:
        return fail("interrupted; nothing was written", 130)
    finally:
        if partial is not None and os.path.exists(partial):
            os.remove(partial)
    return 0
