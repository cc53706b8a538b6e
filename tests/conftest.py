import os

# Small kernels: one thread each for Taichi and torch keeps the suite fast and immune to
# oversubscription when something else runs on this 2-core machine.
os.environ.setdefault("TAICHI_QUAD_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from taichi_quad import dynamics as dyn  # noqa: E402


def random_rotation(B, generator, dtype):
    q = torch.linalg.qr(torch.randn(B, 3, 3, generator=generator, dtype=torch.float64))[0]
    det = torch.linalg.det(q)
    q[:, :, 2] *= det[:, None]
    return q.to(dtype)


def random_state_and_params(B, seed=0, dtype=torch.float64):
    """Random states (any attitude, fast motion) and randomised per-step parameters."""
    g = torch.Generator().manual_seed(seed)
    rn = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)
    R = random_rotation(B, g, torch.float64)
    state = torch.cat([rn(B, 3) * 3, rn(B, 3) * 4, rn(B, 3) * 3,
                       rn(B, 3) * 3 + torch.tensor([0, 0, 9.8], dtype=torch.float64),
                       rn(B, 3) * 3 + torch.tensor([0, 0, 9.8], dtype=torch.float64),
                       R.reshape(B, 9)], dim=1)
    heading = rn(B, 3) * 6  # the raw target vector t: any length, any direction
    rand = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)
    params = dyn.pack_params(
        dt=1 / 15 + 0.007 * rn(B), latency_lambda=12 + 1.2 * rn(B), thrust_scale=1 + 0.01 * rn(B),
        drag_quadratic=0.01 + 0.005 * rand(B), drag_linear=0.3 + 0.15 * rand(B), drag_linear_up=0.2 + 0.2 * rand(B),
        wind=rn(B, 3), disturbance=0.2 * rn(B, 3), heading=heading, yaw_rate=6.0, gravity=(0.0, 0.0, -9.80665),
        yaw_inertia=5.0 * rand(B))
    action = rn(B, 3) * 3 + torch.tensor([0, 0, 9.8], dtype=torch.float64)
    return state.to(dtype).contiguous(), action.to(dtype).contiguous(), params.to(dtype).contiguous()


@pytest.fixture
def float64_batch():
    return random_state_and_params(8, seed=1)
