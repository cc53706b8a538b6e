"""Export a shipped policy's step to ONNX and run one step in onnxruntime: the inputs a
flight computer feeds it and the command it returns.

    python examples/export_onnx.py --policy single_agent --out policy.onnx
"""
import argparse

import numpy as np
import onnxruntime

from policies.checkpoint import load_policy
from policies.deploy.export import export_policy

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--policy", default="single_agent", help="a checkpoint file or a shipped policy's name")
parser.add_argument("--out", default="policy.onnx")
args = parser.parse_args()

policy, cfg = load_policy(args.policy)
export_policy(policy, "onnx", args.out, raw_depth=True)   # takes the 64x48 depth image in metres

session = onnxruntime.InferenceSession(args.out, providers=["CPUExecutionProvider"])
depth_m = np.full((1, 48, 64), 30.0, np.float32)           # nothing within 30 m
# state: target velocity (3, yaw-aligned frame), up axis (3), margin r_q (1), velocity (3)
state = np.array([[4.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.2, 0.0, 0.0, 0.0]], np.float32)
state = state[:, :session.get_inputs()[1].shape[1]]        # odometry-free policies: 7 numbers
hidden = np.zeros((1, 192), np.float32)                    # GRU state, zeros at the start of a flight
command, velocity_estimate, hidden = session.run(None, {"depth_m": depth_m, "state": state, "hidden": hidden})
thrust = command - (velocity_estimate if cfg.damped_command else 0) + np.array([0.0, 0.0, 9.80665])
print("inputs:", [(i.name, i.shape) for i in session.get_inputs()])
print("net acceleration command (yaw frame):", np.round(command[0], 3))
print("thrust acceleration (yaw frame, + g):", np.round(thrust[0], 3))
