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


@pytest.mark.parametrize(
    "policy_kwargs",
    [
        dict(),  # the compiled kernels (on the CPU)
        dict(cpu_kernels=False),
        dict(level_sizes=(9, 6, 4), timescales=(1.0, 4.0, 16.0), noise_std=(0.3, 0.0, 0.1)),
    ],
)
def test_gradients_from_heads_equal_autograd(policy_kwargs):
    """The heads' backward by hand from the losses' gradients with respect to the values and means (in
    closed form, as ReMASTER.gradient_step gives them) against autograd throughout, in float64: the same
    gradients and the same Nones (the critic loss does not reach the action head, the actor loss not the
    value heads), in the order of trainable_parameters() also with a frozen parameter."""
    th.manual_seed(3)
    policy = make_policy(policy_kwargs).double()
    policy.value_heads[0].bias.requires_grad_(False)
    seq_len, batch, n_levels = 9, 5, policy.core.n_levels
    obs = th.randn(seq_len, batch, 12, dtype=th.float64)
    state = tuple(th.randn(batch, size, dtype=th.float64) * 0.5 for size in policy.state_sizes)
    noise = [th.randn(seq_len, batch, size, dtype=th.float64) for size in policy.core.level_sizes]
    value_targets = th.randn(n_levels, seq_len, batch, dtype=th.float64)
    mean_targets = th.rand(seq_len, batch, 2, dtype=th.float64) * 2 - 1
    mask = (th.rand(seq_len, batch) > 0.3).double()

    def losses(values, means):
        critic = 1.5 * ((value_targets - values) ** 2 * mask).sum() / values.numel()
        return critic, 0.5 * ((mean_targets - means) ** 2 * mask.unsqueeze(-1)).sum() / (n_levels * means.numel())

    with th.no_grad():
        outputs, _ = policy.core(policy.flatten_observations(obs), state, noise=noise)
        values, means = policy.heads(outputs)
    value_grad = (value_targets - values) * mask * (-2.0 * 1.5 / values.numel())
    mean_grad = (mean_targets - means) * mask.unsqueeze(-1) * (-2.0 * 0.5 / (n_levels * means.numel()))
    by_hand = policy.gradients_from_heads(obs, state, outputs, means, [value_grad, None], [None, mean_grad])
    _, through_loss_autograd = policy.loss_gradients(obs, state, losses, noise=noise)
    policy.fast_backward = False
    _, reference = policy.loss_gradients(obs, state, losses, noise=noise)
    names = [name for name, p in policy.named_parameters() if p.requires_grad]
    assert len(names) == len(policy.trainable_parameters()) == len(reference[0]) == len(by_hand[0])
    for k in range(2):
        for name, got, alternative, want in zip(names, by_hand[k], through_loss_autograd[k], reference[k]):
            assert (got is None) == (alternative is None) == (want is None), f"loss {k}, {name}"
            if want is not None:
                th.testing.assert_close(got, want, rtol=1e-10, atol=1e-12, msg=f"loss {k}, {name}")
                th.testing.assert_close(alternative, want, rtol=1e-10, atol=1e-12, msg=f"loss {k}, {name}")
    assert by_hand[0][names.index("action_head.weight")] is None
    assert by_hand[1][names.index("value_heads.0.weight")] is None


def test_policy_parameter_cache_follows_replaced_parameters():
    """trainable_parameters() is cached: load_state_dict(assign=True) replaces the Parameter objects, and
    requires_grad is read on every call."""

    def same(first, second):
        first, second = list(first), list(second)
        return len(first) == len(second) and all(a is b for a, b in zip(first, second))

    policy = make_policy(dict(level_sizes=(8, 4)))
    assert same(policy.trainable_parameters(), policy.parameters())
    policy.load_state_dict({name: value + 1.0 for name, value in policy.state_dict().items()}, assign=True)
    assert same(policy.trainable_parameters(), policy.parameters())
    policy.action_head.bias.requires_grad_(False)
    assert all(p.requires_grad for p in policy.trainable_parameters())
    assert len(policy.trainable_parameters()) == len(list(policy.parameters())) - 1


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
            fused_update=False,  # the same neuronal noise draws in both (the fused update has its own)
            policy_kwargs=dict(fast_backward=fast),
        )
        assert model.policy.hand_backward == fast
        model.learn(total_timesteps=300)  # past the default replay's 153 held-back rows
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


# ----- the compiled CPU path (cpu_kernels) against PyTorch ------------------------------------------
def paired_policies(policy_kwargs, dtype=th.float64):
    """The same policy (same weights) twice: PyTorch throughout, and the compiled kernels."""
    torch_policy = make_policy({**policy_kwargs, "cpu_kernels": False}).to(dtype)
    kernel_policy = make_policy({**policy_kwargs, "cpu_kernels": True}).to(dtype)
    kernel_policy.load_state_dict(torch_policy.state_dict())
    return torch_policy, kernel_policy


@pytest.mark.parametrize(
    "policy_kwargs",
    [
        dict(),
        dict(level_sizes=(7,), timescales=(3.0,)),
        dict(level_sizes=(9, 6, 4), timescales=(1.0, 4.0, 16.0), noise_std=(0.3, 0.0, 0.1)),
    ],
)
def test_kernels_give_pytorchs_replay_and_gradients_in_float64(policy_kwargs):
    th.manual_seed(4)
    torch_policy, kernel_policy = paired_policies(policy_kwargs)
    seq_len, n_seq = 6, 5
    obs = th.randn(seq_len, n_seq, 12, dtype=th.float64)
    next_obs = th.randn(seq_len, n_seq, 12, dtype=th.float64)
    state = tuple(th.randn(n_seq, size, dtype=th.float64) * 0.5 for size in torch_policy.state_sizes)
    noise = [th.randn(seq_len + 1, 3 * n_seq, size, dtype=th.float64) for size in torch_policy.core.level_sizes]
    replays = [p.replay(obs, next_obs, state, noise, with_training_pass=True) for p in (torch_policy, kernel_policy)]
    for a, b in zip(replays[0][:3], replays[1][:3]):
        th.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    value_weights = th.randn(torch_policy.core.n_levels, seq_len, n_seq, dtype=th.float64)

    def losses(values, means):
        return (values * value_weights).pow(2).sum(), means.pow(2).sum()

    results = [
        p.loss_gradients(obs, state, losses, level_outputs=r.training_outputs)
        for p, r in zip((torch_policy, kernel_policy), replays)
    ]
    for k in range(2):
        for g_torch, g_kernel in zip(results[0][1][k], results[1][1][k]):
            th.testing.assert_close(g_kernel, g_torch, rtol=1e-9, atol=1e-11)


def pytorch_and_kernel_models(dtype, **policy_kwargs):
    """Two small trained models, cpu_kernels=False then True (the update in parts, as PyTorch's:
    ``test_fused_update.py`` compares the fused one), in ``dtype`` (weights not yet shared)."""
    models = []
    for kernels in (False, True):
        model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", learning_starts=50, buffer_size=2000, batch_size=4,
                         seed=0, fused_update=False, policy_kwargs=dict(cpu_kernels=kernels, **policy_kwargs))
        model.learn(total_timesteps=300)  # past the default replay's 153 held-back rows
        model.policy.to(dtype)
        models.append(model)
    return models


def batch_in_dtype(data, dtype):
    """A sampled batch with its float fields and initial states in ``dtype``."""
    return data._replace(**{name: getattr(data, name).to(dtype) for name in ("observations", "actions",
                         "next_observations", "dones", "rewards", "mask", "behaviour_log_probs")},
                         initial_states=tuple(s.to(dtype) for s in data.initial_states))


@pytest.mark.parametrize("dtype, rtol", [(th.float64, 1e-9), (th.float32, 2e-4)])
def test_kernels_give_pytorchs_update(dtype, rtol):
    """Whole updates (targets, both losses, both optimisers) on the same batches and noise draws."""
    models = pytorch_and_kernel_models(dtype, level_sizes=(20, 10))
    models[1].policy.load_state_dict(models[0].policy.state_dict())
    flat = th.nn.utils.parameters_to_vector
    for step in range(3):
        np.random.seed(step)
        data = models[0].replay_buffer.sample(4)
        data = batch_in_dtype(data, dtype)
        for model in models:
            th.manual_seed(10 + step)  # the same neuronal noise draws in both
            model.gradient_step(data)
        th.testing.assert_close(flat(models[1].policy.parameters()), flat(models[0].policy.parameters()),
                                rtol=rtol, atol=rtol * 1e-2)


def test_kernels_follow_every_change_of_the_weights():
    """The parameters are views of the kernels' flat vector: in-place changes (optimisers, loading,
    Polyak) reach the kernels; a move of their storage (.double(), a copy) rebuilds it."""
    torch_policy, kernel_policy = paired_policies(dict(level_sizes=(8, 4)), dtype=th.float32)
    x = th.randn(3, 2, 12)
    state = kernel_policy.initial_state(2)

    def outputs(policy):
        with th.no_grad():
            return policy.core(x, state, deterministic=True)[0][0]

    th.testing.assert_close(outputs(kernel_policy), outputs(torch_policy))
    with th.no_grad():
        for p in torch_policy.parameters():
            p.add_(0.1 * th.randn_like(p))
    kernel_policy.load_state_dict(torch_policy.state_dict())
    th.testing.assert_close(outputs(kernel_policy), outputs(torch_policy))
    kernel_policy.double()
    torch_policy.double()
    x = x.double()
    state = tuple(s.double() for s in state)
    th.testing.assert_close(outputs(kernel_policy), outputs(torch_policy), rtol=1e-12, atol=1e-12)


def test_cpu_kernels_argument_is_checked():
    with pytest.raises(ValueError, match="cpu_kernels"):
        make_policy(dict(cpu_kernels="yes"))


# ----- acting (one step) through the step kernel ------------------------------------------------------
@pytest.mark.parametrize(
    "policy_kwargs",
    [
        dict(),
        dict(level_sizes=(7,), timescales=(3.0,)),
        dict(level_sizes=(9, 6, 4), timescales=(1.0, 4.0, 16.0), noise_std=(0.3, 0.0, 0.1)),
        dict(rnn_type="lstm", level_sizes=(7,)),
    ],
)
@pytest.mark.parametrize("n_envs", [1, 3])
@pytest.mark.parametrize("noise", [True, False])
def test_acting_with_the_step_kernel_gives_pytorchs_step(policy_kwargs, n_envs, noise):
    """``act`` on the kernels (one compiled step with the action head) against PyTorch's step: the same
    means and new state, the same draws from torch's generator, and the caller's states untouched."""
    torch_policy, kernel_policy = paired_policies(policy_kwargs, dtype=th.float32)
    policies = (torch_policy, kernel_policy)
    for policy in policies:
        policy.core.noise_multiplier = 0.7 if noise else 0.0
    th.manual_seed(6)
    rng = np.random.default_rng(6)
    first = tuple(th.randn(n_envs, size) * 0.5 for size in torch_policy.state_sizes)  # nonzero: resets show
    states = [first, first]
    returned = []  # every state returned so far, with a copy, to check that later calls leave it alone
    for step in range(6):
        obs = rng.standard_normal((n_envs, 12)).astype(np.float32)
        starts = (np.arange(n_envs) + step) % 3 == 0  # mixed: some envs start an episode, some not
        results = []
        for policy, state in zip(policies, states):
            before = [tensor.clone() for tensor in state]
            th.manual_seed(100 + step)
            means, new_state = policy.act(obs, state, starts)
            results.append((means, new_state, th.random.get_rng_state()))
            for tensor, copy in zip(state, before):
                assert th.equal(tensor, copy)
            returned.append((new_state, [tensor.clone() for tensor in new_state]))
        (torch_means, torch_state, torch_rng), (kernel_means, kernel_state, kernel_rng) = results
        assert kernel_means.dtype == np.float64 and kernel_means.shape == (n_envs, 2)
        np.testing.assert_allclose(kernel_means, torch_means, rtol=0, atol=1e-5)
        assert [t.shape for t in kernel_state] == [t.shape for t in torch_state]
        for kernel_tensor, torch_tensor in zip(kernel_state, torch_state):
            th.testing.assert_close(kernel_tensor, torch_tensor, rtol=0, atol=1e-5)
        assert th.equal(kernel_rng, torch_rng)  # the same number of draws from torch's generator
        states = [torch_state, kernel_state]
    for state, copy in returned:
        for tensor, tensor_copy in zip(state, copy):
            assert th.equal(tensor, tensor_copy)
    assert kernel_policy.backend.name == "cpu-kernels" and torch_policy.backend.name == "pytorch"


@pytest.mark.parametrize("policy_kwargs", [dict(level_sizes=(8, 4)), dict(rnn_type="lstm", level_sizes=(8,))])
def test_acting_with_the_step_kernel_follows_the_weights(policy_kwargs):
    """Updates in place reach the step kernel; a move of the parameters' storage is picked up."""
    torch_policy, kernel_policy = paired_policies(policy_kwargs, dtype=th.float32)
    obs = np.random.default_rng(0).standard_normal((2, 12)).astype(np.float32)
    starts = np.array([True, False])

    def acted(policy):
        policy.core.noise_multiplier = 0.0
        return policy.act(obs, policy.initial_state(2), starts)[0]

    np.testing.assert_allclose(acted(kernel_policy), acted(torch_policy), atol=1e-5)
    with th.no_grad():
        for p in torch_policy.parameters():
            p.add_(0.3 * th.randn_like(p))
    kernel_policy.load_state_dict(torch_policy.state_dict())
    np.testing.assert_allclose(acted(kernel_policy), acted(torch_policy), atol=1e-5)
    kernel_policy.action_head.weight.data = kernel_policy.action_head.weight.data.clone() * 2.0
    torch_policy.action_head.weight.data *= 2.0
    np.testing.assert_allclose(acted(kernel_policy), acted(torch_policy), atol=1e-5)


def test_the_step_kernels_state_is_a_sequence_of_tensors_over_one_array():
    """The state the step kernel returns: the sequence of its tensors (made on first access), whose
    numpy views ``state_arrays`` gives; a copy or a pickle is a plain tuple; passed back as it is, as
    a tuple of its tensors or as a copy, the next step is the same."""
    import copy
    import pickle

    from sb3_remaster.common.backends import state_arrays

    _, policy = paired_policies(dict(level_sizes=(8, 4)), dtype=th.float32)
    policy.core.noise_multiplier = 0.0
    obs = np.random.default_rng(0).standard_normal((2, 12)).astype(np.float32)
    _, state = policy.act(obs, policy.initial_state(2), np.array([True, False]))
    assert len(state) == 4 and [tuple(tensor.shape) for tensor in state] == [(2, 8), (2, 8), (2, 4), (2, 4)]
    for tensor, array in zip(state, state_arrays(state)):
        assert np.shares_memory(tensor.numpy(), array) and np.array_equal(tensor.numpy(), array)
    for other in (copy.deepcopy(state), pickle.loads(pickle.dumps(state))):
        assert type(other) is tuple and all(th.equal(a, b) for a, b in zip(other, state))
    no_starts = np.zeros(2, dtype=bool)
    steps = [policy.act(obs, s, no_starts) for s in (state, tuple(state), copy.deepcopy(state))]
    for means, new_state in steps[1:]:
        assert means.tobytes() == steps[0][0].tobytes()
        assert all(th.equal(a, b) for a, b in zip(new_state, steps[0][1]))
    assert not any(th.equal(a, b) for a, b in zip(steps[0][1], state))  # it stepped


def test_runs_acting_on_the_step_kernel_are_deterministic():
    """Two runs with the same seed (acting on the step kernel, updates on the kernels) fill the same buffer."""
    buffers = []
    for _ in range(2):
        model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", learning_starts=100, buffer_size=1000, batch_size=4,
                         seed=1, policy_kwargs=dict(level_sizes=(20, 10)))
        model.learn(total_timesteps=300)
        assert model.policy.backend.step_buffers  # it acted on the step kernel
        buffers.append(model.replay_buffer)
    first, second = buffers
    assert first.stored_transitions == second.stored_transitions == 300 and first.pos == second.pos
    for name in ("observations", "actions", "rewards", "dones", "episode_starts", "behaviour_log_probs"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name), err_msg=name)
    for a, b in zip(first.rnn_states, second.rnn_states):
        np.testing.assert_array_equal(a, b)
    assert np.abs(first.rnn_states[0][:300]).sum() > 0


@pytest.mark.parametrize("kernels", [True, False])
def test_replaced_parameters_are_seen_by_both_paths(kernels):
    """load_state_dict(assign=True) replaces the Parameter objects: the cached lists follow."""
    core = make_policy(dict(level_sizes=(8, 4), cpu_kernels=kernels)).core
    x, state = th.randn(3, 2, 12), core.initial_state(2)
    with th.no_grad():
        core(x, state, deterministic=True)  # fills the caches
    shifted = {name: value + 0.5 for name, value in core.state_dict().items()}
    core.load_state_dict(shifted, assign=True)
    fresh = make_policy(dict(level_sizes=(8, 4), cpu_kernels=False)).core
    fresh.load_state_dict(shifted)
    with th.no_grad():
        th.testing.assert_close(core(x, state, deterministic=True)[0][0], fresh(x, state, deterministic=True)[0][0])


# ----- the LSTM core on the compiled CPU kernels ------------------------------------------------------
LSTM_KWARGS = dict(rnn_type="lstm", level_sizes=(11,))


def shaken(policy):
    """Random weights (not the initial ones: the LSTM's heads start at zero), bias_ih_l0 included."""
    with th.no_grad():
        for p in policy.parameters():
            p.add_(0.3 * th.randn_like(p))
    return policy


@pytest.mark.parametrize("dtype, rtol", [(th.float64, 1e-9), (th.float32, 2e-4)])
def test_lstm_kernels_give_autograds_replay_and_gradients(dtype, rtol):
    """The LSTM on the kernels (replay with the training pass, then the hand-written backward from the
    training block of that pass, or from a pass of its own) against nn.LSTM and autograd."""
    th.manual_seed(7)
    torch_policy, kernel_policy = paired_policies(LSTM_KWARGS, dtype=dtype)
    kernel_policy.load_state_dict(shaken(torch_policy).state_dict())
    assert kernel_policy.hand_backward and not torch_policy.hand_backward
    seq_len, n_seq = 7, 5
    obs, next_obs = th.randn(seq_len, n_seq, 12, dtype=dtype), th.randn(seq_len, n_seq, 12, dtype=dtype)
    state = tuple(th.randn(n_seq, size, dtype=dtype) * 0.5 for size in torch_policy.state_sizes)
    replays = [p.replay(obs, next_obs, state, with_training_pass=True) for p in (torch_policy, kernel_policy)]
    for a, b in zip(replays[0], replays[1]):
        if a is not None:
            for a_part, b_part in zip(*((a, b) if isinstance(a, tuple) else ((a,), (b,)))):
                th.testing.assert_close(b_part, a_part, rtol=rtol, atol=rtol * 1e-2)
    value_weights = th.randn(1, seq_len, n_seq, dtype=dtype)

    def losses(values, means):
        return (values * value_weights).pow(2).sum(), means.pow(2).sum()

    _, reference = torch_policy.loss_gradients(obs, state, losses)
    training = replays[1]
    assert training.training_saved is not None  # the gates of the replay's training block
    # the losses' gradients by the heads' outputs in closed form, then by hand from the replay's gates
    value_grad = 2.0 * training.training_values * value_weights**2
    from_replay = kernel_policy.gradients_from_heads(
        obs, state, training.training_outputs, training.training_means, [value_grad, None],
        [None, 2.0 * training.training_means], saved=training.training_saved,
    )
    own_pass = kernel_policy.loss_gradients(obs, state, losses)[1]  # a kernel forward of the window itself
    # without the saved gates the backward runs the forward again
    again = kernel_policy.loss_gradients(obs, state, losses, level_outputs=training.training_outputs)[1]
    for got in (from_replay, own_pass, again):
        for k in range(2):
            assert len(got[k]) == len(reference[k]) == len(kernel_policy.trainable_parameters())
            for g_kernel, g_torch in zip(got[k], reference[k]):
                assert (g_kernel is None) == (g_torch is None)
                if g_torch is not None:
                    th.testing.assert_close(g_kernel, g_torch, rtol=rtol, atol=rtol * 1e-2)
    if dtype == th.float64:  # in float64: the same to rounding
        flat = th.cat([g.reshape(-1) for g in from_replay[0] if g is not None])
        want = th.cat([g.reshape(-1) for g in reference[0] if g is not None])
        assert float((flat - want).norm() / want.norm()) < 1e-12


def test_lstm_sequence_gradients_from_a_block_of_a_saved_pass():
    """A block of a kernel replay (some steps of some columns, ``WindowPass.block``) carries its gates:
    the same gradients as a pass without them (the forward again); the caller's arrays are left alone."""
    from sb3_remaster.common.backends import WindowPass

    th.manual_seed(8)
    policy = shaken(make_policy({**LSTM_KWARGS, "cpu_kernels": True})).double()
    core, backend = policy.core, policy.backend
    x = th.randn(9, 6, 12, dtype=th.float64)
    state = tuple(th.randn(6, 11, dtype=th.float64) for _ in range(2))
    window = backend.replay(x, state)
    (h_all,) = window.outputs
    c_all = th.from_numpy(window.saved.out_c)
    steps, columns = slice(2, 7), slice(1, 4)
    block = window.block(steps, columns)
    assert block.saved is not None and block.saved.gates.shape == (4, 5, 3, 11)
    block_state = (h_all[1, columns], c_all[1, columns])
    output_grads = [th.randn(2, 5, 3, 11, dtype=th.float64)]
    copy = output_grads[0].clone()
    found = backend.sequence_gradients(x[steps, columns], block_state, block, output_grads)
    fresh = backend.sequence_gradients(x[steps, columns], block_state, WindowPass(block.outputs, ()), output_grads)
    assert th.equal(output_grads[0], copy)
    assert [g.shape[1:] for g in found] == [p.shape for p in core.parameters()]
    for a, b in zip(found, fresh):
        th.testing.assert_close(a, b, rtol=1e-13, atol=1e-15)
    # against autograd
    lstm = core.lstm
    with th.enable_grad():
        (h,), _ = core(x[steps, columns], block_state)
        trained = (lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_hh_l0)
        grads = th.autograd.grad((h * output_grads[0][1]).sum(), trained)
    # bias_ih_l0 is frozen: its gradient is bias_hh_l0's (the two are one bias)
    for name, got, want in zip(["weight_ih", "weight_hh", "bias_ih", "bias_hh"], found, [*grads, grads[2]]):
        th.testing.assert_close(got[1], want, rtol=1e-10, atol=1e-12, msg=name)


def test_lstm_without_kernels_stays_in_pytorch():
    """cpu_kernels=False: nn.LSTM and autograd throughout, no hand-written backward."""
    policy = make_policy({**LSTM_KWARGS, "cpu_kernels": False})
    assert not policy.hand_backward and not policy.core.has_sequence_gradients
    assert policy.backend.name == "pytorch" and not policy.backend.has_sequence_gradients
    with pytest.raises(NotImplementedError):
        policy.core.sequence_gradients(th.randn(2, 1, 12), policy.initial_state(1), [th.zeros(2, 1, 11)],
                                       [th.zeros(1, 2, 1, 11)])
    assert make_policy(LSTM_KWARGS).hand_backward  # on the CPU by default


@pytest.mark.parametrize("dtype, rtol", [(th.float64, 1e-9), (th.float32, 2e-4)])
def test_lstm_kernels_give_autograds_update(dtype, rtol):
    """Whole LSTM updates (the fast path: one batched replay with the training pass, the backward by
    hand) against the autograd path, on the same batches."""
    models = pytorch_and_kernel_models(dtype, rnn_type="lstm", level_sizes=(12,))
    assert models[1].policy.hand_backward and not models[0].policy.hand_backward
    models[1].policy.load_state_dict(shaken(models[0].policy).state_dict())
    flat = th.nn.utils.parameters_to_vector
    for step in range(3):
        np.random.seed(step)
        data = models[0].replay_buffer.sample(4)
        data = batch_in_dtype(data, dtype)
        before = flat(models[0].policy.parameters()).detach().clone()
        for model in models:
            model.gradient_step(data)
        reference = flat(models[0].policy.parameters()).detach()
        got = flat(models[1].policy.parameters()).detach()
        th.testing.assert_close(got, reference, rtol=rtol, atol=rtol * 1e-2)
        if dtype == th.float64:  # the updates themselves, not only the weights
            want = reference - before
            assert float((got - before - want).norm() / want.norm()) < 1e-6


def test_seeded_lstm_runs_on_the_kernels_are_deterministic():
    weights = []
    for _ in range(2):
        model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", learning_starts=60, buffer_size=1000, batch_size=4,
                         seed=3, policy_kwargs=dict(rnn_type="lstm", level_sizes=(12,)))
        assert model.policy.hand_backward
        model.learn(total_timesteps=400)  # past the default replay's 153 held-back rows
        assert model._n_updates > 0 and model.policy.backend.name == "cpu-kernels"
        weights.append(th.nn.utils.parameters_to_vector(model.policy.parameters()).detach())
    assert th.equal(weights[0], weights[1])


@pytest.mark.parametrize("policy_kwargs", [dict(level_sizes=(8, 4)), LSTM_KWARGS])
def test_a_copied_or_pickled_policy_makes_its_own_backend(policy_kwargs):
    """The backend holds views of the parameters: a deep copy or a pickle of the policy builds its own,
    over its own parameters, and acts as the original."""
    import copy
    import pickle

    policy = make_policy({**policy_kwargs, "cpu_kernels": True})
    policy.core.noise_multiplier = 0.0
    obs = np.random.default_rng(0).standard_normal((2, 12)).astype(np.float32)
    want = policy.act(obs, policy.initial_state(2), np.array([True, True]))[0]
    for clone in (copy.deepcopy(policy), pickle.loads(pickle.dumps(policy))):
        assert clone.backend is not policy.backend and clone.backend.core is clone.core
        if hasattr(clone.backend, "flat"):  # the MTSRNN's parameters are views of its packed vector
            storage = clone.backend.flat.untyped_storage().data_ptr()
            assert clone.core.input_weight.untyped_storage().data_ptr() == storage
        got = clone.act(obs, clone.initial_state(2), np.array([True, True]))[0]
        assert got.tobytes() == want.tobytes()
        with th.no_grad():  # and it follows its own weights, not the original's
            clone.action_head.bias.add_(1.0)
        assert not np.allclose(clone.act(obs, clone.initial_state(2), np.array([True, True]))[0], want)
