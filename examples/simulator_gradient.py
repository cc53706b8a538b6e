"""The differentiable simulator on its own: fly 8 drones for a few steps with a constant
thrust command, then take the gradient of where they end up (and how close they come to
the obstacles) with respect to that command, and improve it by gradient descent.

    python examples/simulator_gradient.py --steps 30 --iters 5
"""
import argparse

import torch

from taichi_quad import QuadEnv, SimConfig, random_scenes

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--steps", type=int, default=30, help="control steps per flight (1/15 s each)")
parser.add_argument("--iters", type=int, default=5, help="gradient steps on the command")
args = parser.parse_args()

B = 8
scene, start, goal, max_speed = random_scenes(B, torch.Generator().manual_seed(0))
# Thrust acceleration in the world frame (m/s^2): hover is (0, 0, g); a little forward.
command = torch.tensor([[1.0, 0.0, 9.80665]] * B, requires_grad=True)
optimizer = torch.optim.Adam([command], lr=0.1)

for it in range(args.iters):
    env = QuadEnv(SimConfig(batch_size=B, randomize=False), seed=0)
    env.reset(start=start, goal=goal, scene=scene)
    for _ in range(args.steps):
        env.step(command)             # p, v, a carry autograd history back to the command
    # Get close to the goal, keep clear of obstacles (distance is differentiable too).
    to_goal = (env.p - env.goal).norm(dim=1).mean()
    clearance = env.obstacle_distance(env.p[:, None]).clamp(max=1.0).mean()
    loss = to_goal - clearance
    optimizer.zero_grad()
    loss.backward()                   # through Taichi's autodiff of every dynamics step
    print(f"iter {it}: distance to goal {to_goal.item():.2f} m, "
          f"|d loss / d command| {command.grad.norm().item():.3f}")
    optimizer.step()

depth = env.render_depth()            # [B, 48, 64] planar depth (m) from each drone's camera
print("depth image", tuple(depth.shape), f"nearest {depth.min().item():.2f} m")
