"""The loop every trainer shares (policies.runloop), on a stand-in iteration: signals,
checkpoint cadence and the messages of a run that fails."""
import json
import os
import signal

import pytest
import torch

from policies import runloop as L


class Writes:
    """A checkpoint `write` that records what it was asked to write."""

    def __init__(self):
        self.calls = []

    def __call__(self, iteration, extra):
        self.calls.append((iteration, extra))


def logged(folder):
    with open(os.path.join(folder, "metrics.jsonl")) as f:
        return [json.loads(line)["iter"] for line in f]


def test_a_first_signal_stops_before_the_next_iteration_and_writes_the_checkpoint_of_the_iterations_done(tmp_path):
    writes = Writes()
    checkpoint = L.Checkpointer(str(tmp_path / "checkpoint.pt"), writes, every_s=1e9)
    with L.StopSignals() as signals, pytest.raises(L.TrainingInterrupted) as stopped:
        with L.RunLoop(range(0, 10), signals, checkpoint, L.MetricsLog(str(tmp_path), 0, False, False)) as loop:
            for it in loop:
                loop.record({"iter": it})
                if it == 2:
                    os.kill(os.getpid(), signal.SIGTERM)
            loop.stop_if_signalled(lambda name, done: f"{name} after {done}", extra={"interrupted": True})
    assert str(stopped.value) == "SIGTERM after 3" and stopped.value.exit_status == 143
    assert not stopped.value.immediate
    assert writes.calls == [(3, {"interrupted": True})]
    assert logged(tmp_path) == [0, 1, 2]


def test_a_second_signal_stops_at_once_flagged_and_names_the_checkpoint_kept(tmp_path):
    writes = Writes()
    checkpoint = L.Checkpointer(str(tmp_path / "checkpoint.pt"), writes, every_s=0.0)
    before = signal.getsignal(signal.SIGINT)
    with L.StopSignals() as signals, pytest.raises(L.TrainingInterrupted) as stopped:
        with L.RunLoop(range(0, 10), signals, checkpoint) as loop:
            for it in loop:
                if it == 2:
                    os.kill(os.getpid(), signal.SIGINT)
                    os.kill(os.getpid(), signal.SIGINT)
    assert stopped.value.immediate and stopped.value.exit_status == 130
    assert str(stopped.value) == (f"stopped at once by a second SIGINT; the checkpoint of iteration 2 is kept in "
                                  f"{tmp_path / 'checkpoint.pt'}")
    assert [it for it, _ in writes.calls] == [1, 2]
    assert signal.getsignal(signal.SIGINT) is before   # the handler is given back


def test_a_checkpoint_is_written_after_an_iteration_once_every_s_have_passed(tmp_path, monkeypatch):
    clock = [0.0]
    monkeypatch.setattr("policies.runloop.time.time", lambda: clock[0])
    writes = Writes()
    checkpoint = L.Checkpointer(str(tmp_path / "checkpoint.pt"), writes, every_s=10.0)
    with L.StopSignals() as signals, L.RunLoop(range(0, 6), signals, checkpoint) as loop:
        for _ in loop:
            clock[0] += 4.0
    assert [it for it, _ in writes.calls] == [3, 6]   # after 12 s and after 24 s


def test_a_divergence_says_which_checkpoint_is_kept_and_a_resumed_run_keeps_its_own(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"the resumed run's")
    checkpoint = L.Checkpointer(str(path), Writes(), every_s=1e9, resume=str(path), start=4)
    with L.StopSignals() as signals, pytest.raises(L.TrainingDiverged) as diverged:
        with L.RunLoop(range(4, 9), signals, checkpoint, prefix="rank 0, ") as loop:
            for it in loop:
                raise L.TrainingDiverged(f"iteration {it}: loss is nan")
    assert str(diverged.value) == f"rank 0, iteration 4: loss is nan; the checkpoint of iteration 4 (before it) " \
                                  f"is kept in {path}"
    fresh = L.Checkpointer(str(tmp_path / "other.pt"), Writes(), every_s=30.0)
    assert fresh.kept() == "no checkpoint was written yet (one is written every 30 s), so none is kept"


def test_a_resumed_log_is_cut_back_to_its_first_iteration_and_a_fresh_one_is_emptied(tmp_path):
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps({"iter": i}) + "\n" for i in range(5)))
    L.MetricsLog(str(tmp_path), 3, resumed=True, tensorboard=False)
    assert logged(tmp_path) == [0, 1, 2]
    L.MetricsLog(str(tmp_path), 0, resumed=False, tensorboard=False)
    assert logged(tmp_path) == []


def test_weights_beyond_the_limit_or_not_finite_count_as_diverged():
    policy = torch.nn.Linear(2, 2)
    assert L.weights_divergence(policy) is None
    with torch.no_grad():
        policy.weight[0, 0] = 101.0
    assert "|w| = 101 > 100" in L.weights_divergence(policy)
    with torch.no_grad():
        policy.bias[1] = float("nan")
    assert L.weights_divergence(policy) == "weight bias is not finite"


def test_a_simulated_velocity_beyond_its_limit_stops_the_run_naming_the_iteration():
    class Flight:
        p = torch.zeros(3, 2, 3)
        v = torch.zeros(3, 2, 3)
        a = torch.zeros(3, 2, 3)

    Flight.v[2, 1, 0] = 600.0
    with pytest.raises(L.TrainingDiverged, match=r"iteration 7: the simulated velocity reached 600 \(limit 500\)"):
        L.check_divergence(7, Flight, torch.nn.Linear(1, 1))
