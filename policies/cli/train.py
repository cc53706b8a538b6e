"""`taichi-quad train`: train the CRNN policy by BPTT through the simulator."""
from __future__ import annotations

import signal
import sys
import threading

from ..checkpoint import load_checkpoint
from ..config import preset
from .checks import positive_int, writable_dir_path
from .options import add_command, add_config_options, add_device, add_preset_option, apply_config_options, run_preset


def add_parser(sub) -> None:
    p = add_command(sub, "train", help="train the CRNN policy by BPTT through the simulator")
    add_preset_option(p)
    p.add_argument("--out", required=True, metavar="DIR", type=writable_dir_path,
                   help="run folder (checkpoint.pt, metrics.jsonl, config.json, tb/); locked while the "
                        "run lasts; one that holds a run needs --resume or --force")
    p.add_argument("--resume", metavar="CKPT",
                   help="continue from a run's checkpoint file (its config); a shipped policy holds no "
                        "optimiser state: start from one with --init-from NAME")
    p.add_argument("--force", action="store_true",
                   help="train into a folder that holds another run, discarding that run's files")
    p.add_argument("--stop-at", type=positive_int, metavar="ITER",
                   help="end this run after ITER iterations (resume it later); between the "
                        "checkpoint's iteration and --iters")
    p.add_argument("--no-progress", "--quiet", action="store_true", help="no progress bar (or log lines)")
    p.add_argument("--algo", choices=("bptt", "ppo"), default="bptt",
                   help="bptt (default) or ppo: the PPO baseline on the same simulator (policies/cli/ppo.py)")
    add_device(p)
    add_config_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Exit statuses: 0 done, 2 bad input or a refused run folder, 3 divergence,
    4 an output could not be written (full disk), 130 SIGINT, 143 SIGTERM."""
    previous = signal.signal(signal.SIGTERM, _terminate) if _main_thread() else None
    try:
        return _run(args)
    except KeyboardInterrupt:
        return _fail("stopped by SIGINT before training began; nothing was written", 128 + signal.SIGINT)
    except _Terminated:
        return _fail("stopped by SIGTERM before training began; nothing was written", 128 + signal.SIGTERM)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run(args) -> int:
    from ..bptt.trainer import train
    from ..runfolder import OutputWriteError
    from ..runloop import TrainingDiverged, TrainingInterrupted

    if args.algo == "ppo":
        from .ppo import run_ppo
        return run_ppo(args, _fail)
    if args.resume and getattr(args, "cfg_init_from", None):
        return _fail("error: --init-from starts a new run from other weights; a run continued with --resume keeps "
                     "its own (drop one of them)", 2)
    try:
        cfg = load_checkpoint(args.resume, for_resume=True)["config"] if args.resume else preset(args.preset)
        cfg = apply_config_options(cfg, args)
    except ValueError as exc:
        return _fail(f"error: {exc}", 2)
    try:
        metrics = train(cfg, args.out, resume=args.resume, progress=not args.no_progress,
                        stop_at=args.stop_at, force=args.force, preset=run_preset(args), device=args.device)
    except TrainingDiverged as exc:
        return _fail(f"diverged: {exc}", 3)
    except TrainingInterrupted as exc:
        return _fail(str(exc), exc.exit_status)
    except OutputWriteError as exc:
        return _fail(f"error: {exc.strerror or exc}", 4)
    except ValueError as exc:  # run folder refused, checkpoint does not fit, --stop-at out of range
        return _fail(f"error: {exc}", 2)
    except OSError as exc:
        return _fail(f"error: {exc.filename or args.out}: {exc.strerror or exc}", 4)
    if metrics:
        print(f"done: iteration {metrics['iter']}, loss {metrics['loss']:.4f}, "
              f"success {metrics['success']:.2f}, avg speed {metrics['avg_speed']:.2f} m/s; "
              f"checkpoint in {args.out}/checkpoint.pt")
    else:
        end = cfg.iters if args.stop_at is None else args.stop_at
        print(f"done: nothing to train (the checkpoint is already at iteration {end}); "
              f"checkpoint in {args.out}/checkpoint.pt")
    return 0


class _Terminated(BaseException):
    """SIGTERM before the training loop takes the signals; a BaseException, as
    `main.Terminated` is."""


def _terminate(signum, frame):
    raise _Terminated()


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _fail(message: str, status: int) -> int:
    print(f"taichi-quad train: {' '.join(message.split())}", file=sys.stderr, flush=True)
    return status
