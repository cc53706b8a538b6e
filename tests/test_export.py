"""The exported policy step (ONNX in onnxruntime, TorchScript) equals the PyTorch step on
inputs recorded from a real rollout of the shipped policy."""
import pytest
import torch

from policies.checkpoint import load_policy
from policies.cli.main import main
from policies.deploy.export import (
    INPUT_NAMES,
    MATCH_TOLERANCE,
    OUTPUT_NAMES,
    RAW_DEPTH_INPUT_NAME,
    SHIPPED_POLICY,
    export_policy,
    exported_runner,
    max_difference,
    normalised_depth,
    record_steps,
    reference_step,
)
from taichi_quad import depth_to_policy_input

RECORDED_STEPS = 20


@pytest.fixture(scope="module")
def shipped():
    policy, cfg = load_policy(SHIPPED_POLICY)
    return policy, cfg, record_steps(policy, cfg, steps=RECORDED_STEPS, seed=3)


def test_recording_holds_every_step_of_a_moving_flight(shipped):
    _, _, rec = shipped
    assert rec.depth.shape == (RECORDED_STEPS, 12, 16) and rec.depth_m.shape == (RECORDED_STEPS, 48, 64)
    assert rec.state.shape == (RECORDED_STEPS, 10) and rec.hidden.shape == (RECORDED_STEPS, 192)
    assert rec.hidden[0].abs().max() == 0 and rec.hidden[-1].abs().max() > 0
    assert (rec.depth_m < 24).any(), "the recorded flight should see obstacles"


@pytest.mark.parametrize("raw_depth", [False, True], ids=["depth_input", "raw_depth"])
def test_onnx_step_in_onnxruntime_matches_pytorch_on_recorded_inputs(shipped, tmp_path, raw_depth):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    policy, _, rec = shipped
    path = export_policy(policy, "onnx", str(tmp_path / "step.onnx"), raw_depth=raw_depth)
    assert max_difference(policy, path, "onnx", rec, raw_depth) <= MATCH_TOLERANCE


@pytest.mark.parametrize("raw_depth", [False, True], ids=["depth_input", "raw_depth"])
def test_torchscript_step_matches_pytorch_on_recorded_inputs(shipped, tmp_path, raw_depth):
    policy, _, rec = shipped
    path = export_policy(policy, "torchscript", str(tmp_path / "step.pt"), raw_depth=raw_depth)
    assert max_difference(policy, path, "torchscript", rec, raw_depth) <= MATCH_TOLERANCE


def test_onnx_file_has_the_documented_names_and_a_dynamic_batch(shipped, tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    policy, _, rec = shipped
    path = export_policy(policy, "onnx", str(tmp_path / "raw.onnx"), raw_depth=True)
    model = onnx.load(path)
    dims = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    inputs = {v.name: dims(v) for v in model.graph.input}
    outputs = {v.name: dims(v) for v in model.graph.output}
    assert inputs == {RAW_DEPTH_INPUT_NAME: ["batch", 48, 64], INPUT_NAMES[1]: ["batch", 10],
                      INPUT_NAMES[2]: ["batch", 192]}
    assert outputs == {OUTPUT_NAMES[0]: ["batch", 3], OUTPUT_NAMES[1]: ["batch", 3], OUTPUT_NAMES[2]: ["batch", 192]}
    # Five recorded steps in one batch give the five single-step answers.
    batch = (rec.depth_m[:5], rec.state[:5], rec.hidden[:5])
    got = exported_runner(path, "onnx", raw_depth=True)(*batch)
    expected = reference_step(policy, *batch, raw_depth=True)
    for g, e in zip(got, expected, strict=True):
        assert g.shape == e.shape and (g - e).abs().max() <= MATCH_TOLERANCE


def test_in_model_normalisation_equals_the_simulators_noise_free_policy_input():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(4, 48, 64, generator=g) * 30.0   # below the 0.3 m clamp, beyond 24 m
    depth[0, :8, :8] = 100.0                            # no hit
    assert (normalised_depth(depth) - depth_to_policy_input(depth, noise_std=0.0)).abs().max() <= 1e-6


def test_cli_export_writes_a_checked_file_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "step.pt"
    assert main(["export", SHIPPED_POLICY, "--format", "torchscript", "--out", str(out), "--check-steps", "3"]) == 0
    assert out.is_file() and "max |torchscript - pytorch| over 3 recorded steps" in capsys.readouterr().out
    assert main(["export", str(tmp_path / "missing.pt"), "--format", "onnx", "--out", str(out)]) == 2
    assert "no file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["export", SHIPPED_POLICY, "--format", "tflite", "--out", str(out)])


def test_export_refuses_its_own_checkpoint_as_output_and_leaves_it_intact(tmp_path, capsys):
    import shutil

    ckpt = tmp_path / "policy.pt"
    shutil.copy(SHIPPED_POLICY, ckpt)
    before = ckpt.read_bytes()
    assert main(["export", str(ckpt), "--format", "onnx", "--out", str(ckpt), "--check-steps", "0"]) == 2
    assert "is the checkpoint being exported" in capsys.readouterr().err
    assert ckpt.read_bytes() == before


def test_a_failed_check_keeps_the_existing_output_and_leaves_no_partial_file(tmp_path, monkeypatch, capsys):
    pytest.importorskip("onnxruntime")
    out = tmp_path / "keep.onnx"
    out.write_bytes(b"a good model")
    monkeypatch.setattr("policies.deploy.export.max_difference", lambda *a, **k: float("nan"))
    assert main(["export", "single_agent", "--format", "onnx", "--out", str(out), "--check-steps", "2"]) == 1
    err = capsys.readouterr().err
    assert "was not written" in err and "wrote" not in err
    assert out.read_bytes() == b"a good model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.onnx"]


def test_a_ppo_checkpoint_gets_one_line(tmp_path, capsys):
    import os

    ppo = os.path.join(os.path.dirname(SHIPPED_POLICY), "compare_run", "ppo", "checkpoint.pt")
    assert main(["export", ppo, "--format", "onnx", "--out", str(tmp_path / "x.onnx")]) == 2
    assert "PPO actor" in capsys.readouterr().err and not (tmp_path / "x.onnx").exists()
