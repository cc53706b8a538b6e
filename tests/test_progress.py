"""Progress in a log: plain lines, at most one per LOG_INTERVAL_S plus the last, never a
carriage return; tqdm's bar on a terminal; nothing with --quiet."""
import io
import os
import subprocess
import sys

from policies import progress


class FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def test_a_log_gets_plain_lines_without_carriage_returns():
    log = io.StringIO()
    for _ in progress.progress_bar(range(500), file=log, desc="train"):
        pass
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert 1 <= len(lines) <= 2  # 500 fast iterations: the first redraw and the last, not one per iteration
    assert "500/500" in lines[-1] and lines[-1].startswith("train")


def test_lines_are_at_most_one_per_interval(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 5.0)
    log = io.StringIO()
    monkeypatch.setattr("tqdm.std.time", lambda: clock[0])
    bar = progress.progress_bar(total=100, file=log)
    for _ in range(100):
        clock[0] += 1.0  # one iteration a second: 100 s in all
        bar.update(1)
    bar.close()
    lines = log.getvalue().splitlines()
    assert 15 <= len(lines) <= 23  # about one per 5 s, plus the first and the last


def test_a_terminal_gets_the_tqdm_bar():
    tty = FakeTerminal()
    for _ in progress.progress_bar(range(3), file=tty, mininterval=0):
        pass
    assert "\r" in tty.getvalue()


def test_quiet_writes_nothing():
    log = io.StringIO()
    for _ in progress.progress_bar(range(3), file=log, disable=True):
        pass
    assert log.getvalue() == ""


def test_train_into_a_log_file_writes_no_carriage_return(tmp_path):
    log = tmp_path / "train.log"
    with open(log, "w") as f:
        result = subprocess.run([sys.executable, "-m", "policies.cli.main", "train", "--preset", "tiny",
                                 "--out", str(tmp_path / "run")], stdout=f, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONPATH=""), timeout=600)
    text = log.read_text()
    assert result.returncode == 0, text
    assert "\r" not in text and "4/4" in text
