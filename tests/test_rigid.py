"""The full quadrotor (`taichi_quad.rigid`): its NumPy twin over 100 control steps,
float64 gradcheck of Taichi's autodiff, the decay, hover at exactly m g, the attitude
step response, and `SimConfig(dynamics="rigid")` in `QuadEnv`."""
import json
import math

import numpy as np
import pytest
import torch

from taichi_quad import Airframe, QuadEnv, SimConfig, rigid
from taichi_quad import dynamics as dyn

from reference.rigid import rigid_step_twin
from tolerances import GRADCHECK_ATOL, GRADCHECK_EPS, GRADCHECK_RTOL

F64 = torch.float64
G = 9.80665


def rigid_env(batch_size=4, seed=3, **changes):
    cfg = SimConfig(batch_size=batch_size, dynamics="rigid", **changes)
    return QuadEnv(cfg, seed=seed, dtype=F64).reset(scene=None)


def step_inputs(env, dt=1 / 15):
    params = env._params.clone()
    params[:, dyn.PARAM_DT] = dt
    params[:, dyn.PARAM_DISTURBANCE:dyn.PARAM_DISTURBANCE + 3] = env.disturbance
    params[:, dyn.PARAM_HEADING:dyn.PARAM_HEADING + 3] = torch.tensor([8.0, 3.0, 0.5], dtype=F64)
    return params, env._airframe


def test_kernel_matches_the_numpy_twin_to_1e_10_over_100_steps():
    env = rigid_env(batch_size=3, seed=5)
    params, airframe = step_inputs(env)
    g = torch.Generator().manual_seed(1)
    x_ti = env.state.detach().clone()
    x_np = x_ti.numpy().copy()
    for k in range(100):
        action = (torch.tensor([[2.0, -1.0, G + 1.0]] * 3, dtype=F64)
                  + 2.0 * torch.randn(3, 3, generator=g, dtype=F64))
        x_ti = rigid.rigid_step(x_ti, action, params, airframe, 20)
        x_np = np.stack([rigid_step_twin(x_np[b], action[b].numpy(), params[b].numpy(), airframe[b].numpy(), 20)
                         for b in range(3)])
        err = np.abs(x_ti.numpy() - x_np).max()
        assert err < 1e-10, f"control step {k}: max |taichi - twin| = {err}"
    assert np.abs(x_np[:, dyn.V:dyn.V + 3]).max() > 1.0  # it flew


def test_gradcheck_float64_through_three_control_steps_decay_off():
    env = rigid_env(batch_size=2, seed=7)
    params, airframe = step_inputs(env)
    state = env.state.detach().clone().requires_grad_(True)
    actions = (torch.tensor([[1.0, 0.5, 9.8], [-0.5, 1.0, 10.5]], dtype=F64)[None].repeat(3, 1, 1)
               + 0.3 * torch.randn(3, 2, 3, generator=torch.Generator().manual_seed(2), dtype=F64))
    actions.requires_grad_(True)

    def fly(s, acts):
        for k in range(acts.shape[0]):
            s = rigid.rigid_step(s, acts[k], params, airframe, 10)
        return s

    assert torch.autograd.gradcheck(fly, (state, actions), eps=GRADCHECK_EPS, atol=GRADCHECK_ATOL,
                                     rtol=GRADCHECK_RTOL)


@pytest.mark.parametrize("mode", ["state", "code"])
def test_decay_scales_the_state_gradient_per_control_step(mode):
    env = rigid_env(batch_size=2, seed=8)
    params, airframe = step_inputs(env)
    state = env.state.detach().clone()
    action = torch.tensor([[0.5, 0.0, 9.9], [0.0, -0.4, 9.7]], dtype=F64)
    grad_out = torch.randn(2, rigid.RIGID_STATE_DIM, generator=torch.Generator().manual_seed(3), dtype=F64)
    grads = {}
    for alpha in (0.0, 0.92):
        s, a = state.clone().requires_grad_(True), action.clone().requires_grad_(True)
        out = rigid.rigid_step(s, a, params, airframe, 20, alpha, mode)
        grads[alpha] = torch.autograd.grad(out, (s, a), grad_out)
    factor = math.exp(-0.92 / 15)
    torch.testing.assert_close(grads[0.92][1], grads[0.0][1], rtol=0, atol=0)  # the action's: not decayed
    if mode == "state":
        torch.testing.assert_close(grads[0.92][0], factor * grads[0.0][0], rtol=1e-13, atol=1e-15)
    else:  # the identity paths of p and v lose (1 - factor) of the next state's gradient
        want = grads[0.0][0].clone()
        want[:, :6] -= (1 - factor) * grad_out[:, :6]
        torch.testing.assert_close(grads[0.92][0], want, rtol=1e-13, atol=1e-15)


def test_hover_holds_at_exactly_m_g():
    env = rigid_env(batch_size=2, seed=0, randomize=False)
    hover = torch.tensor([[0.0, 0.0, G]] * 2, dtype=F64)
    for _ in range(100):
        env.step(hover)
    mass = Airframe().mass
    torch.testing.assert_close(env.motor_thrusts.sum(dim=1), torch.full((2,), mass * G, dtype=F64),
                               rtol=1e-12, atol=0)
    assert env.p.abs().max() < 1e-8 and env.v.abs().max() < 1e-8 and env.omega.abs().max() < 1e-10
    torch.testing.assert_close(env.R[:, :, 2], torch.tensor([[0.0, 0.0, 1.0]] * 2, dtype=F64), rtol=0, atol=1e-12)


def test_attitude_follows_a_tilt_step_within_the_controllers_time_constant():
    """A command tilted by 0.3 rad: the up axis reaches 63 % of the tilt within
    1 / K_R + 3 tau_m (the attitude loop's time constant plus the lag of the loops below
    it) and settles within 2 %."""
    airframe = Airframe()
    env = rigid_env(batch_size=1, seed=0, randomize=False, dt=1 / 150, dt_jitter=0.0)
    tilt = 0.3
    command = torch.tensor([[G * math.tan(tilt), 0.0, G]], dtype=F64)
    angles = []
    for _ in range(150):  # 1 s
        env.step(command, heading=torch.tensor([[100.0, 0.0, 0.0]], dtype=F64))
        z = env.R[0, :, 2]
        angles.append(math.atan2(float(z[0]), float(z[2])))
    angles = np.array(angles)
    t63 = (np.argmax(angles >= 0.63 * tilt) + 1) / 150
    assert t63 <= 1 / airframe.attitude_gain[0] + 3 * airframe.motor_time_constant
    assert abs(angles[-1] - tilt) < 0.02 * tilt
    assert angles.max() < 1.25 * tilt  # no large overshoot


def test_point_mass_draws_are_unchanged_by_the_rigid_option():
    """The rigid model draws its airframe after the point mass's parameters: a seed
    gives the same wind, drag, latency and camera either way."""
    pm = QuadEnv(SimConfig(batch_size=4), seed=9, dtype=F64).reset(scene=None)
    rb = rigid_env(batch_size=4, seed=9)
    for name in ("latency_lambda", "thrust_scale", "drag_linear", "wind", "yaw_rate", "camera_pitch_deg"):
        torch.testing.assert_close(getattr(rb, name), getattr(pm, name), rtol=0, atol=0)
    assert rb.state.shape == (4, rigid.RIGID_STATE_DIM) and pm.state.shape == (4, dyn.STATE_DIM)
    with pytest.raises(AttributeError, match="dynamics='rigid'"):
        _ = pm.omega


def test_airframe_is_validated_and_round_trips_through_the_config():
    with pytest.raises(ValueError, match="thrust_to_weight"):
        Airframe(thrust_to_weight=0.9)
    with pytest.raises(ValueError, match="inertia"):
        Airframe(inertia=(1e-3, -1e-3, 1e-3))
    with pytest.raises(ValueError, match="dynamics"):
        SimConfig(dynamics="quaternion")
    cfg = SimConfig(dynamics="rigid", airframe=Airframe(mass=0.9, rate_gain=(30.0, 10.0)))
    again = SimConfig.from_dict(cfg.to_dict())
    assert again == cfg and again.airframe.rate_gain == (30.0, 10.0)
    assert SimConfig.from_dict({k: v for k, v in SimConfig().to_dict().items()
                                if k not in ("dynamics", "airframe")}).dynamics == "point-mass"


def test_eval_flies_a_point_mass_policy_in_the_rigid_model(tmp_path, capsys):
    from policies.cli.main import main

    out = tmp_path / "rigid.json"
    assert main(["eval", "single_agent", "--scenes", "forest", "--speeds", "4", "--episodes", "2",
                 "--dynamics", "rigid", "--json", str(out), "--quiet"]) == 0
    report = json.loads(out.read_text())
    assert report["dynamics"] == "rigid" and report["results"][0]["episodes"] == 2
    assert main(["eval", "single_agent", "--task", "swap", "--dynamics", "rigid", "--quiet"]) == 2
    assert "--dynamics applies to --task single" in capsys.readouterr().err
