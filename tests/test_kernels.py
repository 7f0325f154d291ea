"""The compiled kernels (sb3_remaster.common.kernels) against the torch cores they stand in for."""

import importlib.util

import kernel_drivers as D
import numba
import numpy as np
import pytest
import torch as th

from sb3_remaster.common import kernels as K
from sb3_remaster.common.recurrent_cores import MTSRNN, LSTMCore

INPUT_DIM, SEQ_LEN, BATCH, N_LOSSES = 4, 7, 3, 2
LEVELS = {
    1: {"level_sizes": (5,), "timescales": (3.0,)},
    2: {"level_sizes": (6, 4), "timescales": (2.0, 8.0)},
    3: {"level_sizes": (5, 4, 3), "timescales": (1.0, 4.0, 16.0)},
}
#: float64 against torch float64: rounding only
RTOL64 = 1e-10
#: float32 against torch float64, relative to the largest entry
RTOL32 = 1e-4


def rel_err(mine, ref) -> float:
    mine = np.asarray(mine, dtype=np.float64)
    ref = ref.detach().double().numpy() if isinstance(ref, th.Tensor) else np.asarray(ref, dtype=np.float64)
    return float(np.abs(mine - ref).max() / max(np.abs(ref).max(), 1e-300))


def make_core(n_levels, noise_std=0.3, seed=0):
    th.manual_seed(seed)
    core = MTSRNN(INPUT_DIM, noise_std=noise_std, **LEVELS[n_levels]).double()
    with th.no_grad():  # larger than the initialisation, so that every term matters
        for p in core.parameters():
            p.normal_(0.0, 0.4)
    return core


def make_window(core, seq_len=SEQ_LEN, batch=BATCH, noisy=True, seed=1):
    gen = th.Generator().manual_seed(seed)
    x = th.randn(seq_len, batch, INPUT_DIM, dtype=th.float64, generator=gen)
    state = tuple(th.randn(batch, size, dtype=th.float64, generator=gen) * 0.5 for size in core.state_sizes)
    noise = (
        [th.randn(seq_len, batch, size, dtype=th.float64, generator=gen) for size in core.level_sizes]
        if noisy
        else None
    )
    return x, state, noise


def per_level(core):
    return (
        core.input_weight,
        list(core.recurrent_weights),
        list(core.bottom_up_weights),
        list(core.top_down_weights),
        list(core.biases),
        [1.0 / tau for tau in core.timescales],
    )


def scaled(core, noise):
    if noise is None:
        return None
    return [n * std * core.noise_multiplier if std > 0 else None for n, std in zip(noise, core.noise_std)]


def reference_grads(core, x, state, noise, output_grads):
    """Autograd through MTSRNN.forward: per loss k, sum_l <output_l, output_grads_l[k]>."""
    outputs, _ = core(x, state, deterministic=noise is None, noise=noise)
    params = list(core.parameters())
    grads = []
    for k in range(output_grads[0].shape[0]):
        loss = sum((o * g[k]).sum() for o, g in zip(outputs, output_grads))
        grads.append(th.autograd.grad(loss, params, retain_graph=True))
    names = [name for name, _ in core.named_parameters()]
    return {name: th.stack([grads[k][i] for k in range(len(grads))]) for i, name in enumerate(names)}


def sequence_gradients_by_name(core, x, state, outputs, output_grads):
    got = core.sequence_gradients(x, state, outputs, output_grads)
    if isinstance(got, dict):
        return got
    return dict(zip([name for name, _ in core.named_parameters()], got))


def test_import_compiles_nothing():
    """Running the module's code (what an import does) compiles no kernel: each compiles on its first call."""
    spec = importlib.util.spec_from_file_location("_kernels_import_check", K.__file__)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    kernels = [v for v in vars(module).values() if isinstance(v, numba.core.registry.CPUDispatcher)]
    assert len(kernels) >= 8
    assert all(not kernel.signatures for kernel in kernels), [
        kernel.py_func.__name__ for kernel in kernels if kernel.signatures
    ]


def test_tanh_f32():
    x = np.concatenate([np.linspace(-12, 12, 20001), np.geomspace(1e-30, 10, 2000), -np.geomspace(1e-30, 10, 2000)])
    x = x.astype(np.float32)
    ours = K.tanh_f32_reference(x)
    ref = np.tanh(x.astype(np.float64))
    assert np.all(np.abs(ours - ref) <= 4.2e-7 * np.abs(ref) + 1e-45)
    assert np.all(np.abs(ours) <= 1.0)
    compiled = np.empty_like(x)
    D.tanh_kernel(x, compiled)
    np.testing.assert_array_equal(compiled, ours)  # the same operations in the same order
    x64 = x.astype(np.float64)
    out64 = np.empty_like(x64)
    D.tanh_kernel(x64, out64)
    np.testing.assert_allclose(out64, np.tanh(x64), rtol=1e-15, atol=0)


def test_layout_round_trip():
    core = make_core(3)
    layout = K.MTSRNNLayout.from_core(core)
    theta = layout.pack_core(core)
    assert theta.shape == (sum(p.numel() for p in core.parameters()),)
    views = layout.unpack(theta)
    assert list(views) == [name for name, _ in core.named_parameters()]
    for name, p in core.named_parameters():
        np.testing.assert_array_equal(views[name], p.detach().numpy())
    # the stacked weight of a level is [below; own; above], rows in that order
    for l, d in enumerate(layout.dims):
        n, below, above, w_off = (int(v) for v in d[:4])
        stacked = theta[w_off : w_off + (below + n + above) * n].reshape(below + n + above, n)
        np.testing.assert_array_equal(stacked[below : below + n], core.recurrent_weights[l].detach().numpy())


def test_kernels_check_sizes():
    core = make_core(2)
    layout = K.MTSRNNLayout.from_core(core)
    x, state, _ = make_window(core)
    c0 = layout.join(state[0::2])
    theta = layout.pack_core(core)
    out_c, out_u = np.empty(SEQ_LEN * BATCH * layout.state_size), np.empty_like(c0)
    args = (layout.dims, layout.leaks, np.empty(0), np.zeros(2), out_c, out_u, np.empty(0), 0, 0, 0)
    with pytest.raises(ValueError, match="theta"):
        K.mtsrnn_forward_kernel(x.numpy(), c0, c0, theta[:-1], *args)
    with pytest.raises(ValueError, match="noise"):
        args_noisy = (*args[:3], np.ones(2), *args[4:])
        K.mtsrnn_forward_kernel(x.numpy(), c0, c0, theta, *args_noisy)


@pytest.mark.parametrize("n_levels", [1, 2, 3])
@pytest.mark.parametrize("noisy", [False, True])
def test_mtsrnn_forward_float64(n_levels, noisy):
    core = make_core(n_levels, noise_std=(0.3, 0.0, 0.2)[:n_levels] if n_levels == 3 else 0.3)
    x, state, noise = make_window(core, noisy=noisy)
    with th.no_grad():
        outputs, new_state = core(x, state, deterministic=not noisy, noise=noise)
    got, c_final, u_final = D.mtsrnn_forward(
        x, state[0::2], state[1::2], *per_level(core), scaled_noise=scaled(core, noise)
    )
    for l in range(n_levels):
        assert rel_err(got[l], outputs[l]) < RTOL64
        assert rel_err(c_final[l], new_state[2 * l]) < RTOL64
        assert rel_err(u_final[l], new_state[2 * l + 1]) < RTOL64


@pytest.mark.parametrize("n_levels", [1, 2, 3])
@pytest.mark.parametrize("noisy", [False, True])
def test_mtsrnn_backward_float64(n_levels, noisy):
    core = make_core(n_levels)
    x, state, noise = make_window(core, noisy=noisy)
    gen = th.Generator().manual_seed(2)
    output_grads = [th.randn(N_LOSSES, SEQ_LEN, BATCH, n, dtype=th.float64, generator=gen) for n in core.level_sizes]
    reference = reference_grads(core, x, state, noise, output_grads)
    with th.no_grad():
        outputs, _ = core(x, state, deterministic=not noisy, noise=noise)
    by_hand = sequence_gradients_by_name(core, x, state, outputs, output_grads)
    weights = per_level(core)
    got = D.mtsrnn_backward(x, state[0::2], outputs, output_grads, *weights[:4], weights[5])
    assert list(got) == list(reference)
    for name, ref in reference.items():
        assert got[name].shape == ref.shape
        assert rel_err(got[name], ref) < RTOL64, name
        assert rel_err(got[name], by_hand[name]) < RTOL64, name


@pytest.mark.parametrize("n_levels", [2, 3])
def test_replay_passes_fused_float64(n_levels):
    """One forward over 3 column blocks (seq_len + 1 steps) that writes the training block's store,
    then the backward from that store, equal the torch passes (as ReMASTERPolicy.replay uses them)."""
    core = make_core(n_levels)
    n_seq, seq_len = 2, 5
    layout = K.MTSRNNLayout.from_core(core)
    replay = D.MTSRNNReplay(layout, seq_len, n_seq, dtype=np.float64)
    x, state, noise = make_window(core, seq_len=seq_len + 1, batch=3 * n_seq, noisy=True)
    replay.x[...] = x.numpy()
    layout.join(state[0::2], out=replay.c0)
    layout.join(state[1::2], out=replay.u0)
    layout.join(noise, out=replay.noise)
    replay.noise_scales[:] = core.noise_std
    theta = layout.pack_core(core)
    got = replay.forward(theta)
    with th.no_grad():
        outputs, new_state = core(x, state, noise=noise)
    for l in range(n_levels):
        assert rel_err(got[l], outputs[l]) < RTOL64
        assert rel_err(layout.split(replay.out_u, (3 * n_seq,))[l], new_state[2 * l + 1]) < RTOL64

    block = slice(2 * n_seq, 3 * n_seq)
    gen = th.Generator().manual_seed(3)
    output_grads = [th.randn(N_LOSSES, seq_len, n_seq, n, dtype=th.float64, generator=gen) for n in core.level_sizes]
    for k in range(N_LOSSES):
        for l in range(n_levels):
            replay.output_grad_levels[k][l][...] = output_grads[l][k].numpy()
    grads = layout.unpack(replay.backward(theta))
    train_x = x[:seq_len, block]
    train_state = tuple(s[block] for s in state)
    train_outputs = [o[:seq_len, block] for o in outputs]
    reference = sequence_gradients_by_name(core, train_x, train_state, train_outputs, output_grads)
    for name, ref in reference.items():
        assert rel_err(grads[name], ref) < RTOL64, name
    # the store the forward wrote equals the one built from the window's arrays
    built = np.empty_like(replay.store)
    K.mtsrnn_window_store(
        np.ascontiguousarray(train_x.numpy()),
        layout.join(train_state[0::2]),
        layout.join([o[:seq_len, block] for o in got]),
        layout.dims,
        built,
    )
    np.testing.assert_array_equal(built, replay.store)


@pytest.mark.parametrize("n_levels", [1, 2, 3])
def test_mtsrnn_float32(n_levels):
    core = make_core(n_levels)
    x, state, noise = make_window(core, noisy=True)
    gen = th.Generator().manual_seed(2)
    output_grads = [th.randn(N_LOSSES, SEQ_LEN, BATCH, n, dtype=th.float64, generator=gen) for n in core.level_sizes]
    with th.no_grad():
        outputs, new_state = core(x, state, noise=noise)
    got, _, u_final = D.mtsrnn_forward(
        x, state[0::2], state[1::2], *per_level(core), scaled_noise=scaled(core, noise), dtype=np.float32
    )
    assert got[0].dtype == np.float32
    for l in range(n_levels):
        assert rel_err(got[l], outputs[l]) < RTOL32
        assert rel_err(u_final[l], new_state[2 * l + 1]) < RTOL32
    reference = sequence_gradients_by_name(core, x, state, outputs, output_grads)
    weights = per_level(core)
    grads = D.mtsrnn_backward(x, state[0::2], outputs, output_grads, *weights[:4], weights[5], dtype=np.float32)
    for name, ref in reference.items():
        assert grads[name].dtype == np.float32
        assert rel_err(grads[name], ref) < RTOL32, name


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_mtsrnn_step(dtype):
    """The acting step equals MTSRNN.forward over one step (state zeroed at episode starts) and the
    action head tanh(Linear(c_1))."""
    core = make_core(3, noise_std=(0.3, 0.0, 0.2))
    n_envs, action_dim = 3, 2
    head = th.nn.Linear(core.level_sizes[0], action_dim).double()
    layout = K.MTSRNNLayout.from_core(core)
    stepper = D.MTSRNNStepper(layout, n_envs, action_dim, dtype)
    stepper.load(core, head)
    stepper.noise_scales[:] = core.noise_std
    x, state, noise = make_window(core, seq_len=3, batch=n_envs)
    layout.join(state[0::2], out=stepper.c)
    layout.join(state[1::2], out=stepper.u)
    starts = np.array([True, False, False])
    tol = RTOL64 if dtype == np.float64 else RTOL32
    for t in range(3):
        keep = th.as_tensor(~starts, dtype=th.float64).unsqueeze(-1)
        state = tuple(s * keep for s in state)
        with th.no_grad():
            outputs, state = core(x[t : t + 1], state, noise=[n[t : t + 1] for n in noise])
            means = th.tanh(head(outputs[0][0]))
        step_noise = layout.join([n[t] for n in noise], dtype=dtype)
        got = stepper(x[t].numpy().astype(dtype), starts, step_noise)
        assert got.shape == (n_envs, action_dim)
        assert rel_err(got, means) < tol
        for l in range(3):
            assert rel_err(stepper.c_levels[l], state[2 * l]) < tol
            assert rel_err(stepper.u_levels[l], state[2 * l + 1]) < tol
        starts = np.array([False, t == 0, False])
    # noise drawn by the stepper (a pool from its generator) or inside the kernel (numba's
    # generator): reproducible from the seed, and only for the levels that have noise
    obs = x[0].numpy().astype(dtype)
    results = []
    for _ in range(2):
        stepper = D.MTSRNNStepper(layout, n_envs, action_dim, dtype, rng=7, noise_pool_steps=2)
        stepper.load(core, head)
        stepper.noise_scales[:] = core.noise_std
        results.append(np.stack([stepper(obs).copy() for _ in range(3)]))  # refills the pool once
    np.testing.assert_array_equal(results[0], results[1])
    assert not np.array_equal(results[0][0], results[0][1])
    drawn = []
    for _ in range(2):
        D.seed_step_noise(5)
        stepper.c[...] = 0.0
        stepper.u[...] = 0.0
        args = (stepper.theta, layout.dims, stepper.leaks, np.empty(0, dtype), stepper.noise_scales)
        K.mtsrnn_step_kernel(
            obs,
            np.zeros(0, np.bool_),
            stepper.c,
            stepper.u,
            *args,
            stepper.head_weight,
            stepper.head_bias,
            stepper.means,
        )
        drawn.append(stepper.means.copy())
    np.testing.assert_array_equal(drawn[0], drawn[1])
    stepper.noise_scales[:] = 0.0
    stepper.c[...] = 0.0
    stepper.u[...] = 0.0
    assert not np.array_equal(stepper(obs), drawn[0])


def make_lstm(hidden=6, seed=0):
    th.manual_seed(seed)
    core = LSTMCore(INPUT_DIM, hidden).double()
    with th.no_grad():
        for p in core.lstm.parameters():
            p.normal_(0.0, 0.5)
    return core


def test_lstm_core_trains_only_bias_hh():
    core = LSTMCore(INPUT_DIM, 6)
    trainable = {name for name, p in core.named_parameters() if p.requires_grad}
    assert trainable == {"lstm.weight_ih_l0", "lstm.weight_hh_l0", "lstm.bias_hh_l0"}
    assert float(core.lstm.bias_ih_l0.abs().max()) == 0.0


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_lstm(dtype):
    core = make_lstm()
    lstm = core.lstm
    H = core.level_sizes[0]
    gen = th.Generator().manual_seed(1)
    x = th.randn(SEQ_LEN, BATCH, INPUT_DIM, dtype=th.float64, generator=gen)
    state = (
        th.randn(BATCH, H, dtype=th.float64, generator=gen),
        th.randn(BATCH, H, dtype=th.float64, generator=gen),
    )
    output_grads = th.randn(N_LOSSES, SEQ_LEN, BATCH, H, dtype=th.float64, generator=gen)
    (out,), (h_n, c_n) = core(x, state)
    params = [lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_hh_l0]
    reference = [th.autograd.grad((out * output_grads[k]).sum(), params, retain_graph=True) for k in range(N_LOSSES)]
    bias = lstm.bias_ih_l0 + lstm.bias_hh_l0
    h_seq, c_seq, gates = D.lstm_forward(x, *state, lstm.weight_ih_l0, lstm.weight_hh_l0, bias, dtype=dtype)
    tol = RTOL64 if dtype == np.float64 else RTOL32
    assert h_seq.dtype == dtype
    assert rel_err(h_seq, out) < tol
    assert rel_err(h_seq[-1], h_n) < tol
    assert rel_err(c_seq[-1], c_n) < tol
    got = D.lstm_backward(x, *state, h_seq, c_seq, gates, output_grads, lstm.weight_hh_l0, dtype=dtype)
    for i, name in enumerate(("weight_ih", "weight_hh", "bias")):
        assert got[i].shape == (N_LOSSES, *params[i].shape)
        for k in range(N_LOSSES):
            assert rel_err(got[i][k], reference[k][i]) < tol, (name, k)
