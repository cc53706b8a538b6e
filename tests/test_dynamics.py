"""The Taichi dynamics step against its PyTorch twin, gradients and decay."""
import math

import pytest
import torch

from taichi_quad import QuadEnv, SimConfig
from taichi_quad import dynamics as dyn

from conftest import random_state_and_params
from reference.dynamics import reference_step
from tolerances import (
    DECAY_LAW,
    FLOAT64_ROLLOUT_GRADIENT,
    FLOAT64_SAME_MATH,
    GRADCHECK_ATOL,
    GRADCHECK_EPS,
    GRADCHECK_RTOL,
)


def test_forward_matches_twin_over_150_random_steps():
    state, action, params = random_state_and_params(16, seed=2)
    x_ti, x_ref = state, state
    g = torch.Generator().manual_seed(3)
    for k in range(150):
        action = (torch.randn(16, 3, generator=g, dtype=torch.float64) * 3
                  + torch.tensor([0.0, 0.0, 9.8], dtype=torch.float64))
        x_ti = dyn.dynamics_step(x_ti, action, params)
        x_ref = reference_step(x_ref, action, params)
        err = (x_ti - x_ref).abs().max().item()
        assert err < 1e-6, f"step {k}: max |taichi - twin| = {err}"


@pytest.mark.parametrize("decay_alpha, decay_mode", [(0.0, "state"), (0.92, "state"),
                                                     (0.92, "position_velocity"), (0.92, "code")])
def test_backward_matches_twin_autograd_over_rollout(decay_alpha, decay_mode):
    state, _, params = random_state_and_params(6, seed=4)
    g = torch.Generator().manual_seed(5)
    actions = (torch.randn(40, 6, 3, generator=g, dtype=torch.float64) * 2
               + torch.tensor([0.0, 0.0, 9.8], dtype=torch.float64))
    grads = []
    for step in (dyn.dynamics_step, reference_step):
        s0 = state.clone().requires_grad_(True)
        acts = actions.clone().requires_grad_(True)
        x, loss = s0, 0.0
        for k in range(40):
            x = step(x, acts[k], params, decay_alpha, decay_mode)
            loss = loss + (x[:, :3] ** 2).sum() + (x[:, 3:6] * x[:, 15:18]).sum() + x[:, 6:9].sum()
        loss.backward()
        grads.append((s0.grad, acts.grad))
    for got, want in zip(grads[0], grads[1], strict=True):
        torch.testing.assert_close(got, want, rtol=FLOAT64_ROLLOUT_GRADIENT, atol=FLOAT64_ROLLOUT_GRADIENT)


@pytest.mark.parametrize("batch", [64, dyn.SERIAL_BELOW])  # the serial and the parallel loop
@pytest.mark.parametrize("decay_alpha, decay_mode", [(0.0, "state"), (0.92, "state"),
                                                     (0.92, "position_velocity"), (0.92, "code")])
def test_step_gradient_equals_twin_autograd_to_1e_12(batch, decay_alpha, decay_mode):
    """One step's backward (Taichi autodiff, then the decay) against torch autograd of
    the twin, both float64, over every state and action component."""
    state, action, params = random_state_and_params(batch, seed=12)
    state[0, dyn.V:dyn.V + 3] = params[0, dyn.PARAM_WIND:dyn.PARAM_WIND + 3]  # v_rel = 0: |v_rel| has a kink
    grad_out = torch.randn(batch, dyn.STATE_DIM, generator=torch.Generator().manual_seed(13), dtype=torch.float64)
    grads = []
    for step in (dyn.dynamics_step, reference_step):
        s, a = state.clone().requires_grad_(True), action.clone().requires_grad_(True)
        grads.append(torch.autograd.grad(step(s, a, params, decay_alpha, decay_mode), (s, a), grad_out))
    for got, want in zip(*grads, strict=True):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, want, rtol=FLOAT64_SAME_MATH, atol=FLOAT64_SAME_MATH)


def test_step_backward_leaves_the_incoming_gradient_unchanged():
    """Taichi's gradient kernel zeroes the output gradient it reads: it gets a copy."""
    state, action, params = random_state_and_params(4, seed=14)
    state.requires_grad_(True)
    grad_out = torch.ones(4, dyn.STATE_DIM, dtype=torch.float64)
    for _ in range(2):  # gradients of repeated backward calls add up in state.grad
        dyn.dynamics_step(state, action, params, 0.92).backward(grad_out)
    assert torch.equal(grad_out, torch.ones_like(grad_out))
    first = torch.autograd.grad(dyn.dynamics_step(state, action, params, 0.92), state, grad_out)[0]
    torch.testing.assert_close(state.grad, 2 * first, rtol=0, atol=0)


def test_gradcheck_float64_several_steps_decay_off():
    state, action, params = random_state_and_params(3, seed=6)
    actions = torch.stack([action, action.flip(0), action * 0.9]).requires_grad_(True)
    state = state.requires_grad_(True)

    def rollout(s, acts):
        for k in range(acts.shape[0]):
            s = dyn.dynamics_step(s, acts[k], params)
        return s

    assert torch.autograd.gradcheck(rollout, (state, actions), eps=GRADCHECK_EPS, atol=GRADCHECK_ATOL,
                                     rtol=GRADCHECK_RTOL)


def test_env_rollout_gradcheck_with_randomisation():
    """Through QuadEnv with wind, drag, disturbance, latency and dt jitter drawn. The
    heading is an input without gradient (like the paper's v_set), so it is held fixed."""
    cfg = SimConfig(batch_size=3, decay_alpha=0.0)
    heading = torch.tensor([[1.0, 0.0, 0.0], [0.6, 0.8, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)

    def rollout(actions):
        env = QuadEnv(cfg, seed=7, dtype=torch.float64).reset(scene=None)
        for k in range(actions.shape[0]):
            env.step(actions[k], heading=heading)
        return torch.cat([env.p, env.v, env.a, env.R.reshape(3, 9)], dim=1)

    actions = torch.randn(5, 3, 3, dtype=torch.float64) + torch.tensor([1.0, 0.5, 9.8], dtype=torch.float64)
    assert torch.autograd.gradcheck(rollout, (actions.requires_grad_(True),), eps=GRADCHECK_EPS,
                                     atol=GRADCHECK_ATOL)


def _final_position_grads(decay_alpha, decay_mode, steps=30):
    cfg = SimConfig(batch_size=2, dt_jitter=0.0, decay_alpha=decay_alpha, decay_mode=decay_mode)
    env = QuadEnv(cfg, seed=8, dtype=torch.float64).reset(scene=None)
    actions = (torch.randn(steps, 2, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
               + torch.tensor([2.0, 0.0, 9.8], dtype=torch.float64)).requires_grad_(True)
    for k in range(steps):
        env.step(actions[k])
    env.p.sum().backward()
    return actions.grad, cfg.dt


def test_decayed_gradient_scales_by_exp_alpha_dt_per_transition():
    alpha, steps = 0.92, 30
    decayed, dt = _final_position_grads(alpha, "state", steps)
    plain, _ = _final_position_grads(0.0, "state", steps)
    checked = 0
    for i in range(steps):
        # action i enters the state after step i; m = steps - 1 - i transitions follow.
        m = steps - 1 - i
        mask = plain[i].abs() > 1e-10
        if not mask.any():  # the last actions have not reached the position yet (latency)
            assert i >= steps - 3
            continue
        checked += 1
        ratio = decayed[i][mask] / plain[i][mask]
        torch.testing.assert_close(ratio, torch.full_like(ratio, math.exp(-alpha * dt * m)),
                                   rtol=DECAY_LAW, atol=0)
    assert checked >= steps - 3


def test_position_velocity_decay_scales_only_the_p_and_v_gradients():
    """Only the gradients carried into p and v are scaled by e^{-alpha dt}: checked
    against the twin with exactly that rule above, and shown to differ from "state"."""
    pv, _ = _final_position_grads(0.92, "position_velocity")
    st, _ = _final_position_grads(0.92, "state")
    plain, _ = _final_position_grads(0.0, "state")
    assert not torch.allclose(pv, st)
    # The last action reaches p only through the p/v path one transition later: scaled once.
    # Earlier actions are scaled less than in "state" mode (u_hat and a carry gradient undecayed).
    assert (pv[:-3].abs() >= st[:-3].abs() - 1e-12).all()
    assert (pv[:-3].abs() <= plain[:-3].abs() + 1e-12).all()


def test_code_decay_scales_only_the_identity_paths_of_p_and_v():
    """The published code's g_decay: d p_N / d p_0 = e^{-alpha sum dt} I (p feeds only
    p), while v's gradient through p (the v dt term) is not decayed, so d p_N / d v_0
    lies between the "state" mode's and the undecayed one."""
    cfg = SimConfig(batch_size=2, dt_jitter=0.0, decay_alpha=0.92, decay_mode="code")
    steps = 20
    env = QuadEnv(cfg, seed=8, dtype=torch.float64).reset(scene=None)
    start = env.state.detach().clone().requires_grad_(True)
    env.state = start
    for _ in range(steps):
        env.step(torch.tensor([[0.5, 0.0, 9.8], [0.0, -0.3, 9.9]], dtype=torch.float64))
    env.p[:, 0].sum().backward()
    factor = math.exp(-0.92 * cfg.dt * steps)
    torch.testing.assert_close(start.grad[:, dyn.P], torch.full((2,), factor, dtype=torch.float64),
                               rtol=DECAY_LAW, atol=0)
    plain = torch.autograd.functional.jacobian(
        lambda s: _fly_from(s, SimConfig(batch_size=2, dt_jitter=0.0, decay_alpha=0.0), steps), start.detach())
    state_mode = torch.autograd.functional.jacobian(
        lambda s: _fly_from(s, SimConfig(batch_size=2, dt_jitter=0.0, decay_alpha=0.92), steps), start.detach())
    code_dv = start.grad[:, dyn.V]
    assert (code_dv > state_mode[:, dyn.V] + 1e-9).all() and (code_dv < plain[:, dyn.V] + 1e-12).all()


def _fly_from(state, cfg, steps):
    env = QuadEnv(cfg, seed=8, dtype=torch.float64).reset(scene=None)
    env.state = state
    for _ in range(steps):
        env.step(torch.tensor([[0.5, 0.0, 9.8], [0.0, -0.3, 9.9]], dtype=torch.float64))
    return env.p[:, 0].sum()


def test_forward_is_unchanged_by_decay():
    state, action, params = random_state_and_params(4, seed=10)
    a = dyn.dynamics_step(state, action, params, 0.0)
    b = dyn.dynamics_step(state, action, params, 2.0, "position_velocity")
    assert torch.equal(a, b)


def test_pack_params_places_each_quantity_at_its_param_column():
    B = 5
    per_env = {name: torch.arange(B * width, dtype=torch.float64).reshape(B, width).squeeze(1) + 100 * i
               for i, (name, width) in enumerate(dyn.PARAM_FIELDS)}
    params = dyn.pack_params(**per_env)
    columns = {"dt": dyn.PARAM_DT, "latency_lambda": dyn.PARAM_LAMBDA, "thrust_scale": dyn.PARAM_THRUST_SCALE,
               "drag_quadratic": dyn.PARAM_DRAG_QUAD, "drag_linear": dyn.PARAM_DRAG_LIN,
               "drag_linear_up": dyn.PARAM_DRAG_LIN_UP, "wind": dyn.PARAM_WIND, "disturbance": dyn.PARAM_DISTURBANCE,
               "heading": dyn.PARAM_HEADING, "yaw_rate": dyn.PARAM_YAW_RATE, "gravity": dyn.PARAM_GRAVITY,
               "yaw_inertia": dyn.PARAM_YAW_INERTIA}
    assert params.shape == (B, dyn.PARAM_DIM) and set(columns) == set(per_env)
    for name, value in per_env.items():
        torch.testing.assert_close(params[:, columns[name]:columns[name] + value.reshape(B, -1).shape[1]],
                                   value.reshape(B, -1), rtol=0, atol=0)
    shared = dyn.pack_params(**{name: (1.0,) * width if width == 3 else 1.0 for name, width in dyn.PARAM_FIELDS},
                             batch_size=B, dtype=torch.float32)
    assert shared.dtype == torch.float32 and torch.equal(shared, torch.ones(B, dyn.PARAM_DIM))
    with pytest.raises(ValueError, match="wind"):
        dyn.pack_params(**{**per_env, "wind": torch.zeros(B - 1, 3)})
