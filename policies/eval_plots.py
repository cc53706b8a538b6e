"""The evaluator's pictures: success and speed against target speed, top-down maps,
a first-person GIF and time series."""
from __future__ import annotations

import os

import numpy as np
import torch

from .plots import plt, time_series_figure, trajectories_figure

MAP_EPISODES = 12


def success_speed_figure(report: dict):
    """Success rate and average speed against target speed, one line per scene family
    (the paper's Fig. 6 A-C style)."""
    fig, (ax_s, ax_v) = plt.subplots(1, 2, figsize=(10, 4))
    scenes = sorted({r["scene"] for r in report["results"]})
    for name in scenes:
        rows = sorted((r for r in report["results"] if r["scene"] == name), key=lambda r: r["target_speed"])
        speeds = [r["target_speed"] for r in rows]
        ax_s.plot(speeds, [100 * r["success_rate"] for r in rows], "o-", label=name)
        ax_v.plot(speeds, [r["avg_speed"] if r["avg_speed"] is not None else np.nan for r in rows], "o-", label=name)
    ax_s.set_ylabel("success rate [%]")
    ax_s.set_ylim(-5, 105)
    ax_v.set_ylabel("average speed of successful flights [m/s]")
    lim = max([r["target_speed"] for r in report["results"]] + [1.0])
    ax_v.plot([0, lim], [0, lim], "k:", lw=1, label="target")
    for ax in (ax_s, ax_v):
        ax.set_xlabel("target speed [m/s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def first_person_gif(path: str, traj, scene, env_index: int = 0, fps: int = 15, max_frames: int = 150) -> str:
    """An animation of one episode: the depth input the policy saw (16x12, brighter =
    nearer) beside the top-down position."""
    from PIL import Image

    from .scene_plot import draw_scene_top_down

    depth = np.stack([d[env_index].numpy() for d in traj.depth])
    p = traj.p[:, env_index].numpy()
    frames = []
    fig, (ax_d, ax_m) = plt.subplots(1, 2, figsize=(8, 3.2), dpi=70)
    draw_scene_top_down(ax_m, scene, env_index if scene.batch_size > 1 else 0)
    ax_m.plot(p[:, 0], p[:, 1], color="0.7", lw=0.8)
    goal = traj.goal[env_index].numpy()
    ax_m.plot(goal[0], goal[1], "g*", ms=10)
    ax_m.set_aspect("equal")
    ax_m.set_xlim(min(p[:, 0].min(), goal[0]) - 3, max(p[:, 0].max(), goal[0]) + 3)
    ax_m.set_ylim(p[:, 1].min() - 6, p[:, 1].max() + 6)
    img = ax_d.imshow(depth[0], vmin=-0.6, vmax=2.5, cmap="magma")
    ax_d.set_title("policy depth input (16x12)")
    ax_d.axis("off")
    marker, = ax_m.plot([p[0, 0]], [p[0, 1]], "ro", ms=5)
    step = max(1, len(depth) // max_frames)
    for k in range(0, len(depth), step):
        img.set_data(depth[k])
        marker.set_data([p[k, 0]], [p[k, 1]])
        ax_m.set_title(f"t = {k / fps:.1f} s, |v| = {np.linalg.norm(traj.v[k, env_index].numpy()):.1f} m/s")
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3]))
    plt.close(fig)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 * step / fps), loop=0)
    return path


def write_eval_plots(plots_dir: str, report: dict, examples: dict, policy, cfg, seed: int,
                     drone_radius: float, goal_radius: float) -> list[str]:
    """Write the figures for `report` into `plots_dir`; returns the paths."""
    from .evaluate import evaluate_batch

    os.makedirs(plots_dir, exist_ok=True)
    written = []

    def save(fig, name):
        path = os.path.join(plots_dir, name)
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)

    save(success_speed_figure(report), "success_speed.png")
    for (name, speed), (scene, traj, _) in examples.items():
        # The first scene of the batch, flown MAP_EPISODES times from starts perturbed
        # by up to 1 m, so that every path is drawn over the obstacles it met.
        one = scene.index(0)
        g = torch.Generator().manual_seed(seed)
        start = traj.start[:1] + torch.randn(MAP_EPISODES, 3, generator=g) * torch.tensor([0.0, 0.5, 0.2])
        goal = traj.goal[:1].expand(MAP_EPISODES, 3).contiguous()
        map_traj, outcome, _ = evaluate_batch(policy, cfg, one, start, goal, speed, seed,
                                              drone_radius, goal_radius)
        fig = trajectories_figure(map_traj, one, drone_radius, max_envs=MAP_EPISODES,
                                  end_steps=outcome.end_step)
        fig.axes[0].set_title(f"{name}, target {speed:g} m/s: {int(outcome.success.sum())}/{MAP_EPISODES} "
                              f"reached the goal, {int(outcome.collision.sum())} collided")
        save(fig, f"map_{name}_{speed:g}ms.png")
    # First-person animation and time series of the first family at the lowest speed.
    (name, speed), (scene, _, _) = next(iter(examples.items()))
    one = scene.index(0)
    start, goal = examples[(name, speed)][1].start[:1], examples[(name, speed)][1].goal[:1]
    traj, _, _ = evaluate_batch(policy, cfg, one, start, goal, speed, seed, drone_radius,
                                goal_radius, record_depth=True)
    written.append(first_person_gif(os.path.join(plots_dir, f"first_person_{name}_{speed:g}ms.gif"), traj, one))
    save(time_series_figure(traj), f"time_series_{name}_{speed:g}ms.png")
    return written

