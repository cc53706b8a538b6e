"""Every script in examples/ runs, from a directory outside the repository, on a tiny
budget, and prints what it promises."""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(script, *args, cwd):
    env = dict(os.environ, PYTHONPATH="", OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


EXTRAS = {"stable_baselines3": "gym", "onnxruntime": "deploy"}
"""The optional extra of pyproject.toml that installs each module (`make install` installs
both, so CI runs these tests; a bare `pip install taichi-quad` skips them)."""


def needs(module):
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed: it comes with the optional [{EXTRAS[module]}] extra "
                    f"(pip install 'taichi-quad[{EXTRAS[module]}]'; make install has it)")


def test_every_example_is_tested():
    tested = {"simulator_gradient.py", "custom_loss_bptt.py", "sb3_ppo.py", "export_onnx.py", "custom_scene.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


def test_simulator_gradient_reaches_the_commands(tmp_path):
    out = run("simulator_gradient.py", "--steps", "8", "--iters", "2", cwd=tmp_path)
    grads = [float(line.rsplit(" ", 1)[1]) for line in out.splitlines() if line.startswith("iter")]
    assert len(grads) == 2 and all(g > 0 for g in grads)
    assert "depth image (8, 48, 64)" in out


def test_custom_loss_trains_and_writes_an_evaluable_checkpoint(tmp_path):
    out = run("custom_loss_bptt.py", "--iters", "2", "--batch-size", "4", "--horizon", "12", "--out", "c.pt",
              cwd=tmp_path)
    assert out.count("cruise") == 2
    from policies.checkpoint import load_policy
    policy, cfg = load_policy(str(tmp_path / "c.pt"))
    assert cfg.iters == 2 and cfg.horizon == 12


def test_sb3_ppo_on_the_registered_environment(tmp_path):
    needs("stable_baselines3")
    out = run("sb3_ppo.py", "--timesteps", "128", "--num-envs", "2", "--horizon", "12", cwd=tmp_path)
    assert "trained 128 steps" in out


def test_export_onnx_and_one_onnxruntime_step(tmp_path):
    needs("onnxruntime")
    out = run("export_onnx.py", "--out", "p.onnx", cwd=tmp_path)
    assert (tmp_path / "p.onnx").stat().st_size > 0
    assert "('depth_m', ['batch', 48, 64])" in out and "net acceleration command" in out


def test_custom_scene_is_written_flown_and_evaluated(tmp_path):
    out = run("custom_scene.py", "--episodes", "2", "--speeds", "4", "--out", "s.json", cwd=tmp_path)
    scene = json.loads((tmp_path / "s.json").read_text())
    assert scene["name"] == "my_scene"
    row = next(line for line in out.splitlines() if line.strip().startswith("my_scene"))
    assert row.split()[1] == "4.0" and row.split()[2] == "2"
