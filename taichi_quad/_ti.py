"""Taichi runtime: initialised once per process, on the CPU, computing in float64.

Kernels take torch tensors as `ti.types.ndarray()` without a fixed dtype, so each
kernel is compiled once per tensor dtype and reads/writes float32 or float64 storage
directly (zero-copy). Arithmetic inside the kernels runs in float64
(`default_fp=ti.f64`), so float32 tensors only round on load and store.

`TAICHI_QUAD_DEBUG=1` initialises Taichi in debug mode (bounds-checked array accesses);
the tests run the step's autodiff backward once in such a process.
"""
import contextlib
import io
import os

import taichi as ti

_initialised = False


def init() -> None:
    """Initialise Taichi once for this process (idempotent)."""
    global _initialised
    if _initialised:
        return
    threads = int(os.environ.get("TAICHI_QUAD_THREADS", os.cpu_count() or 1))
    with contextlib.redirect_stdout(io.StringIO()):  # ti.init prints its arch banner
        ti.init(
            arch=ti.cpu,
            default_fp=ti.f64,
            log_level=ti.ERROR,
            cpu_max_num_threads=max(1, threads),
            debug=os.environ.get("TAICHI_QUAD_DEBUG", "0") == "1",
        )
    _initialised = True
