"""The README: at most 400 lines, its self-contained Python snippets (the simulator,
Gymnasium, Stable-Baselines3) run from a directory outside the repository, and every
relative link it holds points at a file of the repository."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
MAX_LINES = 400


def section(title: str) -> str:
    start = README.index(f"## {title}\n")
    end = README.find("\n## ", start + 1)
    return README[start:end if end > 0 else None]


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, re.S)


def run_python(code: str, cwd):
    env = dict(os.environ, PYTHONPATH="", OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


def test_readme_is_at_most_400_lines():
    assert len(README.splitlines()) <= MAX_LINES


def test_readme_keeps_the_two_commands():
    assert "make demo" in README and "make test" in README


def test_relative_links_point_at_files():
    for target in re.findall(r"\]\(([^)#]+)\)", README):
        if not target.startswith(("http://", "https://")):
            assert (ROOT / target).exists(), target


def test_the_simulator_snippet_runs_outside_the_repository(tmp_path):
    (code,) = python_blocks(section("The simulator in Python"))
    run_python(code + "\nassert depth.shape == (8, 48, 64) and u.grad is not None\n", tmp_path)


def test_the_gymnasium_snippets_run_outside_the_repository(tmp_path):
    pytest.importorskip("stable_baselines3")
    make, sb3 = python_blocks(section("Gymnasium"))
    sb3 = sb3.replace("total_timesteps=4096", "total_timesteps=64").replace(
        'num_envs=8)))', 'num_envs=8, horizon=12), seed=0), n_steps=8, batch_size=64)')
    out = run_python(make + sb3 + "\nprint(frame.shape, obs['state'].shape, model.num_timesteps)\n", tmp_path)
    assert "(240, 320, 3) (8, 10) 64" in out
