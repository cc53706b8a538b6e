"""The gradient-decay properties that notebooks/gradient_decay.ipynb illustrates, checked
directly on the simulator: the exact e^{-alpha dt m} law, the undecayed growth, the
profile's peak, and the published position-velocity variant."""
import pytest
import torch

from taichi_quad import QuadEnv, Scene, SimConfig

DT = 1 / 15
EVENT_STEP = 90
HOVER = (0.0, 0.0, 9.80665)
NO_DRAG = dict(drag_linear=0.0, drag_linear_spread=0.0, drag_quadratic=0.0, drag_quadratic_spread=0.0)


def cruise(alpha, mode="state", drag=True, scene=None):
    """One drone, nominal dynamics, constant dt, cruising at 2 m/s along x with hover
    commands (leaf tensors) for EVENT_STEP steps. Returns (env, commands)."""
    config = SimConfig(batch_size=1, randomize=False, dt_jitter=0.0, decay_alpha=alpha,
                       decay_mode=mode, **({} if drag else NO_DRAG))
    env = QuadEnv(config, dtype=torch.float64)
    env.reset(velocity=torch.tensor([[2.0, 0.0, 0.0]], dtype=torch.float64), scene=scene)
    commands = [torch.tensor([HOVER], dtype=torch.float64, requires_grad=True) for _ in range(EVENT_STEP)]
    for u in commands:
        env.step(u)
    return env, commands


def sphere_at_event(drag):
    """A sphere (r 0.5) 0.6 m ahead of and 0.3 m beside the drone at the event step."""
    centre = cruise(0.0, drag=drag)[0].p.detach()[0] + torch.tensor([0.6, 0.3, 0.0], dtype=torch.float64)
    sphere = torch.cat([centre, torch.tensor([0.5], dtype=torch.float64)]).view(1, 1, 4)
    return Scene.create(spheres=sphere, batch_size=1, dtype=torch.float64)


def command_gradients(alpha, mode="state", drag=True, scene=None, loss="obstacle"):
    """|dL/du_i| indexed by m = EVENT_STEP - 1 - i (state transitions between command i and
    the event). loss "obstacle": the avoidance loss of the distance to `scene` at the event;
    "linear": L = p_N . (1, 0, 0), so that dL/dp_N is a fixed unit vector."""
    env, commands = cruise(alpha, mode, drag, scene)
    if loss == "linear":
        env.p[0, 0].backward()
    else:
        from policies.bptt.losses import obstacle_loss
        clearance = env.obstacle_distance(env.p[:, None, :])
        obstacle_loss(clearance, torch.ones_like(clearance)).sum().backward()
    return torch.stack([u.grad[0] for u in commands]).norm(dim=1).flip(0)


@pytest.fixture(scope="module")
def scenes():
    return {drag: sphere_at_event(drag) for drag in (False, True)}


@pytest.mark.parametrize("drag", [False, True], ids=["no_drag", "nominal_drag"])
def test_state_decay_scales_episode_gradient_by_exp_minus_alpha_dt_m(scenes, drag):
    undecayed = command_gradients(0.0, drag=drag, scene=scenes[drag])
    m = torch.arange(EVENT_STEP, dtype=torch.float64)
    # The last two commands cannot reach p_N: one step of latency, and p_N uses a_{N-1}.
    assert torch.all(undecayed[:2] == 0) and torch.all(undecayed[2:] > 0)
    for alpha in (0.5, 0.92, 2.0):
        decayed = command_gradients(alpha, drag=drag, scene=scenes[drag])
        ratio = decayed[2:] / (undecayed[2:] * torch.exp(-alpha * DT * m[2:]))
        assert torch.allclose(ratio, torch.ones_like(ratio), rtol=1e-9, atol=0), f"alpha {alpha}"


def test_undecayed_gradient_grows_by_dt_squared_per_step_without_drag():
    # Paper Supplementary S2: dL/da_t = (N - t + 1) g dt^2 -- linear in the time before the loss.
    g = command_gradients(0.0, drag=False, loss="linear")
    growth = g[41:] - g[40:-1]   # once the filter's transient (e^{-lambda dt m}) has died out
    assert torch.allclose(growth, torch.full_like(growth, DT**2), rtol=1e-9, atol=0)


@pytest.mark.parametrize("alpha", [0.5, 0.92, 2.0])
def test_decayed_gradient_rises_then_vanishes_peaking_near_one_over_alpha(scenes, alpha):
    g = command_gradients(alpha, drag=False, scene=scenes[False])
    peak = int(g.argmax())
    assert torch.all(g[1:peak + 1] >= g[:peak]), "rises up to the peak"
    assert torch.all(g[peak + 1:] <= g[peak:-1]), "falls after the peak"
    # (m dt + c) e^{-alpha m dt} peaks at 1/alpha - c; c < 0 here: the actuator delay.
    assert 1 / alpha <= peak * DT <= 1 / alpha + 0.2
    undecayed = command_gradients(0.0, drag=False, scene=scenes[False])
    assert torch.all(undecayed[1:] >= undecayed[:-1]), "without decay: ever increasing"


@pytest.mark.parametrize("alpha", [0.92, 2.0])
def test_position_velocity_decay_is_state_decay_delayed_by_the_actuator(scenes, alpha):
    """The published code's mode leaves the command's path through latency, filter and
    acceleration undecayed: its profile is the state mode's times e^{alpha s}, s a time
    shift below the latency plus the filter's time constant, constant far from the event
    when there is no drag."""
    bound = DT + 1 / SimConfig().latency_lambda + 0.02
    for drag in (False, True):
        state = command_gradients(alpha, "state", drag=drag, scene=scenes[drag])
        pv = command_gradients(alpha, "position_velocity", drag=drag, scene=scenes[drag])
        shift = torch.log(pv[2:] / state[2:]) / alpha   # seconds
        assert torch.all(shift > 0) and torch.all(shift < bound), f"drag {drag}"
        if not drag:
            far = shift[28:]
            assert far.max() - far.min() < 0.01
