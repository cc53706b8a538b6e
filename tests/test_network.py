"""The CRNN policy's shapes and frames, and the batched stem replay."""
import pytest
import torch

from policies.network import CRNNPolicy
from policies.observation import from_frame, state_dim, thrust_action, to_frame, yaw_frame


def test_policy_shapes_with_and_without_velocity():
    for use_velocity in (True, False):
        policy = CRNNPolicy(use_velocity=use_velocity)
        depth = torch.randn(5, 12, 16)
        state = torch.randn(5, state_dim(use_velocity))
        cmd, v_est, h = policy(depth, state, policy.initial_hidden(5))
        assert cmd.shape == (5, 3) and v_est.shape == (5, 3) and h.shape == (5, 192)


def test_initial_commands_are_near_hover():
    policy = CRNNPolicy()
    cmd, _, _ = policy(torch.randn(8, 12, 16), torch.randn(8, 10), policy.initial_hidden(8))
    frame = yaw_frame(torch.eye(3).expand(8, 3, 3))
    u = thrust_action(frame, cmd, 9.80665)
    assert (u - torch.tensor([0.0, 0.0, 9.80665])).abs().max() < 0.5


def test_yaw_frame_is_horizontal_heading_and_round_trips():
    yaw = 0.7
    pitch = 0.3
    Rz = torch.tensor([[torch.cos(torch.tensor(yaw)), -torch.sin(torch.tensor(yaw)), 0],
                       [torch.sin(torch.tensor(yaw)), torch.cos(torch.tensor(yaw)), 0], [0, 0, 1.0]])
    c, s = torch.cos(torch.tensor(pitch)), torch.sin(torch.tensor(pitch))
    Ry = torch.tensor([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])
    R = (Rz @ Ry)[None]
    frame = yaw_frame(R)
    torch.testing.assert_close(frame[0], Rz, atol=1e-6, rtol=0)
    x = torch.randn(1, 3)
    torch.testing.assert_close(from_frame(frame, to_frame(frame, x)), x, atol=1e-6, rtol=0)
    # a command "forward" in the yaw frame points along the heading in the world
    u = thrust_action(frame, torch.tensor([[1.0, 0.0, 0.0]]), 9.8)
    torch.testing.assert_close(u[0], torch.tensor([c * 0 + torch.cos(torch.tensor(yaw)),
                                                   torch.sin(torch.tensor(yaw)), 9.8]), atol=1e-6, rtol=0)


def test_batched_stem_replay_gives_the_same_gradients_as_per_step_autograd():
    torch.manual_seed(0)
    policy = CRNNPolicy()
    T, B = 6, 3
    depth = torch.randn(T, B, 12, 16)
    state = torch.randn(T, B, 10)

    def run(batched):
        policy.zero_grad()
        h = policy.initial_hidden(B)
        feats, loss = [], 0.0
        for k in range(T):
            if batched:
                with torch.no_grad():
                    f = policy.encode_depth(depth[k])
                f.requires_grad_(True)
                feats.append(f)
            else:
                f = policy.encode_depth(depth[k])
            cmd, v_est, h = policy.recurrent_step(f, state[k], h)
            loss = loss + (cmd ** 2).sum() + v_est.sum()
        loss.backward()
        if batched:
            policy.encode_depth(depth.reshape(T * B, 12, 16)).backward(torch.cat([f.grad for f in feats]))
        return [p.grad.clone() for p in policy.parameters()]

    for g_naive, g_batched in zip(run(False), run(True), strict=False):
        torch.testing.assert_close(g_batched, g_naive, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("chunk", [5, 256])
def test_replay_stem_in_chunks_matches_per_step_autograd_through_a_real_rollout(chunk):
    from policies.bptt.trainer import episode_losses
    from policies.config import preset
    from policies.rollout import replay_stem

    cfg = preset("tiny")  # 12 steps x 4 environments = 48 stem inputs

    def gradients(batched):
        torch.manual_seed(0)
        policy = CRNNPolicy()
        terms, traj = episode_losses(cfg, policy, iteration=3, batched_stem=batched)
        terms["loss"].backward()
        if batched:
            assert len(traj.stem_inputs) == cfg.horizon
            replay_stem(policy, traj, chunk=chunk)
        return [p.grad.clone() for p in policy.parameters()]

    for g_naive, g_batched in zip(gradients(False), gradients(True), strict=False):
        assert g_naive.abs().max() > 0
        torch.testing.assert_close(g_batched, g_naive, rtol=1e-4, atol=1e-7)
