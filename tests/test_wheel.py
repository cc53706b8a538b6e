"""The wheel: at most 10 MB, the current shipped policies with their model cards and
evaluations, the scenes and the calibration example; no training log, comparison run or
superseded policy; a short package description and an SPDX license. Builds the wheel
from a copy of the source tree (a few seconds)."""
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from policies.cli.pretrained import card_of, card_status
from policies.shipped import shipped_names

ROOT = Path(__file__).resolve().parents[1]
MAX_WHEEL_BYTES = 10 * 1000 * 1000


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    pytest.importorskip("setuptools", minversion="77")
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "DESCRIPTION.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for package in ("taichi_quad", "policies"):
        shutil.copytree(ROOT / package, src / package, ignore=ignore)
    out = tmp_path_factory.mktemp("dist")
    result = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                             "-w", str(out), str(src)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    (path,) = out.glob("taichi_quad-*.whl")
    return path


@pytest.mark.slow
def test_wheel_is_small_and_holds_no_training_log(wheel):
    assert wheel.stat().st_size <= MAX_WHEEL_BYTES
    names = zipfile.ZipFile(wheel).namelist()
    assert not [n for n in names if n.endswith(".jsonl") or "compare" in n.split("/")[-1] and "pretrained" in n]
    assert not [n for n in names if "compare_run" in n or "compare_quick" in n or "/plots/" in n]


@pytest.mark.slow
def test_wheel_ships_the_current_policies_their_cards_and_evaluations(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in shipped_names():
        superseded = card_status(card_of(name)).startswith("superseded")
        for suffix in (".pt", ".md"):
            assert (f"policies/pretrained/{name}{suffix}" in names) != superseded, (name, suffix)
    assert "policies/pretrained/eval.json" in names and "policies/pretrained/no_odom.eval.json" in names
    assert any(n.startswith("taichi_quad/scenes/") and n.endswith(".json") for n in names)
    assert "policies/deploy/calibration/example_log.csv" in names
    assert "policies/gym_task.py" in names and "taichi_quad/_sb3.py" in names


@pytest.mark.slow
def test_wheel_metadata_is_short_with_an_spdx_license(wheel):
    archive = zipfile.ZipFile(wheel)
    (metadata,) = [n for n in archive.namelist() if n.endswith(".dist-info/METADATA")]
    text = archive.read(metadata).decode()
    assert "License-Expression: MIT" in text
    description = text.split("\n\n", 1)[1]
    assert len(description) < 3000 and "taichi_quad/Flight-v0" in description
