"""Taichi runtime: initialised once per process, on the CPU (default) or a CUDA GPU,
computing in float64. It starts on the first kernel call (or the first `arch()` or
`device()`), not at import: importing taichi_quad starts no runtime, so
`taichi_quad.init(arch="cuda")` takes effect whenever it is called before that.

Kernels take torch tensors as `ti.types.ndarray()` without a fixed dtype, so each
kernel is compiled once per tensor dtype and reads/writes float32 or float64 storage
directly (zero-copy). Arithmetic inside the kernels runs in float64
(`default_fp=ti.f64`), so float32 tensors only round on load and store.

The arch: `taichi_quad.init(arch="cuda")`, or `TAICHI_QUAD_ARCH=cuda` in the
environment before the first kernel call (values: cpu, cuda; default cpu). On CUDA the
kernels read and write CUDA torch tensors in place, and every input must be on
`device()`; on the CPU, on the CPU. Switching arch after kernels ran re-initialises
Taichi: kernels recompile on their next call and the fields registered with `on_init`
are rebuilt.

`TAICHI_QUAD_THREADS` sets the CPU thread pool (default: the CPU count, divided by
`LOCAL_WORLD_SIZE` under torchrun so the ranks of one machine share its cores).
`TAICHI_QUAD_DEBUG=1` initialises Taichi in debug mode (bounds-checked array accesses);
the tests run the step's autodiff backward once in such a process.
"""
import contextlib
import functools
import io
import os

import taichi as ti
import torch

ARCHES = ("cpu", "cuda")
ARCH_VARIABLE = "TAICHI_QUAD_ARCH"

_arch: str | None = None
_on_init: list = []


def _cpu_threads() -> int:
    if "TAICHI_QUAD_THREADS" in os.environ:
        return max(1, int(os.environ["TAICHI_QUAD_THREADS"]))
    ranks_here = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return max(1, (os.cpu_count() or 1) // ranks_here)


def _requested_arch(arch: str | None) -> str:
    name = arch if arch is not None else os.environ.get(ARCH_VARIABLE, "cpu")
    name = str(name).strip().lower()
    if name not in ARCHES:
        source = "arch" if arch is not None else ARCH_VARIABLE
        raise ValueError(f"{source} must be one of {', '.join(ARCHES)}, got {name!r}")
    return name


def init(arch: str | None = None) -> None:
    """Initialise Taichi for this process on `arch` ("cpu" or "cuda"; None: the arch
    already running, else `TAICHI_QUAD_ARCH`, else "cpu"). Idempotent for the arch
    already running; another arch re-initialises Taichi. RuntimeError if CUDA is asked
    for and Taichi or torch finds no CUDA device."""
    global _arch
    if arch is None and _arch is not None:
        return
    name = _requested_arch(arch)
    if name == _arch:
        return
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("taichi_quad arch 'cuda' needs a CUDA device visible to torch; "
                           "torch.cuda.is_available() is False")
    if _arch is not None:
        ti.reset()
    with contextlib.redirect_stdout(io.StringIO()):  # ti.init prints its arch banner
        ti.init(
            arch=ti.cuda if name == "cuda" else ti.cpu,
            default_fp=ti.f64,
            log_level=ti.ERROR,
            cpu_max_num_threads=_cpu_threads(),
            debug=os.environ.get("TAICHI_QUAD_DEBUG", "0") == "1",
        )
    if name == "cuda" and ti.lang.impl.current_cfg().arch != ti.cuda:
        ti.reset()
        _arch = None
        raise RuntimeError("taichi_quad arch 'cuda': Taichi found no usable CUDA device "
                           "(its CUDA backend fell back to the CPU)")
    _arch = name
    for build in _on_init:
        build()


def arch() -> str:
    """The arch Taichi runs on ("cpu" or "cuda"), initialising it if needed."""
    init()
    return _arch


def device() -> torch.device:
    """The torch device whose tensors the kernels read and write in place."""
    return torch.device("cuda") if arch() == "cuda" else torch.device("cpu")


def on_init(build) -> None:
    """Call `build()` (it creates Taichi fields) once Taichi runs, and again after every
    re-initialisation: now if Taichi runs already, else when it starts."""
    _on_init.append(build)
    if _arch is not None:
        build()


def _start_on_first_kernel_call() -> None:
    """Make every Taichi kernel launch (a field's `from_torch` and `to_torch` included)
    start the runtime through `init` when it has not started: Taichi itself would
    refuse, and its defaults (float32) are not this package's."""
    kernel = ti.lang.kernel_impl.Kernel
    launch = kernel.__call__

    @functools.wraps(launch)
    def call(self, *args, **kwargs):
        if _arch is None:
            init()
        if _arch == "cuda":
            check_stream()
        return launch(self, *args, **kwargs)

    kernel.__call__ = call


_start_on_first_kernel_call()
_requested_arch(None)  # a TAICHI_QUAD_ARCH that names no arch is refused at import; the runtime starts later


def check_stream(cuda=torch.cuda) -> None:
    """RuntimeError unless torch's current CUDA stream is the default one. Taichi 1.7
    launches its kernels on the legacy default stream, torch's own unless a
    `torch.cuda.stream(...)` block says otherwise: on that one stream the two run in
    program order, with no synchronisation; on another, torch's work would race with
    the kernels reading and writing its tensors. (`cuda`: the module to ask, for tests.)"""
    current = cuda.current_stream()
    if current != cuda.default_stream(current.device):
        raise RuntimeError(f"taichi_quad's kernels run on CUDA's default stream, but torch's current stream is "
                           f"{current}: leave the torch.cuda.stream(...) block before calling the simulator "
                           f"(or synchronise the streams yourself)")


def check_device(name: str, x: torch.Tensor) -> None:
    """ValueError unless tensor `x` is on `device()`."""
    want = device()
    if x.device.type != want.type:
        raise ValueError(f"{name} must be on {want.type} (taichi_quad runs on {arch()}), got device {x.device}")
