"""Matplotlib figures of flights it is given: scenes top-down, paths coloured by speed,
time series, success and speed against target speed, a first-person animation. Used by
the trainer (TensorBoard) and the evaluator; it flies nothing itself. The backend is
left to the caller (the CLI selects Agg; notebooks keep theirs)."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Rectangle

from ..runfolder import atomic_output
from .protocol import PROTOCOL


def save_figure(fig, path: str, **savefig_kwargs) -> str:
    """Write `fig` to `path` (the format from its suffix) through a temporary file that is
    renamed into place when complete, and close it; returns the path."""
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, **savefig_kwargs)
    finally:
        plt.close(fig)
    return path


def _np(x):
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def draw_scene_top_down(ax, scene, index: int = 0, z_slice: float | None = None) -> None:
    """Draw obstacles of scene `index` in the x-y plane. With `z_slice`, spheres are
    drawn at their cross-section at that height."""
    b = index if scene.batch_size > 1 else 0
    for x, y, z, r in scene.spheres[b].tolist():
        if r <= 0:
            continue
        if z_slice is not None:
            dz = abs(z - z_slice)
            if dz >= r:
                continue
            r = (r * r - dz * dz) ** 0.5
        ax.add_patch(Circle((x, y), r, color="tab:orange", alpha=0.6, lw=0))
    for x, y, r in scene.cylinders[b].tolist():
        if r > 0:
            ax.add_patch(Circle((x, y), r, color="tab:brown", alpha=0.7, lw=0))
    for cx, cy, _cz, hx, hy, hz in scene.boxes[b].tolist():
        if min(hx, hy, hz) > 0:
            ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="tab:blue", alpha=0.5, lw=0))
    for x, _z, r in scene.cylinders_h[b].tolist():
        if r > 0:
            ax.axvspan(x - r, x + r, color="tab:purple", alpha=0.15, lw=0)


def time_series_figure(traj, env_index: int = 0):
    """Velocity, acceleration and thrust command of one environment against time."""
    t = np.cumsum(_np(traj.dt[:, env_index]))
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    for ax, name, data, unit in zip(axes, ("velocity", "acceleration", "thrust command"),
                                    (traj.v, traj.a, traj.action), ("m/s", "m/s²", "m/s²"), strict=False):
        d = _np(data[:, env_index])
        for i, axis in enumerate("xyz"):
            ax.plot(t, d[:, i], label=axis)
        if name == "velocity":
            ax.plot(t, np.linalg.norm(d, axis=1), "k--", label="|v|")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", ncol=4, fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def trajectories_figure(traj, scene=None, collision_radius: float = PROTOCOL.collision_radius, max_envs: int = 16,
                        ax=None, end_steps=None):
    """Top-down (x-y) paths coloured by speed, collisions marked with a red x; with
    `end_steps [B]`, each path is drawn up to its episode's end."""
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(8, 6))
    else:
        fig = ax.figure
    if scene is not None:
        draw_scene_top_down(ax, scene, 0)
    p, speed = _np(traj.p), np.linalg.norm(_np(traj.v), axis=-1)
    dist = _np(traj.distance)
    vmax = max(float(speed.max()), 1e-3)
    for b in range(min(p.shape[1], max_envs)):
        end = p.shape[0] if end_steps is None else int(end_steps[b]) + 1
        pts = np.concatenate([_np(traj.start[b])[None], p[:end, b]], axis=0)
        seg = ax.scatter(pts[1:, 0], pts[1:, 1], c=speed[:end, b], s=4, cmap="viridis", vmin=0, vmax=vmax)
        ax.plot(pts[:, 0], pts[:, 1], color="0.6", lw=0.5, zorder=0)
        hit = np.nonzero(dist[:end, b] < collision_radius)[0]
        if len(hit):
            ax.plot(p[hit[0], b, 0], p[hit[0], b, 1], "rx", ms=9, mew=2)
        g = _np(traj.goal[b])
        ax.plot(g[0], g[1], "g*", ms=10)
    if own:
        fig.colorbar(seg, ax=ax, label="speed [m/s]")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return fig


SWARM_COLOURS = ["#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00", "#a65628", "#f781bf", "#17becf"]
"""One colour per drone of a group (the video's colours)."""


def swarm_trajectories_figure(traj, scene, group_size: int, run: int = 0, end_step: int | None = None,
                              drone_radius: float = PROTOCOL.collision_radius, ax=None):
    """Top-down paths of the `group_size` drones of run `run` (environments
    run G .. run G + G - 1, scene `run`), one colour per drone, pale at the start and
    full at the end (time), a dot every second; starts o, goals *. Only boxes that
    reach the drones' mean start height are drawn, so a wall's gate shows as a gap."""
    from matplotlib.colors import LinearSegmentedColormap, to_rgb

    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(8, 6))
    else:
        fig = ax.figure
    G = int(group_size)
    rows = slice(run * G, run * G + G)
    p = _np(traj.p)[:, rows]
    end = p.shape[0] if end_step is None else int(end_step) + 1
    p = p[:end]
    height = float(_np(traj.start)[rows, 2].mean())
    b = run if scene.batch_size > 1 else 0
    for cx, cy, cz, hx, hy, hz in scene.boxes[b].tolist():
        if min(hx, hy, hz) > 0 and cz - hz <= height <= cz + hz:
            ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="0.35", lw=0))
    for x, y, r in scene.cylinders[b].tolist():
        if r > 0:
            ax.add_patch(Circle((x, y), r, color="tab:brown", alpha=0.7, lw=0))
    t = np.cumsum(_np(traj.dt)[:end, run * G])
    start, goal = _np(traj.start)[rows], _np(traj.goal)[rows]
    for j in range(G):
        colour = to_rgb(SWARM_COLOURS[j % len(SWARM_COLOURS)])
        cmap = LinearSegmentedColormap.from_list(f"drone{j}", [tuple(0.85 + 0.15 * c for c in colour), colour])
        ax.plot(np.r_[start[j, 0], p[:, j, 0]], np.r_[start[j, 1], p[:, j, 1]], color=colour, lw=0.6, alpha=0.5)
        ax.scatter(p[:, j, 0], p[:, j, 1], c=t, cmap=cmap, s=10, vmin=0, vmax=max(float(t[-1]), 1e-3), lw=0)
        second = np.searchsorted(t, np.arange(1, int(t[-1]) + 1))
        ax.plot(p[second, j, 0], p[second, j, 1], ".", color=colour, ms=4, mec="k", mew=0.3)
        ax.plot(start[j, 0], start[j, 1], "o", color=colour, ms=7, mec="k")
        ax.plot(goal[j, 0], goal[j, 1], "*", color=colour, ms=12, mec="k")
    # The view: the drones' paths, starts and goals with a margin (a swap wall runs on
    # for 60 m either side).
    points = np.concatenate([p.reshape(-1, 3), start, goal])
    low, high = points[:, :2].min(axis=0) - SWARM_VIEW_MARGIN, points[:, :2].max(axis=0) + SWARM_VIEW_MARGIN
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.text(0.01, 0.01, f"pale -> full: t = 0 -> {t[-1]:.1f} s; dots every 1 s", transform=ax.transAxes, fontsize=8)
    return fig


SWARM_VIEW_MARGIN = 1.5
"""Metres shown around the swarm's paths, starts and goals."""


def trajectory_figures(traj, scene=None) -> dict:
    return {"trajectories": trajectories_figure(traj, scene), "time_series": time_series_figure(traj)}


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
    with atomic_output(path) as tmp:
        frames[0].save(tmp, save_all=True, append_images=frames[1:], duration=int(1000 * step / fps), loop=0)
    return path
