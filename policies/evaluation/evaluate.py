"""`taichi-quad eval`: a deterministic evaluator of success rate and speed.

Protocol (paper, Results D; `policies.evaluation.protocol`): an episode succeeds when
the drone comes within `goal_radius` (5 m) of the goal before the time limit without
touching an obstacle (centre closer than `drone_radius` to the nearest obstacle surface). Each (scene family,
target speed) pair flies `episodes` episodes in one batch, without gradients. Speeds
are reported over successful episodes: `avg_speed` is the mean over them of each
episode's mean speed until it reached the goal, `peak_speed` the mean of their peaks.
`height_above_line` is over all episodes: the mean of each episode's mean height above
its straight start-goal line until its end (a policy's altitude bias). `stall_rate`: the
share of episodes that timed out hovering, their mean speed over the last STALL_WINDOW_S
below STALL_SPEED (a policy stuck in front of an obstacle, against one still flying).
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import torch

from taichi_quad import QuadEnv, load_scene, obstacle_distance, scene_family
from taichi_quad import device as tq_device
from taichi_quad.eval_scenes import EVALUATION_FAMILIES

from .. import runfolder
from ..checkpoint import load_policy
from ..config import TrainConfig
from ..device import use_device
from ..rollout import Observer, Trajectory, rollout
from .protocol import PROTOCOL, EvalProtocol, family_generator, scene_file_generator
from .state_estimate import DriftModel, observer_for, resolve_velocity_input, velocity_input_of

DEFAULT_SCENES = EVALUATION_FAMILIES
"""The evaluation protocol's families (every family of the registry but fig5, the
odometry-free site of `odometry-compare`)."""
DEFAULT_SPEEDS = (4.0, 7.0, 10.0, 13.0)
STALL_WINDOW_S = 5.0
STALL_SPEED = 0.5
"""A timeout is a stall when the mean speed (m/s) over the last STALL_WINDOW_S seconds of
the episode is below STALL_SPEED."""


@dataclass
class EpisodeOutcome:
    success: torch.Tensor      # [B] bool
    collision: torch.Tensor    # [B] bool
    timeout: torch.Tensor      # [B] bool
    end_step: torch.Tensor     # [B] step index of the first event (or T - 1)
    avg_speed: torch.Tensor    # [B] mean speed until end_step
    peak_speed: torch.Tensor   # [B] max speed until end_step
    height: torch.Tensor       # [B] mean height (m) above the start-goal line until end_step
    stalled: torch.Tensor      # [B] bool: a timeout hovering over the last STALL_WINDOW_S


@dataclass(frozen=True)
class Weather:
    """The air the episodes fly in. None keeps what the checkpoint trained in (the
    published randomisation: a constant wind drawn per episode, N(0, (1, 1, 0.2)^2) m/s
    per world axis, and the disturbance acceleration's std 0.2 m/s^2); `Weather(wind_std=
    (0, 0, 0), disturbance_std=0)` is calm air. An odometry-free policy cannot see a
    steady wind over open ground (the depth of a plane does not change as the drone
    drifts across it), so it is the condition that separates it from odometry."""
    wind_std: tuple[float, float, float] | None = None
    """Std (m/s) per world axis of the per-episode wind."""
    disturbance_std: float | None = None
    """Std (m/s^2) of the disturbance acceleration process."""

    def apply(self, cfg: TrainConfig) -> TrainConfig:
        """`cfg` with its simulator's wind and disturbance replaced where given."""
        given = {name: value for name, value in dataclasses.asdict(self).items() if value is not None}
        return cfg.replace(sim=cfg.sim.replace(**given)) if given else cfg


TRAINING_WEATHER = Weather()
"""The air each checkpoint trained in (every evaluation's default)."""


def flown_weather(cfg: TrainConfig) -> dict:
    """The wind and disturbance stds an evaluation flew in (its report's record)."""
    return {"wind_std": list(cfg.sim.wind_std), "disturbance_std": cfg.sim.disturbance_std}


def first_step(event: torch.Tensor) -> torch.Tensor:
    """[B] index of the first step at which `event` [T, B] holds, T where it never does."""
    never = torch.full(event.shape[1:], event.shape[0], dtype=torch.long, device=event.device)
    return torch.where(event.any(0), event.float().argmax(0), never)


def classify(traj: Trajectory, drone_radius: float, goal_radius: float) -> EpisodeOutcome:
    """First event decides: a collision (distance < drone_radius) or reaching the goal;
    neither before the last step is a timeout."""
    T = traj.p.shape[0]
    steps = torch.arange(T)[:, None]
    hit = traj.distance < drone_radius
    reached = (traj.p - traj.goal[None]).norm(dim=-1) < goal_radius
    first_hit, first_goal = first_step(hit), first_step(reached)
    success = first_goal < first_hit
    collision = first_hit <= first_goal
    collision &= first_hit < T
    timeout = ~(success | collision)
    end = torch.minimum(first_hit, first_goal).clamp(max=T - 1)
    speed = traj.v.norm(dim=-1)
    until = steps <= end[None]
    avg = (speed * until).sum(0) / until.sum(0).clamp(min=1)
    peak = torch.where(until, speed, torch.zeros_like(speed)).max(0).values
    height = height_above_line(traj.p, traj.start, traj.goal)
    time_left = traj.dt.flip(0).cumsum(0).flip(0)           # [T, B] from each step's start to the end
    last = time_left <= STALL_WINDOW_S + 1e-6
    stalled = timeout & ((speed * last).sum(0) / last.sum(0).clamp(min=1) < STALL_SPEED)
    return EpisodeOutcome(success, collision, timeout, end, avg, peak,
                          (height * until).sum(0) / until.sum(0).clamp(min=1), stalled)


def height_above_line(p: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """[T, B] z of p [T, B, 3] minus that of the start-goal segment's point at the same
    horizontal progress along it (clamped to the segment)."""
    line = (goal - start).to(p.dtype)
    across = line[:, :2]
    progress = ((p[..., :2] - start[None, :, :2]) * across[None]).sum(-1) / (across * across).sum(-1).clamp(min=1e-12)
    return p[..., 2] - (start[None, :, 2] + progress.clamp(0.0, 1.0) * line[None, :, 2])


def policy_observer(policy, cfg: TrainConfig, batch_size: int, seed: int, velocity_input: str | None = None,
                    drift: DriftModel | None = None) -> Observer:
    """The rollout's `Observer` of one batch of `batch_size` episodes flown with
    `velocity_input` (`policies.evaluation.state_estimate`; default the policy's own,
    ValueError when the policy cannot fly with it) and, with "drift", `drift`."""
    velocity_input = resolve_velocity_input(policy.use_velocity, velocity_input)
    return observer_for(velocity_input, batch_size, cfg.sim.dt, seed, drift)


def evaluate_batch(policy, cfg: TrainConfig, scene, start, goal, speed: float, seed: int,
                   drone_radius: float, goal_radius: float, time_limit: float | None = None,
                   margin: float | None = None, env_type=QuadEnv, swarm=None, observer: Observer | None = None):
    """Fly one batch of episodes until each has collided or reached the goal, or the time
    limit; returns (Trajectory, EpisodeOutcome, env). `env_type`: a QuadEnv subclass
    (the video recorder's, which keeps what the camera saw at each step). `swarm`: the
    environments fly in groups that see each other (`policies.evaluation.swarm`).
    `observer`: what the policy is fed (`policy_observer`; default the policy's own
    velocity input), the target's reference and whether the depth inputs are kept; the
    episodes end by the protocol's rule whatever its `done`."""
    B = start.shape[0]
    if observer is None:
        observer = policy_observer(policy, cfg, B, seed)
    resolve_velocity_input(policy.use_velocity, velocity_input_of(observer))  # ValueError if the policy cannot
    sim = cfg.sim.replace(batch_size=B)
    generator = torch.Generator().manual_seed(seed)
    env = env_type(sim, seed=seed)
    device = env.device  # the episodes are drawn on the CPU and moved once
    start, goal = start.to(device), goal.to(device)
    env.reset(start=start.float().contiguous(), goal=goal.float().contiguous(), scene=scene, swarm=swarm)
    margin_value = 0.5 * (cfg.margin_min + cfg.margin_max) if margin is None else margin
    T = EvalProtocol(drone_radius, goal_radius, time_limit).steps(start, goal, speed, sim.dt)
    goal_f = goal.to(env.dtype)

    def done(p, distance):
        return ((p - goal_f).norm(dim=1) < goal_radius) | (distance < drone_radius)

    with torch.no_grad():
        traj = rollout(policy, env, T, torch.full((B,), float(speed)), torch.full((B,), margin_value),
                       generator, substeps=cfg.substeps, distance_sampling="chord", depth_timing=cfg.depth_timing,
                       damped_command=cfg.damped_command, observer=observer.replace(done=done))
    traj = traj.to("cpu")  # the statistics and figures read it on the CPU
    return traj, classify(traj, drone_radius, goal_radius), env


def summarize(outcome: EpisodeOutcome) -> dict:
    n = outcome.success.numel()
    ok = outcome.success
    mean = lambda x: float(x[ok].mean()) if ok.any() else None  # JSON null: no success
    return {"episodes": n,
            "success_rate": float(ok.double().mean()),
            "collision_rate": float(outcome.collision.double().mean()),
            "timeout_rate": float(outcome.timeout.double().mean()),
            "stall_rate": float(outcome.stalled.double().mean()),
            "avg_speed": mean(outcome.avg_speed),
            "peak_speed": mean(outcome.peak_speed),
            "height_above_line": float(outcome.height.mean())}


def check_episodes(name: str, scene, start, goal, drone_radius: float, goal_radius: float,
                   unit: str = "episode") -> None:
    """ValueError if an episode could not be flown as asked: its start already within the
    goal radius (success at step 0) or within the drone radius of an obstacle (a
    collision at step 0). `unit` names a row of `start` in the message."""
    near_goal = (start - goal).norm(dim=1) < goal_radius
    if bool(near_goal.any()):
        i = int(near_goal.nonzero()[0, 0])
        raise ValueError(f"{name}: the start of {unit} {i} lies within the goal radius {goal_radius:g} m of its "
                         f"goal ({(start[i] - goal[i]).norm():.2f} m away); move the goal or pass --goal-radius")
    device = tq_device()
    clearance = obstacle_distance(scene.to(start.dtype, device), start[:, None, :].to(device).contiguous(),
                                  signed=True)[:, 0].cpu()
    blocked = clearance < drone_radius
    if bool(blocked.any()):
        i = int(blocked.nonzero()[0, 0])
        where = "inside an obstacle" if clearance[i] < 0 else f"{clearance[i]:.2f} m from an obstacle"
        raise ValueError(f"{name}: the start of {unit} {i} lies {where} (the drone radius is {drone_radius:g} m)")


def scene_batches(scenes, scene_files, episodes: int, speed: float, seed: int,
                  wall_half_width: tuple[float, float] | None = None):
    """Yield (name, scene, start, goal) for each requested family and scene file
    (`wall_half_width`: the walls family's, `scene_family`'s option)."""
    for name in scenes:
        options = {"wall_half_width": wall_half_width} if name == "walls" and wall_half_width else {}
        scene, start, goal, _ = scene_family(name, episodes, family_generator(seed, name, speed), max_speed=speed,
                                             **options)
        yield name, scene, start, goal
    for path in scene_files:
        scene = load_scene(path)
        if scene.start is None or scene.goal is None:
            raise ValueError(f"scene file {path!r} needs 'start' and 'goal' for evaluation")
        start = scene.start.float().expand(episodes, 3).clone()
        goal = scene.goal.float().expand(episodes, 3).clone()
        # Episodes differ in a small initial position perturbation and the dynamics drawn.
        start = start + 0.1 * torch.randn(episodes, 3, generator=scene_file_generator(seed, speed))
        yield scene.name or os.path.splitext(os.path.basename(path))[0], scene.to(torch.float32), start, goal


def evaluate(checkpoint: str, scenes=DEFAULT_SCENES, scene_files=(), speeds=DEFAULT_SPEEDS,
             episodes: int = 64, seed: int = 0, drone_radius: float = PROTOCOL.collision_radius,
             goal_radius: float = PROTOCOL.goal_radius,
             time_limit: float | None = None, plots_dir: str | None = None, progress=print,
             velocity_input: str | None = None, drift: DriftModel | None = None,
             dynamics: str | None = None, weather: Weather = TRAINING_WEATHER, device: str = "cpu",
             wall_half_width: tuple[float, float] | None = None) -> dict:
    """Fly `checkpoint` over the families and speeds; `dynamics` ("point-mass" or
    "rigid"; None: the checkpoint's own) is the simulator model the episodes fly in,
    `weather` the wind and disturbance (default: the checkpoint's own);
    `wall_half_width` (low, high) the walls family's half-widths (default its own);
    `device` ("cpu" or "cuda") where the simulator and the policy run (the episodes are
    the same on either)."""
    if wall_half_width is not None and "walls" not in scenes:
        raise ValueError("wall_half_width applies to the walls family, which this evaluation does not fly")
    torch_device = use_device(device)
    policy, cfg = load_policy(checkpoint)
    policy = policy.to(torch_device)
    if dynamics is not None:
        cfg = cfg.replace(sim=cfg.sim.replace(dynamics=dynamics))
    cfg = weather.apply(cfg)
    feed = {"velocity_input": resolve_velocity_input(policy.use_velocity, velocity_input), "drift": drift}
    names = list(scenes)
    for speed in speeds:  # the scene files' episodes, before any is flown
        for (name, scene, start, goal), path in zip(scene_batches((), scene_files, episodes, speed, seed),
                                                    scene_files, strict=True):
            check_episodes(name, scene, start, goal, drone_radius, goal_radius)
            if speed == speeds[0]:
                if name in names:  # its rows and figures would be taken for the other's
                    raise ValueError(f"scene file {path!r} names its scene {name!r}, as another scene of this "
                                     f"evaluation does; give each scene its own name")
                names.append(name)
    results, examples = [], {}
    for speed in speeds:
        for name, scene, start, goal in scene_batches(scenes, scene_files, episodes, speed, seed, wall_half_width):
            check_episodes(name, scene, start, goal, drone_radius, goal_radius)
            observer = policy_observer(policy, cfg, start.shape[0], seed, **feed)
            traj, outcome, _ = evaluate_batch(policy, cfg, scene, start, goal, speed, seed,
                                              drone_radius, goal_radius, time_limit, observer=observer)
            row = {"scene": name, "target_speed": float(speed), **summarize(outcome)}
            results.append(row)
            examples[(name, float(speed))] = (scene, traj, outcome)
            if progress:
                progress(format_row(row))
    report = {"results": results, "checkpoint": checkpoint, "seed": seed,
              "drone_radius": drone_radius, "goal_radius": goal_radius, "velocity_input": feed["velocity_input"],
              "dynamics": cfg.sim.dynamics, **flown_weather(cfg)}
    if wall_half_width is not None:
        report["wall_half_width"] = list(wall_half_width)
    if feed["velocity_input"] == "drift":
        report["drift"] = dataclasses.asdict(drift or DriftModel())
    if plots_dir:
        report["plots"] = write_plots(plots_dir, report, examples, policy, cfg, seed, drone_radius, goal_radius,
                                      **feed)
    return report


MAP_EPISODES = 12
"""Episodes drawn on each top-down map."""


def write_plots(plots_dir: str, report: dict, examples: dict, policy, cfg, seed: int,
                drone_radius: float, goal_radius: float, **feed) -> list[str]:
    """Fly the episodes the figures show (with `feed`: `policy_observer`'s velocity_input and
    drift) and write them into `plots_dir`, all or none (`runfolder.atomic_folder`);
    returns the paths."""
    with runfolder.atomic_folder(plots_dir) as stage:
        names = _draw_plots(stage, report, examples, policy, cfg, seed, drone_radius, goal_radius, **feed)
    return [os.path.join(plots_dir, name) for name in names]


def _draw_plots(folder: str, report: dict, examples: dict, policy, cfg, seed: int,
                drone_radius: float, goal_radius: float, **feed) -> list[str]:
    """`write_plots` into `folder`; returns the file names."""
    from . import figures

    written = []

    def save(fig, name):
        figures.save_figure(fig, os.path.join(folder, name), dpi=110, bbox_inches="tight")
        written.append(name)

    save(figures.success_speed_figure(report), "success_speed.png")
    for (name, speed), (scene, traj, _) in examples.items():
        # The first scene of the batch, flown MAP_EPISODES times from starts perturbed
        # by up to 1 m, so that every path is drawn over the obstacles it met.
        one = scene.index(0)
        g = torch.Generator().manual_seed(seed)
        start = traj.start[:1] + torch.randn(MAP_EPISODES, 3, generator=g) * torch.tensor([0.0, 0.5, 0.2])
        goal = traj.goal[:1].expand(MAP_EPISODES, 3).contiguous()
        map_traj, outcome, _ = evaluate_batch(policy, cfg, one, start, goal, speed, seed, drone_radius, goal_radius,
                                              observer=policy_observer(policy, cfg, MAP_EPISODES, seed, **feed))
        fig = figures.trajectories_figure(map_traj, one, drone_radius, max_envs=MAP_EPISODES,
                                          end_steps=outcome.end_step)
        fig.axes[0].set_title(f"{name}, target {speed:g} m/s: {int(outcome.success.sum())}/{MAP_EPISODES} "
                              f"reached the goal, {int(outcome.collision.sum())} collided")
        save(fig, f"map_{name}_{speed:g}ms.png")
    # First-person animation and time series of the first family at the lowest speed.
    (name, speed), (scene, first, _) = next(iter(examples.items()))
    one = scene.index(0)
    observer = policy_observer(policy, cfg, 1, seed, **feed).replace(record_depth=True)
    traj, _, _ = evaluate_batch(policy, cfg, one, first.start[:1], first.goal[:1], speed, seed, drone_radius,
                                goal_radius, observer=observer)
    gif = f"first_person_{name}_{speed:g}ms.gif"
    figures.first_person_gif(os.path.join(folder, gif), traj, one)
    written.append(gif)
    save(figures.time_series_figure(traj), f"time_series_{name}_{speed:g}ms.png")
    return written


HEADER = (f"{'scene':>10s} {'speed':>6s} {'episodes':>8s} {'success':>8s} {'collision':>9s} "
          f"{'timeout':>8s} {'stalled':>8s} {'avg_v':>7s} {'peak_v':>7s}")


def format_row(r: dict) -> str:
    speed = lambda x: f"{x:7.2f}" if x is not None else f"{'-':>7s}"
    return (f"{r['scene']:>10s} {r['target_speed']:6.1f} {r['episodes']:8d} {r['success_rate']:8.2f} "
            f"{r['collision_rate']:9.2f} {r['timeout_rate']:8.2f} {r['stall_rate']:8.2f} "
            f"{speed(r['avg_speed'])} {speed(r['peak_speed'])}")


def format_table(report: dict) -> str:
    return "\n".join([HEADER] + [format_row(r) for r in report["results"]])


def write_json(report: dict, path: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    runfolder.atomic_write_text(path, json.dumps(report, indent=2))  # never a partial file
