"""`make demo`: the main job."""
from __future__ import annotations

import torch


def scripted_rollout(steps: int = 150, batch_size: int = 8) -> dict:
    """Fly B drones towards a goal 20 m ahead with a proportional thrust command."""
    from taichi_quad import QuadEnv, SimConfig

    cfg = SimConfig(batch_size=batch_size)
    env = QuadEnv(cfg, seed=0).reset()
    gravity = torch.tensor([0.0, 0.0, cfg.gravity])
    for _ in range(steps):
        to_goal = env.goal - env.p.detach()
        v_set = to_goal / to_goal.norm(dim=1, keepdim=True).clamp(min=1e-6) * 3.0
        action = (2.0 * (v_set - env.v.detach()) + gravity).contiguous()
        env.step(action)
    dist = (env.goal - env.p.detach()).norm(dim=1)
    return {"steps": steps, "batch_size": batch_size,
            "mean_distance_to_goal": dist.mean().item(),
            "mean_speed": env.v.detach().norm(dim=1).mean().item()}


def run_demo(args) -> int:
    result = scripted_rollout()
    print(f"scripted rollout: {result['batch_size']} drones, {result['steps']} steps; "
          f"mean distance to goal {result['mean_distance_to_goal']:.2f} m, "
          f"mean final speed {result['mean_speed']:.2f} m/s")
    return 0
