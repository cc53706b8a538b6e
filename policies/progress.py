"""Progress bars that suit where they are written: tqdm's bar on a terminal; plain lines
in a log (stderr redirected to a file or a pipe), at most one every `LOG_INTERVAL_S`
seconds plus the last, never a carriage return. `taichi-quad ... > log 2>&1` so writes
one readable line per few seconds instead of one line of a bar redrawn at every
iteration. `--quiet` still disables them (`disable=`).
"""
from __future__ import annotations

import sys

LOG_INTERVAL_S = 5.0
"""Least time (s) between two progress lines in a log."""
LOG_WIDTH = 100
"""Width of a progress line in a log (tqdm's `ncols`)."""


def is_terminal(stream) -> bool:
    """Whether `stream` is an interactive terminal."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


class LineWriter:
    """A file for tqdm that turns each redraw of the bar into one line: carriage returns
    dropped, blank redraws (tqdm clearing its line) skipped, each line ended with a newline."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip()
        if line:
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(iterable=None, *, file=None, **kwargs):
    """`tqdm(iterable, **kwargs)` on `file` (default stderr) if it is a terminal, else the
    same bar written as plain lines (`LineWriter`), at most every `LOG_INTERVAL_S` s."""
    from tqdm import tqdm

    stream = sys.stderr if file is None else file
    if is_terminal(stream):
        return tqdm(iterable, file=stream, **kwargs)
    kwargs.pop("dynamic_ncols", None)
    kwargs["mininterval"] = max(kwargs.get("mininterval", 0.0), LOG_INTERVAL_S)
    kwargs["maxinterval"] = max(kwargs.get("maxinterval", 0.0), kwargs["mininterval"])
    kwargs.setdefault("ncols", LOG_WIDTH)
    return tqdm(iterable, file=LineWriter(stream), **kwargs)
