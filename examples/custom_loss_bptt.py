"""Train the paper's CRNN policy by backpropagation through time with a loss of your own:
the paper's loss terms plus a term that keeps the drone near a cruise height. One
iteration: draw episodes, fly them through the differentiable simulator, backpropagate
the loss through policy and physics, one AdamW step (what `taichi-quad train` does).

    python examples/custom_loss_bptt.py --iters 20
"""
import argparse

from policies.bptt.losses import loss_terms
from policies.bptt.trainer import episode_env, fly, make_optimizer
from policies.checkpoint import save_checkpoint
from policies.config import preset
from policies.network import policy_for
from policies.rollout import replay_stem

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--iters", type=int, default=20)
parser.add_argument("--batch-size", type=int, default=16)
parser.add_argument("--horizon", type=int, default=60, help="control steps per episode")
parser.add_argument("--cruise-height", type=float, default=0.5, help="m above the start")
parser.add_argument("--out", default="custom_loss.pt", help="checkpoint to write (`taichi-quad eval` flies it)")
args = parser.parse_args()

cfg = preset("quick").replace(iters=args.iters, batch_size=args.batch_size, horizon=args.horizon)
policy = policy_for(cfg)
optimizer, scheduler = make_optimizer(cfg, policy)

for it in range(cfg.iters):
    episodes = episode_env(cfg, it)                 # fresh scenes, starts, goals, dynamics
    traj = fly(cfg, policy, episodes, cfg.batched_stem)
    terms = loss_terms(cfg, traj)                   # the paper's physics-driven loss
    height = traj.p[..., 2] - traj.start[None, :, 2]
    cruise = (height - args.cruise_height).pow(2).mean()   # our own term, differentiable too
    loss = terms["loss"] + 0.5 * cruise
    optimizer.zero_grad(set_to_none=True)
    loss.backward()                                 # through the policy and the simulator
    replay_stem(policy, traj)                       # the CNN stem's gradients (batched replay)
    optimizer.step()
    scheduler.step()
    success = (traj.distance.min(dim=0).values > cfg.collision_radius).float().mean()
    print(f"iter {it:3d}  loss {loss.item():7.3f}  cruise {cruise.item():.3f}  collision-free {success:.2f}")

save_checkpoint(args.out, cfg, policy, iteration=cfg.iters)
print(f"wrote {args.out}")
