"""A run you can trust (issue 12): run folders, stops, checked inputs, met as a user meets
them. Every refusal is one line on stderr without a traceback, nothing that existed is
lost, and the exit status is the documented one (docs/exit-statuses.md)."""
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

from policies import checkpoint as C
from policies import config as TC
from policies.cli import main as cli_main
from policies.runfolder import LOCK_NAME

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLI = [sys.executable, "-c", "import sys; from policies.cli.main import main; sys.exit(main())"]


def train(out, *extra):
    return cli_main(["train", "--preset", "tiny", "--out", str(out), "--no-progress", *map(str, extra)])


def one_line_error(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def exit_status(call) -> int:
    """The exit status of a command, whether argparse exits or `run` returns it."""
    try:
        return call()
    except SystemExit as exc:
        return exc.code


def iterations(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line)["iter"] for line in f]


def snapshot(folder):
    return {name: open(os.path.join(folder, name), "rb").read()
            for name in ("checkpoint.pt", "metrics.jsonl", "config.json")}


def popen(args, **kw):
    return subprocess.Popen(CLI + list(map(str, args)), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def wait_for_signal_handler(proc, sig, timeout=120):
    """Wait until `proc` catches `sig` (Linux: its /proc status; elsewhere a fixed wait):
    a command installs its SIGTERM handler when it starts its work, past the imports,
    which take seconds more on a loaded machine."""
    status = f"/proc/{proc.pid}/status"
    if not os.path.exists(status):
        time.sleep(6)
        return
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()
        with open(status) as f:
            caught = next(int(line.split()[1], 16) for line in f if line.startswith("SigCgt:"))
        if caught >> (sig - 1) & 1:
            return
        time.sleep(0.1)
    raise AssertionError(f"the command did not catch {sig.name} within {timeout} s")


def wait_for_lines(path, n, proc, timeout=90):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            raise AssertionError(proc.communicate())
        if os.path.exists(path):
            with open(path) as f:
                if sum(1 for line in f if line.endswith("\n")) >= n:
                    return
        time.sleep(0.1)
    raise AssertionError(f"{path} did not reach {n} lines")


# -- run folders -----------------------------------------------------------------------------
@pytest.mark.slow
def test_a_locked_run_folder_is_refused_naming_the_holder_and_a_dead_holders_lock_is_taken_over(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from policies.runfolder import RunLock; "
         f"RunLock({str(out)!r}).acquire(); print('held', flush=True); time.sleep(120)"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert train(out, "--iters", 1) == 2
        line = one_line_error(capsys.readouterr().err)
        assert "in use by another run" in line and f"pid {holder.pid}" in line and "started" in line
        assert not (out / "metrics.jsonl").exists()
    finally:
        holder.kill()  # kill -9: the lock file stays behind, stale
        holder.wait()
    assert (out / LOCK_NAME).exists()
    assert train(out, "--iters", 1) == 0
    assert iterations(out) == [0] and not (out / LOCK_NAME).exists()


def test_a_folder_that_holds_a_run_needs_resume_or_force(tmp_path, capsys):
    out = tmp_path / "run"
    assert train(out, "--iters", 2) == 0
    before = snapshot(out)
    capsys.readouterr()
    assert train(out, "--iters", 3) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "already holds a run" in line and "--resume" in line and "--force" in line
    assert snapshot(out) == before  # nothing lost
    assert train(out, "--iters", 1, "--force") == 0
    assert iterations(out) == [0]


def test_a_resumed_run_never_moves_backwards_and_stop_at_is_checked(tmp_path, capsys):
    out = tmp_path / "run"
    assert train(out, "--iters", 4, "--stop-at", 3) == 0
    ckpt = str(out / "checkpoint.pt")
    before = snapshot(out)
    capsys.readouterr()
    for extra in (("--stop-at", 2), ("--stop-at", 9), ("--iters", 2)):
        assert cli_main(["train", "--out", str(out), "--resume", ckpt, "--no-progress", *map(str, extra)]) == 2
        line = one_line_error(capsys.readouterr().err)
        assert "iteration" in line
    assert snapshot(out) == before
    with pytest.raises(SystemExit) as exit_info:
        train(out, "--stop-at", 0)
    assert exit_info.value.code == 2
    assert "--stop-at" in one_line_error(capsys.readouterr().err)


def test_resume_trims_a_torn_metrics_line_and_removes_killed_temporaries_and_tensorboard_shows_each_iteration_once(
        tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    assert train(out, "--iters", 4, "--stop-at", 2) == 0
    ckpt = str(out / "checkpoint.pt")
    shutil.copy(ckpt, tmp_path / "at2.pt")
    assert cli_main(["train", "--out", str(out), "--resume", ckpt, "--no-progress"]) == 0
    # As if killed after iterations 2 and 3 were logged but before their checkpoint:
    shutil.copy(tmp_path / "at2.pt", ckpt)
    with open(out / "metrics.jsonl", "a") as f:
        f.write('{"iter": 4, "loss": 1.2')  # a torn last line
    (out / "checkpoint.pt.tmp.4242").write_bytes(b"half a checkpoint")
    assert cli_main(["train", "--out", str(out), "--resume", ckpt, "--no-progress"]) == 0
    assert iterations(out) == [0, 1, 2, 3]
    assert not list(out.glob("*.tmp.*"))
    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("loss/loss")] == [0, 1, 2, 3]


def test_a_full_disk_says_so_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch, capsys):
    real = C._write_file
    calls = {"n": 0}

    def full_disk(path, data):
        calls["n"] += 1
        if calls["n"] >= 2:
            with open(path, "wb") as f:
                f.write(bytes(data)[:100])  # part of it lands, then the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(path, data)

    monkeypatch.setattr(C, "_write_file", full_disk)
    out = tmp_path / "run"
    assert train(out, "--iters", 4, "--checkpoint-every-s", 0) == 4
    line = one_line_error(capsys.readouterr().err)
    assert "no space left on device" in line and "previous checkpoint is kept" in line
    assert C.load_checkpoint(str(out / "checkpoint.pt"))["iteration"] == 1
    assert not list(out.glob("*.tmp.*"))


# -- stops -----------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_sigint_and_sigterm_write_a_final_checkpoint_and_exit_with_the_conventional_status(tmp_path, sig, status):
    out = tmp_path / "run"
    proc = popen(["train", "--preset", "tiny", "--iters", 1000, "--out", out, "--no-progress"])
    wait_for_lines(out / "metrics.jsonl", 2, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    line = one_line_error(err)
    assert signal.Signals(sig).name in line and "--resume" in line
    done = len(iterations(out))
    assert C.load_checkpoint(str(out / "checkpoint.pt"), for_resume=True)["iteration"] == done
    assert not (out / LOCK_NAME).exists()


def test_diverged_weights_stop_with_exit_3_naming_the_iteration_and_keep_a_checkpoint_from_before(
        tmp_path, monkeypatch, capsys):
    from policies.bptt import trainer as T
    real = T.train_iteration

    def blow_up(cfg, policy, optimizer, iteration, share=None):
        metrics, traj = real(cfg, policy, optimizer, iteration, share)
        if iteration == 2:  # loss and gradient were finite; the step made the weights absurd
            with torch.no_grad():
                next(policy.parameters()).mul_(1e6)
        return metrics, traj

    monkeypatch.setattr(T, "train_iteration", blow_up)
    out = tmp_path / "run"
    assert train(out, "--iters", 5, "--checkpoint-every-s", 0) == 3
    line = one_line_error(capsys.readouterr().err)
    assert "iteration 2" in line and "weight" in line and "iteration 2 (before it) is kept" in line
    payload = C.load_checkpoint(str(out / "checkpoint.pt"), for_resume=True)
    assert payload["iteration"] == 2
    assert max(v.abs().max().item() for v in payload["model"].values()) < 100
    assert train(tmp_path / "fresh", "--iters", 5) == 3  # no checkpoint yet: the message says so
    assert "no checkpoint was written yet" in one_line_error(capsys.readouterr().err)


def test_a_diverged_simulated_state_stops_with_exit_3_naming_iteration_and_environment(tmp_path, monkeypatch, capsys):
    from taichi_quad import QuadEnv
    real = QuadEnv.step

    def poisoned(self, action, heading=None):
        if self.step_count == 3:
            action = action.detach().clone()
            action[1] = float("inf")
        return real(self, action, heading)

    monkeypatch.setattr(QuadEnv, "step", poisoned)
    out = tmp_path / "run"
    assert train(out, "--iters", 3) == 3
    line = one_line_error(capsys.readouterr().err)
    assert "iteration 0" in line and "environment 1" in line and "action" in line
    assert "no checkpoint was written yet" in line


def test_step_names_the_environment_whose_state_became_non_finite():
    from taichi_quad import QuadEnv, SimConfig
    from taichi_quad.env import NonFiniteStateError
    env = QuadEnv(SimConfig(batch_size=3), seed=0).reset(scene=None)
    action = torch.zeros(3, 3)
    action[2] = 3e38  # finite, but the state overflows float32
    with pytest.raises(NonFiniteStateError, match="environment 2"):
        for _ in range(3):
            env.step(action)
    assert torch.isfinite(env.state).all()  # the state before the bad step is kept


# -- input checked before work starts ----------------------------------------------------------
@pytest.mark.parametrize("args, word", [
    (["--batch-size", "0"], "--batch-size"),
    (["--batch-size", "2.5"], "--batch-size"),
    (["--lr", "nan"], "--lr"),
    (["--gate-probability", "1.5"], "--gate-probability"),
    (["--use-velocity", "maybe"], "--use-velocity"),
    (["--wind-std", "1,nan,0"], "--wind-std"),
    (["--depth-width", "30"], "--depth-width"),
    (["--iters", "0"], "--iters"),
    (["--stop-at", "-1"], "--stop-at"),
])
def test_train_values_are_checked_at_parse_time_naming_the_option(tmp_path, capsys, args, word):
    out = tmp_path / "run"
    assert exit_status(lambda: train(out, *args)) == 2
    assert word in one_line_error(capsys.readouterr().err)
    assert not out.exists()


def test_unwritable_out_is_refused_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("keep me")
    with pytest.raises(SystemExit) as exit_info:
        train(blocker / "run", "--iters", 1)
    assert exit_info.value.code == 2
    assert "--out" in one_line_error(capsys.readouterr().err)
    assert blocker.read_text() == "keep me"


def test_demo_iters_0_is_refused(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["demo", "--iters", "0", "--out", "/nonexistent-never-created"])
    assert exit_info.value.code == 2
    assert "--iters" in one_line_error(capsys.readouterr().err)


@pytest.mark.parametrize("cls, field, value", [
    ("sim", "batch_size", 4.0), ("sim", "randomize", 1), ("sim", "wind_std", (1.0, float("nan"), 0.0)),
    ("sim", "dt", float("inf")), ("sim", "gravity", True), ("sim", "depth_width", 0),
    ("train", "iters", 1.0), ("train", "use_velocity", "yes"), ("train", "lr", -1.0),
    ("train", "gate_probability", 2.0), ("train", "seed", -1), ("train", "horizon", 1),
])
def test_config_fields_are_type_and_range_checked_where_they_are_built(cls, field, value):
    from taichi_quad import SimConfig
    with pytest.raises(ValueError, match=field):
        SimConfig(**{field: value}) if cls == "sim" else TC.TrainConfig(**{field: value})


def test_train_config_keeps_the_batch_size_sync():
    cfg = TC.TrainConfig(batch_size=6)
    assert cfg.sim.batch_size == 6 and cfg.replace(batch_size=3).sim.batch_size == 3


def _write(path, data: bytes):
    path.write_bytes(data)
    return str(path)


@pytest.mark.parametrize("name, make", [
    ("missing", lambda d: str(d / "nope.json")),
    ("folder", lambda d: str(d)),
    ("not utf-8", lambda d: _write(d / "latin.json", b'{"name": "caf\xe9"}')),
    ("not json", lambda d: _write(d / "bad.json", b"{spheres: 1")),
    ("deep", lambda d: _write(d / "deep.json", b"[" * 50000 + b"]" * 50000)),
    ("absurd", lambda d: _write(d / "absurd.json", b'{"spheres": [[1e300, 0, 0, 1]]}')),
    ("huge int", lambda d: _write(d / "int.json", b'{"ground_z": 1' + b"0" * 400 + b"}")),
    ("nan", lambda d: _write(d / "nan.json", b'{"ground_z": NaN}')),
])
def test_a_scene_file_that_cannot_be_read_gets_a_value_error_naming_it(tmp_path, name, make):
    from taichi_quad.scene import load_scene
    path = make(tmp_path)
    with pytest.raises(ValueError) as info:
        load_scene(path)
    assert path in str(info.value) and "\n" not in str(info.value)


def test_scene_create_checks_what_from_dict_checks():
    from taichi_quad import Scene
    for kwargs, word in ((dict(spheres=[[0, 0, float("nan"), 1]]), "spheres"),
                         (dict(spheres=[[0, 0, 0, -1.0]]), "negative radius"),
                         (dict(boxes=[[0, 0, 0, 1, -1, 1]]), "negative half extent"),
                         (dict(ground_z=float("inf")), "ground_z"),
                         (dict(goal=[0.0, 0.0, 1e9]), "goal")):
        with pytest.raises(ValueError, match=word):
            Scene.create(**kwargs)
        d = Scene.create().to_dict()
        with pytest.raises(ValueError):
            Scene.from_dict({**d, **{k: (v if k != "goal" else list(v))
                                     for k, v in kwargs.items()}})


def test_a_reflection_is_not_a_camera_rotation_and_empty_batches_give_empty_results():
    from taichi_quad import Scene
    from taichi_quad.distance import obstacle_distance
    from taichi_quad.render import render_depth
    scene = Scene.create(spheres=[[5.0, 0.0, 0.0, 1.0]])
    mirror = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64))[None]
    with pytest.raises(ValueError, match="det -1"):
        render_depth(scene, torch.zeros(1, 3, dtype=torch.float64), mirror, width=8, height=8)
    empty = render_depth(scene, torch.zeros(0, 3, dtype=torch.float64), torch.zeros(0, 3, 3, dtype=torch.float64),
                         width=8, height=8)
    assert empty.shape == (0, 8, 8)
    assert Scene.create(batch_size=0).packed().shape[0] == 0
    d = obstacle_distance(Scene.create(spheres=torch.zeros(0, 1, 4, dtype=torch.float64)),
                          torch.zeros(0, 5, 3, dtype=torch.float64))
    assert d.shape == (0, 5)


def test_train_resume_gives_the_same_clear_errors_as_eval_for_bad_checkpoints(tmp_path, capsys):
    from policies.network import policy_for
    cfg = TC.preset("tiny")
    cases = {}
    cases["corrupt"] = _write(tmp_path / "corrupt.pt", b"not a checkpoint")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    cases["foreign"] = str(tmp_path / "foreign.pt")
    torch.save({"format": C.CHECKPOINT_FORMAT, "config": json.dumps(cfg.to_dict())}, tmp_path / "incomplete.pt")
    cases["incomplete"] = str(tmp_path / "incomplete.pt")
    C.save_checkpoint(str(tmp_path / "mismatched.pt"), cfg, policy_for(cfg.replace(use_velocity=False)),
                      *__import__("policies.bptt.trainer", fromlist=["x"]).make_optimizer(
                          cfg, policy_for(cfg.replace(use_velocity=False))))
    cases["mismatched"] = str(tmp_path / "mismatched.pt")
    C.save_checkpoint(str(tmp_path / "bare.pt"), cfg, policy_for(cfg))
    for name, path in cases.items():
        out = tmp_path / f"out_{name}"
        assert cli_main(["train", "--out", str(out), "--resume", path, "--no-progress"]) == 2, name
        train_line = one_line_error(capsys.readouterr().err)
        assert path in train_line, (name, train_line)
        if name != "bare":
            assert cli_main(["eval", path, "--episodes", "1", "--scenes", "random", "--speeds", "4", "--quiet"]) == 2
            eval_line = one_line_error(capsys.readouterr().err)
            assert train_line.split("error: ", 1)[1] == eval_line.split("error: ", 1)[1] or name == "mismatched", \
                (train_line, eval_line)
        assert not (out / "metrics.jsonl").exists()
    assert cli_main(["train", "--out", str(tmp_path / "o"), "--resume", str(tmp_path / "bare.pt"),
                     "--no-progress"]) == 2
    assert "cannot be resumed" in one_line_error(capsys.readouterr().err)


# -- signals in every command ------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_ends_eval_with_one_line_and_no_json(tmp_path, sig, status):
    out = tmp_path / "eval.json"
    proc = popen(["eval", "single_agent", "--speeds", "4,7,10,13", "--episodes", "256", "--quiet",
                  "--json", out])
    wait_for_signal_handler(proc, signal.SIGTERM)  # past the imports: run_command holds SIGTERM
    time.sleep(1)  # flying
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == status, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].endswith(f"stopped by {sig.name}")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_a_blown_up_run_is_a_divergence_not_done(tmp_path, capsys):
    """`--lr 10` sends the loss to 1e5 times its start and the drones past 100 m/s
    within a few iterations: exit 3, named, instead of "done"."""
    out = tmp_path / "blow"
    status = exit_status(lambda: cli_main(["train", "--preset", "tiny", "--iters", "20", "--lr", "10",
                                                "--out", str(out), "--quiet"]))
    assert status == 3
    err = capsys.readouterr().err
    assert "diverged" in err and ("times the run's first" in err or "mean speed" in err)


def test_blow_up_judges_the_loss_against_the_runs_start_and_the_speed():
    from policies.runloop import BLOW_UP_MEAN_SPEED, blow_up

    assert blow_up({"loss": 5.0, "avg_speed": 6.0}, first_loss=3.0) is None
    assert "times the run's first" in blow_up({"loss": 4000.0, "avg_speed": 6.0}, first_loss=3.0)
    assert "mean speed" in blow_up({"loss": 3.0, "avg_speed": BLOW_UP_MEAN_SPEED + 1}, first_loss=3.0)


def test_init_from_with_resume_is_refused_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert train(out, "--iters", "2") == 0
    before = snapshot(out)
    capsys.readouterr()
    status = exit_status(lambda: cli_main(["train", "--out", str(out), "--resume", str(out / "checkpoint.pt"),
                                           "--init-from", "swarm", "--no-progress"]))
    assert status == 2 and "--init-from starts a new run" in capsys.readouterr().err
    assert snapshot(out) == before


def test_demo_refuses_a_folder_holding_a_run_it_did_not_write(tmp_path, capsys):
    out = tmp_path / "run"
    assert train(out, "--iters", "1") == 0
    before = snapshot(out)
    capsys.readouterr()
    assert exit_status(lambda: cli_main(["demo", "--out", str(out), "--iters", "1", "--quiet"])) == 2
    assert "demo did not write" in capsys.readouterr().err
    assert snapshot(out) == before


def test_a_full_disk_ends_eval_with_one_line_and_exit_4(tmp_path, monkeypatch, capsys):
    from policies import runfolder

    def full(path, text):
        raise OSError(errno.ENOSPC, "No space left on device", path)

    monkeypatch.setattr(runfolder, "atomic_write_text", full)
    out = tmp_path / "eval.json"
    status = exit_status(lambda: cli_main(["eval", "single_agent", "--scenes", "forest", "--speeds", "4",
                                           "--episodes", "2", "--quiet", "--json", str(out)]))
    assert status == 4
    err = capsys.readouterr().err
    assert "No space left on device" in err and "Traceback" not in err and not out.exists()


# -- outputs of every command: checked before work, whole or absent, never over an input ----------------
CALIBRATION_LOG = os.path.join(ROOT, "policies", "deploy", "calibration", "example_log.csv")


def unwritable_place(tmp_path) -> str:
    """A folder in which this user cannot create a file (root passes every permission
    check, so for root one where the kernel refuses: /proc)."""
    if os.geteuid() == 0:
        if not os.path.isdir("/proc"):
            pytest.skip("needs /proc to find a folder that root cannot write")
        return "/proc/taichi-quad-test"
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    return str(locked / "out")


@pytest.mark.parametrize("argv", [
    ["eval", "single_agent", "--json", "{U}/eval.json"],
    ["eval", "single_agent", "--plots", "{U}/plots"],
    ["render", "single_agent", "--out", "{U}/flight.gif"],
    ["compare", "--budget", "100", "--out", "{U}/compare"],
    ["odometry-compare", "--odometry", "single_agent", "--out", "{U}/odometry"],
    ["calibrate", CALIBRATION_LOG, "--out", "{U}/calibration"],
    ["export", "single_agent", "--format", "onnx", "--out", "{U}/policy.onnx"],
    ["list-pretrained", "--json", "{U}/list.json"],
    ["bench", "--json", "{U}/bench.json"],
    ["demo", "--out", "{U}/demo"],
], ids=lambda argv: " ".join(argv[:1] + argv[-2:-1]))
def test_an_unwritable_output_is_refused_in_one_line_before_any_work(tmp_path, capsys, argv):
    place = unwritable_place(tmp_path)
    argv = [a.replace("{U}", place) for a in argv]
    t0 = time.time()
    assert exit_status(lambda: cli_main(argv)) == 2
    line = one_line_error(capsys.readouterr().err)
    assert f"argument {argv[-2]}: cannot write there" in line, line
    assert time.time() - t0 < 10  # refused while the line is read: nothing flown or trained


def test_an_output_that_is_also_an_input_is_refused_and_the_input_kept(tmp_path, capsys, monkeypatch):
    from policies.cli import pretrained

    ckpt = tmp_path / "policy.pt"
    shutil.copy(C.checkpoint_path("single_agent"), ckpt)
    scene = tmp_path / "scene.gif"  # a scene file whose name a video could take
    scene.write_text(json.dumps({"start": [0, 0, 1.5], "goal": [20, 0, 1.5]}))
    log = tmp_path / "cal" / "calibration.json"
    log.parent.mkdir()
    shutil.copy(CALIBRATION_LOG, log)
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    (shipped / "single_agent.eval.json").write_text("{}")
    monkeypatch.setattr(pretrained, "pretrained_dir", lambda: shipped)
    inputs = [ckpt, scene, log, shipped / "single_agent.eval.json"]
    before = [p.read_bytes() for p in inputs]
    for argv, named in (
            (["eval", str(ckpt), "--json", str(ckpt)], "CKPT"),
            (["eval", "single_agent", "--scene-file", str(scene), "--json", str(scene)], "--scene-file"),
            (["eval", "single_agent", "--json", str(tmp_path / "x"), "--plots", str(tmp_path / "x")], "--plots"),
            (["render", "single_agent", "--scene", str(scene), "--out", str(scene)], "--scene"),
            (["calibrate", str(log), "--out", str(log.parent)], "LOG.csv"),
            (["list-pretrained", "--json", str(shipped / "single_agent.eval.json")], "a shipped policy's file")):
        assert exit_status(lambda argv=argv: cli_main(argv)) == 2, argv
        line = one_line_error(capsys.readouterr().err)
        assert named in line and ("must not replace an input" in line or "a file of its own" in line), line
    assert [p.read_bytes() for p in inputs] == before


@pytest.mark.parametrize("failure, status", [(OSError(errno.ENOSPC, "No space left on device"), 4),
                                             (KeyboardInterrupt(), 130)])
def test_a_failed_render_leaves_no_partial_video_and_keeps_the_previous_one(tmp_path, monkeypatch, capsys,
                                                                           failure, status):
    from PIL import Image

    out = tmp_path / "flight.gif"
    out.write_bytes(b"the previous video")

    def torn_save(self, fp, *args, **kwargs):
        with open(fp, "wb") as f:
            f.write(b"GIF89a, half of it")
        raise failure

    monkeypatch.setattr(Image.Image, "save", torn_save)
    status_seen = cli_main(["render", "single_agent", "--out", str(out), "--width", "32", "--height", "24",
                            "--time-limit", "0.5", "--quiet"])
    assert status_seen == status
    one_line_error(capsys.readouterr().err)
    assert out.read_bytes() == b"the previous video" and os.listdir(tmp_path) == ["flight.gif"]


@pytest.mark.parametrize("failure, status", [(OSError(errno.ENOSPC, "No space left on device"), 4),
                                             (KeyboardInterrupt(), 130)])
def test_a_failed_eval_plots_folder_is_left_as_it_was(tmp_path, monkeypatch, capsys, failure, status):
    """The animation, the last figure but one, fails: no new folder, no figure replaced in
    an existing one, no staging left behind, and no --json (written after the plots)."""
    from policies.evaluation import figures

    def failing_gif(path, *args, **kwargs):
        with open(path, "wb") as f:
            f.write(b"GIF89a, half of it")
        raise failure

    monkeypatch.setattr(figures, "first_person_gif", failing_gif)
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "success_speed.png").write_bytes(b"the previous figure")
    (existing / "notes.txt").write_text("mine")
    for plots in (tmp_path / "new", existing):
        before = sorted(os.listdir(tmp_path))
        argv = ["eval", "single_agent", "--scenes", "forest", "--speeds", "4", "--episodes", "2", "--quiet",
                "--plots", str(plots), "--json", str(tmp_path / "eval.json")]
        assert cli_main(argv) == status
        one_line_error(capsys.readouterr().err)
        assert sorted(os.listdir(tmp_path)) == before
    assert sorted(os.listdir(existing)) == ["notes.txt", "success_speed.png"]
    assert (existing / "success_speed.png").read_bytes() == b"the previous figure"


# -- inputs that cannot take effect ----------------------------------------------------------------
@pytest.mark.parametrize("start, words", [([10, 0, 1.5], "inside an obstacle"),
                                          ([19, 0, 1.5], "within the goal radius")])
def test_render_refuses_a_start_in_an_obstacle_or_at_the_goal_as_eval_does(tmp_path, capsys, start, words):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"start": start, "goal": [20, 0, 1.5], "spheres": [[10, 0, 1.5, 1.0]]}))
    out = tmp_path / "flight.gif"
    assert cli_main(["render", "single_agent", "--scene", str(scene), "--out", str(out), "--quiet"]) == 2
    assert words in one_line_error(capsys.readouterr().err) and not out.exists()


@pytest.mark.parametrize("argv, words", [
    (["eval", "single_agent", "--scenes", "forest,urban,forest"], "forest given more than once"),
    (["eval", "single_agent", "--speeds", "4,7,4"], "4 given more than once"),
    (["eval", "single_agent", "--task", "swap", "--drift-scale-std", "1"], "apply to --velocity-input drift"),
    (["export", "single_agent", "--format", "torchscript", "--out", "{T}/policy.onnx"], "the other format"),
    (["calibrate", "{T}", "--out", "{T}/cal"], "is a folder"),
    (["calibrate", "{T}/binary.csv", "--out", "{T}/cal"], "binary.csv' is not UTF-8"),
    (["eval", "single_agent", "--scenes", "forest", "--scene-file", "{T}/forest.json", "--json", "{T}/e.json"],
     "names its scene 'forest', as another scene"),
])
def test_an_input_that_cannot_take_effect_is_refused_in_one_line(tmp_path, capsys, argv, words):
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00t,thrust_x")
    (tmp_path / "forest.json").write_text(json.dumps({"start": [0, 0, 1.5], "goal": [20, 0, 1.5]}))
    argv = [a.replace("{T}", str(tmp_path)) for a in argv]
    assert exit_status(lambda: cli_main(argv + ["--quiet"] * (argv[0] == "eval"))) == 2
    assert words in one_line_error(capsys.readouterr().err)
    assert sorted(os.listdir(tmp_path)) == ["binary.csv", "forest.json"]


@pytest.mark.parametrize("raised, status, words", [
    ("diverged", 3, "diverged: iteration 4: the loss is nan"),
    ("interrupted", 130, "stopped by SIGINT before iteration 4"),
])
def test_a_training_inside_any_command_ends_with_trains_statuses(capsys, raised, status, words):
    """`demo` and `compare` train too: their divergence is exit 3, their stop 130 / 143."""
    import argparse

    from policies.cli.main import run_command
    from policies.runloop import TrainingDiverged, TrainingInterrupted

    def command(args):
        if raised == "diverged":
            raise TrainingDiverged("iteration 4: the loss is nan")
        raise TrainingInterrupted("stopped by SIGINT before iteration 4; checkpoint kept", signal.SIGINT)

    assert run_command(argparse.Namespace(command="demo", func=command)) == status
    line = one_line_error(capsys.readouterr().err)
    assert line.startswith("taichi-quad demo: ") and words in line


def test_the_exit_status_table_covers_every_command():
    from policies.cli.main import build_parser

    with open(os.path.join(ROOT, "docs", "exit-statuses.md")) as f:
        rows = [line for line in f if line.startswith("| `")]
    documented = {row.split("`")[1] for row in rows}
    commands = set(build_parser()._subparsers._group_actions[0].choices)
    assert commands == documented, (commands - documented, documented - commands)


def test_compare_refuses_a_method_folder_that_another_run_holds(tmp_path, capsys):
    from policies.runfolder import RunLock

    folder = tmp_path / "cmp" / "bptt_decay"
    folder.mkdir(parents=True)
    with RunLock(str(folder)):
        status = cli_main(["compare", "--budget", "48", "--preset", "tiny", "--methods", "bptt_decay",
                           "--episodes", "1", "--out", str(tmp_path / "cmp")])
        assert status == 2
        assert "in use by another run" in one_line_error(capsys.readouterr().err)
        assert sorted(os.listdir(folder)) == [LOCK_NAME]


@pytest.mark.slow
def test_sigterm_while_render_writes_its_video_leaves_the_previous_one_and_no_partial_file(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "flight.mp4"
    out.write_bytes(b"the previous video")
    proc = popen(["render", "single_agent", "--out", out, "--width", "640", "--height", "480", "--quiet"])
    t0 = time.time()
    while not [n for n in os.listdir(tmp_path) if n != "flight.mp4"]:  # the partial video, being written
        assert proc.poll() is None and time.time() - t0 < 120, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].endswith("stopped by SIGTERM")
    assert out.read_bytes() == b"the previous video" and os.listdir(tmp_path) == ["flight.mp4"]
