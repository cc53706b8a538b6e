"""Swarm evaluation tasks (`taichi-quad eval CKPT --task swap | swarm-forest`).

A run is one group of SWARM_DRONES drones flown together in one scene (a `Swarm` of
that group size: each sees the others in its depth image and receives nothing else).
- `swap`: two sides of three start on opposite sides of a wall across the corridor
  (x = 0) with one narrow square gate (side SWAP_GATE_SIDE), each drone's goal the
  start of the drone facing it on the other side: all six must pass the gate. Each
  drone's target points at its goal, or with `SwapOptions(reference="gate")` at the
  gate until it is across (`gate_reference`).
- `swarm-forest`: six drones abreast cross a `forest` evaluation scene in the same
  direction, each to the goal straight ahead of it.

Protocol: the run ends at the first step at which every drone is within `goal_radius`
(SWARM_GOAL_RADIUS, 1.2 m) of its goal, or at the time limit. It succeeds when it ends
before the time limit and no drone collided up to its end: a drone collides with the
scene when its centre comes closer than `drone_radius` to a scene surface, and with
another drone when their centres come closer than 2 x `drone_radius`; both are checked
at SUBSTEPS points along each step's flown segment (every drone at the same fractions
of the step). Per task and target speed: success rate, completion time (mean over
successful runs of the time at which the run ended), minimum inter-drone distance, and
per drone of the group (index 0..5) the number of runs in which it collided with the
scene and with another drone.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import torch

from taichi_quad import Scene, obstacle_distance, scene_family
from taichi_quad import device as tq_device
from taichi_quad.swarm import Swarm, pairwise_distances
from taichi_quad.training_scenes import GROUND_Z, gate_wall_boxes

from ..checkpoint import load_policy
from ..device import use_device
from .evaluate import evaluate_batch, first_step, policy_observer
from .protocol import PROTOCOL, numbered_generator

TASKS = ("swap", "swarm-forest")
SWARM_DRONES = 6
"""Drones per run (one group)."""
SWARM_GOAL_RADIUS = 1.2
"""A drone has arrived within this distance (m) of its goal (paper: every drone within 1.2 m)."""
DEFAULT_SWARM_SPEEDS = (2.0,)
"""Target speeds (m/s) of the swarm tasks: inside the training range U(0.75, 3.25)."""
SUBSTEPS = 10
"""Collision checks per step along the flown segment."""
SWAP_SIDE_X = 4.0
"""The two sides start at x = -+4 m, the wall at x = 0."""
SWAP_LATERAL_SPACING = 1.5
"""A side's drones start this far (m) apart in y, centred on y = 0: -1.5, 0, 1.5 for
the task's three (`swap_lateral`)."""
SWAP_HEIGHT = 0.0
"""z (m) of starts and goals (ground at -1)."""
SWAP_GATE_SIDE = 1.0
"""Side (m) of the gate's square opening: the narrowest gate of the training scenes."""
SWAP_GATE_JITTER = (0.5, 0.2)
"""The gate's centre is drawn in y ~ U(-0.5, 0.5), z ~ U(-0.2, 0.2) per run."""
SWAP_WALL_TOP = 6.0
"""The wall rises from the ground to this height (m)."""
SWAP_WALL_HALF_WIDTH = 60.0
"""Beyond the gate wall's 9 m either side, two boxes carry the wall on to y = -+60 m:
the gate is the only way across."""
START_JITTER = 0.1
"""Std (m) of the Gaussian jitter of each start coordinate."""
FOREST_LATERAL_SPACING = 1.0
"""The forest drones fly abreast this far apart (m), centred on the family's start and
goal line: the task's six at y = -2.5, -1.5, ..., 2.5."""


SWAP_GATE_SIDE_RANGE = (0.4, 8.0)
"""Allowed gate sides (m) of `--gate-side`. The opening's centre is within 0.2 m of
z = 0, 1 m above the ground, so from a side of about 1.6 m the ground bounds it below."""
SWAP_REFERENCES = ("goal", "gate")
"""What a swap drone's target v_set points at: `goal`, its goal, a straight line through
the wall for all but the drones facing the gate (the policy must find the opening);
`gate`, the opening's centre until the drone is across the wall, then its goal (the
reference directions the paper's motion capture gave; the drones must share the gate)."""


@dataclass(frozen=True)
class SwapOptions:
    """The swap task's settings (`--gate-side`, `--swap-reference`)."""
    gate_side: float = SWAP_GATE_SIDE
    reference: str = "goal"

    def __post_init__(self):
        low, high = SWAP_GATE_SIDE_RANGE
        if not low <= self.gate_side <= high:
            raise ValueError(f"gate side must be in [{low:g}, {high:g}] m, got {self.gate_side:g}")
        if self.reference not in SWAP_REFERENCES:
            raise ValueError(f"unknown swap reference {self.reference!r}; known: {', '.join(SWAP_REFERENCES)}")


def abreast(drones: int, spacing: float) -> list[float]:
    """y (m) of `drones` drones abreast, `spacing` apart around y = 0."""
    return [(i - 0.5 * (drones - 1)) * spacing for i in range(drones)]


def swap_lateral(per_side: int) -> list[float]:
    """y (m) of a side's `per_side` drones, SWAP_LATERAL_SPACING apart around y = 0."""
    return abreast(per_side, SWAP_LATERAL_SPACING)


def swap_task(runs: int, generator: torch.Generator, dtype=torch.float32,
              gate_side: float | torch.Tensor = SWAP_GATE_SIDE, group_size: int = SWARM_DRONES):
    """`runs` swap scenes and their G x runs starts, goals and gate centres: (scene [runs],
    start [G runs, 3], goal [G runs, 3], gate [G runs, 3] the centre of each drone's run's
    opening); drones 0..G/2-1 of a run start at x = -4, the others at x = +4 (the task:
    G = 6, drones 0-2 and 3-5). `gate_side` (m): the opening's side (default the
    narrowest training gate), or one per run ([runs]; a training curriculum's)."""
    if group_size < 2 or group_size % 2:
        raise ValueError(f"a swap needs an even group of >= 2 drones, got {group_size}")
    side = torch.as_tensor(gate_side, dtype=torch.float64).expand(runs).clone()
    for value in (side.min(), side.max()):
        SwapOptions(gate_side=float(value))   # checks the side
    hole_y = SWAP_GATE_JITTER[0] * (2 * torch.rand(runs, generator=generator, dtype=torch.float64) - 1)
    hole_z = SWAP_GATE_JITTER[1] * (2 * torch.rand(runs, generator=generator, dtype=torch.float64) - 1)
    wall = gate_wall_boxes(0.0, hole_y, hole_z, side, GROUND_Z, SWAP_WALL_TOP)
    inner = float(wall[0, :, 1:2].abs().add(wall[0, :, 4:5]).max())   # |y| where the gate wall ends
    half_z, centre_z = 0.5 * (SWAP_WALL_TOP - GROUND_Z), 0.5 * (SWAP_WALL_TOP + GROUND_Z)
    half_y = 0.5 * (SWAP_WALL_HALF_WIDTH - inner)
    extension = torch.tensor([[0.0, sign * (inner + half_y), centre_z, float(wall[0, 0, 3]), half_y, half_z]
                              for sign in (-1.0, 1.0)], dtype=torch.float64)
    wall = torch.cat([wall, extension.expand(runs, 2, 6)], dim=1)
    scene = Scene.create(boxes=wall, ground_z=GROUND_Z, name="swap", batch_size=runs, dtype=dtype)
    left = [(-SWAP_SIDE_X, y, SWAP_HEIGHT) for y in swap_lateral(group_size // 2)]
    right = [(SWAP_SIDE_X, y, SWAP_HEIGHT) for y in swap_lateral(group_size // 2)]
    start = torch.tensor(left + right, dtype=torch.float64).repeat(runs, 1)
    goal = torch.tensor(right + left, dtype=torch.float64).repeat(runs, 1)
    start = start + START_JITTER * torch.randn(start.shape, generator=generator, dtype=torch.float64)
    gate = torch.stack([torch.zeros(runs, dtype=torch.float64), hole_y, hole_z], -1).repeat_interleave(group_size, 0)
    return scene, start.to(dtype), goal.to(dtype), gate.to(dtype)


def gate_reference(start: torch.Tensor, goal: torch.Tensor, gate: torch.Tensor):
    """The swap's reference through its gate (`SwapOptions.reference` "gate"), for `rollout`'s
    `reference`: a drone still on its start's side of the wall (x = 0) is given the
    direction to the gate opening's centre `gate` [B, 3], at the distance to its goal
    (so at full target speed until near the goal); once across, its goal."""
    side = torch.sign(start[:, 0])

    def reference(p: torch.Tensor) -> torch.Tensor:
        before = (p[:, 0] * side > 0)[:, None]
        to_gate = gate - p
        direction = to_gate / to_gate.norm(dim=1, keepdim=True).clamp_min(1e-6)
        return torch.where(before, p + direction * (goal - p).norm(dim=1, keepdim=True), goal)
    return reference


def swarm_forest_task(runs: int, generator: torch.Generator, speed: float | None, dtype=torch.float32,
                      group_size: int = SWARM_DRONES, speed_multiplier: float = 1.0):
    """`runs` forest scenes (the `forest` family) with G drones abreast each,
    FOREST_LATERAL_SPACING apart (the task: G = 6): (scene [runs], start [G runs, 3], goal
    [G runs, 3], max_speed [G runs]). `speed`: every run's target speed (m/s), or None for
    one drawn per run as in training (times `speed_multiplier`)."""
    scene, start, goal, max_speed = scene_family("forest", runs, generator, max_speed=speed,
                                                 speed_multiplier=speed_multiplier, dtype=torch.float64)
    offset = torch.zeros(group_size, 3, dtype=torch.float64)
    offset[:, 1] = torch.tensor(abreast(group_size, FOREST_LATERAL_SPACING), dtype=torch.float64)
    start = (start.repeat_interleave(group_size, 0) + offset.repeat(runs, 1))
    goal = (goal.repeat_interleave(group_size, 0) + offset.repeat(runs, 1))
    start = start + START_JITTER * torch.randn(start.shape, generator=generator, dtype=torch.float64)
    return scene.to(dtype), start.to(dtype), goal.to(dtype), max_speed.repeat_interleave(group_size).to(dtype)


@dataclass
class SwarmOutcome:
    """Per run (R runs of G drones) and per drone ([R, G])."""
    success: torch.Tensor            # [R] bool
    collision: torch.Tensor          # [R] bool: some drone collided up to the run's end
    timeout: torch.Tensor            # [R] bool
    end_step: torch.Tensor           # [R] first step with every drone arrived, else T - 1
    completion_time: torch.Tensor    # [R] s: time at the end of step end_step
    min_inter_drone: torch.Tensor    # [R] m: smallest centre distance up to the end
    scene_collision: torch.Tensor    # [R, G] bool
    drone_collision: torch.Tensor    # [R, G] bool


def classify_swarm(p: torch.Tensor, start: torch.Tensor, goal: torch.Tensor, dt: torch.Tensor, scene: Scene,
                   group_size: int, drone_radius: float, goal_radius: float = SWARM_GOAL_RADIUS,
                   substeps: int = SUBSTEPS) -> SwarmOutcome:
    """The outcome of R = B / G runs from positions p [T, B, 3] after each step (start
    [B, 3] before the first), goals [B, 3], step durations dt [T, B], the runs' scenes
    (batch 1 or R); see the module docstring."""
    T, B, _ = p.shape
    G, R = int(group_size), B // int(group_size)
    p, start, goal = p.double(), start.double(), goal.double()
    before = torch.cat([start[None], p[:-1]])
    frac = torch.arange(1, substeps + 1, dtype=torch.float64) / substeps
    samples = before[:, None] + (p - before)[:, None] * frac[None, :, None, None]       # [T, S, B, 3]
    # Scene distance: the points of a run's drones against the run's scene.
    per_run = samples.permute(2, 0, 1, 3).reshape(R, G * T * substeps, 3).contiguous()
    device = tq_device()  # the kernels' device; the statistics stay on the CPU
    scene_d = obstacle_distance(scene.to(torch.float64, device), per_run.to(device)).cpu()
    scene_d = scene_d.reshape(B, T, substeps).amin(-1).T   # [T, B]
    pair = pairwise_distances(samples, G).amin(-1).amin(1)                                           # [T, B]
    scene_hit = scene_d < drone_radius
    drone_hit = pair < 2 * drone_radius
    arrived = ((p - goal[None]).norm(dim=-1) < goal_radius).reshape(T, R, G).all(-1)                  # [T, R]
    first_all = first_step(arrived)
    end = first_all.clamp(max=T - 1)
    until = (torch.arange(T)[:, None] <= end[None]).repeat_interleave(G, dim=1)                       # [T, B]
    scene_collision = (scene_hit & until).any(0).reshape(R, G)
    drone_collision = (drone_hit & until).any(0).reshape(R, G)
    collision = (scene_collision | drone_collision).any(1)
    success = (first_all < T) & ~collision
    timeout = ~success & ~collision
    clock = torch.cumsum(dt.double(), 0)[:, ::G]                                                       # [T, R]
    completion = clock.gather(0, end[None])[0]
    min_pair = torch.where(until, pair, torch.full_like(pair, math.inf)).amin(0).reshape(R, G).amin(1)
    return SwarmOutcome(success, collision, timeout, end, completion, min_pair, scene_collision, drone_collision)


def summarize_swarm(outcome: SwarmOutcome) -> dict:
    ok = outcome.success
    return {"episodes": int(ok.numel()),
            "success_rate": float(ok.double().mean()),
            "collision_rate": float(outcome.collision.double().mean()),
            "timeout_rate": float(outcome.timeout.double().mean()),
            "completion_time": float(outcome.completion_time[ok].mean()) if ok.any() else None,
            "min_inter_drone_distance": float(outcome.min_inter_drone.min()),
            "mean_min_inter_drone_distance": float(outcome.min_inter_drone.mean()),
            "scene_collisions_per_drone": outcome.scene_collision.sum(0).tolist(),
            "drone_collisions_per_drone": outcome.drone_collision.sum(0).tolist()}


def task_batch(task: str, runs: int, speed: float, seed: int, swap: SwapOptions = SwapOptions()):
    """(scene [runs], start [6 runs, 3], goal [6 runs, 3], gate [6 runs, 3] or None) of a
    task, deterministic in (seed, speed); `swap.gate_side`: the swap gate's (the same
    draws at every side)."""
    if task not in TASKS:
        raise ValueError(f"unknown swarm task {task!r}; known: {', '.join(TASKS)}")
    g = numbered_generator(seed, TASKS.index(task), speed)
    if task == "swap":
        return swap_task(runs, g, gate_side=swap.gate_side)
    return (*swarm_forest_task(runs, g, speed)[:3], None)


def task_swarm(cfg) -> Swarm:
    """The evaluation swarm: groups of SWARM_DRONES, the largest drone radius of training."""
    return Swarm(group_size=SWARM_DRONES, radius=float(cfg.drone_radius_range[1]),
                 height_ratio=float(cfg.drone_height_ratio))


def fly_task(policy, cfg, task: str, runs: int, speed: float, seed: int, drone_radius: float,
             goal_radius: float, time_limit: float | None = None, env_type=None,
             swap: SwapOptions = SwapOptions()):
    """Fly `runs` runs of a task; returns (scene, Trajectory, SwarmOutcome, env)."""
    scene, start, goal, gate = task_batch(task, runs, speed, seed, swap)
    device = tq_device()  # the reference is evaluated where the rollout runs
    reference = (gate_reference(start.to(device), goal.to(device), gate.to(device))
                 if task == "swap" and swap.reference == "gate" else None)
    kwargs = {} if env_type is None else {"env_type": env_type}
    observer = policy_observer(policy, cfg, start.shape[0], seed).replace(reference=reference,
                                                                         record_depth=env_type is not None)
    traj, _, env = evaluate_batch(policy, cfg, scene, start, goal, speed, seed, drone_radius, goal_radius,
                                  time_limit=time_limit, swarm=task_swarm(cfg), observer=observer, **kwargs)
    outcome = classify_swarm(traj.p.detach(), traj.start, traj.goal, traj.dt, scene, SWARM_DRONES, drone_radius,
                             goal_radius)
    return scene, traj, outcome, env


def _mean_where(x: torch.Tensor, ok: torch.Tensor) -> float | None:
    """Mean of x over the drones of successful runs (None: no success)."""
    return float(x[ok].mean()) if bool(ok.any()) else None


def evaluate_swarm(checkpoint: str, task: str, speeds=DEFAULT_SWARM_SPEEDS, episodes: int = 50, seed: int = 0,
                   drone_radius: float = PROTOCOL.collision_radius, goal_radius: float = SWARM_GOAL_RADIUS,
                   time_limit: float | None = None, plots_dir: str | None = None, progress=print,
                   swap: SwapOptions | None = None, device: str = "cpu") -> dict:
    """The task's rows (one per target speed, `episodes` runs each) in the layout of
    `evaluate.evaluate`'s report, plus the swarm columns; `swap`: swap only; `device`
    where the simulator and the policy run."""
    if task != "swap" and swap is not None:
        raise ValueError(f"swap options (gate side, reference) apply to the swap task, not {task}")
    swap = swap or SwapOptions()
    torch_device = use_device(device)
    policy, cfg = load_policy(checkpoint)
    policy = policy.to(torch_device)
    if task == "swap" and swap.reference == "gate" and not getattr(policy, "use_velocity", True):
        raise ValueError("--swap-reference gate steers by the drone's position; an odometry-free policy flies its "
                         "target frozen at the start and never sees a reference (use the default, goal)")
    results, examples = [], {}
    for speed in speeds:
        scene, traj, outcome, _ = fly_task(policy, cfg, task, episodes, speed, seed, drone_radius, goal_radius,
                                           time_limit, swap=swap)
        speed_b = traj.v.detach().norm(dim=-1)
        ok = outcome.success.repeat_interleave(SWARM_DRONES)
        row = {"scene": task, "target_speed": float(speed), **summarize_swarm(outcome),
               "avg_speed": _mean_where(speed_b.mean(0), ok), "peak_speed": _mean_where(speed_b.amax(0), ok)}
        results.append(row)
        examples[float(speed)] = (scene, traj, outcome)
        if progress:
            progress(format_swarm_row(row))
    report = {"results": results, "checkpoint": checkpoint, "seed": seed, "task": task,
              "drones_per_run": SWARM_DRONES, "drone_radius": drone_radius, "goal_radius": goal_radius}
    if task == "swap":
        report["gate_side"] = float(swap.gate_side)
        report["swap_reference"] = swap.reference
    if plots_dir:
        report["plots"] = write_swarm_plots(plots_dir, task, examples, policy, cfg, seed, drone_radius, goal_radius,
                                            time_limit, swap)
    return report


def write_swarm_plots(plots_dir: str, task: str, examples: dict, policy, cfg, seed: int, drone_radius: float,
                      goal_radius: float, time_limit: float | None, swap: SwapOptions = SwapOptions()) -> list[str]:
    """Per speed: the top-down trajectories of run 0 coloured by drone and time; for the
    lowest speed an animation (GIF) of one run; all or none (`runfolder.atomic_folder`)."""
    from ..runfolder import atomic_folder
    from . import figures, video

    names = []
    with atomic_folder(plots_dir) as stage:
        for speed, (scene, traj, outcome) in examples.items():
            fig = figures.swarm_trajectories_figure(traj, scene, SWARM_DRONES, run=0,
                                                    end_step=int(outcome.end_step[0]), drone_radius=drone_radius)
            verdict = ("success" if bool(outcome.success[0])
                       else "collision" if bool(outcome.collision[0]) else "timeout")
            fig.axes[0].set_title(f"{task}, target {speed:g} m/s, run 0: {verdict}")
            names.append(f"{task}_{speed:g}ms.png")
            figures.save_figure(fig, os.path.join(stage, names[-1]), dpi=110, bbox_inches="tight")
        speed = min(examples)
        flight = swarm_flight(policy, cfg, task, speed, seed, drone_radius, goal_radius, time_limit,
                              swap=swap)
        names.append(f"{task}_{speed:g}ms.gif")
        video.write_video(os.path.join(stage, names[-1]), flight, cfg.sim.dt)
    return [os.path.join(plots_dir, name) for name in names]


ANIMATION_FPV = (160, 120)
"""(width, height) of the animation's first-person view."""


def swarm_flight(policy, cfg, task: str, speed: float, seed: int, drone_radius: float, goal_radius: float,
                 time_limit: float | None = None, view: int = 0, swap: SwapOptions = SwapOptions()):
    """One run of a task recorded for `video.write_video` (every drone on the map, drone
    `view`'s first-person view with the other drones in it)."""
    from . import video

    width, height = ANIMATION_FPV

    class SwarmRecordingEnv(video.recording_env_type(width, height, view)):
        def _keep(self) -> None:
            super()._keep()
            with torch.no_grad():
                self.record["fpv"][-1] = render_with_swarm(self, width, height)[view]

    scene, traj, outcome, env = fly_task(policy, cfg, task, 1, speed, seed, drone_radius, goal_radius,
                                         time_limit, env_type=SwarmRecordingEnv, swap=swap)
    rec = env.record
    K = traj.p.shape[0]
    stack = lambda xs: torch.stack(xs[:K]).double().cpu().numpy()  # noqa: E731
    dt = traj.dt.double().numpy()
    import numpy as np
    clock = np.concatenate([np.zeros((1, dt.shape[1])), np.cumsum(dt, axis=0)[:-1]], axis=0)
    end = int(outcome.end_step[0])
    return video.Flight(scene=scene, p=stack(rec["p"]), v=stack(rec["v"]), clearance=stack(rec["clearance"]),
                        time=clock, fpv=stack(rec["fpv"]),
                        policy_input=torch.stack([d[view] for d in traj.depth[:K]]).double().numpy(),
                        goal=traj.goal.double().numpy(), start=traj.start.double().numpy(),
                        end_step=np.full(SWARM_DRONES, end),
                        success=np.full(SWARM_DRONES, bool(outcome.success[0])),
                        collision=(outcome.scene_collision[0] | outcome.drone_collision[0]).numpy(),
                        target_speed=float(speed), view=view)


def render_with_swarm(env, width: int, height: int) -> torch.Tensor:
    """Depth [B, height, width] every drone of `env` sees now, the others of its group in it."""
    from taichi_quad import render_depth

    from .video import camera_fov
    return render_depth(env.scene, env.p.detach().contiguous(), env.camera_rotation().contiguous(), width=width,
                        height=height, fov_x_half_tan=camera_fov(env), swarm=env.swarm)


HEADER = (f"{'task':>12s} {'speed':>6s} {'runs':>5s} {'success':>8s} {'collision':>9s} {'timeout':>8s} "
          f"{'time_s':>7s} {'min_gap':>8s}  collisions per drone (scene/drone)")


def format_swarm_row(r: dict) -> str:
    t = f"{r['completion_time']:7.2f}" if r["completion_time"] is not None else f"{'-':>7s}"
    per = " ".join(f"{a}/{b}" for a, b in zip(r["scene_collisions_per_drone"], r["drone_collisions_per_drone"],
                                               strict=True))
    return (f"{r['scene']:>12s} {r['target_speed']:6.1f} {r['episodes']:5d} {r['success_rate']:8.2f} "
            f"{r['collision_rate']:9.2f} {r['timeout_rate']:8.2f} {t} {r['min_inter_drone_distance']:8.2f}  {per}")


def format_swarm_table(report: dict) -> str:
    return "\n".join([HEADER] + [format_swarm_row(r) for r in report["results"]])
