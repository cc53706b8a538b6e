"""`taichi-quad render`: one episode as a video, its first-person view from the same ray
caster, frame count and size, time from the episode's dt, one colour per drone."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.checkpoint import load_policy
from policies.cli.render import episode_starts
from policies.evaluation import video
from policies.shipped import shipped_path
from taichi_quad import QuadEnv, render_depth

TIME_LIMIT = 1.0
"""s: 15 control steps, enough for the checks and quick."""


@pytest.fixture(scope="module")
def flown():
    policy, cfg = load_policy(shipped_path("single_agent"))
    scene, start, goal, _ = episode_starts("forest", 1, 7.0, 4)
    start = start + torch.tensor([[0.0, 0.0, 0.0], [0.0, 2.5, 0.0], [0.0, -2.5, 0.0]])  # apart on the map
    goal = goal.expand(3, 3).contiguous()
    flight = video.fly(policy, cfg, scene, start, goal, 7.0, seed=4, time_limit=TIME_LIMIT)
    return cfg, scene, start, goal, flight


def test_one_frame_per_step_with_real_time_stamps(flown):
    cfg, _, start, _, flight = flown
    steps = int(np.ceil(TIME_LIMIT / cfg.sim.dt))
    assert flight.frames == steps
    assert flight.p.shape == (steps, 3, 3) and flight.fpv.shape == (steps, 240, 320)
    assert np.allclose(flight.p[0], start.double().numpy())
    dt = np.diff(flight.time[:, 0])
    assert flight.time[0, 0] == 0 and np.all(dt > 0)
    assert not np.allclose(dt, cfg.sim.dt)  # the episode's jittered steps, not the nominal one
    assert abs(dt.mean() - cfg.sim.dt) < 0.2 * cfg.sim.dt


def test_first_person_frame_at_time_zero_is_a_direct_render_of_the_start_pose(flown):
    cfg, scene, start, goal, flight = flown
    env = QuadEnv(cfg.sim.replace(batch_size=start.shape[0]), seed=4).reset(
        start=start.float().contiguous(), goal=goal.float().contiguous(), scene=scene)
    direct = render_depth(scene, env.p[:1].contiguous(), env.camera_rotation()[:1].contiguous(), width=320,
                          height=240, fov_x_half_tan=video.camera_fov(env)[:1].contiguous())[0]
    assert np.allclose(flight.fpv[0], direct.double().numpy())
    frame0 = next(video.frames(flight))
    t, x, h, w = video.layout(320, 240).fpv
    assert np.array_equal(frame0[t:t + h, x:x + w], video.shade_depth(direct))
    assert (flight.fpv[0] < 99).any() and (flight.fpv[0] > 99).any()  # obstacles and sky in view


def _has_colour(img, rgb, tol=12) -> bool:
    return bool((np.abs(img.astype(int) - np.array(rgb)).max(axis=-1) <= tol).any())


def test_each_drone_has_its_colour_on_the_map(flown):
    flight = flown[-1]
    *_, last = video.frames(flight)
    t, x, h, w = video.layout(320, 240).map
    panel = last[t:t + h, x:x + w]
    for b in range(flight.p.shape[1]):
        assert _has_colour(panel, video._rgb(video.drone_colour(b))), b


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_video_file_has_the_expected_frames_and_size(flown, tmp_path, suffix):
    cfg, scene, start, goal, flight = flown
    if suffix == ".mp4" and not video.mp4_available():
        pytest.skip("MP4 needs the optional [video] extra (imageio-ffmpeg), not installed here; "
                    "`make install` installs it, so CI runs this case")
    path = video.write_video(str(tmp_path / f"flight{suffix}"), flight, cfg.sim.dt)
    frames = video.read_video(path)
    height, width = video.layout(320, 240).size
    assert len(frames) == flight.frames
    assert frames[0].shape == (height, width, 3)
    t, x, h, w = video.layout(320, 240).fpv
    first = next(video.frames(flight))[t:t + h, x:x + w].astype(float)
    assert np.abs(frames[0][t:t + h, x:x + w].astype(float) - first).mean() < 8  # lossy encodings


def test_render_command_writes_a_gif(tmp_path, capsys):
    from policies.cli.main import main

    out = tmp_path / "f.gif"
    assert main(["render", "single_agent", "--scene", "random", "--speed", "4", "--time-limit", "0.5",
                 "--width", "64", "--height", "48", "--out", str(out), "--quiet"]) == 0
    assert out.is_file() and "frames" in capsys.readouterr().out
    assert len(video.read_video(str(out))) == int(np.ceil(0.5 / (1 / 15)))


def test_single_drone_flight_draws(tmp_path):
    policy, cfg = load_policy(shipped_path("single_agent"))
    scene, start, goal, _ = episode_starts("random", 1, 4.0, 0)
    flight = video.fly(policy, cfg, scene, start, goal, 4.0, time_limit=0.3, width=64, height=48)
    frame = next(video.frames(flight))
    assert frame.shape == (*video.layout(64, 48).size, 3) and frame.dtype == np.uint8
    assert torch.is_tensor(start)


def test_render_flies_the_full_quadrotor_on_request(tmp_path, capsys):
    from policies.cli.main import main

    out = tmp_path / "rigid.gif"
    assert main(["render", "single_agent", "--scene", "random", "--speed", "4", "--time-limit", "0.3",
                 "--width", "64", "--height", "48", "--out", str(out), "--quiet", "--dynamics", "rigid"]) == 0
    assert len(video.read_video(str(out))) == int(np.ceil(0.3 / (1 / 15)))
