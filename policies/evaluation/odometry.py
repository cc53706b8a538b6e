"""The odometry comparison (paper, Results C and Fig. 5): the odometry policy flown with
true and with drifting state (`policies.evaluation.state_estimate`), and the
odometry-free policy, on the same episodes at each target speed.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict

import torch

from taichi_quad.eval_scenes import FIG5_HALF_WIDTH

from .. import runfolder
from .evaluate import (
    TRAINING_WEATHER,
    Weather,
    evaluate_batch,
    first_step,
    flown_weather,
    policy_observer,
    scene_batches,
    summarize,
)
from .protocol import PROTOCOL
from .state_estimate import DriftModel

# -- the comparison (Fig. 5) -------------------------------------------------------------------
MODES = (("true", "odometry"), ("drift", "odometry"), ("none", "no_odometry"))
"""(velocity input, which checkpoint flies it) of the comparison's three modes."""
MODE_LABELS = {"true": "odometry, true state", "drift": "odometry with drift", "none": "odometry-free"}
DEFAULT_COMPARE_SPEEDS = (4.0, 7.0, 10.0)
"""The paper's three target speeds (m/s)."""
DEFAULT_COMPARE_SCENES = ("fig5",)
"""The paper's Fig. 5 site (`taichi_quad.eval_scenes`' fig5: an open run-up, then trunks
and blocks); `--scenes forest` (or any family) remains an option."""
SITE_HALF_WIDTH = FIG5_HALF_WIDTH
"""Half-width (m) of the test site of the paper's criterion (`reached_behind`): the
fig5 site's (and the `forest` family's) obstacles stand within 6 m of the start-goal
line."""


def reached_behind(p: torch.Tensor, start: torch.Tensor, goal: torch.Tensor, distance: torch.Tensor,
                   drone_radius: float, goal_radius: float, site_half_width: float = SITE_HALF_WIDTH) -> torch.Tensor:
    """The paper's criterion for Fig. 5, "reach the area behind the obstacles" of a
    bounded test site: [B] bool, the drone gets within `goal_radius` of its goal (our
    success) or crosses the plane through the goal normal to the start-goal line, before
    its first collision (`distance` [T, B] below `drone_radius`) and without leaving the
    site (more than `site_half_width` from that line at any step until then). A drone
    that strays off the site and then comes within `goal_radius` of its goal succeeds
    by ours and not by this one. p [T, B, 3] after each step, start and goal [B, 3]."""
    p, start, goal = p.double(), start.double(), goal.double()
    length = (goal - start).norm(dim=1)
    axis = (goal - start) / length.clamp(min=1e-9)[:, None]
    offset = p - start[None]
    progress = (offset * axis[None]).sum(-1)                                               # [T, B]
    lateral = (offset - progress[..., None] * axis[None]).norm(dim=-1)
    behind = first_step((progress >= length[None]) | ((p - goal[None]).norm(dim=-1) < goal_radius))
    left_site = first_step(lateral > site_half_width)
    hit = first_step(distance < drone_radius)
    return (behind < p.shape[0]) & (behind < left_site) & (behind < hit)


def _rms(x: torch.Tensor, until: torch.Tensor) -> float:
    """sqrt of the mean over the steps `until [T, B]` of |x|^2, x [T, B, 3]."""
    return float(((x.double() ** 2).sum(-1) * until).sum().div(until.sum().clamp(min=1)).sqrt())


def _mean_error_curve(x: torch.Tensor, until: torch.Tensor) -> list:
    """Per step, the mean of |x| [T, B, 3] over the episodes still flying (`until`); None where none is."""
    norm = x.double().norm(dim=-1)
    count = until.sum(1)
    mean = (norm * until).sum(1) / count.clamp(min=1)
    return [float(m) if c > 0 else None for m, c in zip(mean, count, strict=True)]


def load_compared(odometry_checkpoint: str | None, no_odometry_checkpoint: str | None) -> dict:
    """{"odometry" | "no_odometry": (policy, cfg)} of the checkpoints given; ValueError
    (one line) when none is, or one was trained with the other kind of input."""
    from ..checkpoint import load_policy

    if odometry_checkpoint is None and no_odometry_checkpoint is None:
        raise ValueError("give at least one checkpoint: --odometry or --no-odometry")
    policies = {}
    for role, path in (("odometry", odometry_checkpoint), ("no_odometry", no_odometry_checkpoint)):
        if path is None:
            continue
        policy, cfg = load_policy(path)
        if policy.use_velocity != (role == "odometry"):
            kind = "with" if role == "odometry" else "without"
            raise ValueError(f"--{role.replace('_', '-')} {path}: needs a policy trained {kind} velocity input")
        policies[role] = (policy, cfg)
    return policies


def compare_odometry(odometry_checkpoint: str | None, no_odometry_checkpoint: str | None, out_dir: str,
                     speeds=DEFAULT_COMPARE_SPEEDS, episodes: int = 32, scenes=DEFAULT_COMPARE_SCENES,
                     seed: int = 0, drone_radius: float = PROTOCOL.collision_radius,
                     goal_radius: float = PROTOCOL.goal_radius,
                     time_limit: float | None = None, drift: DriftModel | None = None,
                     site_half_width: float = SITE_HALF_WIDTH, weather: Weather = TRAINING_WEATHER, progress=print,
                     device: str = "cpu") -> dict:
    """Fly the odometry policy with true and drifting state and the odometry-free policy
    on the same episodes (the evaluator's scene batches) at each target speed; write
    `out_dir/odometry.json` and the figures (all or none); return the report. Per row: success,
    collision and timeout rates; `max_speed` the mean over all episodes of each one's
    peak speed until it ended (`max_speed_std` its std, `max_speed_successful` over the
    successful ones); `reached_behind_rate` the paper's criterion (`reached_behind`), as
    against ours (`success_rate`: the goal within `goal_radius`); `velocity_estimate_rmse`
    the head's v_pred against the true velocity and `fed_velocity_rmse` the fed
    velocity's (0 true, null odometry-free); `wind_std` and `disturbance_std` the air
    flown in (`weather`; default: each checkpoint's own). `device`: where the simulator
    and the policies run."""
    from ..device import use_device
    from . import figures

    torch_device = use_device(device)
    drift = drift or DriftModel()
    checkpoints = {"odometry": odometry_checkpoint, "no_odometry": no_odometry_checkpoint}
    policies = {role: (policy.to(torch_device), weather.apply(cfg))
                for role, (policy, cfg) in load_compared(odometry_checkpoint, no_odometry_checkpoint).items()}
    results, flights = [], {}
    for velocity_input, role in MODES:
        if role not in policies:
            continue
        policy, cfg = policies[role]
        for speed in speeds:
            for name, scene, start, goal in scene_batches(scenes, (), episodes, speed, seed):
                observer = policy_observer(policy, cfg, episodes, seed, velocity_input, drift)
                traj, outcome, _ = evaluate_batch(policy, cfg, scene, start, goal, speed, seed, drone_radius,
                                                  goal_radius, time_limit, observer=observer)
                until = (torch.arange(traj.p.shape[0])[:, None] <= outcome.end_step[None]).double()
                head_error = traj.v_estimate - traj.v_observed
                fed = observer.odometry.errors() if observer.odometry is not None else torch.zeros_like(head_error)
                peaks, ok = outcome.peak_speed.double(), outcome.success
                row = {"mode": velocity_input, "label": MODE_LABELS[velocity_input], "checkpoint": checkpoints[role],
                       "scene": name, "target_speed": float(speed), **summarize(outcome),
                       "reached_behind_rate": float(reached_behind(traj.p, start, goal, traj.distance, drone_radius,
                                                                   goal_radius, site_half_width).double().mean()),
                       "max_speed": float(peaks.mean()),
                       "max_speed_std": float(peaks.std()) if peaks.numel() > 1 else 0.0,
                       "max_speed_successful": float(peaks[ok].mean()) if ok.any() else None,
                       "velocity_estimate_rmse": _rms(head_error, until),
                       "fed_velocity_rmse": None if velocity_input == "none" else _rms(fed, until),
                       "velocity_estimate_error": _mean_error_curve(head_error, until),
                       "fed_velocity_error": None if velocity_input == "none" else _mean_error_curve(fed, until),
                       **flown_weather(cfg)}
                row.pop("peak_speed")
                results.append(row)
                flights.setdefault((velocity_input, float(speed)), []).append(peaks)
                if progress:
                    progress(format_compare_row(row))
    dt = next(iter(policies.values()))[1].sim.dt
    report = {"results": results, "checkpoints": checkpoints, "scenes": list(scenes), "seed": seed,
              "drone_radius": drone_radius, "goal_radius": goal_radius, "site_half_width": site_half_width,
              "control_period_s": dt,
              "drift": asdict(drift)}
    drawn = ((compare_figure(report, flights), "odometry_success_speed.png"),
             (velocity_error_figure(report), "velocity_error.png"))
    report["figures"] = [os.path.join(out_dir, file_name) for _, file_name in drawn]
    with runfolder.atomic_folder(out_dir) as stage:  # the report and its figures, all or none
        for fig, file_name in drawn:
            figures.save_figure(fig, os.path.join(stage, file_name), dpi=110, bbox_inches="tight")
        runfolder.atomic_write_text(os.path.join(stage, "odometry.json"), json.dumps(report, indent=2))
    return report


def compare_figure(report: dict, flights: dict):
    """Fig. 5 B-C: success rate per target speed and mode (bars labelled with the number
    of successful episodes; behind each, pale, the rate of the paper's criterion
    `reached_behind`), and the distribution of each episode's maximum speed."""
    from .figures import plt

    modes = [m for m, _ in MODES if any(r["mode"] == m for r in report["results"])]
    speeds = sorted({r["target_speed"] for r in report["results"]})
    fig, (ax_s, ax_v) = plt.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / max(len(modes), 1)
    for i, mode in enumerate(modes):
        xs, rates, behind_rates, counts = [], [], [], []
        for j, speed in enumerate(speeds):
            rows = [r for r in report["results"] if r["mode"] == mode and r["target_speed"] == speed]
            n = sum(r["episodes"] for r in rows)
            ok = sum(round(r["success_rate"] * r["episodes"]) for r in rows)
            behind = sum(round(r["reached_behind_rate"] * r["episodes"]) for r in rows)
            xs.append(j + (i - (len(modes) - 1) / 2) * width)
            rates.append(100 * ok / max(n, 1))
            behind_rates.append(100 * behind / max(n, 1))
            counts.append(f"{ok}/{n}")
        bars = ax_s.bar(xs, rates, width, label=MODE_LABELS[mode])
        # The paper's looser criterion (reached the area behind the obstacles) as a pale bar.
        ax_s.bar(xs, behind_rates, width, color=bars.patches[0].get_facecolor(), alpha=0.3)
        ax_s.bar_label(bars, counts, fontsize=7)
        peaks = [torch.cat(flights[(mode, speed)]).numpy() for speed in speeds]
        box = ax_v.boxplot(peaks, positions=xs, widths=0.9 * width, patch_artist=True, manage_ticks=False,
                         medianprops={"color": "k"})
        for patch in box["boxes"]:
            patch.set_facecolor(bars.patches[0].get_facecolor())
    for ax in (ax_s, ax_v):
        ax.set_xticks(range(len(speeds)), [f"{s:g}" for s in speeds])
        ax.set_xlabel("target speed [m/s]")
        ax.grid(alpha=0.3, axis="y")
    ax_s.set_ylabel("success rate [%] (pale: reached the area behind)")
    ax_s.set_ylim(0, 125)
    ax_s.set_yticks(range(0, 101, 20))
    ax_s.legend(fontsize=8, loc="upper center", ncol=len(modes))
    ax_v.set_ylabel("maximum speed per episode [m/s]")
    fig.tight_layout()
    return fig


def velocity_error_figure(report: dict):
    """Per target speed, the mean over the episodes still flying of |v_pred - v| (the
    head's velocity estimate, solid) and |v^ - v| (the fed estimate, dashed) against time."""
    from .figures import plt

    speeds = sorted({r["target_speed"] for r in report["results"]})
    fig, axes = plt.subplots(1, len(speeds), figsize=(4.2 * len(speeds), 3.6), sharey=True, squeeze=False)
    colours = {"true": "tab:blue", "drift": "tab:orange", "none": "tab:green"}
    dt = report["control_period_s"]
    several_scenes = len(report["scenes"]) > 1
    for ax, speed in zip(axes[0], speeds, strict=True):
        for r in report["results"]:
            if r["target_speed"] != speed:
                continue
            t = [k * dt for k in range(len(r["velocity_estimate_error"]))]
            ax.plot(t, [math.nan if e is None else e for e in r["velocity_estimate_error"]], color=colours[r["mode"]],
                    label=f"{r['label']}{', ' + r['scene'] if several_scenes else ''}: head v_pred")
            if r["mode"] == "drift":
                ax.plot(t, [math.nan if e is None else e for e in r["fed_velocity_error"]], "--",
                        color=colours[r["mode"]], label="drifting estimate fed")
        ax.set_title(f"target {speed:g} m/s")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("velocity error |estimate - v| [m/s]")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    return fig


HEADER = (f"{'mode':>6s} {'scene':>8s} {'speed':>6s} {'episodes':>8s} {'success':>8s} {'behind':>6s} {'max_v':>6s} "
          f"{'v_pred_rmse':>11s} {'fed_rmse':>8s}")


def format_compare_row(r: dict) -> str:
    fed = f"{r['fed_velocity_rmse']:8.2f}" if r["fed_velocity_rmse"] is not None else f"{'-':>8s}"
    return (f"{r['mode']:>6s} {r['scene']:>8s} {r['target_speed']:6.1f} {r['episodes']:8d} {r['success_rate']:8.2f} "
            f"{r['reached_behind_rate']:6.2f} {r['max_speed']:6.2f} {r['velocity_estimate_rmse']:11.2f} {fed}")


def format_compare_table(report: dict) -> str:
    return "\n".join([HEADER] + [format_compare_row(r) for r in report["results"]])
