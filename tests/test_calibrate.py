"""Calibration from flight logs: logs synthesised by QuadEnv with known parameters and
measurement noise are fitted back; the gradient fit's parameter gradient is Taichi's
autodiff, checked against the torch twin."""
import json

import pytest
import torch

from policies.cli.main import main
from policies.deploy import calibrate as cal
from taichi_quad import SimConfig
from taichi_quad import dynamics as dyn

from conftest import random_state_and_params
from reference.dynamics import reference_step

FIT_TOLERANCE = 0.05
"""Relative error allowed on theta_1, theta_2, lambda and on the thrust error s - 1."""


def relative_errors(parameters: dict, truth: dict) -> dict:
    errors = {n: abs(parameters[n] - truth[n]) / truth[n] for n in cal.PARAMETERS[:3]}
    errors["thrust_error"] = abs(parameters["thrust_scale"] - truth["thrust_scale"]) / abs(truth["thrust_scale"] - 1)
    return errors


@pytest.fixture(scope="module")
def synthetic():
    sim = SimConfig(thrust_error_std=cal.EXAMPLE_THRUST_ERROR_STD)
    return cal.synthesize_log(sim, duration_s=30.0, velocity_noise_std=cal.EXAMPLE_VELOCITY_NOISE_STD, seed=5)


def test_parameter_gradient_of_the_taichi_step_equals_the_twins():
    state, action, params = random_state_and_params(6, seed=4)
    grad_out = torch.randn(6, dyn.STATE_DIM, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    leaves = [x.clone().requires_grad_(True) for x in (state, action, params)]
    out = cal.StepWithParameterGradient.apply(*leaves)
    assert torch.equal(out, dyn.dynamics_step(state, action, params))
    out.backward(grad_out)
    twin = [x.clone().requires_grad_(True) for x in (state, action, params)]
    reference_step(*twin).backward(grad_out)
    for ours, theirs in zip(leaves, twin, strict=True):
        assert torch.allclose(ours.grad, theirs.grad, rtol=1e-10, atol=1e-10)


def test_simulating_the_log_with_the_true_parameters_leaves_only_the_measurement_noise(synthetic):
    log, truth = synthetic
    theta = torch.tensor([[truth[n] for n in cal.PARAMETERS]], dtype=torch.float64)
    rmse = float(cal.velocity_mse(log, cal.simulate(log, theta))[0].sqrt())
    noise_rmse = 3 ** 0.5 * cal.EXAMPLE_VELOCITY_NOISE_STD
    assert abs(rmse - noise_rmse) < 0.1 * noise_rmse


def test_gradient_fit_gets_within_5_percent_in_fewer_simulator_runs_than_the_grid(synthetic):
    log, truth = synthetic
    grad = cal.gradient_fit(log)
    errors = relative_errors(grad.parameters, truth)
    assert max(errors.values()) < FIT_TOLERANCE, errors
    grid = cal.grid_search(log)
    worst = lambda h: max(relative_errors(h, truth).values())
    grid_runs = cal.runs_to_reach(grid, worst, FIT_TOLERANCE)
    gradient_runs = cal.runs_to_reach(grad, worst, FIT_TOLERANCE)
    assert grid_runs is not None and gradient_runs < grid_runs, (gradient_runs, grid_runs)


def test_log_file_round_trip_and_the_net_acceleration_form(synthetic, tmp_path):
    log, _ = synthetic
    path = tmp_path / "log.csv"
    cal.write_log(str(path), log)
    back = cal.read_log(str(path))
    for name in ("t", "thrust", "velocity", "R"):
        assert torch.allclose(getattr(back, name), getattr(log, name), atol=1e-7), name
    text = path.read_text().splitlines()
    rows = [line.split(",") for line in text[1:]]
    acc = [",".join([r[0], r[1], r[2], repr(float(r[3]) - 9.80665), *r[4:]]) for r in rows]
    (tmp_path / "acc.csv").write_text("\n".join([text[0].replace("thrust_", "acc_")] + acc) + "\n")
    assert torch.allclose(cal.read_log(str(tmp_path / "acc.csv")).thrust, back.thrust, atol=1e-9)


@pytest.mark.parametrize("edit, message", [
    (lambda lines: [lines[0].replace("vel_z", "speed_z")] + lines[1:], "lacks the column(s) vel_z"),
    (lambda lines: [lines[0].replace("thrust_", "force_")] + lines[1:], "needs the command as columns"),
    (lambda lines: lines[:1] + [lines[2], lines[1]] + lines[3:], "time does not increase at line 3"),
    (lambda lines: lines[:1] + [lines[1].rsplit(",", 4)[0] + ",2,0,0,0"] + lines[2:], "line 2 is not a unit"),
    (lambda lines: lines[:1] + [lines[1].replace(lines[1].split(",")[4], "fast", 1)] + lines[2:], "not a number"),
    (lambda lines: lines[:5], "calibration needs at least"),
    (lambda lines: lines[:1] + [",".join(lines[1].split(",")[:4] + ["500"] + lines[1].split(",")[5:])] + lines[2:],
     "line 2 holds a velocity beyond 100 m/s"),
    (lambda lines: lines[:1] + [",".join(lines[1].split(",")[:3] + ["1e4"] + lines[1].split(",")[4:])] + lines[2:],
     "line 2 holds a command beyond 200 m/s"),
])
def test_a_bad_log_is_rejected_with_its_problem_named(tmp_path, edit, message):
    lines = open(cal.EXAMPLE_LOG).read().splitlines()
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(edit(lines)) + "\n")
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        cal.read_log(str(path))


def test_committed_example_log_is_the_simulators_synthesis(tmp_path):
    truth = cal.make_example_log(str(tmp_path / "log.csv"), str(tmp_path / "truth.json"))
    assert (tmp_path / "log.csv").read_text() == open(cal.EXAMPLE_LOG).read()
    assert json.load(open(cal.EXAMPLE_TRUTH))["parameters"] == truth


def test_cli_writes_the_sim_config_snippet_and_the_figure(tmp_path, capsys):
    out = tmp_path / "cal"
    assert main(["calibrate", cal.EXAMPLE_LOG, "--out", str(out), "--grid-points", "3", "--grid-levels", "1",
                 "--max-runs", "8"]) == 0
    report = json.load(open(out / "calibration.json"))
    assert set(report["sim_config"]) == {"drag_quadratic", "drag_linear", "latency_lambda"}
    SimConfig(**report["sim_config"])
    assert report["fits"]["grid"]["runs"] == 3 ** 4 and report["fits"]["gradient"]["runs"] <= 8
    assert (out / "velocity_fit.png").stat().st_size > 10_000
    assert main(["calibrate", str(tmp_path / "none.csv"), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_fit_that_is_not_finite_writes_no_calibration(tmp_path, monkeypatch):
    real = cal.gradient_fit

    def broken(*args, **kwargs):
        fit = real(*args, **kwargs)
        return cal.Fit(fit.method, fit.parameters, float("nan"), fit.runs, fit.history)

    monkeypatch.setattr(cal, "gradient_fit", broken)
    with pytest.raises(ValueError, match="gradient fit .* is not finite"):
        cal.calibrate(cal.EXAMPLE_LOG, str(tmp_path / "cal"), grid_points=2, grid_levels=1, max_runs=2)
    assert not (tmp_path / "cal" / "calibration.json").exists()
