"""A video of one episode (`taichi-quad render`): what the drone saw and where it flew.

Each frame is one control step k (the state x_k from which the policy chose its k-th
command) and holds, in a 640 x 360 image:
- the first-person view, rendered by the same Taichi ray caster as the policy's camera
  (`render_depth`, the episode's camera pitch and field of view) at a readable size
  (320 x 240 by default), depth-shaded (near = bright, no hit = dark blue);
- the 16 x 12 depth input the policy was given at that step, magnified 10x;
- speed, clearance (distance from the centre to the nearest obstacle surface) and the
  time, t_k = dt_0 + ... + dt_{k-1} from the episode's own (jittered) time steps;
- a top-down map with each drone's path so far (B >= 1 drones of one scene, one colour
  each; the first-person view is of drone `view`).

The episode is flown by `evaluate.evaluate_batch`, with an environment that records the
camera at every step. MP4 needs the optional `imageio-ffmpeg` (`pip install
'taichi-quad[video]'`, it ships its own ffmpeg); GIF needs only Pillow. A GIF's frame
durations are the real time steps; an MP4 runs at the nominal 1 / dt frames per second.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from taichi_quad import NO_HIT_DEPTH, QuadEnv, render_depth
from taichi_quad.render import shade_depth

from ..runfolder import atomic_output
from . import figures
from .protocol import PROTOCOL

FPV_SIZE = (320, 240)
"""(width, height) of the first-person view."""
INPUT_SCALE = 10
"""Magnification of the 16 x 12 policy input (160 x 120 on screen)."""
MAP_WIDTH = 320
# `shade_depth` (near = bright, no hit = dark blue) is the simulator's, shared with the
# Gymnasium environment's render().
DRONE_COLOURS = ["#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00", "#a65628", "#f781bf", "#17becf"]


def drone_colour(i: int) -> str:
    return DRONE_COLOURS[i % len(DRONE_COLOURS)]


def _rgb(colour: str) -> tuple[int, int, int]:
    from matplotlib.colors import to_rgb
    return tuple(int(round(255 * c)) for c in to_rgb(colour))


# -- recording -------------------------------------------------------------------------------


def recording_env_type(width: int, height: int, view: int = 0):
    """A QuadEnv subclass that, before every step, keeps the state the policy acted on:
    positions, velocities, clearance of every drone, and drone `view`'s first-person
    depth image [height, width] rendered from its camera."""

    class RecordingEnv(QuadEnv):
        def reset(self, *args, **kwargs):
            out = super().reset(*args, **kwargs)
            self.record = {"p": [], "v": [], "clearance": [], "fpv": [], "camera_R": [], "fov": []}
            return out

        def step(self, action, *args, **kwargs):
            self._keep()
            return super().step(action, *args, **kwargs)

        def _keep(self) -> None:
            with torch.no_grad():
                p = self.p.detach().clone()
                self.record["p"].append(p)
                self.record["v"].append(self.v.detach().clone())
                self.record["clearance"].append(self.obstacle_distance(p[:, None].contiguous())[:, 0].clone())
                self.record["fpv"].append(first_person_depth(self, width, height, view))

    return RecordingEnv


def camera_fov(env) -> torch.Tensor:
    """tan of half the horizontal field of view of every camera of `env`, [B]."""
    fov = getattr(env, "camera_fov_x_half_tan", None)
    if fov is None:
        fov = env.config.camera_fov_x_half_tan
    return torch.as_tensor(fov, dtype=env.dtype, device=env.device).expand(env.batch_size).contiguous()


def first_person_depth(env, width: int = FPV_SIZE[0], height: int = FPV_SIZE[1], view: int = 0) -> torch.Tensor:
    """Planar depth [height, width] (m) that drone `view` of `env` sees now, with its
    camera's pitch and field of view: `QuadEnv.render_depth` at another resolution."""
    if env.scene is None:
        return torch.full((height, width), NO_HIT_DEPTH, dtype=env.dtype, device=env.device)
    scene = env.scene.index(view) if env.scene.batch_size > 1 else env.scene
    pos = env.p.detach()[view:view + 1].contiguous()
    R = env.camera_rotation()[view:view + 1].contiguous()
    fov = camera_fov(env)[view:view + 1].contiguous()
    return render_depth(scene, pos, R, width=width, height=height, fov_x_half_tan=fov)[0]


@dataclass
class Flight:
    """One recorded episode of B drones in one scene, time-major, K frames."""
    scene: object
    p: np.ndarray          # [K, B, 3] position at each frame
    v: np.ndarray          # [K, B, 3]
    clearance: np.ndarray  # [K, B] m
    time: np.ndarray       # [K, B] s, from the episode's dt
    fpv: np.ndarray        # [K, H, W] depth (m) of drone `view`
    policy_input: np.ndarray  # [K, 12, 16] what drone `view`'s policy was given
    goal: np.ndarray       # [B, 3]
    start: np.ndarray      # [B, 3]
    end_step: np.ndarray   # [B] step of the episode's first event
    success: np.ndarray    # [B] bool
    collision: np.ndarray  # [B] bool
    target_speed: float
    view: int = 0

    @property
    def frames(self) -> int:
        return self.p.shape[0]


def fly(policy, cfg, scene, start, goal, speed: float, seed: int = 0, drone_radius: float = PROTOCOL.collision_radius,
        goal_radius: float = PROTOCOL.goal_radius, time_limit: float | None = None, width: int = FPV_SIZE[0],
        height: int = FPV_SIZE[1], view: int = 0) -> Flight:
    """Fly B = len(start) drones in `scene` (batch 1) through `evaluate_batch`, recording
    every step."""
    from .evaluate import evaluate_batch, policy_observer

    observer = policy_observer(policy, cfg, start.shape[0], seed).replace(record_depth=True)
    traj, outcome, env = evaluate_batch(policy, cfg, scene, start, goal, speed, seed, drone_radius, goal_radius,
                                        time_limit=time_limit, env_type=recording_env_type(width, height, view),
                                        observer=observer)
    rec = env.record
    K = traj.p.shape[0]
    stack = lambda xs: torch.stack(xs[:K]).double().cpu().numpy()
    dt = traj.dt.double().numpy()
    time = np.concatenate([np.zeros((1, dt.shape[1])), np.cumsum(dt, axis=0)[:-1]], axis=0)
    return Flight(scene=scene, p=stack(rec["p"]), v=stack(rec["v"]), clearance=stack(rec["clearance"]),
                  time=time, fpv=stack(rec["fpv"]),
                  policy_input=torch.stack([d[view] for d in traj.depth[:K]]).double().numpy(),
                  goal=traj.goal.double().numpy(), start=traj.start.double().numpy(),
                  end_step=outcome.end_step.numpy(), success=outcome.success.numpy(),
                  collision=outcome.collision.numpy(), target_speed=float(speed), view=view)


# -- drawing ---------------------------------------------------------------------------------


def shade_input(policy_input) -> np.ndarray:
    """The policy's normalised input [12, 16] -> uint8 RGB, magnified INPUT_SCALE x, in
    the colours of `figures.first_person_gif` (magma, -0.6 .. 2.5)."""
    from matplotlib import colormaps

    x = np.clip((np.asarray(policy_input) + 0.6) / 3.1, 0.0, 1.0)
    rgb = (colormaps["magma"](x)[..., :3] * 255).round().astype(np.uint8)
    return np.repeat(np.repeat(rgb, INPUT_SCALE, axis=0), INPUT_SCALE, axis=1)


@dataclass(frozen=True)
class Layout:
    """Where each panel lies in a frame: (top, left, height, width)."""
    fpv: tuple
    policy_input: tuple
    readout: tuple
    map: tuple
    size: tuple  # (height, width)


def layout(fpv_width: int, fpv_height: int, input_hw=(12, 16)) -> Layout:
    ih, iw = input_hw[0] * INPUT_SCALE, input_hw[1] * INPUT_SCALE
    left_w = max(fpv_width, iw + 160)
    height = fpv_height + max(ih, 120)
    height += height % 2
    width = left_w + MAP_WIDTH
    width += width % 2
    return Layout(fpv=(0, 0, fpv_height, fpv_width), policy_input=(fpv_height, 0, ih, iw),
                  readout=(fpv_height, iw, height - fpv_height, left_w - iw),
                  map=(0, left_w, height, width - left_w), size=(height, width))


class _MapPanel:
    """The top-down map, drawn once with matplotlib; each frame moves the paths."""

    def __init__(self, flight: Flight, height: int, width: int):
        import matplotlib.pyplot as plt

        self.plt = plt
        dpi = 100
        self.fig = plt.figure(figsize=(width / dpi, height / dpi), dpi=dpi)
        ax = self.fig.add_axes((0.14, 0.09, 0.83, 0.84))
        figures.draw_scene_top_down(ax, flight.scene, 0)
        p = flight.p
        B = p.shape[1]
        self.lines, self.markers = [], []
        for b in range(B):
            top = 2 if b == flight.view else 0  # the drone in the first-person view on top
            line, = ax.plot([], [], color=drone_colour(b), lw=1.4, zorder=3 + top)
            marker, = ax.plot([], [], "o", color=drone_colour(b), ms=4, zorder=4 + top)
            self.lines.append(line)
            self.markers.append(marker)
            ax.plot(flight.goal[b, 0], flight.goal[b, 1], "g*", ms=9, zorder=2)
        xs = np.concatenate([p[..., 0].ravel(), flight.goal[:, 0], flight.start[:, 0]])
        ys = np.concatenate([p[..., 1].ravel(), flight.goal[:, 1], flight.start[:, 1]])
        pad = 3.0
        x0, x1, y0, y1 = xs.min() - pad, xs.max() + pad, ys.min() - pad, ys.max() + pad
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal", adjustable="box")
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x [m]", fontsize=7, labelpad=1)
        ax.set_ylabel("y [m]", fontsize=7, labelpad=1)
        self.title = ax.set_title("", fontsize=8)
        self.flight = flight
        self.size = (height, width)

    def draw(self, k: int) -> np.ndarray:
        f = self.flight
        for b, (line, marker) in enumerate(zip(self.lines, self.markers, strict=True)):
            upto = min(k, int(f.end_step[b]) + 1)
            line.set_data(f.p[:upto + 1, b, 0], f.p[:upto + 1, b, 1])
            marker.set_data([f.p[upto, b, 0]], [f.p[upto, b, 1]])
        self.title.set_text(f"top-down, t = {f.time[k, f.view]:.2f} s")
        self.fig.canvas.draw()
        img = np.asarray(self.fig.canvas.buffer_rgba())[..., :3]
        h, w = self.size
        return img[:h, :w]

    def close(self) -> None:
        self.plt.close(self.fig)


def _status(flight: Flight, b: int, k: int) -> str:
    if k < int(flight.end_step[b]):
        return ""
    if flight.success[b]:
        return "reached the goal"
    if flight.collision[b]:
        return "collided"
    return "time limit"


def _readout(flight: Flight, k: int, height: int, width: int) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    b = flight.view
    speed = np.linalg.norm(flight.v[k, b])
    lines = [(f"t {flight.time[k, b]:6.2f} s   step {k}", (0, 0, 0)),
             (f"speed {speed:5.2f} m/s", (0, 0, 0)),
             (f"target {flight.target_speed:g} m/s", (90, 90, 90)),
             (f"clearance {flight.clearance[k, b]:5.2f} m", (0, 0, 0))]
    B = flight.p.shape[1]
    if B > 1:
        for i in range(min(B, 4)):
            if i == b:
                continue
            lines.append((f"#{i}: {np.linalg.norm(flight.v[k, i]):4.1f} m/s {flight.clearance[k, i]:4.1f} m",
                          _rgb(drone_colour(i))))
    status = _status(flight, b, k)
    if status:
        lines.append((status, (0, 130, 0) if flight.success[b] else (200, 0, 0)))
    draw.rectangle((0, 0, 5, height), fill=_rgb(drone_colour(b)))
    y = 6
    for text, colour in lines:
        if y > height - 12:
            break
        draw.text((12, y), text, fill=colour)
        y += 14
    return np.asarray(img)


def frames(flight: Flight):
    """Yield the video's frames, uint8 [H, W, 3], one per step."""
    fh, fw = flight.fpv.shape[1:]
    lay = layout(fw, fh, flight.policy_input.shape[1:])
    mp = _MapPanel(flight, lay.map[2], lay.map[3])
    try:
        for k in range(flight.frames):
            frame = np.full((*lay.size, 3), 255, dtype=np.uint8)
            t, x, h, w = lay.fpv
            frame[t:t + h, x:x + w] = shade_depth(flight.fpv[k])
            t, x, h, w = lay.policy_input
            frame[t:t + h, x:x + w] = shade_input(flight.policy_input[k])
            t, x, h, w = lay.readout
            frame[t:t + h, x:x + w] = _readout(flight, k, h, w)
            t, x, h, w = lay.map
            frame[t:t + h, x:x + w] = mp.draw(k)
            yield frame
    finally:
        mp.close()


# -- writing ---------------------------------------------------------------------------------

VIDEO_SUFFIXES = (".mp4", ".gif")


def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def write_video(path: str, flight: Flight, nominal_dt: float, progress=None) -> str:
    """Write the frames of `flight` to `path` (.mp4 or .gif) through a temporary file
    renamed into place when complete (an interrupted or failed write leaves no partial
    video and keeps an existing one); returns the path. `progress`: called once per
    frame written."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"video file must end in {' or '.join(VIDEO_SUFFIXES)}, got {path!r}")
    if suffix == ".mp4" and not mp4_available():
        raise ValueError("MP4 needs imageio-ffmpeg: pip install 'taichi-quad[video]' (or write a .gif)")
    with atomic_output(path) as tmp:
        _write_frames(tmp, suffix, flight, nominal_dt, progress)
    return path


def _write_frames(path: str, suffix: str, flight: Flight, nominal_dt: float, progress) -> None:
    """The frames of `flight` into the file `path`, as GIF or MP4 (`suffix`)."""
    if suffix == ".gif":
        from PIL import Image

        images = []
        for frame in frames(flight):
            images.append(Image.fromarray(frame))
            if progress:
                progress()
        dt = np.diff(flight.time[:, flight.view], append=flight.time[-1, flight.view] + nominal_dt)
        durations = [max(10, int(round(1000 * x))) for x in dt]
        images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0)
        return
    import imageio_ffmpeg

    fh, fw = flight.fpv.shape[1:]
    height, width = layout(fw, fh, flight.policy_input.shape[1:]).size
    writer = imageio_ffmpeg.write_frames(path, (width, height), fps=1.0 / nominal_dt, macro_block_size=2,
                                         quality=8, ffmpeg_log_level="error")
    writer.send(None)
    try:
        for frame in frames(flight):
            writer.send(np.ascontiguousarray(frame))
            if progress:
                progress()
    finally:
        writer.close()


def read_video(path: str) -> list[np.ndarray]:
    """The frames of a video this module wrote, uint8 [H, W, 3] (tests)."""
    if path.lower().endswith(".gif"):
        from PIL import Image, ImageSequence

        with Image.open(path) as im:
            return [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(path)
    meta = next(reader)
    w, h = meta["size"]
    return [np.frombuffer(b, dtype=np.uint8).reshape(h, w, 3) for b in reader]
