"""What the policy is fed (policies/evaluation/state_estimate.py and odometry.py): the drifting estimate's
statistics, odometry-free flight seeing neither position nor velocity, the mode checks,
and the Fig. 5 comparison's outputs (`taichi-quad odometry-compare`)."""
import json
import math

import pytest
import torch

from policies.checkpoint import load_policy, save_checkpoint
from policies.cli.main import main
from policies.config import preset
from policies.evaluation.evaluate import Weather, evaluate_batch, policy_observer
from policies.evaluation.odometry import compare_odometry, reached_behind
from policies.evaluation.state_estimate import DriftingOdometry, DriftModel, drift_generator, resolve_velocity_input
from policies.network import policy_for
from policies.rollout import Observer
from taichi_quad import QuadEnv, Scene, camera_rotation, render_depth


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Untrained tiny policies: with velocity input, and odometry-free (the preset's settings)."""
    folder = tmp_path_factory.mktemp("odometry")
    paths = {}
    for name, use_velocity in (("odometry", True), ("no_odometry", False)):
        torch.manual_seed(1)
        cfg = preset("tiny").replace(use_velocity=use_velocity, yaw_drift=not use_velocity)
        paths[name] = str(folder / f"{name}.pt")
        save_checkpoint(paths[name], cfg, policy_for(cfg))
    return paths


def fly_observer(model, batch, steps, dt, seed, v):
    odometry = DriftingOdometry(model, batch, dt, drift_generator(seed))
    p = torch.zeros(batch, 3)
    fed = [odometry(p, v, k) for k in range(steps)]
    return odometry, fed


# -- the drift model ----------------------------------------------------------------------------
def test_bias_random_walk_variance_grows_linearly_in_time():
    sigma_b, dt, B, T = 0.3, 0.1, 4000, 40
    odometry, fed = fly_observer(DriftModel(bias_walk_std=sigma_b, scale_std=0.0), B, T, dt, 0, torch.zeros(B, 3))
    bias = odometry.errors().double()                                  # v = 0: the error is the bias
    assert torch.equal(bias[0], torch.zeros(B, 3))                      # beta_0 = 0
    for k in (5, 10, 20, 39):
        expected = sigma_b ** 2 * k * dt                                # Var(beta_k) = sigma_b^2 k dt
        assert bias[k].var().item() == pytest.approx(expected, rel=0.06), k
        assert abs(bias[k].mean().item()) < 4 * math.sqrt(expected / (3 * B))
    increments = bias[1:] - bias[:-1]                                   # independent increments
    corr = torch.corrcoef(torch.stack([increments[3].flatten(), increments[4].flatten()]))[0, 1]
    assert abs(corr.item()) < 0.05
    # The fed position integrates the velocity error: e_k = sum_{j<k} (v^_j - v_j) dt.
    position_error = torch.stack([p for p, _ in fed]).double()
    assert torch.allclose(position_error[1:], torch.cumsum(bias[:-1], dim=0) * dt, atol=1e-5)


def test_scale_error_is_one_normal_draw_per_episode():
    sigma_s, B = 0.2, 20000
    v = torch.tensor([1.0, -2.0, 3.0]).expand(B, 3)
    odometry, fed = fly_observer(DriftModel(bias_walk_std=0.0, scale_std=sigma_s), B, 3, 0.1, 5, v)
    scale = (fed[2][1] / v - 1).double()                               # v^ = (1 + s) v
    assert torch.allclose(scale, scale[:, :1].expand(B, 3), atol=1e-5)  # one s for all axes and steps
    assert torch.allclose(fed[0][1], fed[2][1])
    s = scale[:, 0]
    assert s.std().item() == pytest.approx(sigma_s, rel=0.03)
    assert abs(s.mean().item()) < 4 * sigma_s / math.sqrt(B)
    within_one_sigma = (s.abs() < sigma_s).double().mean().item()
    assert within_one_sigma == pytest.approx(math.erf(1 / math.sqrt(2)), abs=0.015)  # normal: 68.3%


def test_drift_is_deterministic_per_seed():
    model, B, v = DriftModel(), 16, torch.randn(16, 3, generator=torch.Generator().manual_seed(0))
    a = fly_observer(model, B, 20, 1 / 15, 7, v)[0].errors()
    b = fly_observer(model, B, 20, 1 / 15, 7, v)[0].errors()
    c = fly_observer(model, B, 20, 1 / 15, 8, v)[0].errors()
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_drift_model_rejects_negative_parameters():
    with pytest.raises(ValueError, match="bias_walk_std"):
        DriftModel(bias_walk_std=-0.1)
    with pytest.raises(ValueError, match="scale_std"):
        DriftModel(scale_std=float("nan"))


# -- flying with each input ---------------------------------------------------------------------
def test_drift_without_noise_flies_exactly_the_true_state(checkpoints):
    from taichi_quad import scene_family

    policy, cfg = load_policy(checkpoints["odometry"])
    scene, start, goal, _ = scene_family("forest", 3, torch.Generator().manual_seed(2), max_speed=7.0)
    args = (policy, cfg, scene, start, goal, 7.0, 3, 0.15, 5.0, 1.0)
    fed = lambda velocity_input, drift=None: policy_observer(policy, cfg, 3, 3, velocity_input, drift)
    true_traj, _, _ = evaluate_batch(*args, observer=fed("true"))
    still, _, _ = evaluate_batch(*args, observer=fed("drift", DriftModel(0.0, 0.0)))
    drifting, _, _ = evaluate_batch(*args, observer=fed("drift"))
    assert torch.equal(true_traj.action, still.action)
    assert not torch.allclose(true_traj.action, drifting.action)


def test_an_observer_the_policy_was_not_trained_for_is_refused(checkpoints):
    start, goal = torch.zeros(1, 3), torch.tensor([[20.0, 0.0, 0.0]])
    policy, cfg = load_policy(checkpoints["no_odometry"])
    with pytest.raises(ValueError, match="velocity input true needs a policy trained with velocity input"):
        evaluate_batch(policy, cfg, None, start, goal, 7.0, 0, 0.15, 5.0, 1.0, observer=Observer())
    policy, cfg = load_policy(checkpoints["odometry"])
    with pytest.raises(ValueError, match="velocity input none needs a policy trained without"):
        evaluate_batch(policy, cfg, None, start, goal, 7.0, 0, 0.15, 5.0, 1.0, observer=Observer(frozen_target=True))


class PushedStart(QuadEnv):
    """Starts with the velocity `PUSH` (instead of the drawn one)."""
    PUSH = torch.zeros(1, 3)

    def reset(self, *args, **kwargs):
        return super().reset(*args, velocity=self.PUSH.expand(self.batch_size, 3).contiguous(), **kwargs)


def fly_in_empty_space(checkpoint, offset, push, velocity_input=None):
    policy, cfg = load_policy(checkpoint)
    start = torch.tensor([[0.0, 0.0, 1.5]]) + torch.tensor(offset)
    goal = start + torch.tensor([100.0, 20.0, 0.0])
    env_type = type("Pushed", (PushedStart,), {"PUSH": torch.tensor([push])})
    traj, _, _ = evaluate_batch(policy, cfg, None, start, goal, 7.0, 4, 0.15, 5.0, 2.0, env_type=env_type,
                                observer=policy_observer(policy, cfg, 1, 4, velocity_input))
    return traj


def test_odometry_free_feeds_no_position_and_no_velocity(checkpoints):
    # Two episodes in empty space, the second shifted by the same offset (start and goal)
    # and started at another velocity: the same inputs, so the same actions at every step.
    a = fly_in_empty_space(checkpoints["no_odometry"], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    b = fly_in_empty_space(checkpoints["no_odometry"], [37.0, -12.0, 4.0], [3.0, -2.0, 1.0])
    assert not torch.allclose(a.p - a.start, b.p - b.start, atol=0.1)  # they flew differently
    assert torch.equal(a.action, b.action)
    assert torch.equal(a.v_set, a.v_set[:1].expand_as(a.v_set))     # the target stays frozen at goal - p_0
    # A policy fed its velocity acts differently on the same two episodes.
    c = fly_in_empty_space(checkpoints["odometry"], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    d = fly_in_empty_space(checkpoints["odometry"], [37.0, -12.0, 4.0], [3.0, -2.0, 1.0])
    assert not torch.allclose(c.action, d.action)


def test_mode_checks_refuse_mismatched_policies():
    assert resolve_velocity_input(True, None) == "true"
    assert resolve_velocity_input(False, None) == "none"
    for use_velocity, mode, words in ((True, "none", "trained with it"), (False, "true", "odometry-free"),
                                      (False, "drift", "odometry-free")):
        with pytest.raises(ValueError, match=words) as exc:
            resolve_velocity_input(use_velocity, mode)
        assert "\n" not in str(exc.value)


def cli_error(argv, capsys) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_cli_refuses_mismatched_policies_with_one_line(checkpoints, capsys, tmp_path):
    fast = ["--scenes", "random", "--speeds", "4", "--episodes", "1", "--time-limit", "0.2", "--quiet"]
    err = cli_error(["eval", checkpoints["odometry"], "--velocity-input", "none", *fast], capsys)
    assert err.startswith("taichi-quad eval: error:") and "without velocity input" in err
    err = cli_error(["eval", checkpoints["no_odometry"], "--velocity-input", "drift", *fast], capsys)
    assert "odometry-free" in err
    err = cli_error(["eval", checkpoints["odometry"], "--drift-scale-std", "0.1", *fast], capsys)
    assert "--velocity-input drift" in err
    out = str(tmp_path / "compare")
    err = cli_error(["odometry-compare", "--odometry", checkpoints["no_odometry"], "--out", out], capsys)
    assert err.startswith("taichi-quad odometry-compare: error: --odometry") and "with velocity input" in err
    err = cli_error(["odometry-compare", "--out", out], capsys)
    assert "--no-odometry" in err


def test_eval_with_drift_reports_its_input_and_parameters(checkpoints, tmp_path, capsys):
    path = tmp_path / "eval.json"
    assert main(["eval", checkpoints["odometry"], "--scenes", "random", "--speeds", "4", "--episodes", "2",
                 "--time-limit", "0.5", "--velocity-input", "drift", "--drift-bias-walk", "0.3",
                 "--json", str(path), "--quiet"]) == 0
    report = json.loads(path.read_text())
    assert report["velocity_input"] == "drift"
    assert report["drift"] == {"bias_walk_std": 0.3, "scale_std": DriftModel().scale_std}
    assert "velocity input: drift" in capsys.readouterr().out


# -- the paper's criterion: the area behind the obstacles -------------------------------------
def scripted(points, clearance=None):
    """p [T, 1, 3] through the given (x, y) points at z 0, and distances [T, 1] (default 9 m)."""
    p = torch.tensor([[x, y, 0.0] for x, y in points], dtype=torch.float64)[:, None]
    d = torch.full((len(points), 1), 9.0, dtype=torch.float64) if clearance is None else \
        torch.tensor(clearance, dtype=torch.float64)[:, None]
    return p, d


def test_reached_behind_classifies_scripted_flights():
    start, goal = torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[20.0, 0.0, 0.0]])

    def behind(points, clearance=None, half_width=6.0):
        p, d = scripted(points, clearance)
        return bool(reached_behind(p, start, goal, d, 0.15, 5.0, half_width)[0])

    # Crosses the goal plane 10 m to the side, never within 5 m of the goal: behind, not our success.
    assert behind([(5, 4), (15, 9), (21, 10)], half_width=12.0)
    # ... but that flight left a 6 m site on the way.
    assert not behind([(5, 4), (15, 9), (21, 10)])
    # Within the goal radius, short of the plane: behind.
    assert behind([(10, 0), (16, 1)])
    # ... but not after straying off the site on the way (our success, not the paper's).
    assert not behind([(5, 7), (16, 1)])
    # Short of both: not behind.
    assert not behind([(10, 0), (14, 1)])
    # A collision before the crossing fails; one after it does not count.
    assert not behind([(10, 0), (14, 1), (21, 0)], clearance=[9.0, 0.1, 9.0])
    assert behind([(10, 0), (21, 0), (22, 0)], clearance=[9.0, 9.0, 0.1])
    # A diagonal start-goal line: the plane is normal to it, not to x.
    goal_diag = torch.tensor([[12.0, 16.0, 0.0]])                            # 20 m away
    p, d = scripted([(6, 8), (12.6, 16.8)])                                   # 21 m along the line
    assert bool(reached_behind(p, start, goal_diag, d, 0.15, 0.5)[0])
    p, d = scripted([(6, 8), (15, 12)])             # 18.6 m along, 4.8 m off, 5 m from the goal
    assert not bool(reached_behind(p, start, goal_diag, d, 0.15, 0.5)[0])


# -- the comparison -----------------------------------------------------------------------------
def test_comparison_writes_its_json_and_figures(checkpoints, tmp_path, capsys):
    out = tmp_path / "compare"
    assert main(["odometry-compare", "--odometry", checkpoints["odometry"], "--no-odometry",
                 checkpoints["no_odometry"], "--speeds", "4,10", "--episodes", "3", "--time-limit", "1",
                 "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "odometry.json").read_text())
    rows = report["results"]
    assert [(r["mode"], r["target_speed"]) for r in rows] == [(m, s) for m in ("true", "drift", "none")
                                                              for s in (4.0, 10.0)]
    for r in rows:
        assert r["episodes"] == 3 and r["max_speed"] > 0
        assert 0 <= r["success_rate"] <= 1 and 0 <= r["reached_behind_rate"] <= 1
        assert r["velocity_estimate_rmse"] > 0 and len(r["velocity_estimate_error"]) >= 1
    fed = {r["mode"]: r["fed_velocity_rmse"] for r in rows}
    assert fed["true"] == 0 and fed["drift"] > 0 and fed["none"] is None
    for name in ("odometry_success_speed.png", "velocity_error.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "odometry.json" in capsys.readouterr().out


def test_comparison_of_one_policy_alone(checkpoints, tmp_path):
    report = compare_odometry(None, checkpoints["no_odometry"], str(tmp_path), speeds=(4.0,), episodes=2,
                              time_limit=0.5, progress=None)
    assert [r["mode"] for r in report["results"]] == ["none"]
    assert report["checkpoints"]["odometry"] is None


# -- the weather: what an odometry-free policy cannot see ---------------------------------------
def test_weather_replaces_only_the_wind_and_the_disturbance():
    cfg = preset("odometry-free")
    assert Weather().apply(cfg) is cfg
    calm = Weather(wind_std=(0.0, 0.0, 0.0), disturbance_std=0.0).apply(cfg)
    changed = {k for k, v in calm.sim.to_dict().items() if v != cfg.sim.to_dict()[k]}
    assert changed == {"wind_std", "disturbance_std"}
    assert calm.replace(sim=cfg.sim) == cfg


def test_calm_air_flies_without_wind_and_a_side_wind_pushes_the_drone(checkpoints):
    policy, cfg = load_policy(checkpoints["no_odometry"])
    B = 8
    start = torch.zeros(B, 3)
    goal = torch.tensor([[40.0, 0.0, 0.0]]).expand(B, 3).clone()
    scene = Scene.create(ground_z=-1.0, batch_size=B, dtype=torch.float32)
    flights = {}
    for name, weather in (("calm", Weather(wind_std=(0.0, 0.0, 0.0), disturbance_std=0.0)),
                          ("side wind", Weather(wind_std=(0.0, 3.0, 0.0), disturbance_std=0.0))):
        traj, _, env = evaluate_batch(policy, weather.apply(cfg), scene, start, goal, 4.0, 0, 0.15, 5.0,
                                      time_limit=2.0)
        flights[name] = (traj, env.wind.clone())
    (calm, calm_wind), (windy, side_wind) = flights["calm"], flights["side wind"]
    assert torch.all(calm_wind == 0) and torch.all(side_wind[:, [0, 2]] == 0) and side_wind[:, 1].abs().min() > 0
    # The same episodes, the same policy: the side wind carries each drone its way.
    drift = (windy.p[-1, :, 1] - calm.p[-1, :, 1]).double()
    assert torch.all(torch.sign(drift) == torch.sign(side_wind[:, 1])), (drift, side_wind[:, 1])


def test_a_drone_drifting_over_open_ground_sees_the_same_depth_image():
    """Why a steady wind is invisible to an odometry-free policy on the fig5 run-up: the
    depth image of a ground plane does not change with the camera's horizontal position,
    only with its height."""
    scene = Scene.create(ground_z=-1.0, dtype=torch.float64)
    R = camera_rotation(torch.eye(3, dtype=torch.float64)[None], -15.0)      # looking down at the ground
    pos = torch.tensor([[0.0, 0.0, 0.0], [0.0, 3.0, 0.0], [7.0, -2.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    depth = render_depth(scene, pos, R.expand(4, 3, 3).contiguous())
    assert (depth[0] < 50).any()                                    # the ground is in view
    for moved in (1, 2):
        torch.testing.assert_close(depth[moved], depth[0], rtol=0, atol=1e-9)
    assert (depth[3] - depth[0]).abs().max() > 0.1                  # height is seen


def test_comparison_records_the_air_it_flew_in(checkpoints, tmp_path):
    out = tmp_path / "calm"
    assert main(["odometry-compare", "--no-odometry", checkpoints["no_odometry"], "--speeds", "4", "--episodes",
                 "2", "--time-limit", "0.5", "--wind-std", "0,0.5,0", "--disturbance-std", "0", "--out", str(out),
                 "--quiet"]) == 0
    row, = json.loads((out / "odometry.json").read_text())["results"]
    assert row["wind_std"] == [0.0, 0.5, 0.0] and row["disturbance_std"] == 0.0
    report = compare_odometry(None, checkpoints["no_odometry"], str(tmp_path / "own"), speeds=(4.0,), episodes=2,
                              time_limit=0.5, progress=None)
    sim = preset("tiny").sim
    assert report["results"][0]["wind_std"] == list(sim.wind_std)
    assert report["results"][0]["disturbance_std"] == sim.disturbance_std


@pytest.mark.parametrize("argv, message", [
    (["--wind-std", "1,1"], "expected 3 comma-separated values"),
    (["--wind-std", "1,1,1,1"], "got 4"),
    (["--wind-std", "1,-1,0"], "entry '-1'"),
    (["--disturbance-std", "nan"], "--disturbance-std"),
])
def test_bad_weather_is_refused_with_one_line(checkpoints, tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main(["odometry-compare", "--no-odometry", checkpoints["no_odometry"], "--out", str(tmp_path / "x"), *argv])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_eval_flies_the_weather_of_single_drones_only(checkpoints, tmp_path, capsys):
    path = tmp_path / "eval.json"
    assert main(["eval", checkpoints["odometry"], "--scenes", "random", "--speeds", "4", "--episodes", "2",
                 "--time-limit", "0.5", "--wind-std", "0,0,0", "--json", str(path), "--quiet"]) == 0
    report = json.loads(path.read_text())
    assert report["wind_std"] == [0.0, 0.0, 0.0] and report["disturbance_std"] == preset("tiny").sim.disturbance_std
    assert main(["eval", checkpoints["odometry"], "--task", "swap", "--wind-std", "0,0,0"]) == 2
    assert "--wind-std applies to --task single" in capsys.readouterr().err
