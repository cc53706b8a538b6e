"""Run folders (policies/runfolder.py): one run per folder, a folder that holds a run is
only trained into again on purpose, and the metrics log survives kills and full disks."""
import errno
import json
import os
from pathlib import Path

import pytest

from policies import runfolder as R


def holding_a_run(folder):
    folder.mkdir()
    for name in R.RUN_FILES:
        (folder / name).write_text(name)
    (folder / "tb").mkdir()
    (folder / "notes.txt").write_text("mine")
    return folder


def test_a_held_folder_is_refused_naming_the_holder_until_its_lock_is_released(tmp_path):
    with R.RunLock(str(tmp_path)):
        with pytest.raises(R.RunFolderError, match=f"in use by another run \\(pid {os.getpid()} on host"):
            R.RunLock(str(tmp_path)).acquire()
    assert not (tmp_path / R.LOCK_NAME).exists()
    R.RunLock(str(tmp_path)).acquire().release()


def test_a_folder_holding_a_run_needs_resume_or_force_and_force_discards_only_the_runs_files(tmp_path):
    folder = holding_a_run(tmp_path / "run")
    with pytest.raises(R.RunFolderError, match="already holds a run .*--resume .*--force"):
        R.prepare(str(folder), resume=None, force=False)
    assert sorted(os.listdir(folder)) == sorted([*R.RUN_FILES, "tb", "notes.txt"])
    R.prepare(str(folder), resume=None, force=True).release()
    assert sorted(os.listdir(folder)) == ["notes.txt"]


def test_resume_takes_the_folders_own_checkpoint_only(tmp_path):
    folder = holding_a_run(tmp_path / "run")
    other = tmp_path / "other.pt"
    other.write_text("another run's")
    with pytest.raises(R.RunFolderError, match="holds another run's checkpoint"):
        R.prepare(str(folder), resume=str(other), force=False)
    lock = R.prepare(str(folder), resume=str(folder / "checkpoint.pt"), force=True)   # force keeps what resumes
    lock.release()
    assert (folder / "checkpoint.pt").read_text() == "checkpoint.pt"


def test_killed_writes_temporaries_are_removed_when_a_run_starts(tmp_path):
    (tmp_path / "checkpoint.pt.tmp.4242").write_text("half")
    (tmp_path / "config.json.tmp.17").write_text("half")
    (tmp_path / "keep.json").write_text("{}")
    R.prepare(str(tmp_path), resume=None, force=False).release()
    assert os.listdir(tmp_path) == ["keep.json"]


def test_metrics_are_cut_back_to_the_resumed_iteration_and_a_torn_last_line_is_dropped(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps({"iter": i, "loss": 1.0}) + "\n" for i in range(4)) + '{"iter": 4, "lo')
    assert R.trim_metrics(str(path), 3) == 3
    assert [json.loads(line)["iter"] for line in path.read_text().splitlines()] == [0, 1, 2]


def test_a_corrupt_line_before_the_last_is_refused_and_the_log_left_as_it_was(tmp_path):
    path = tmp_path / "metrics.jsonl"
    text = '{"iter": 0}\nnot json\n{"iter": 2}\n'
    path.write_text(text)
    with pytest.raises(R.RunFolderError, match="line 2 is corrupt"):
        R.trim_metrics(str(path), 1)
    assert path.read_text() == text


def test_an_atomic_write_that_fails_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "config.json"
    path.write_text("old")

    def no_replace(src, dst):
        raise OSError(errno.EIO, "I/O error")

    monkeypatch.setattr(R.os, "replace", no_replace)
    with pytest.raises(OSError):
        R.atomic_write_text(str(path), "new")
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["config.json"]


def test_a_metrics_line_that_cannot_be_written_says_so_and_what_is_kept(tmp_path):
    with pytest.raises(R.OutputWriteError, match="cannot write .*metrics.jsonl: .*; the checkpoint is kept"):
        R.append_metrics(str(tmp_path / "missing" / "metrics.jsonl"), {"iter": 0}, lambda: "the checkpoint is kept")
    assert "the disk is full" in R.write_error_message("m.jsonl", OSError(errno.ENOSPC, "No space left on device"))


# -- outputs of every command: whole or absent ---------------------------------------------------
@pytest.mark.parametrize("failure", [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()])
def test_a_failed_atomic_output_leaves_no_partial_file_and_keeps_the_good_one(tmp_path, failure):
    good = tmp_path / "flight.gif"
    good.write_bytes(b"good video")
    with pytest.raises(type(failure)):
        with R.atomic_output(str(good)) as tmp:
            assert tmp.endswith(".gif") and os.path.dirname(tmp) == str(tmp_path)
            with open(tmp, "wb") as f:
                f.write(b"half a vid")
            raise failure
    assert good.read_bytes() == b"good video" and os.listdir(tmp_path) == ["flight.gif"]
    with pytest.raises(OSError, match="no data"):  # a writer that wrote nothing replaces nothing
        with R.atomic_output(str(good)):
            pass
    assert good.read_bytes() == b"good video" and os.listdir(tmp_path) == ["flight.gif"]
    with R.atomic_output(str(good)) as tmp:
        with open(tmp, "wb") as f:
            f.write(b"new video")
    assert good.read_bytes() == b"new video" and os.listdir(tmp_path) == ["flight.gif"]


def test_an_atomic_folder_appears_whole_or_not_at_all_and_an_existing_one_keeps_its_other_files(tmp_path):
    new = tmp_path / "plots"
    with pytest.raises(KeyboardInterrupt):
        with R.atomic_folder(str(new)) as stage:
            (Path(stage) / "a.png").write_bytes(b"a")
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == []
    with R.atomic_folder(str(new)) as stage:
        assert not new.exists()
        (Path(stage) / "a.png").write_bytes(b"a")
    assert sorted(os.listdir(new)) == ["a.png"] and os.listdir(tmp_path) == ["plots"]
    (new / "notes.txt").write_text("mine")
    with pytest.raises(OSError):
        with R.atomic_folder(str(new)) as stage:
            (Path(stage) / "a.png").write_bytes(b"half")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert (new / "a.png").read_bytes() == b"a" and sorted(os.listdir(new)) == ["a.png", "notes.txt"]
    with R.atomic_folder(str(new)) as stage:
        (Path(stage) / "a.png").write_bytes(b"A")
        (Path(stage) / "b.png").write_bytes(b"B")
    assert sorted(os.listdir(new)) == ["a.png", "b.png", "notes.txt"] and (new / "a.png").read_bytes() == b"A"
