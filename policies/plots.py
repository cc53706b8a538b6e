"""Matplotlib figures of flights: used by the trainer (TensorBoard) and the evaluator.
The backend is left to the caller (the CLI selects Agg; notebooks keep theirs)."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np


def _np(x):
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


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


def trajectories_figure(traj, scene=None, collision_radius: float = 0.15, max_envs: int = 16, ax=None,
                        end_steps=None):
    """Top-down (x-y) paths coloured by speed, collisions marked with a red x; with
    `end_steps [B]`, each path is drawn up to its episode's end."""
    from .scene_plot import draw_scene_top_down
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


def trajectory_figures(traj, scene=None) -> dict:
    return {"trajectories": trajectories_figure(traj, scene), "time_series": time_series_figure(traj)}
