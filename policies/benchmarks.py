"""The project's benchmarks (`taichi-quad bench` runs them, `policies.cli.bench`).

Each benchmark is a function returning a flat dict of named numbers (`BENCHMARKS`);
`benchmark_names` picks those a run does, `machine_rows` says where they ran.
"""
from __future__ import annotations

import os
import time

import torch


def _sync() -> None:
    """Wait for the GPU's queued work (Taichi's and torch's) when running on CUDA, so a
    timing covers it."""
    from taichi_quad import device

    if device().type == "cuda":
        import taichi as ti
        ti.sync()
        torch.cuda.synchronize()


def _timeit(fn, repeats: int, warmup: int = 3) -> float:
    """Median wall time of `fn()` in seconds."""
    for _ in range(warmup):
        fn()
    _sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def bench_step(batch_size: int = 64) -> dict:
    """Forward + backward of one dynamics step at B = 64, float32 (on the running device)."""
    from taichi_quad import QuadEnv, SimConfig
    from taichi_quad import dynamics as dyn

    env = QuadEnv(SimConfig(batch_size=batch_size), seed=0).reset(scene=None)
    state = env.state.clone().requires_grad_(True)
    action = torch.zeros(batch_size, 3, device=env.device)
    action[:, 2] = 9.81
    action.requires_grad_(True)
    env.step(action.detach())
    params = dyn.pack_params(dt=1 / 15, latency_lambda=12.0, thrust_scale=1.0, drag_quadratic=0.0,
                             drag_linear=0.375, drag_linear_up=0.375, wind=(0.0, 0.0, 0.0),
                             disturbance=(0.0, 0.0, 0.0), heading=(1.0, 0.0, 0.0), yaw_rate=6.0,
                             gravity=(0.0, 0.0, -9.80665), batch_size=batch_size,
                             dtype=torch.float32).to(env.device)
    grad = torch.ones(batch_size, dyn.STATE_DIM, device=env.device)

    def fwd_bwd():
        out = dyn.dynamics_step(state, action, params, 0.92, "state")
        out.backward(grad)

    horizon = 150

    def rollout_fwd_bwd():
        x = state
        for _ in range(horizon):
            x = dyn.dynamics_step(x, action, params, 0.92, "state")
        x.backward(grad)

    def fwd():
        with torch.no_grad():
            dyn.dynamics_step(state, action, params, 0.92, "state")

    def env_step():
        with torch.no_grad():
            env.step(action.detach())

    return {
        # Per step of a 150-step rollout, forward then one backward (as in training).
        "step_fwd_bwd_ms": 1e3 * _timeit(rollout_fwd_bwd, 30) / horizon,
        # One isolated step: includes starting the autograd engine once per step.
        "step_fwd_bwd_isolated_ms": 1e3 * _timeit(fwd_bwd, 2000),
        "step_fwd_ms": 1e3 * _timeit(fwd, 2000),
        "env_step_fwd_ms": 1e3 * _timeit(env_step, 1000),
    }


BREAKDOWN = ("episodes", "sim", "render", "distance", "network_fwd", "rollout_other", "loss", "backward",
             "sim_backward", "stem_replay", "optimizer")
"""The parts of one training iteration that `_iteration_breakdown` times, in order;
`sim_backward` and `stem_replay` are parts of `backward`."""


def _iteration_breakdown(cfg, policy, optimizer, iteration: int) -> dict:
    """Seconds of each part of one `train_iteration`, made of the same calls, timed:
    episodes (scenes and resets), sim (`QuadEnv.step` forward), render (depth image and
    policy input), distance (obstacle distances), network_fwd (the policy's calls in the
    rollout), rollout_other (the rest of the rollout: observations, records), loss,
    backward (`loss.backward()` and the stem replay; of it, sim_backward: the dynamics
    gradient kernels, stem_replay: the replay), optimizer (clipping and the AdamW step)."""
    from taichi_quad import QuadEnv
    from taichi_quad import dynamics as dyn

    from .bptt.iteration import episode_env, fly
    from .bptt.losses import loss_terms
    from .rollout import replay_stem

    seconds = dict.fromkeys(BREAKDOWN, 0.0)

    def timed(key, fn):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            _sync()
            seconds[key] += time.perf_counter() - t0
            return out
        return call

    class TimedEnv(QuadEnv):
        step = timed("sim", QuadEnv.step)
        depth_input = timed("render", QuadEnv.depth_input)
        obstacle_distance = timed("distance", QuadEnv.obstacle_distance)

    step_vjp = dyn.step_vjp
    t0 = time.perf_counter()
    episodes = timed("episodes", episode_env)(cfg, iteration, env_type=TimedEnv)
    policy.encode_depth = timed("network_fwd", policy.encode_depth)
    policy.recurrent_step = timed("network_fwd", policy.recurrent_step)
    try:
        t_rollout = time.perf_counter()
        traj = fly(cfg, policy, episodes, cfg.batched_stem)
        seconds["rollout_other"] = time.perf_counter() - t_rollout - sum(
            seconds[k] for k in ("sim", "render", "distance", "network_fwd"))
    finally:
        del policy.encode_depth, policy.recurrent_step
    terms = timed("loss", loss_terms)(cfg, traj)
    optimizer.zero_grad(set_to_none=True)
    dyn.step_vjp = timed("sim_backward", step_vjp)
    try:
        t_backward = time.perf_counter()
        terms["loss"].backward()
        timed("stem_replay", replay_stem)(policy, traj)
        seconds["backward"] = time.perf_counter() - t_backward
    finally:
        dyn.step_vjp = step_vjp

    def step():
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else float("inf"))
        optimizer.step()

    timed("optimizer", step)()
    seconds["total"] = time.perf_counter() - t0
    return seconds


def bench_train() -> dict:
    """One `paper` iteration (B = 64, T = 150, simulation, rendering, loss, backward,
    AdamW step), with the stem replayed in batches and with per-step autograd; where
    its time goes (`_iteration_breakdown`, medians of 3 iterations: `train_iter_<part>_s`);
    and the bare network over the same rollout written the naive way (one forward call
    per step, one backward), for comparison. `train_iter_per_network_naive`: the median
    over those 3 iterations of the iteration's time over that of a naive network loop
    timed right after it (pairs, so that a change of the machine's load between the rows
    does not enter the ratio)."""
    from .bptt.iteration import make_optimizer, train_iteration
    from .config import preset
    from .network import CRNNPolicy, policy_for
    from .observation import depth_input_hw, state_dim

    cfg = preset("paper")
    policy = policy_for(cfg)
    optimizer, _ = make_optimizer(cfg, policy)
    iteration = iter(range(10**6))
    train_s = _timeit(lambda: train_iteration(cfg, policy, optimizer, next(iteration)), 3, warmup=1)
    cfg_naive = preset("paper")
    cfg_naive.batched_stem = False
    naive_stem_s = _timeit(lambda: train_iteration(cfg_naive, policy, optimizer, next(iteration)), 3, warmup=1)

    B, T = cfg.batch_size, cfg.horizon
    depth = torch.randn(T, B, *depth_input_hw(cfg.sim))
    state = torch.randn(T, B, state_dim(True))

    def network_naive():
        policy.zero_grad()
        h = policy.initial_hidden(B)
        loss = 0.0
        for k in range(T):
            cmd, v_est, h = policy(depth[k], state[k], h)
            loss = loss + (cmd ** 2).sum() + (v_est ** 2).sum()
        loss.backward()

    parts, ratios = [], []
    for _ in range(3):
        parts.append(_iteration_breakdown(cfg, policy, optimizer, next(iteration)))
        ratios.append(parts[-1]["total"] / _timeit(network_naive, 1, warmup=0))
    breakdown = {f"train_iter_{key}_s": sorted(p[key] for p in parts)[1] for key in (*BREAKDOWN, "total")}
    rows = {"train_iter_s": train_s, "train_iter_unbatched_stem_s": naive_stem_s,
            **breakdown,
            "network_naive_s": _timeit(network_naive, 3, warmup=1),
            "train_iter_per_network_naive": sorted(ratios)[1]}
    # The paper's stride-1 stem (8x the multiply-adds of stride 2): the same naive loop.
    policy = CRNNPolicy(first_stride=1, input_hw=depth_input_hw(cfg.sim))
    rows["network_naive_stride1_s"] = _timeit(network_naive, 2, warmup=1)
    return rows


def bench_render(batch_size: int = 64, width: int = 64, height: int = 48) -> dict:
    """Depth rendering of the paper's training scenes (30 spheres, 30 boxes, 30 vertical
    and 2 horizontal cylinders, ground, roof in half) at B = 64, 64 x 48: the culled
    Taichi kernel on cameras on the start-goal line, facing the goal, pitched up 10
    degrees; the frontal row: cameras at the start of the same scenes looking level down
    the corridor (along x, towards the goal's side), every obstacle ahead of them; and
    nearest points, 10 per env; the swarm rows: the same for B = 64 drones in
    groups of 8 sharing a scene (`group_scenes`), each seeing and counting the other 7 (on the running device)."""
    from taichi_quad import camera_rotation, device, nearest_point, random_scenes, render_depth

    g = torch.Generator().manual_seed(0)
    scene, start, goal, _ = random_scenes(batch_size, g)
    frac = 0.8 * torch.rand(batch_size, 1, generator=g)
    pos = (start + frac * (goal - start)).contiguous()
    forward = torch.nn.functional.normalize(goal - start, dim=1)
    left = torch.nn.functional.normalize(torch.cross(torch.tensor([[0.0, 0.0, 1.0]]).expand_as(forward),
                                                     forward, dim=1), dim=1)
    R = camera_rotation(torch.stack([forward, left, torch.cross(forward, left, dim=1)], dim=2), 10.0).contiguous()
    rays = batch_size * width * height
    points = (pos[:, None] + torch.randn(batch_size, 10, 3, generator=g)).contiguous().to(device())
    pos, R = pos.to(device()), R.to(device())
    taichi_s = _timeit(lambda: render_depth(scene, pos, R, width, height), 50)
    down_x = torch.zeros(batch_size, 3)
    down_x[:, 0] = torch.sign(goal[:, 0] - start[:, 0])
    frontal_R = torch.stack([down_x, torch.cross(torch.tensor([[0.0, 0.0, 1.0]]).expand_as(down_x), down_x, dim=1),
                             torch.tensor([[0.0, 0.0, 1.0]]).expand_as(down_x)], dim=2).contiguous().to(device())
    frontal_pos = start.contiguous().to(device())
    frontal_s = _timeit(lambda: render_depth(scene, frontal_pos, frontal_R, width, height), 50)
    nearest_s = _timeit(lambda: nearest_point(scene, points), 200)
    from taichi_quad.swarm import Swarm, group_scenes

    swarm = Swarm(group_size=8)
    s_scene, s_start, s_goal, _ = group_scenes(batch_size // 8, 8, g)
    s_pos = (s_start + frac * (s_goal - s_start)).contiguous()
    s_forward = torch.nn.functional.normalize((s_goal - s_start) * torch.tensor([1.0, 1.0, 0.0]), dim=1)
    s_left = torch.cross(torch.tensor([[0.0, 0.0, 1.0]]).expand_as(s_forward), s_forward, dim=1)
    s_R = camera_rotation(torch.stack([s_forward, s_left, torch.cross(s_forward, s_left, dim=1)], dim=2), 10.0)
    s_points = (s_pos[:, None] + torch.randn(batch_size, 10, 3, generator=g)).contiguous().to(pos.device)
    s_pos, s_R = s_pos.to(pos.device), s_R.contiguous().to(pos.device)
    s_render = _timeit(lambda: render_depth(s_scene, s_pos, s_R, width, height, swarm=swarm), 50)
    s_nearest = _timeit(lambda: nearest_point(s_scene, s_points, swarm=swarm), 200)
    return {
        "render_mrays_per_s": rays / taichi_s / 1e6,
        "render_ms": 1e3 * taichi_s,
        "render_frontal_mrays_per_s": rays / frontal_s / 1e6,
        "render_frontal_ms": 1e3 * frontal_s,
        "nearest_point_ms": 1e3 * nearest_s,
        "render_swarm_mrays_per_s": rays / s_render / 1e6,
        "render_swarm_ms": 1e3 * s_render,
        "nearest_point_swarm_ms": 1e3 * s_nearest,
    }


def bench_policy() -> dict:
    """One policy step (batch of one, the shipped policy) on one thread: PyTorch, and the
    exported ONNX file in onnxruntime (skipped without the `deploy` extra); each with the
    16x12 input and with the raw 64x48 depth image; and the margin against the control
    period (15 Hz)."""
    import tempfile

    from taichi_quad import SimConfig

    from .checkpoint import load_policy
    from .deploy.export import SHIPPED_POLICY, PolicyStep, example_inputs, export_policy, exported_runner

    budget_ms = 1e3 * SimConfig().dt
    policy, _ = load_policy(SHIPPED_POLICY)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows = {"policy_budget_ms": budget_ms}
    try:
        for raw in (False, True):
            suffix = "_raw_depth" if raw else ""
            step = PolicyStep(policy, raw_depth=raw).eval()
            inputs = example_inputs(policy, raw)
            with torch.no_grad():
                torch_ms = 1e3 * _timeit(lambda s=step, x=inputs: s(*x), 500, warmup=20)
            rows[f"policy_torch{suffix}_ms"] = torch_ms
            rows[f"policy_torch{suffix}_margin_x"] = budget_ms / torch_ms
            try:
                import onnxruntime  # noqa: F401
            except ImportError:
                continue
            with tempfile.TemporaryDirectory() as folder:
                path = export_policy(policy, "onnx", f"{folder}/policy.onnx", raw_depth=raw)
                run_onnx = exported_runner(path, "onnx", raw)
                onnx_ms = 1e3 * _timeit(lambda r=run_onnx, x=inputs: r(*x), 500, warmup=20)
            rows[f"policy_onnx{suffix}_ms"] = onnx_ms
            rows[f"policy_onnx{suffix}_margin_x"] = budget_ms / onnx_ms
    finally:
        torch.set_num_threads(threads)
    return rows


SCALING_BATCHES = (64, 256, 1024, 4096)
SCALING_HORIZON = 30


def bench_scaling() -> dict:
    """Cost against the batch size B on the running device (the CPU, or CUDA with
    `--device cuda`), float32, per B in SCALING_BATCHES: `QuadEnv.step` forward +
    backward per step of a 30-step rollout (`scaling_step_ms_b<B>`), and one depth frame
    with its policy input, `QuadEnv.depth_input`, in the paper's training scenes
    (`scaling_render_ms_b<B>`). Run once per device: the B where the GPU's row drops
    below the CPU's is where it overtakes."""
    from taichi_quad import QuadEnv, SimConfig

    rows = {}
    for B in SCALING_BATCHES:
        env = QuadEnv(SimConfig(batch_size=B), seed=0).reset()
        start = env.state.clone()
        hover = torch.zeros(B, 3, device=env.device)
        hover[:, 2] = env.config.gravity

        def rollout(env=env, start=start, hover=hover):
            env.state = start
            action = hover.clone().requires_grad_(True)
            for _ in range(SCALING_HORIZON):
                env.step(action)
            env.p.sum().backward()

        rows[f"scaling_step_ms_b{B}"] = 1e3 * _timeit(rollout, 5, warmup=1) / SCALING_HORIZON
        rows[f"scaling_render_ms_b{B}"] = 1e3 * _timeit(env.depth_input, 10, warmup=2)
    return rows


def bench_rigid(batch_size: int = 64) -> dict:
    """The full quadrotor (`SimConfig(dynamics="rigid")`, its default 20 substeps) against
    the point mass: one control step forward and backward per step of a 150-step
    rollout at B = 64, float32 (`rigid_step_fwd_bwd_ms`, `point_mass_step_fwd_bwd_ms`,
    their ratio); one `paper` training iteration under each model (`train_iter_rigid_s`,
    `train_iter_point_mass_s`, their ratio), one after the other, twice, medians."""
    from taichi_quad import QuadEnv, SimConfig

    from .bptt.iteration import make_optimizer, train_iteration
    from .config import preset
    from .network import policy_for

    horizon = 150
    rows = {}
    for name, dynamics in (("point_mass", "point-mass"), ("rigid", "rigid")):
        env = QuadEnv(SimConfig(batch_size=batch_size, dynamics=dynamics), seed=0).reset(scene=None)
        hover = torch.zeros(batch_size, 3, device=env.device)
        hover[:, 2] = 9.81
        start = env.state.clone()

        def rollout_fwd_bwd(env=env, hover=hover, start=start):
            env.state = start.clone().requires_grad_(True)
            for _ in range(horizon):
                env.step(hover)
            env.p.sum().backward()

        rows[f"{name}_step_fwd_bwd_ms"] = 1e3 * _timeit(rollout_fwd_bwd, 5, warmup=1) / horizon
    rows["rigid_step_per_point_mass"] = rows["rigid_step_fwd_bwd_ms"] / rows["point_mass_step_fwd_bwd_ms"]
    iteration = iter(range(10**6))
    for name, dynamics in (("point_mass", "point-mass"), ("rigid", "rigid")):
        cfg = preset("paper")
        cfg = cfg.replace(sim=cfg.sim.replace(dynamics=dynamics))
        policy = policy_for(cfg)
        optimizer, _ = make_optimizer(cfg, policy)
        def one_iteration(cfg=cfg, policy=policy, optimizer=optimizer):
            train_iteration(cfg, policy, optimizer, next(iteration))

        rows[f"train_iter_{name}_s"] = _timeit(one_iteration, 2, warmup=1)
    rows["train_iter_rigid_per_point_mass"] = rows["train_iter_rigid_s"] / rows["train_iter_point_mass_s"]
    return rows


TRAIN_BATCHES = (64, 256, 1024)


def bench_train_scaling() -> dict:
    """The `paper` preset's training iteration (T = 150; rollout, loss, backward, AdamW
    step) at each B in TRAIN_BATCHES on the running device, the policy there too
    (`train_iter_s_b<B>`, median of 2 after one warm-up), and its throughput in
    simulated drone-steps per second, B x 150 / iteration time
    (`train_drone_steps_per_s_b<B>`): the same samples in fewer, larger batches.
    `train_iter_s` is the B 64 row (the `train` benchmark's name for it on the CPU)."""
    rows = _iterations_per_batch("paper", TRAIN_BATCHES, "train_iter_s", "train_drone_steps_per_s")
    rows["train_iter_s"] = rows[f"train_iter_s_b{TRAIN_BATCHES[0]}"]
    return rows


SWARM_BATCHES = (32, 64, 128, 256)


def bench_swarm() -> dict:
    """The `swarm` preset's training iteration (groups of 4 or 8 drones per scene, gates,
    the published 180 steps) at each B in SWARM_BATCHES on the running device
    (`swarm_iter_s_b<B>`, median of 2 after one warm-up) and its throughput in simulated
    drone-steps per second, B x 180 / iteration time (`swarm_drone_steps_per_s_b<B>`):
    the batch size that pays most on this machine."""
    return _iterations_per_batch("swarm", SWARM_BATCHES, "swarm_iter_s", "swarm_drone_steps_per_s")


def _iterations_per_batch(preset_name: str, batches, seconds_key: str, throughput_key: str) -> dict:
    """One training iteration of the preset at each batch size B on the running device
    (`<seconds_key>_b<B>`, median of 2 after one warm-up) and its drone-steps per second,
    B x horizon / iteration time (`<throughput_key>_b<B>`)."""
    from taichi_quad import device

    from .bptt.iteration import make_optimizer, train_iteration
    from .config import preset
    from .network import policy_for

    rows = {}
    iteration = iter(range(10**6))
    for B in batches:
        cfg = preset(preset_name).replace(batch_size=B)
        policy = policy_for(cfg).to(device())
        optimizer, _ = make_optimizer(cfg, policy)

        def one_iteration(cfg=cfg, policy=policy, optimizer=optimizer):
            train_iteration(cfg, policy, optimizer, next(iteration))

        seconds = _timeit(one_iteration, 2, warmup=1)
        rows[f"{seconds_key}_b{B}"] = seconds
        rows[f"{throughput_key}_b{B}"] = B * cfg.horizon / seconds
    return rows


BENCHMARKS = {
    "step": bench_step,
    "rigid": bench_rigid,
    "train": bench_train,
    "render": bench_render,
    "policy": bench_policy,
    "scaling": bench_scaling,
    "swarm": bench_swarm,
    "train_scaling": bench_train_scaling,
}
CUDA_BENCHMARKS = ("step", "render", "scaling", "train_scaling", "swarm")
"""The benchmarks that run on CUDA (`--device cuda`, the policy and the trainer there
too); the others time parts of the CPU trainer (its breakdown, the rigid model's ratio)
and the deployed policy, which runs on the CPU."""


def benchmark_names(only=None, device: str = "cpu") -> list[str]:
    """The benchmarks a run does: those named in `only` (a list or a comma-separated
    string), by default all, or with `device="cuda"` those of CUDA_BENCHMARKS.
    ValueError for an unknown name, and on CUDA for one that runs on the CPU only."""
    if isinstance(only, str):
        only = [n.strip() for n in only.split(",") if n.strip()]
    names = list(BENCHMARKS if device == "cpu" else CUDA_BENCHMARKS) if not only else list(only)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; known: {sorted(BENCHMARKS)}")
    if device == "cuda":
        cpu_only = [n for n in names if n not in CUDA_BENCHMARKS]
        if cpu_only:
            raise ValueError(f"--device cuda runs {', '.join(CUDA_BENCHMARKS)}; {', '.join(cpu_only)} "
                             f"run on the CPU only")
    return names


def machine_rows(device: str) -> dict:
    """The rows that say where the benchmarks ran: torch's threads, the CPU count, the
    device (and the GPU's name on CUDA)."""
    rows: dict = {"torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "device": device}
    if device == "cuda":
        rows["cuda_device"] = torch.cuda.get_device_name()
    return rows
