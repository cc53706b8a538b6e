"""Small argparse `type=` validators and output-path checks for every command.

Each validator takes the option's text and returns the parsed value or raises
`argparse.ArgumentTypeError` whose message states the allowed range; argparse then
prints one line, `taichi-quad CMD: error: argument --NAME: MESSAGE`, and exits 2.

    p.add_argument("--episodes", type=positive_int)
    p.add_argument("--goal-radius", type=positive_float)
    p.add_argument("--json", type=writable_file_path)
    p.add_argument("--speeds", type=float_list(positive_float))

`output_path_error(path)` / `output_dir_error(path)` return a one-line reason why a
file / folder cannot be written there (None when it can), leaving nothing behind;
`overwrite_error(outputs, inputs)` why an output would replace an input.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import tempfile
from collections.abc import Callable

__all__ = [
    "positive_int", "non_negative_int", "int_at_least", "int_in_range", "seed",
    "positive_float", "non_negative_float", "finite_float", "float_in_range",
    "fraction", "probability", "float_list", "int_list", "name_list",
    "writable_file_path", "writable_dir_path", "output_path_error", "output_dir_error",
    "same_path", "overwrite_error", "MAX_SEED",
]

from ..seeds import MAX_SEED  # noqa: E402 - the one bound, re-exported for the options


def _int(text) -> int:
    if isinstance(text, bool):
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
    if isinstance(text, int):
        return text
    s = str(text).strip()
    try:
        return int(s)
    except ValueError:
        pass
    # "1e3" or "10.0" are integers written as floats: accept only when exact.
    try:
        x = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if math.isfinite(x) and x == int(x) and abs(x) < 2**53:
        return int(x)
    raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")


def _float(text) -> float:
    if isinstance(text, bool):
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}")
    try:
        x = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return x


# -- integers ------------------------------------------------------------------------------
def int_in_range(low: int | None = None, high: int | None = None) -> Callable[[str], int]:
    """An integer in [low, high] (either bound may be None = open)."""
    def check(text) -> int:
        n = _int(text)
        if low is not None and high is not None and not low <= n <= high:
            raise argparse.ArgumentTypeError(f"must be an integer in [{low}, {high}], got {n}")
        if low is not None and n < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {n}")
        if high is not None and n > high:
            raise argparse.ArgumentTypeError(f"must be <= {high}, got {n}")
        return n
    check.__name__ = "integer"
    return check


def int_at_least(low: int) -> Callable[[str], int]:
    return int_in_range(low, None)


def positive_int(text) -> int:
    """An integer >= 1."""
    return int_in_range(1, None)(text)


def non_negative_int(text) -> int:
    """An integer >= 0."""
    return int_in_range(0, None)(text)


def seed(text) -> int:
    """A random seed: an integer in [0, MAX_SEED] (2**40, `policies.seeds`)."""
    return int_in_range(0, MAX_SEED)(text)


# -- floats ----------------------------------------------------------------------------------
def float_in_range(low: float | None = None, high: float | None = None, *,
                   low_open: bool = False, high_open: bool = False) -> Callable[[str], float]:
    """A finite number in the interval from low to high; `*_open` excludes the bound."""
    def describe() -> str:
        if low is not None and high is not None:
            return f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        if low is not None:
            return f"{'>' if low_open else '>='} {low:g}"
        if high is not None:
            return f"{'<' if high_open else '<='} {high:g}"
        return "finite"

    def check(text) -> float:
        x = _float(text)
        ok = True
        if low is not None:
            ok &= x > low if low_open else x >= low
        if high is not None:
            ok &= x < high if high_open else x <= high
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {describe()}, got {text}")
        return x
    check.__name__ = "number"
    return check


def finite_float(text) -> float:
    """Any finite number."""
    return _float(text)


def positive_float(text) -> float:
    """A finite number > 0."""
    return float_in_range(0.0, None, low_open=True)(text)


def non_negative_float(text) -> float:
    """A finite number >= 0."""
    return float_in_range(0.0, None)(text)


def fraction(text) -> float:
    """A number in (0, 1] (a share of something that must not be empty)."""
    return float_in_range(0.0, 1.0, low_open=True)(text)


def probability(text) -> float:
    """A number in [0, 1]."""
    return float_in_range(0.0, 1.0)(text)


# -- lists -----------------------------------------------------------------------------------
def float_list(item: Callable = finite_float, min_items: int = 1, unique: bool = False) -> Callable[[str], list]:
    """A comma-separated list whose every entry passes `item` ("4,7,10"); `unique`: no
    value twice (each would be a row of its own, the same row twice)."""
    def check(text) -> list:
        parts = [s.strip() for s in str(text).split(",")]
        if any(p == "" for p in parts) and str(text).strip() != "":
            parts = [p for p in parts if p]
        if len(parts) < min_items:
            raise argparse.ArgumentTypeError(
                f"expected at least {min_items} comma-separated value(s), got {text!r}")
        out = []
        for p in parts:
            try:
                out.append(item(p))
            except argparse.ArgumentTypeError as exc:
                raise argparse.ArgumentTypeError(f"entry {p!r}: {exc}") from None
        twice = sorted({x for x in out if out.count(x) > 1})
        if unique and twice:
            raise argparse.ArgumentTypeError(f"{', '.join(f'{x:g}' for x in twice)} given more than once")
        return out
    check.__name__ = "list"
    return check


def int_list(item: Callable = positive_int, min_items: int = 1, unique: bool = False) -> Callable[[str], list]:
    return float_list(item, min_items, unique)


def name_list(allowed, min_items: int = 1) -> Callable[[str], list]:
    """A comma-separated list of names, each one of `allowed` (a collection or a
    zero-argument callable returning one)."""
    def check(text) -> list:
        names = [s.strip() for s in str(text).split(",") if s.strip()]
        if len(names) < min_items:
            raise argparse.ArgumentTypeError(f"expected at least {min_items} name(s), got {text!r}")
        known = list(allowed() if callable(allowed) else allowed)
        unknown = [n for n in names if n not in known]
        if unknown:
            raise argparse.ArgumentTypeError(
                f"unknown name(s) {', '.join(unknown)}; choose from {', '.join(known)}")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise argparse.ArgumentTypeError(f"{', '.join(twice)} given more than once")
        return names
    check.__name__ = "names"
    return check


# -- output paths ----------------------------------------------------------------------------
def _nearest_existing(path: str) -> str:
    p = os.path.abspath(path)
    while not os.path.exists(p):
        parent = os.path.dirname(p)
        if parent == p:
            break
        p = parent
    return p


def _creation_error(folder: str, path: str) -> str | None:
    """Why no file can be created in the existing `folder` on the way to `path` (None when
    one can): creates and removes an empty hidden file there, since permission bits do not
    tell for root, a read-only mount or a folder such as /proc."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".taichi-quad-probe-", dir=folder)
    except OSError as exc:
        return f"cannot create {path}: {folder}: {exc.strerror or exc}"
    os.close(fd)
    with contextlib.suppress(OSError):
        os.remove(probe)
    return None


def output_dir_error(path: str) -> str | None:
    """Why a folder cannot be created/written at `path` (None when it can). Leaves
    nothing behind: checks the path itself or its nearest existing ancestor (with a file
    created there and removed)."""
    if not isinstance(path, str) or not path.strip():
        return "the path is empty"
    if "\0" in path:
        return "the path contains a NUL character"
    full = os.path.abspath(path)
    if os.path.exists(full):
        if not os.path.isdir(full):
            return f"{path} exists and is not a folder"
        if not os.access(full, os.W_OK | os.X_OK):
            return f"{path} is not writable"
        return _creation_error(full, path)
    base = _nearest_existing(full)
    if not os.path.isdir(base):
        return f"{base} is a file, so {path} cannot be created"
    if not os.access(base, os.W_OK | os.X_OK):
        return f"{path} cannot be created: {base} is not writable"
    return _creation_error(base, path)


def output_path_error(path: str) -> str | None:
    """Why a file cannot be written at `path` (None when it can). Leaves nothing behind.
    Outputs are written to a temporary file beside `path` and renamed, so its folder must
    take a new file even when `path` exists."""
    if not isinstance(path, str) or not path.strip():
        return "the path is empty"
    if "\0" in path:
        return "the path contains a NUL character"
    full = os.path.abspath(path)
    if path.endswith(os.sep) or os.path.isdir(full):
        return f"{path} is a folder, expected a file name"
    if os.path.exists(full) and not os.access(full, os.W_OK):
        return f"{path} exists and is not writable"
    parent = os.path.dirname(full)
    if os.path.exists(parent):
        if not os.path.isdir(parent):
            return f"{parent} is not a folder"
        if not os.access(parent, os.W_OK | os.X_OK):
            return f"cannot create {path}: {parent} is not writable"
        return _creation_error(parent, path)
    return output_dir_error(parent)


def same_path(a: str, b: str) -> bool:
    """Whether the paths `a` and `b` name the same file (links resolved; either may not
    exist yet)."""
    try:
        if os.path.samefile(a, b):
            return True
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def _paths(value) -> list:
    return [p for p in (value if isinstance(value, (list, tuple)) else [value]) if p]


def overwrite_error(outputs: dict, inputs: dict) -> str | None:
    """Why an output would replace an input ({option: path or list of paths} each; None
    when none would): `eval X.pt --json X.pt` would write its report over the checkpoint."""
    for out_name, out_paths in outputs.items():
        for in_name, in_paths in inputs.items():
            for out_path in _paths(out_paths):
                for in_path in _paths(in_paths):
                    if same_path(out_path, in_path):
                        return (f"{out_name} would write {out_path}, which is {in_name}; an output must not "
                                f"replace an input")
    return None


def writable_file_path(text) -> str:
    """argparse type: a file path that can be written (checked now, created later)."""
    why = output_path_error(text)
    if why:
        raise argparse.ArgumentTypeError(f"cannot write there: {why}")
    return text


def writable_dir_path(text) -> str:
    """argparse type: a folder path that exists writable or can be created."""
    why = output_dir_error(text)
    if why:
        raise argparse.ArgumentTypeError(f"cannot write there: {why}")
    return text
