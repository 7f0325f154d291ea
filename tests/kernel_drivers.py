"""
Python drivers of the compiled kernels (``sb3_remaster.common.kernels``) for the tests and the
kernel benchmark: per-level arguments like the torch modules' (they pack on every call: for tests
and reading, not for speed), a stepper and a replay with their buffers, and two small compiled
helpers. Production reaches the kernels through ``sb3_remaster.common.backends``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from sb3_remaster.common.kernels import (
    _JIT,
    MTSRNNLayout,
    _as,
    _tanh,
    lstm_backward_kernel,
    lstm_forward_kernel,
    mtsrnn_backward_kernel,
    mtsrnn_forward_kernel,
    mtsrnn_step_kernel,
    mtsrnn_window_store,
)


@njit(**_JIT)
def tanh_kernel(x, out):
    """The kernels' tanh over a 1-D array (float32: the rational approximation; float64: libm)."""
    for j in range(x.shape[0]):
        out[j] = _tanh(x[j])


@njit(**_JIT)
def seed_step_noise(seed):
    """Seed numba's generator, used by ``mtsrnn_step_kernel`` when it draws the noise itself."""
    np.random.seed(seed)


# ----- MTSRNN --------------------------------------------------------------------
def _layout_of(input_weight, recurrent) -> MTSRNNLayout:
    return MTSRNNLayout(np.shape(input_weight)[0], [np.shape(w)[0] for w in recurrent])


def _pack_lists(layout, input_weight, recurrent, bottom_up, top_down, biases, dtype) -> np.ndarray:
    params = {"input_weight": input_weight}
    for l in range(layout.n_levels):
        params[f"recurrent_weights.{l}"] = recurrent[l]
        params[f"biases.{l}"] = biases[l] if biases is not None else np.zeros(layout.level_sizes[l])
    for l in range(layout.n_levels - 1):
        params[f"bottom_up_weights.{l}"] = bottom_up[l]
        params[f"top_down_weights.{l}"] = top_down[l]
    return layout.pack(params, dtype)


def mtsrnn_forward(
    x,
    c0s: Sequence,
    u0s: Sequence,
    input_weight,
    recurrent: Sequence,
    bottom_up: Sequence,
    top_down: Sequence,
    biases: Sequence,
    leaks: Sequence[float],
    scaled_noise: Sequence | None = None,
    dtype=None,
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """
    The MTSRNN's forward with per-level arguments (arrays or tensors), as ``MTSRNN.forward``. It
    packs them on every call: for speed keep the packed arrays and call ``mtsrnn_forward_kernel``
    (or use ``MTSRNNReplay``).

    :param x: (T, B, D). :param c0s, u0s: per level (B, n_l).
    :param input_weight: (D, n_1); ``recurrent[l]`` (n_l, n_l); ``bottom_up[l - 1]`` (n_{l-1}, n_l);
        ``top_down[l]`` (n_{l+1}, n_l); ``biases[l]`` (n_l,).
    :param leaks: 1 / tau per level.
    :param scaled_noise: per level the noise already scaled (T, B, n_l), or None (no noise).
    :param dtype: float32 or float64 (default: x's).
    :return: outputs c per level (T, B, n_l), final c and u per level (views of packed arrays).
    """
    x = _as(x, dtype)
    dtype = x.dtype
    T, B, _ = x.shape
    layout = _layout_of(input_weight, recurrent)
    theta = _pack_lists(layout, input_weight, recurrent, bottom_up, top_down, biases, dtype)
    c0 = layout.join(c0s, (B,), dtype)
    u0 = layout.join(u0s, (B,), dtype)
    noise, scales = np.empty(0, dtype), np.zeros(layout.n_levels)
    if scaled_noise is not None and any(n is not None for n in scaled_noise):
        noise = layout.join(scaled_noise, (T, B), dtype)
        scales = np.array([0.0 if n is None else 1.0 for n in scaled_noise])
    out_c = np.empty(T * B * layout.state_size, dtype)
    out_u = np.empty(B * layout.state_size, dtype)
    store = np.empty(0, dtype)
    leaks = np.asarray(leaks, dtype=np.float64)
    mtsrnn_forward_kernel(x, c0, u0, theta, layout.dims, leaks, noise, scales, out_c, out_u, store, 0, 0, 0)
    outputs = layout.split(out_c, (T, B))
    return outputs, [o[-1] for o in outputs], layout.split(out_u, (B,))


def mtsrnn_backward(
    x,
    c0s: Sequence,
    outputs: Sequence,
    output_grads: Sequence,
    input_weight,
    recurrent: Sequence,
    bottom_up: Sequence,
    top_down: Sequence,
    leaks: Sequence[float],
    dtype=None,
) -> dict[str, np.ndarray]:
    """
    ``MTSRNN.sequence_gradients`` with per-level arguments: parameter name -> (K, *shape). Packs
    its arguments on every call (for speed: ``mtsrnn_backward_kernel``).

    :param outputs: per level (T, B, n_l), the forward's outputs c (with its noise).
    :param output_grads: per level (K, T, B, n_l), dLoss_k / dc_l.
    """
    x = _as(x, dtype)
    dtype = x.dtype
    T, B, _ = x.shape
    layout = _layout_of(input_weight, recurrent)
    theta = _pack_lists(layout, input_weight, recurrent, bottom_up, top_down, None, dtype)
    c0 = layout.join(c0s, (B,), dtype)
    packed_outputs = layout.join(outputs, (T, B), dtype)
    per_level_grads = [_as(g, dtype) for g in output_grads]
    K = per_level_grads[0].shape[0]
    packed_grads = np.empty((K, T * B * layout.state_size), dtype)
    for k in range(K):
        layout.join([g[k] for g in per_level_grads], (T, B), dtype, out=packed_grads[k])
    store = np.empty(layout.store_size(T, B), dtype)
    mtsrnn_window_store(x, c0, packed_outputs, layout.dims, store)
    grads = np.empty((K, layout.n_params), dtype)
    mtsrnn_backward_kernel(store, packed_grads, theta, layout.dims, np.asarray(leaks, dtype=np.float64), grads, T, B)
    return layout.unpack(grads)


class MTSRNNStepper:
    """
    The acting step of an ``MTSRNN`` policy for ``n_envs`` envs over preallocated buffers: call it
    with the observations (n_envs, D) and optionally the episode starts (n_envs,) bool and the
    noise (n_envs * N,) level-major; it updates the state ``c`` and ``u`` ((n_envs * N,) each,
    level-major; ``c_levels``/``u_levels`` are per-level (n_envs, n_l) views) in place and
    returns the action means (n_envs, A), a buffer reused by the next call. Refresh the weights
    with ``load`` after an update; set ``noise_scales`` (L,) (std times multiplier per level).

    Without ``noise``, while a level has a nonzero scale, the step takes the next row of a pool of
    standard-normal draws (``noise_pool_steps`` steps at a time from ``rng``, a numpy Generator or a
    seed): per sample several times cheaper than drawing inside the kernel (numba's generator, what
    ``mtsrnn_step_kernel`` does when given an empty noise array) or calling the Generator per step.
    """

    def __init__(
        self,
        layout: MTSRNNLayout,
        n_envs: int,
        action_dim: int,
        dtype=np.float32,
        rng: np.random.Generator | int | None = None,
        noise_pool_steps: int = 256,
    ) -> None:
        self.layout = layout
        self.dtype = np.dtype(dtype)
        self.theta = np.zeros(layout.n_params, self.dtype)
        self.head_weight = np.zeros((action_dim, layout.level_sizes[0]), self.dtype)
        self.head_bias = np.zeros(action_dim, self.dtype)
        self.c = np.zeros(n_envs * layout.state_size, self.dtype)
        self.u = np.zeros(n_envs * layout.state_size, self.dtype)
        self.c_levels = layout.split(self.c, (n_envs,))
        self.u_levels = layout.split(self.u, (n_envs,))
        self.means = np.zeros((n_envs, action_dim), self.dtype)
        self.leaks = layout.leaks.copy() if layout.leaks is not None else np.ones(layout.n_levels)
        self.noise_scales = np.zeros(layout.n_levels)
        self.rng = np.random.default_rng(rng)
        self._pool = np.empty((max(1, noise_pool_steps), n_envs * layout.state_size), self.dtype)
        self._pool_next = self._pool.shape[0]
        self._no_noise = np.empty(0, self.dtype)
        self._no_starts = np.zeros(0, dtype=np.bool_)

    def load(self, core, action_head=None) -> None:
        """Copy the weights of an ``MTSRNN`` (and an ``nn.Linear`` action head)."""
        self.layout.pack_core(core, self.dtype, out=self.theta)
        self.leaks[:] = [1.0 / tau for tau in core.timescales]
        if action_head is not None:
            self.head_weight[...] = action_head.weight.detach().cpu().numpy()
            self.head_bias[...] = action_head.bias.detach().cpu().numpy()

    def __call__(
        self,
        observation: np.ndarray,
        episode_starts: np.ndarray | None = None,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        if noise is None:
            noise = self._no_noise
            if any(self.noise_scales):
                if self._pool_next == self._pool.shape[0]:
                    self.rng.standard_normal(out=self._pool, dtype=self.dtype)
                    self._pool_next = 0
                noise = self._pool[self._pool_next]
                self._pool_next += 1
        mtsrnn_step_kernel(
            observation,
            self._no_starts if episode_starts is None else episode_starts,
            self.c,
            self.u,
            self.theta,
            self.layout.dims,
            self.leaks,
            noise,
            self.noise_scales,
            self.head_weight,
            self.head_bias,
            self.means,
        )
        return self.means


class MTSRNNReplay:
    """
    Preallocated buffers and calls for one update's recurrence, as ``ReMASTER._replay_passes`` and
    the hand-written backward use it: one forward over ``n_blocks`` column blocks of ``n_seq``
    windows (target passes A and B, then the training pass) for ``seq_len + 1`` steps, which also
    writes the training block's store (its first ``seq_len`` steps); then, once the heads have
    given dLoss_k / dc for the training block, the backward from that store.

    The caller fills ``x`` (seq_len + 1, n_blocks * n_seq, D), ``c0``/``u0`` ((n_blocks * n_seq) * N,),
    ``noise`` ((seq_len + 1) * n_blocks * n_seq * N,) standard normal and ``noise_scales`` (L,)
    (per-level views: ``c0_levels``, ``u0_levels``, ``noise_levels``) and reads ``out_c``
    (``outputs``: per level (seq_len + 1, n_blocks * n_seq, n_l)), ``out_u``; then fills
    ``output_grads`` (K, seq_len * n_seq * N) (per level and loss: ``output_grad_levels[k][l]``,
    (seq_len, n_seq, n_l)) and reads ``grads`` (K, P) (``layout.unpack(grads)`` by name). Torch
    tensors may share all of them (``torch.from_numpy``).
    """

    def __init__(
        self,
        layout: MTSRNNLayout,
        seq_len: int,
        n_seq: int,
        n_blocks: int = 3,
        n_losses: int = 2,
        dtype=np.float32,
    ) -> None:
        self.layout = layout
        self.seq_len, self.n_seq, self.n_blocks, self.n_losses = seq_len, n_seq, n_blocks, n_losses
        dtype = np.dtype(dtype)
        T, B, N = seq_len + 1, n_blocks * n_seq, layout.state_size
        self.x = np.zeros((T, B, layout.input_dim), dtype)
        self.c0 = np.zeros(B * N, dtype)
        self.u0 = np.zeros(B * N, dtype)
        self.noise = np.zeros(T * B * N, dtype)
        self.noise_scales = np.zeros(layout.n_levels)
        self.leaks = layout.leaks.copy() if layout.leaks is not None else np.ones(layout.n_levels)
        self.out_c = np.zeros(T * B * N, dtype)
        self.out_u = np.zeros(B * N, dtype)
        self.store = np.zeros(layout.store_size(seq_len, n_seq), dtype)
        self.output_grads = np.zeros((n_losses, seq_len * n_seq * N), dtype)
        self.grads = np.zeros((n_losses, layout.n_params), dtype)
        self.train_col0 = (n_blocks - 1) * n_seq
        self.c0_levels = layout.split(self.c0, (B,))
        self.u0_levels = layout.split(self.u0, (B,))
        self.noise_levels = layout.split(self.noise, (T, B))
        self.outputs = layout.split(self.out_c, (T, B))
        self.output_grad_levels = [layout.split(self.output_grads[k], (seq_len, n_seq)) for k in range(n_losses)]

    def forward(self, theta: np.ndarray) -> list[np.ndarray]:
        """All passes in one call; returns the outputs per level (seq_len + 1, n_blocks * n_seq, n_l)."""
        mtsrnn_forward_kernel(
            self.x, self.c0, self.u0, theta, self.layout.dims, self.leaks, self.noise, self.noise_scales,
            self.out_c, self.out_u, self.store, self.train_col0, self.n_seq, self.seq_len,
        )  # fmt: skip
        return self.outputs

    def backward(self, theta: np.ndarray) -> np.ndarray:
        """The training block's gradients from ``output_grads``; returns ``grads`` (K, P)."""
        mtsrnn_backward_kernel(
            self.store,
            self.output_grads,
            theta,
            self.layout.dims,
            self.leaks,
            self.grads,
            self.seq_len,
            self.n_seq,
        )
        return self.grads



# ----- LSTM
def lstm_forward(x, h0, c0, weight_ih, weight_hh, bias, dtype=None, out=None):
    """
    The LSTM's forward (``lstm_forward_kernel``) on arrays or tensors; ``bias`` = bias_ih + bias_hh.

    :param out: optional (out_h, out_c, gates) buffers: (T, B, H), (T, B, H), (4, T, B, H).
    :return: (h per step (T, B, H), c per step (T, B, H), gates (4, T, B, H)).
    """
    x = _as(x, dtype)
    dtype = x.dtype
    T, B, _ = x.shape
    H = np.shape(weight_hh)[1]
    if out is None:
        out = (np.empty((T, B, H), dtype), np.empty((T, B, H), dtype), np.empty((4, T, B, H), dtype))
    lstm_forward_kernel(
        x,
        _as(h0, dtype),
        _as(c0, dtype),
        _as(weight_ih, dtype),
        _as(weight_hh, dtype),
        _as(bias, dtype),
        *out,
    )
    return out


def lstm_backward(x, h0, c0, out_h, out_c, gates, output_grads, weight_hh, dtype=None):
    """
    Gradients of K losses given dLoss_k / dh (K, T, B, H): (d weight_ih (K, 4H, D),
    d weight_hh (K, 4H, H), d bias (K, 4H)); the bias gradient is that of ``bias_hh`` (and of
    ``bias_ih``).
    """
    x = _as(x, dtype)
    dtype = x.dtype
    output_grads = _as(output_grads, dtype)
    K = output_grads.shape[0]
    D = x.shape[2]
    H = np.shape(weight_hh)[1]
    grad_ih = np.empty((K, 4 * H, D), dtype)
    grad_hh = np.empty((K, 4 * H, H), dtype)
    grad_bias = np.empty((K, 4 * H), dtype)
    lstm_backward_kernel(
        x,
        _as(h0, dtype),
        _as(c0, dtype),
        out_h,
        out_c,
        gates,
        output_grads,
        _as(weight_hh, dtype),
        grad_ih,
        grad_hh,
        grad_bias,
    )
    return grad_ih, grad_hh, grad_bias
