"""Run folders: the rules that keep a training's `--out` folder trustworthy.

- A run holds a lock on its folder (`run.lock`: an `flock` on the file, which also
  records pid, host and start time). A second run on the same folder is refused with a
  message naming the holder. The kernel drops the lock when its process dies, so the lock
  of a killed run is taken over (`kill -9` included); where `flock` is unavailable the
  recorded pid is checked instead.
- A folder that holds a run (`checkpoint.pt`, `metrics.jsonl` or `config.json`) is only
  trained into again with `resume` (from that folder's own checkpoint) or `force`
  (which discards the old run's files first).
- Temporary files of writes that were killed halfway are removed when a run starts.
- `metrics.jsonl` is cut back to the resumed iteration; a torn final line (a write cut
  off by a kill or a full disk) is dropped.

Also here, for the outputs of every command: `atomic_write_text`, `atomic_output` (a file
written under a temporary name and renamed into place when complete) and `atomic_folder`
(a folder's files staged and moved into place together).
"""
from __future__ import annotations

import contextlib
import datetime
import errno
import glob
import json
import os
import shutil
import socket

LOCK_NAME = "run.lock"
RUN_FILES = ("checkpoint.pt", "metrics.jsonl", "config.json")
"""Files whose presence means a folder holds a run."""
TEMP_PATTERNS = ("checkpoint.pt.tmp.*", "*.tmp.*")

try:
    import fcntl
except ImportError:  # pragma: no cover - not on Linux
    fcntl = None


class RunFolderError(ValueError):
    """The run folder cannot be used as asked (held by another run, holds a run, ...)."""


class OutputWriteError(OSError):
    """A file of the run could not be written (full disk, I/O error); its message says
    which file and that the previous checkpoint is kept."""


def write_error_message(path: str, exc: OSError, kept: str = "") -> str:
    why = "no space left on device (the disk is full)" if exc.errno == errno.ENOSPC else (
        exc.strerror or str(exc))
    return f"cannot write {path}: {why}" + (f"; {kept}" if kept else "")


def append_metrics(path: str, metrics: dict, kept) -> None:
    """Append one iteration's `metrics` to metrics.jsonl at `path`. A failed write (a full
    disk) raises OutputWriteError naming the file and `kept()`, what became of the last
    checkpoint (asked only then)."""
    try:
        with open(path, "a") as f:
            f.write(json.dumps(metrics) + "\n")
    except OSError as exc:
        raise OutputWriteError(exc.errno, write_error_message(path, exc, kept())) from None


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_holder(path: str) -> dict:
    try:
        with open(path) as f:
            info = json.loads(f.read() or "{}")
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}


def describe_holder(info: dict) -> str:
    if not info:
        return "an unknown process"
    return (f"pid {info.get('pid', '?')} on host {info.get('host', '?')}, "
            f"started {info.get('started', '?')}")


class RunLock:
    """The lock of one run on its folder; `release()` (or `with`) gives it back."""

    def __init__(self, folder: str):
        self.folder = folder
        self.path = os.path.join(folder, LOCK_NAME)
        self.fd: int | None = None
        self.took_over: dict | None = None

    def acquire(self) -> RunLock:
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            previous = _read_holder(self.path)
            locked = self._try_flock(fd, previous)
            if not locked:
                os.close(fd)
                raise RunFolderError(
                    f"run folder {self.folder} is in use by another run ({describe_holder(previous)}); "
                    f"wait for it to end or choose another --out")
            # The file may have been removed (released) between open and flock: retry.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            if previous.get("pid") and previous.get("pid") != os.getpid():
                self.took_over = previous
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(me) + "\n").encode(), 0)
            self.fd = fd
            return self
        raise RunFolderError(f"run folder {self.folder}: could not take its lock {self.path}")

    @staticmethod
    def _try_flock(fd: int, previous: dict) -> bool:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                return False
            except OSError as exc:
                if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                    raise
        # No flock here (some network file systems): trust the recorded pid on this host.
        pid, host = previous.get("pid"), previous.get("host")
        if not isinstance(pid, int) or pid == os.getpid():
            return True
        if host not in (None, socket.gethostname()):
            return False  # another machine's run: cannot tell whether it lives
        return not _pid_alive(pid)

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.remove(self.path)
        with contextlib.suppress(OSError):
            os.close(self.fd)  # closing drops the flock
        self.fd = None

    def __enter__(self) -> RunLock:
        return self.acquire() if self.fd is None else self

    def __exit__(self, *exc) -> None:
        self.release()


def holds_run(folder: str) -> list[str]:
    """The run files in `folder` (empty when it holds no run)."""
    return [name for name in RUN_FILES if os.path.exists(os.path.join(folder, name))]


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def prepare(folder: str, resume: str | None, force: bool) -> RunLock:
    """Lock `folder` (creating it) for a run and apply the run-folder rules; returns the
    held lock. Raises RunFolderError (nothing touched) when the run must not start."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise RunFolderError(f"--out {folder} exists and is not a folder")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(f"cannot create the run folder {folder}: {exc.strerror or exc}") from None
    lock = RunLock(folder).acquire()
    try:
        existing = holds_run(folder)
        own_checkpoint = os.path.join(folder, "checkpoint.pt")
        if existing and not force:
            if not resume:
                raise RunFolderError(
                    f"run folder {folder} already holds a run ({', '.join(existing)}); "
                    f"continue it with --resume {own_checkpoint}, or pass --force to discard it, "
                    f"or choose another --out")
            if os.path.exists(own_checkpoint) and not _same_file(resume, own_checkpoint):
                raise RunFolderError(
                    f"run folder {folder} holds another run's checkpoint; resume from "
                    f"{own_checkpoint}, pass --force to replace that run, or choose another --out")
        remove_temporaries(folder)
        if force and existing and not (resume and _same_file(resume, own_checkpoint)):
            discard_run(folder)
    except BaseException:
        lock.release()
        raise
    return lock


def remove_temporaries(folder: str) -> list[str]:
    """Delete the temporary files that killed writes left behind (the caller holds the
    lock, so no live write owns them)."""
    removed = []
    for pattern in TEMP_PATTERNS:
        for path in glob.glob(os.path.join(glob.escape(folder), pattern)):
            if os.path.isfile(path) and os.path.basename(path) != LOCK_NAME:
                with contextlib.suppress(OSError):
                    os.remove(path)
                    removed.append(path)
    return removed


def discard_run(folder: str) -> None:
    """`--force`: remove the previous run's files (checkpoint, metrics, config, events)."""
    for name in RUN_FILES:
        with contextlib.suppress(FileNotFoundError):
            os.remove(os.path.join(folder, name))
    shutil.rmtree(os.path.join(folder, "tb"), ignore_errors=True)


def atomic_write_text(path: str, text: str) -> None:
    """Write `text` to `path` through a temporary file and `os.replace`; on failure the
    old file is untouched and the temporary removed (OSError propagates)."""
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def trim_metrics(path: str, before_iter: int) -> int:
    """Keep the lines of metrics.jsonl with iter < `before_iter`; a torn (unparsable)
    final line is dropped. Returns the number of lines kept. A corrupt line elsewhere
    raises RunFolderError naming it (nothing changed)."""
    if not os.path.exists(path):
        return 0
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise RunFolderError(f"cannot read {path}: {exc.strerror or exc}") from None
    lines = raw.split(b"\n")
    kept = []
    nonempty = [i for i, line in enumerate(lines) if line.strip()]
    for i in nonempty:
        try:
            row = json.loads(lines[i].decode("utf-8"))
            it = row["iter"]
            if not isinstance(it, int):
                raise TypeError("iter")
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            if i == nonempty[-1]:
                break  # a torn last line: cut off by a kill or a full disk
            raise RunFolderError(f"{path} line {i + 1} is corrupt; fix or remove that line, or "
                                 f"start a new run") from None
        if it < before_iter:
            kept.append(lines[i].decode("utf-8") + "\n")
    atomic_write_text(path, "".join(kept))
    return len(kept)


RUN_RECORD = "run"
"""Key of `config.json`'s record of how the run was started (`run_record`); the
config's readers (`--config FILE`) skip it."""


def git_commit(folder: str | None = None) -> str | None:
    """The commit checked out where this package lies (None outside a git work tree or
    without git)."""
    import subprocess

    folder = folder or os.path.dirname(os.path.abspath(__file__))
    try:
        result = subprocess.run(["git", "-C", folder, "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = result.stdout.strip()
    return commit if result.returncode == 0 and commit else None


def run_record(preset: str | None, previous: dict | None = None) -> dict:
    """`{"preset", "version", "git_commit"}` of a run: the preset it started from (None:
    a checkpoint or a config file; a resumed run keeps its folder's earlier preset), the
    package version and the git commit when there is one."""
    from taichi_quad import __version__

    if preset is None and previous:
        preset = previous.get("preset")
    return {"preset": preset, "version": __version__, "git_commit": git_commit()}


def write_config(out_dir: str, config: dict, preset: str | None = None) -> None:
    """Write `out_dir/config.json`: the run's config (`to_dict()`) and its `run_record`."""
    path = os.path.join(out_dir, "config.json")
    previous = None
    try:
        with open(path) as f:
            previous = json.load(f).get(RUN_RECORD)
    except (OSError, ValueError, AttributeError):
        pass
    atomic_write_text(path, json.dumps({**config, RUN_RECORD: run_record(preset, previous)}, indent=2))


def partial_path(path: str) -> str:
    """The temporary name under which the file `path` is written before it is renamed into
    place: hidden, in the same folder (so that the rename is atomic), with the same suffix
    (matplotlib and ffmpeg choose the format by it)."""
    folder, name = os.path.split(os.path.abspath(path))
    stem, suffix = os.path.splitext(name)
    return os.path.join(folder, f".{stem}.partial-{os.getpid()}{suffix}")


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str):
    """`with atomic_output(path) as tmp:` write the file at `tmp`; when the block ends
    without an exception the file, which must exist and not be empty, is renamed to `path`;
    otherwise (an error, Ctrl-C, SIGTERM) it is removed. A failed or interrupted write
    leaves no partial file and never replaces a good one."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = partial_path(path)
    try:
        yield tmp
        if not os.path.isfile(tmp) or os.path.getsize(tmp) == 0:
            raise OSError(errno.EIO, "the writer produced no data", path)
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


@contextlib.contextmanager
def atomic_folder(path: str):
    """`with atomic_folder(path) as stage:` write the files of the output folder `path`
    into the folder `stage`; when the block ends without an exception they are moved into
    `path` (a new folder appears whole, by one rename; an existing one receives each file
    by a rename and keeps its other files), otherwise `stage` is removed. An interrupted
    or failed command leaves no partial folder and replaces no file of an existing one."""
    full = os.path.abspath(path)
    existing = os.path.isdir(full)
    if existing:
        stage = os.path.join(full, f".staging-{os.getpid()}")
    else:
        parent, name = os.path.split(full)
        os.makedirs(parent, exist_ok=True)
        stage = os.path.join(parent, f".{name}.partial-{os.getpid()}")
    shutil.rmtree(stage, ignore_errors=True)
    os.mkdir(stage)
    try:
        yield stage
        if existing:
            for name in sorted(os.listdir(stage)):
                os.replace(os.path.join(stage, name), os.path.join(full, name))
            os.rmdir(stage)
        else:
            os.rename(stage, full)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
