"""The evaluator's protocol with a scripted policy, its JSON, determinism and plots."""
import json
import os

import pytest
import torch

from policies import config as TC
from policies.bptt import trainer as T
from policies.evaluation import evaluate as E
from policies.evaluation.figures import first_person_gif, success_speed_figure, time_series_figure, trajectories_figure
from policies.rollout import Observer
from taichi_quad import Scene


class ScriptedPolicy(torch.nn.Module):
    """Tracks the target velocity with a proportional command; sees nothing."""
    use_velocity = True

    def initial_hidden(self, batch_size):
        return torch.zeros(batch_size, 1)

    def encode_depth(self, depth_input):
        return depth_input.new_zeros(depth_input.shape[0], 1)

    def recurrent_step(self, feature, state, hidden):
        v_set, v = state[:, 0:3], state[:, 7:10]
        return 3.0 * (v_set - v), v, hidden


def fly(scene, goal_x=20.0, speed=4.0, time_limit=None, episodes=3):
    cfg = TC.preset("tiny")
    start = torch.zeros(episodes, 3)
    goal = torch.tensor([[goal_x, 0.0, 0.0]]).expand(episodes, 3).contiguous()
    traj, outcome, _ = E.evaluate_batch(ScriptedPolicy(), cfg, scene, start, goal, speed, seed=0,
                                        drone_radius=0.15, goal_radius=5.0, time_limit=time_limit)
    return traj, outcome


def empty_scene():
    return Scene.create(ground_z=-5.0)


def test_straight_flight_in_empty_space_succeeds():
    traj, outcome = fly(empty_scene())
    assert outcome.success.all() and not outcome.collision.any() and not outcome.timeout.any()
    row = E.summarize(outcome)
    assert row["success_rate"] == 1.0
    assert 2.0 < row["avg_speed"] <= 4.6 and row["peak_speed"] >= row["avg_speed"]


def test_height_above_line_follows_a_sloped_line_and_the_flight_up_to_its_end():
    start = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    goal = torch.tensor([[10.0, 0.0, 0.0], [10.0, 0.0, 3.0]], dtype=torch.float64)   # level, rising 0.2 per m
    x = torch.tensor([-1.0, 2.0, 5.0, 12.0], dtype=torch.float64)
    p = torch.zeros(4, 2, 3, dtype=torch.float64)
    p[..., 0] = x[:, None]
    p[:, 0, 2] = 1.5                                         # 1.5 m above the level line everywhere
    p[:, 1, 2] = torch.tensor([1.0, 1.4, 2.0, 4.0])          # on, on, on, then 1 m above the segment's end
    torch.testing.assert_close(E.height_above_line(p, start, goal),
                               torch.tensor([[1.5, 0.0], [1.5, 0.0], [1.5, 0.0], [1.5, 1.0]], dtype=torch.float64))
    # In a flight 1 m above a level line, the row's height is 1 m.
    scene = empty_scene()
    cfg = TC.preset("tiny")
    start3 = torch.tensor([[0.0, 0.0, 1.0]]).expand(2, 3).contiguous()
    goal3 = torch.tensor([[20.0, 0.0, 1.0]]).expand(2, 3).contiguous()
    traj, outcome, _ = E.evaluate_batch(ScriptedPolicy(), cfg, scene, start3, goal3, 4.0, seed=0, drone_radius=0.15,
                                        goal_radius=5.0)
    manual = E.height_above_line(traj.p.double(), traj.start.double(), traj.goal.double())
    until = torch.arange(traj.p.shape[0])[:, None] <= outcome.end_step[None]
    torch.testing.assert_close(outcome.height.double(), (manual * until).sum(0) / until.sum(0), rtol=1e-5, atol=1e-6)
    assert abs(E.summarize(outcome)["height_above_line"]) < 0.3   # the scripted policy holds its height


def test_wall_across_the_corridor_is_a_collision():
    wall = Scene.create(boxes=[[8.0, 0.0, 0.0, 0.2, 20.0, 20.0]], ground_z=-5.0)
    _, outcome = fly(wall)
    assert outcome.collision.all() and not outcome.success.any()
    assert E.summarize(outcome)["avg_speed"] is None


def test_unreachable_time_limit_is_a_timeout():
    _, outcome = fly(empty_scene(), goal_x=200.0, time_limit=3.0)
    assert outcome.timeout.all() and not outcome.success.any() and not outcome.collision.any()


class BrakingPolicy(ScriptedPolicy):
    """Brakes to a hover wherever it is: a policy stuck in front of an obstacle."""

    def recurrent_step(self, feature, state, hidden):
        return -3.0 * state[:, 7:10], state[:, 7:10], hidden


def test_a_hovering_timeout_is_a_stall_and_a_slow_flight_is_not():
    _, flying = fly(empty_scene(), goal_x=200.0, time_limit=8.0)
    cfg = TC.preset("tiny")
    start, goal = torch.zeros(2, 3), torch.tensor([[20.0, 0.0, 0.0]]).expand(2, 3).contiguous()
    traj, hovering, _ = E.evaluate_batch(BrakingPolicy(), cfg, empty_scene(), start, goal, 4.0, seed=0,
                                         drone_radius=0.15, goal_radius=5.0, time_limit=8.0)
    assert flying.timeout.all() and not flying.stalled.any()
    assert hovering.timeout.all() and hovering.stalled.all()
    assert traj.v[-10:].norm(dim=-1).max() < E.STALL_SPEED
    assert E.summarize(hovering)["stall_rate"] == 1.0 and E.summarize(flying)["stall_rate"] == 0.0
    _, done = fly(empty_scene())
    assert done.success.all() and not done.stalled.any()   # only a timeout can be a stall


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_run")
    T.train(TC.preset("tiny"), str(out), progress=False)
    return str(out / "checkpoint.pt")


def test_eval_json_schema_and_determinism(tiny_checkpoint, tmp_path):
    from policies.cli import main
    args = ["eval", tiny_checkpoint, "--scenes", "random,gate", "--speeds", "2,4",
            "--episodes", "3", "--time-limit", "2", "--seed", "5"]
    assert main(args + ["--json", str(tmp_path / "a.json")]) == 0
    assert main(args + ["--json", str(tmp_path / "b.json")]) == 0
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    assert a["results"] == b["results"]
    assert a["checkpoint"] == tiny_checkpoint and a["seed"] == 5
    assert [(r["scene"], r["target_speed"]) for r in a["results"]] == [
        ("random", 2.0), ("gate", 2.0), ("random", 4.0), ("gate", 4.0)]
    for r in a["results"]:
        assert set(r) >= {"scene", "target_speed", "episodes", "success_rate", "collision_rate",
                          "timeout_rate", "stall_rate", "avg_speed", "peak_speed"}
        assert 0.0 <= r["stall_rate"] <= r["timeout_rate"]
        assert r["episodes"] == 3
        assert abs(r["success_rate"] + r["collision_rate"] + r["timeout_rate"] - 1) < 1e-9


def test_eval_scene_file_and_bad_checkpoint(tiny_checkpoint, tmp_path, capsys):
    import taichi_quad
    from policies.cli import main
    path = os.path.join(os.path.dirname(taichi_quad.__file__), "scenes", "gate_wall.json")
    assert main(["eval", tiny_checkpoint, "--scene-file", path, "--speeds", "3", "--episodes", "2",
                 "--time-limit", "1", "--json", str(tmp_path / "f.json")]) == 0
    rows = json.loads((tmp_path / "f.json").read_text())["results"]
    assert rows[0]["scene"] == "gate_wall"
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    assert main(["eval", str(bad)]) == 2
    assert "corrupt" in capsys.readouterr().err


def _png_ok(fig, path):
    fig.savefig(path)
    return os.path.getsize(path) > 1000


def test_each_plot_writes_a_non_empty_image(tmp_path, tiny_checkpoint):
    wall = Scene.create(spheres=[[8.0, 0.5, 0.0, 1.0]], ground_z=-1.0)
    cfg = TC.preset("tiny")
    start, goal = torch.zeros(2, 3), torch.tensor([[20.0, 0, 0]] * 2)
    traj, _, _ = E.evaluate_batch(ScriptedPolicy(), cfg, wall, start, goal, 4.0, 0, 0.15, 5.0,
                                  time_limit=2.0, observer=Observer(record_depth=True))
    assert _png_ok(trajectories_figure(traj, wall), tmp_path / "map.png")
    assert _png_ok(time_series_figure(traj), tmp_path / "ts.png")
    report = {"results": [{"scene": "x", "target_speed": s, "success_rate": 0.5, "avg_speed": s * 0.8}
                          for s in (2.0, 4.0)]}
    assert _png_ok(success_speed_figure(report), tmp_path / "succ.png")
    gif = first_person_gif(str(tmp_path / "fp.gif"), traj, wall)
    assert os.path.getsize(gif) > 1000
    # The evaluator's --plots writes them all.
    report = E.evaluate(tiny_checkpoint, scenes=["random"], speeds=[2.0], episodes=2, time_limit=1.0,
                        plots_dir=str(tmp_path / "plots"), progress=None)
    assert len(report["plots"]) >= 4
    assert all(os.path.getsize(p) > 1000 for p in report["plots"])


def test_an_episode_that_cannot_be_flown_is_refused_naming_it(tmp_path, capsys):
    import json as _json

    from policies.cli.main import main as cli

    def scene_file(name, **scene):
        path = tmp_path / name
        path.write_text(_json.dumps({"ground_z": -1.0, **scene}))
        return str(path)

    inside = scene_file("inside.json", spheres=[[0.0, 0.0, 0.0, 1.0]], start=[0.0, 0.0, 0.0], goal=[20.0, 0.0, 0.0])
    at_goal = scene_file("at_goal.json", start=[0.0, 0.0, 0.0], goal=[2.0, 0.0, 0.0])
    for path, text in ((inside, "inside an obstacle"), (at_goal, "within the goal radius")):
        assert cli(["eval", "single_agent", "--scene-file", path, "--speeds", "4", "--episodes", "2", "--quiet"]) == 2
        assert text in capsys.readouterr().err


def test_eval_flies_walls_of_the_width_asked_and_records_it(tiny_checkpoint, tmp_path, capsys):
    from policies.cli.main import main

    path = tmp_path / "walls.json"
    assert main(["eval", tiny_checkpoint, "--scenes", "walls,random", "--speeds", "4", "--episodes", "3",
                 "--time-limit", "0.5", "--wall-half-width", "6", "--json", str(path), "--quiet"]) == 0
    report = json.loads(path.read_text())
    assert report["wall_half_width"] == [6.0, 6.0] and [r["scene"] for r in report["results"]] == ["walls", "random"]
    # The same walls as scene_family draws them, 12 m wide; the random rows are the evaluation's own.
    batches = dict((name, scene) for name, scene, *_ in E.scene_batches(["walls", "random"], (), 3, 4.0, 0, (6.0, 6.0)))
    assert torch.equal(batches["walls"].boxes[:, 0, 4], torch.full((3,), 6.0))
    plain = dict((name, scene) for name, scene, *_ in E.scene_batches(["random"], (), 3, 4.0, 0))
    assert torch.equal(batches["random"].packed(), plain["random"].packed())
    assert main(["eval", tiny_checkpoint, "--scenes", "urban", "--wall-half-width", "6"]) == 2
    assert "--wall-half-width applies to --scenes walls" in capsys.readouterr().err
    with pytest.raises(ValueError, match="wall_half_width applies to the walls family"):
        E.evaluate(tiny_checkpoint, scenes=["urban"], wall_half_width=(6.0, 6.0))
