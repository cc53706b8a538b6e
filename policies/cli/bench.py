"""`taichi-quad bench`: run the project's benchmarks (`policies.benchmarks`), print one
line per number and write them all as one flat JSON object (`--json`)."""
from __future__ import annotations

import json
import os
import sys

from .. import runfolder


def add_parser(sub) -> None:
    from ..benchmarks import BENCHMARKS, CUDA_BENCHMARKS
    from .checks import name_list, writable_file_path
    from .options import add_command, add_quiet

    bench = add_command(sub, "bench", help="run the project's benchmarks and print one row each")
    bench.add_argument("--json", metavar="OUT", type=writable_file_path, help="write all rows as one flat JSON object")
    bench.add_argument("--only", metavar="NAMES", type=name_list(BENCHMARKS),
                       help=f"comma-separated subset of: {', '.join(BENCHMARKS)} (default: all)")
    bench.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                       help="where the simulator's kernels run: cuda runs the step, render and scaling "
                            f"benchmarks on the GPU (default with it: {', '.join(CUDA_BENCHMARKS)})")
    add_quiet(bench)
    bench.set_defaults(func=run)


def run(args) -> int:
    try:
        run_bench(json_out=args.json, only=args.only, quiet=args.quiet, device=args.device)
    except (RuntimeError, ValueError) as exc:
        print(f"taichi-quad bench: {exc}", file=sys.stderr)
        return 2
    return 0


def run_bench(json_out: str | None = None, only=None, quiet: bool = True, device: str = "cpu") -> dict:
    """Run the benchmarks named in `only` (`policies.benchmarks.benchmark_names`), one
    printed line per number; a tqdm bar over the benchmarks unless quiet. `device="cuda"`
    re-initialises taichi_quad on the GPU (RuntimeError without one; ValueError for a
    benchmark that runs on the CPU only)."""
    from ..benchmarks import BENCHMARKS, benchmark_names, machine_rows
    from ..device import use_device
    from ..progress import progress_bar

    names = benchmark_names(only, device)
    use_device(device)
    rows = machine_rows(device)
    bar = progress_bar(names, unit="benchmark", desc="bench", disable=quiet, dynamic_ncols=True)
    for name in bar:
        bar.set_postfix_str(name)
        result = BENCHMARKS[name]()
        for key, value in result.items():
            bar.write(f"{key:32s} {value:12.4f}")
        rows.update(result)
    bar.close()
    if json_out:
        os.makedirs(os.path.dirname(os.path.abspath(json_out)), exist_ok=True)
        runfolder.atomic_write_text(json_out, json.dumps(rows, indent=2))
    return rows
