"""Start-up: importing the packages starts no Taichi runtime; it starts on the first
kernel call, so `taichi_quad.init` chooses the arch whenever it comes before that."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_importing_the_packages_starts_no_taichi_runtime_and_the_first_kernel_call_starts_it_in_float64():
    done = python(
        "import taichi, taichi_quad, policies, policies.cli.main, policies.bptt.trainer, policies.evaluation.evaluate\n"
        "from taichi_quad import _ti\n"
        "assert _ti._arch is None, _ti._arch\n"
        "assert taichi.lang.impl.get_runtime().prog is None\n"
        "import torch\n"
        "from taichi_quad import Scene, obstacle_distance\n"
        "sphere = Scene.create(spheres=[[3.0, 0.0, 0.0, 1.0]])\n"
        "d = obstacle_distance(sphere, torch.zeros(1, 1, 3, dtype=torch.float64))\n"
        "assert _ti._arch == 'cpu', _ti._arch\n"
        "assert taichi.lang.impl.current_cfg().default_fp == taichi.f64\n"
        "assert abs(d.item() - 2.0) < 1e-12, d.item()\n"
        "print('ok')\n")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_init_after_import_chooses_the_arch_and_an_unknown_arch_is_refused():
    done = python(
        "import taichi_quad\n"
        "from taichi_quad import _ti\n"
        "try:\n"
        "    taichi_quad.init(arch='tpu')\n"
        "except ValueError as exc:\n"
        "    print('refused:', exc)\n"
        "taichi_quad.init(arch='cpu')\n"
        "assert _ti._arch == 'cpu'\n")
    assert done.returncode == 0, done.stderr
    assert "refused: arch must be one of cpu, cuda" in done.stdout


@pytest.mark.slow
def test_help_prints_no_taichi_start_up_line():
    done = subprocess.run([sys.executable, "-m", "policies.cli.main", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "usage: taichi-quad" in done.stdout
    assert "[Taichi]" not in done.stdout + done.stderr
