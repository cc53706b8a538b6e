"""One policy step as a standalone model (ONNX or TorchScript) for a flight computer.

The exported step is the network alone: depth input, state vector and hidden state in;
the head's acceleration command, its velocity estimate (both in the yaw-aligned frame Y)
and the new hidden state out. Building the state vector and turning the command into
the world-frame thrust acceleration stay in `policies.observation` (see `policies.deploy.pilot`).

Inputs and outputs (batch dimension N, dynamic; float32):

| name | shape | meaning |
|---|---|---|
| `depth` | `[N, 12, 16]` | the policy's depth input (normalised, max-pooled), or with `raw_depth` |
| `depth_m` | `[N, 48, 64]` | the camera's planar depth image in metres (normalised and pooled inside, no noise) |
| `state` | `[N, 10]` (`[N, 7]` odometry-free) | target velocity, up axis, margin[, velocity] in Y |
| `hidden` | `[N, 192]` | the GRU's hidden state (zeros at the start of a flight) |
| `command` | `[N, 3]` | the head's net acceleration command in Y |
| `velocity_estimate` | `[N, 3]` | the head's velocity estimate in Y |
| `hidden_out` | `[N, 192]` | the hidden state to feed to the next step |
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch import nn

from taichi_quad import QuadEnv, scene_family
from taichi_quad.render import DEPTH_CLAMP, DEPTH_INPUT_OFFSET, DEPTH_INPUT_SCALE, POLICY_POOL, depth_to_policy_input

from ..network import FEATURE_DIM, CRNNPolicy
from ..observation import state_dim
from ..rollout import rollout

FORMATS = ("onnx", "torchscript")
ONNX_OPSET = 17
INPUT_NAMES = ("depth", "state", "hidden")
RAW_DEPTH_INPUT_NAME = "depth_m"
OUTPUT_NAMES = ("command", "velocity_estimate", "hidden_out")
MATCH_TOLERANCE = 1e-5
"""Largest accepted |exported - PyTorch| on any output of a recorded step."""
PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED_POLICY = os.path.join(PACKAGE_DIR, "pretrained", "single_agent.pt")
"""The checkpoint shipped with the package (its model card: policies/pretrained/single_agent.md)."""
RECORD_SCENE = "forest"
RECORD_SPEED = 7.0
"""The recorded flight: one episode of this evaluation family at this target speed (m/s)."""


def normalised_depth(depth_m: torch.Tensor) -> torch.Tensor:
    """The policy's depth input without noise, in torch ops (exportable):
    x = 3 / clamp(depth, 0.3, 24) - 0.6, then max-pooled 4x4. `depth_m [N, H, W]`."""
    x = DEPTH_INPUT_SCALE / depth_m.clamp(*DEPTH_CLAMP) - DEPTH_INPUT_OFFSET
    return nn.functional.max_pool2d(x.unsqueeze(1), POLICY_POOL).squeeze(1)


class PolicyStep(nn.Module):
    """One step of a CRNN policy: (depth, state, hidden) -> (command, velocity estimate,
    hidden). With `raw_depth`, `depth` is the camera's image in metres."""

    def __init__(self, policy: CRNNPolicy, raw_depth: bool = False):
        super().__init__()
        self.policy = policy
        self.raw_depth = raw_depth

    def forward(self, depth: torch.Tensor, state: torch.Tensor, hidden: torch.Tensor):
        depth_input = normalised_depth(depth) if self.raw_depth else depth
        return self.policy(depth_input, state, hidden)


@dataclass
class RecordedSteps:
    """The network's inputs at each step of a rollout, batch of one, float32."""
    depth_m: torch.Tensor      # [T, 48, 64] the rendered image (metres)
    depth: torch.Tensor        # [T, 12, 16] the depth input the policy received
    state: torch.Tensor        # [T, S]
    hidden: torch.Tensor       # [T, 192] the hidden state going into the step

    def inputs(self, k: int, raw_depth: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        depth = self.depth_m if raw_depth else self.depth
        return depth[k:k + 1], self.state[k:k + 1], self.hidden[k:k + 1]


class _RecordingPolicy:
    """Delegates to the policy and keeps every step's depth input, state and hidden state."""

    def __init__(self, policy: CRNNPolicy):
        self.policy = policy
        self.use_velocity = policy.use_velocity
        self.depth, self.state, self.hidden = [], [], []

    def initial_hidden(self, batch_size: int) -> torch.Tensor:
        return self.policy.initial_hidden(batch_size)

    def encode_depth(self, depth_input):
        self.depth.append(depth_input.detach().clone())
        return self.policy.encode_depth(depth_input)

    def recurrent_step(self, feature, state, hidden):
        self.state.append(state.detach().clone())
        self.hidden.append(hidden.detach().clone())
        return self.policy.recurrent_step(feature, state, hidden)


class _RecordingEnv(QuadEnv):
    """A QuadEnv that keeps every rendered depth image."""

    def render_depth(self, max_depth: float | None = None):
        image = super().render_depth()  # recorded whole (to NO_HIT_DEPTH), as a camera gives it
        self.frames.append(image.detach().clone())
        return image if max_depth is None else image.clamp(max=max_depth)


def record_steps(policy: CRNNPolicy, cfg, steps: int = 40, seed: int = 0) -> RecordedSteps:
    """Fly one evaluation episode (`RECORD_SCENE` at `RECORD_SPEED`) for `steps` steps
    with `policies.rollout.rollout` and record the network's inputs at every step."""
    generator = torch.Generator().manual_seed(seed)
    scene, start, goal, _ = scene_family(RECORD_SCENE, 1, generator, max_speed=RECORD_SPEED)
    env = _RecordingEnv(cfg.sim.replace(batch_size=1), seed=seed)
    env.frames = []
    env.reset(start=start.float().contiguous(), goal=goal.float().contiguous(), scene=scene)
    recorder = _RecordingPolicy(policy)
    margin = 0.5 * (cfg.margin_min + cfg.margin_max)
    with torch.no_grad():
        rollout(recorder, env, steps, torch.full((1,), RECORD_SPEED), torch.full((1,), margin), generator,
                substeps=cfg.substeps)
    n = len(recorder.depth)
    cat = lambda xs: torch.cat(xs[:n]).float()
    return RecordedSteps(depth_m=cat(env.frames), depth=cat(recorder.depth), state=cat(recorder.state),
                         hidden=cat(recorder.hidden))


def example_inputs(policy: CRNNPolicy, raw_depth: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Zero-valued inputs of a batch of one with the exported step's shapes."""
    h, w = policy.input_hw
    depth_hw = (h * POLICY_POOL, w * POLICY_POOL) if raw_depth else (h, w)
    return (torch.zeros(1, *depth_hw), torch.zeros(1, state_dim(policy.use_velocity)),
            torch.zeros(1, FEATURE_DIM))


def input_names(raw_depth: bool) -> tuple[str, ...]:
    return ((RAW_DEPTH_INPUT_NAME,) if raw_depth else INPUT_NAMES[:1]) + INPUT_NAMES[1:]


def export_policy(policy: CRNNPolicy, fmt: str, out: str, raw_depth: bool = False) -> str:
    """Write one step of `policy` as `fmt` ("onnx" or "torchscript") to `out`."""
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r} is not one of {FORMATS}")
    folder = os.path.dirname(os.path.abspath(out))
    os.makedirs(folder, exist_ok=True)
    step = PolicyStep(policy, raw_depth).eval()
    example = example_inputs(policy, raw_depth)
    if fmt == "torchscript":
        with torch.no_grad():
            traced = torch.jit.trace(step, example)
        traced.save(out)
        return out
    try:
        import onnx  # noqa: F401 - the exporter needs it
    except ImportError:
        raise ValueError("ONNX export needs the 'onnx' package: pip install 'taichi-quad[deploy]'") from None
    names = input_names(raw_depth)
    batch = {0: "batch"}
    # The TorchScript-based exporter (dynamo=False): it needs only `onnx`.
    torch.onnx.export(step, example, out, input_names=list(names), output_names=list(OUTPUT_NAMES),
                      dynamic_axes={name: batch for name in names + OUTPUT_NAMES}, opset_version=ONNX_OPSET,
                      dynamo=False)
    return out


def onnx_session(path: str, threads: int = 1):
    """An onnxruntime session on the CPU with `threads` intra-op threads, run sequentially."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ValueError("running ONNX needs 'onnxruntime': pip install 'taichi-quad[deploy]'") from None
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(path, sess_options=options, providers=["CPUExecutionProvider"])


def exported_runner(path: str, fmt: str, raw_depth: bool):
    """fn(depth, state, hidden) -> (command, velocity estimate, hidden) as torch tensors,
    running the exported file."""
    if fmt == "torchscript":
        module = torch.jit.load(path)

        def run_torchscript(*inputs):
            with torch.no_grad():
                return tuple(module(*inputs))
        return run_torchscript
    session = onnx_session(path)
    names = input_names(raw_depth)

    def run_onnx(*inputs):
        outputs = session.run(list(OUTPUT_NAMES), {n: x.numpy() for n, x in zip(names, inputs, strict=True)})
        return tuple(torch.from_numpy(o) for o in outputs)
    return run_onnx


def reference_step(policy: CRNNPolicy, depth, state, hidden, raw_depth: bool):
    """The PyTorch step the export must match; with `raw_depth`, the image is made into
    the policy input by the simulator's own (Taichi) kernel, without noise."""
    depth_input = depth_to_policy_input(depth, noise_std=0.0) if raw_depth else depth
    with torch.no_grad():
        return policy(depth_input, state, hidden)


def max_difference(policy: CRNNPolicy, path: str, fmt: str, recorded: RecordedSteps, raw_depth: bool) -> float:
    """Largest |exported - PyTorch| over every output of every recorded step."""
    run = exported_runner(path, fmt, raw_depth)
    worst = 0.0
    for k in range(recorded.state.shape[0]):
        inputs = recorded.inputs(k, raw_depth)
        expected = reference_step(policy, *inputs, raw_depth)
        got = run(*inputs)
        worst = max(worst, max(float((g - e).abs().max()) for g, e in zip(got, expected, strict=True)))
    return worst
