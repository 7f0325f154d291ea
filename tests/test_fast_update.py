"""The fast update (hand-written BPTT for the MTSRNN) gives the gradients of plain autograd."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_remaster import ReMASTER


def make_policy(policy_kwargs):
    env = gym.make("SequentialTargets-v0")
    return ReMASTER("MtsrnnPolicy", env, policy_kwargs=policy_kwargs, buffer_size=1000, seed=0).policy


@pytest.mark.parametrize(
    "policy_kwargs",
    [
        dict(),  # the paper's network: (100, 50), tau (2, 8)
        dict(level_sizes=(7,), timescales=(3.0,)),
        dict(level_sizes=(9, 6, 4), timescales=(1.0, 4.0, 16.0), noise_std=(0.3, 0.0, 0.1)),
        dict(rnn_type="lstm", level_sizes=(11,)),
    ],
)
def test_fast_gradients_equal_autograd(policy_kwargs):
    th.manual_seed(1)
    policy = make_policy(policy_kwargs).double()
    seq_len, batch = 9, 5
    obs = th.randn(seq_len, batch, 12, dtype=th.float64)
    state = tuple(th.randn(batch, size, dtype=th.float64) * 0.5 for size in policy.state_sizes)
    noise = [th.randn(seq_len, batch, size, dtype=th.float64) for size in policy.core.level_sizes]
    value_weights = th.randn(policy.core.n_levels, seq_len, batch, dtype=th.float64)
    mean_targets = th.randn(seq_len, batch, 2, dtype=th.float64)

    def losses(values, means):
        return (values * value_weights).pow(2).sum(), (means - mean_targets).pow(2).sum()

    fast_losses, fast = policy.loss_gradients(obs, state, losses, noise=noise)
    policy.fast_backward = False
    ref_losses, reference = policy.loss_gradients(obs, state, losses, noise=noise)
    for fast_loss, ref_loss in zip(fast_losses, ref_losses):
        th.testing.assert_close(fast_loss, ref_loss)
    names = [name for name, p in policy.named_parameters() if p.requires_grad]
    for k in range(2):
        for name, g_fast, g_ref in zip(names, fast[k], reference[k]):
            g_fast = th.zeros_like(g_ref) if g_fast is None and g_ref is not None else g_fast
            g_ref = th.zeros_like(g_fast) if g_ref is None and g_fast is not None else g_ref
            if g_fast is None:
                continue
            th.testing.assert_close(g_fast, g_ref, rtol=1e-9, atol=1e-11, msg=f"loss {k}, {name}")


def test_fast_update_step_equals_reference_step():
    """A full ReMASTER update (targets, both optimisers) with the fast and the autograd backward."""
    params = []
    for fast in (True, False):
        model = ReMASTER(
            "MtsrnnPolicy",
            "SequentialTargets-v0",
            learning_starts=50,
            buffer_size=2000,
            batch_size=4,
            seed=0,
            policy_kwargs=dict(fast_backward=fast),
        )
        assert model.policy.hand_backward == fast
        model.learn(total_timesteps=120)
        data = model.replay_buffer.sample(4)
        th.manual_seed(5)
        model.gradient_step(data)
        params.append(th.nn.utils.parameters_to_vector(model.policy.parameters()).detach())
    th.testing.assert_close(params[0], params[1], rtol=1e-5, atol=1e-7)
    assert not np.allclose(params[0].numpy(), 0)


@pytest.mark.parametrize("n_losses", [1, 3])
def test_sequence_gradients_leave_their_inputs_alone_and_add_up(n_losses):
    """The reverse sweep accumulates in place: into its own buffers, never into the caller's, and one
    sweep over K stacked losses equals K sweeps of one loss each."""
    th.manual_seed(2)
    core = make_policy(dict(level_sizes=(6, 4))).core.double()
    seq_len, batch = 7, 3
    x = th.randn(seq_len, batch, 12, dtype=th.float64)
    state = tuple(th.randn(batch, size, dtype=th.float64) for size in core.state_sizes)
    with th.no_grad():
        outputs, _ = core(x, state, deterministic=True)
    output_grads = [th.randn(n_losses, seq_len, batch, size, dtype=th.float64) for size in core.level_sizes]
    copies = [g.clone() for g in output_grads]
    together = core.sequence_gradients(x, state, outputs, output_grads)
    for g, copy in zip(output_grads, copies):
        assert th.equal(g, copy)
    assert [g.shape[1:] for g in together] == [p.shape for p in core.parameters()]
    for k in range(n_losses):
        alone = core.sequence_gradients(x, state, outputs, [g[k : k + 1] for g in output_grads])
        for grads, grads_alone in zip(together, alone):
            th.testing.assert_close(grads[k], grads_alone[0], rtol=1e-10, atol=1e-12)
    for g, copy in zip(output_grads, copies):
        assert th.equal(g, copy)
