"""Draws docs/frames.png: the world, body, camera and yaw-aligned frames of one attitude,
each computed by the code that uses it (`yaw_frame`, `camera_rotation`).

    python docs/frames.py
"""
import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from policies.observation import yaw_frame  # noqa: E402
from taichi_quad import SimConfig, camera_rotation  # noqa: E402

YAW_DEG, PITCH_DOWN_DEG, ROLL_DEG = 35.0, 25.0, 12.0
"""The drawn attitude: yawed left, nose pitched down (accelerating forward), rolled right."""
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "frames.png")


def rotation(axis: int, deg: float) -> torch.Tensor:
    """Right-handed rotation by `deg` about world axis `axis` (0 x, 1 y, 2 z)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = ((axis + 1) % 3, (axis + 2) % 3)
    R = torch.eye(3, dtype=torch.float64)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def main() -> None:
    # Columns of R: the body's forward, left, up axes in the world (z yaw, y pitch, x roll).
    R = rotation(2, YAW_DEG) @ rotation(1, PITCH_DOWN_DEG) @ rotation(0, ROLL_DEG)
    frames = {
        "world W": (torch.eye(3, dtype=torch.float64), "0.4", (0.0, 0.0, 0.0)),
        "body B = R": (R, "tab:blue", (2.0, 1.0, 1.0)),
        "yaw-aligned Y": (yaw_frame(R[None])[0], "tab:green", (2.0, 1.0, 1.0)),
        f"camera C (pitched up {SimConfig().camera_pitch_deg:g} deg)":
            (camera_rotation(R[None], SimConfig().camera_pitch_deg)[0], "tab:red", (2.0, 1.0, 1.0)),
    }
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    for label, (F, color, origin) in frames.items():
        for k, axis_name in enumerate(("forward x", "left y", "up z")):
            d = F[:, k].tolist()
            ax.quiver(*origin, *d, color=color, lw=2 if k == 0 else 1.3, arrow_length_ratio=0.12,
                      label=label if k == 0 else None)
            tip = [o + 1.1 * c for o, c in zip(origin, d, strict=True)]
            ax.text(*tip, axis_name.split()[1] if label != "world W" else axis_name, color=color, fontsize=8)
    ax.quiver(0.4, -0.6, 0.6, 0, 0, -0.6, color="k", lw=1, arrow_length_ratio=0.2)
    ax.text(0.45, -0.6, 0.35, "gravity (0, 0, -g)", fontsize=8)
    ax.set_xlim(-0.2, 3.2), ax.set_ylim(-0.8, 2.4), ax.set_zlim(-0.2, 2.4)
    ax.set_xlabel("world x"), ax.set_ylabel("world y"), ax.set_zlabel("world z (up)")
    ax.view_init(elev=18, azim=-60)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"Frames: yaw {YAW_DEG:g} deg, nose down {PITCH_DOWN_DEG:g} deg, roll {ROLL_DEG:g} deg")
    fig.tight_layout()
    fig.savefig(OUT, dpi=100)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
