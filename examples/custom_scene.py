"""Write a scene file of your own (a few trees and a wall with a gap), fly a shipped
policy through it and evaluate it: success, collisions, speed.

    python examples/custom_scene.py --episodes 8 --speeds 4,7
"""
import argparse
import json

from policies.evaluation.evaluate import evaluate, format_table

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--policy", default="single_agent", help="a checkpoint file or a shipped policy's name")
parser.add_argument("--episodes", type=int, default=8)
parser.add_argument("--speeds", default="4,7", help="comma-separated target speeds (m/s)")
parser.add_argument("--out", default="my_scene.json")
args = parser.parse_args()

# Units: metres, world frame (x forward, z up). Cylinders are vertical: [x, y, radius];
# spheres [x, y, z, radius]; boxes axis-aligned [cx, cy, cz, hx, hy, hz] (centre and half
# extents). The two boxes are a wall at x = 11 m with a 2 m gap on the start-goal line.
scene = {
    "name": "my_scene",
    "ground_z": -1.0,
    "cylinders": [[4.0, -1.0, 0.25], [6.0, 1.2, 0.2], [8.5, -0.3, 0.3]],
    "spheres": [[6.5, -1.5, 0.5, 0.4]],
    "boxes": [[11.0, -4.0, 1.0, 0.2, 3.0, 2.0], [11.0, 4.0, 1.0, 0.2, 3.0, 2.0]],
    "start": [0.0, 0.0, 0.0],
    "goal": [18.0, 0.0, 0.0],
}
with open(args.out, "w") as f:
    json.dump(scene, f, indent=1)

speeds = [float(v) for v in args.speeds.split(",")]
report = evaluate(args.policy, scenes=(), scene_files=[args.out], speeds=speeds, episodes=args.episodes,
                  progress=None)
print(format_table(report))
