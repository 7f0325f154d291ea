"""
A whole ReMASTER update as one compiled call (the CPU kernel backends' fast path, MTSRNN and LSTM).

One call of :func:`mtsrnn_update_kernel` (or :func:`lstm_update_kernel`) per gradient step does
what ``ReMASTER.gradient_step`` does through the policy, the backend and the optimisers: it draws
the neuronal noise, runs the three passes (targets A and B, training; the LSTM, without noise,
trains on pass A unless a target network computes the targets), the heads, the targets
(``update.compute_targets``), both losses and their
closed-form gradients with respect to the heads (``update.losses``), the heads' parameter
gradients, backpropagation through time for both losses at once, the gradient norms (and their
clipping) and both RMSProp steps (``optim.RMSpropTF``), on the flat vectors that the policy's
Parameters and the optimisers' mean squares are views of (:class:`FusedUpdate`
makes them), so that nothing is copied back. Python is entered once per update, after sampling.

The maths is the unfused path's, term by term; the tests run the oracle against this path and
compare it with the unfused one with the same noise given (``noise=``). The only difference is the
neuronal noise's generator (:func:`fill_standard_normal`): a seeded MTSRNN run with the fused
update is not the same run as one without it (the LSTM has no neuronal noise, but the float
rounding of its fused steps differs too).

Neuronal noise
--------------
Standard normal by the ziggurat method (Marsaglia & Tsang 2000, 128 layers, in Doornik's 2005
form with the layer index and the uniform taken from separate bits of one 64-bit draw), exact up to
the 53-bit uniforms; the 64-bit draws come from SplitMix64 (Steele, Lea & Flood 2014) started at a
seed that each update draws from torch's global generator (an update without neuronal noise, the
LSTM's or one with ``noise_std=0``, draws none, as the unfused update draws nothing then). So a
seeded run is deterministic, and a resumed one (which restores torch's generator) goes on exactly.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from numba import njit

from sb3_remaster.common.backends import LSTMKernelBackend, MTSRNNKernelBackend, _match_blas_threads
from sb3_remaster.common.kernels import (
    _JIT,
    _check_layout,
    _copy,
    _level,
    _mm_nt,
    _tanh,
    lstm_backward_kernel,
    lstm_forward_kernel,
    mtsrnn_backward_kernel,
    mtsrnn_forward_kernel,
)
from sb3_remaster.common.optim import RMSpropTF
from sb3_remaster.common.type_aliases import UpdateStats

if TYPE_CHECKING:
    from sb3_remaster.common.type_aliases import SequenceReplayBufferSamples
    from sb3_remaster.remaster.policies import ReMASTERPolicy


# ----- the generator ------------------------------------------------------------------------------
def _ziggurat_tables(layers: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """The layers' right edges x_0 > x_1 = R > ... > x_layers = 0 (x_0 = V / f(R): the base layer,
    whose tail beyond R is sampled apart) and the ratios x_{i+1} / x_i (inside: no density test)."""
    r, v = 3.442619855899, 9.91256303526217e-3  # R and the area V of each layer, for 128 layers
    x = np.zeros(layers + 1)
    f = math.exp(-0.5 * r * r)
    x[0], x[1] = v / f, r
    for i in range(2, layers):
        x[i] = math.sqrt(-2.0 * math.log(v / x[i - 1] + f))
        f = math.exp(-0.5 * x[i] * x[i])
    return x, x[1:] / x[:-1]


_ZIG_X, _ZIG_RATIO = _ziggurat_tables()
_ZIG_R = float(_ZIG_X[1])
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_LOW7 = np.uint64(127)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2^-53


@njit(**_JIT, inline="always")
def _mix64(z):
    """SplitMix64's output function: the draw of state ``z``."""
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@njit(**_JIT)
def _next64(state):
    """SplitMix64's next draw; ``state`` (1,) uint64 in place."""
    z = state[0] + _GOLDEN
    state[0] = z
    return _mix64(z)


@njit(**_JIT)
def _uniform(state):
    """Uniform on (0, 1), from 53 bits."""
    return (np.float64(np.int64(_next64(state) >> _S11)) + 0.5) * _TO_UNIT


@njit(**_JIT)
def _outside_layer(u, layer, state):
    """The ziggurat's rare case (~1.2% of draws): ``u`` fell outside its layer's rectangle. Draws
    from the stream ``state`` until it has a sample."""
    while True:
        if layer == 0:  # the tail beyond R (Marsaglia 1964)
            while True:
                x = math.log(_uniform(state)) / _ZIG_R
                y = math.log(_uniform(state))
                if -2.0 * y >= x * x:
                    return x - _ZIG_R if u < 0.0 else _ZIG_R - x
        x = u * _ZIG_X[layer]
        # the wedge: accept under the density, relative to f(x)
        f0 = math.exp(-0.5 * (_ZIG_X[layer] * _ZIG_X[layer] - x * x))
        f1 = math.exp(-0.5 * (_ZIG_X[layer + 1] * _ZIG_X[layer + 1] - x * x))
        if f1 + _uniform(state) * (f0 - f1) < 1.0:
            return x
        bits = _next64(state)  # a new draw, from the start
        layer = np.intp(bits & _LOW7)
        u = 2.0 * np.float64(np.int64(bits >> _S11)) * _TO_UNIT - 1.0
        if abs(u) < _ZIG_RATIO[layer]:
            return u * _ZIG_X[layer]


@njit(**_JIT)
def _fill_normal(out, key, first, rare):
    """
    ``out[i]`` from draw ``first + i`` of the counter-based stream ``key`` (SplitMix64 at state
    key + (first + i + 1) * golden), the rare case from the stream ``rare``: the common case has no
    dependency between iterations.
    """
    base = key + np.uint64(first) * _GOLDEN
    for i in range(out.shape[0]):
        bits = _mix64(base + np.uint64(i + 1) * _GOLDEN)
        layer = np.intp(bits & _LOW7)
        u = 2.0 * np.float64(np.int64(bits >> _S11)) * _TO_UNIT - 1.0  # uniform on [-1, 1)
        if abs(u) < _ZIG_RATIO[layer]:  # inside the layer's rectangle, below the density
            out[i] = u * _ZIG_X[layer]
        else:
            out[i] = _outside_layer(u, layer, rare)


@njit(**_JIT)
def _streams(seed):
    """The key of the main stream and the state of the rare case's stream of ``seed``."""
    key = _mix64(np.uint64(seed))
    rare = np.empty(1, np.uint64)
    rare[0] = _mix64(key ^ _MIX1)
    return key, rare


@njit(**_JIT)
def fill_standard_normal(out, seed):
    """
    Fill ``out`` with standard-normal draws from the stream of ``seed`` (the fused update's generator).

    :param out: A 1-D float32 or float64 array, written in place.
    :param seed: The stream's seed (an int64).
    """
    key, rare = _streams(seed)
    _fill_normal(out, key, 0, rare)


@njit(**_JIT)
def _fill_level_noise(noise, lead, dims, scales, key, first, rare):
    """Level-major noise of ``lead`` rows per level for the levels with a nonzero scale, from draw
    ``first`` of the stream ``key`` on; returns the next draw's index."""
    for l in range(dims.shape[0]):
        if scales[l] != 0.0:
            block = _level(noise, lead, dims, l)
            _fill_normal(block, key, first, rare)
            first += block.shape[0]
    return first


# ----- the update ---------------------------------------------------------------------------------
#: Entries of the kernel's ``config`` (float64), after the L discounts
(
    _CFG_STD,
    _CFG_LOG_RHO_MAX,
    _CFG_SINGLE_VALUE,
    _CFG_ACTOR_CLIP,
    _CFG_CRITIC_SCALE,
    _CFG_ACTOR_SCALE,
    _CFG_MAX_NORM,
    _CFG_LR_CRITIC,
    _CFG_LR_ACTOR,
    _CFG_ALPHA_CRITIC,
    _CFG_ALPHA_ACTOR,
    _CFG_EPS_CRITIC,
    _CFG_EPS_ACTOR,
) = range(13)
_N_CFG = 13
#: Entries of the kernel's ``stats`` (float64), then the L value losses and the A saturations
(
    _ST_CRITIC_LOSS,
    _ST_ACTOR_LOSS,
    _ST_RHO_MEAN,
    _ST_RHO_CLIPPED,
    _ST_CRITIC_NORM,
    _ST_ACTOR_NORM,
    _ST_TARGET_DISTANCE,
) = range(7)
_N_STATS = 7


@njit(**_JIT)
def _heads(oc, steps, cols, col0, n_out, heads, dims, A, values, means):
    """
    Values (L, n_out, n) and means (n_out, n, A) of the columns ``col0 : col0 + n`` at steps
    ``0 : n_out`` of a pass's level-major outputs ``oc`` (``steps`` steps of ``cols`` columns): one
    product per head over every column of those steps (cheaper than a dot product per row), then
    the columns picked.
    """
    L = dims.shape[0]
    n = values.shape[2]
    rows = n_out * cols
    scal = np.zeros(2, heads.dtype)
    scal[0] = 1.0
    head_out = np.empty((rows, 1), heads.dtype)
    offset = 0
    for l in range(L):
        nl = dims[l, 0]
        out_l = _level(oc, steps * cols, dims, l)[: rows * nl].reshape(rows, nl)
        _mm_nt(out_l, heads[offset : offset + nl].reshape(1, nl), head_out, scal, False)
        bias = heads[offset + nl]
        for t in range(n_out):
            for b in range(n):
                values[l, t, b] = head_out[t * cols + col0 + b, 0] + bias
        offset += nl + 1
    if means.shape[0] > 0:
        n1 = dims[0, 0]
        out_1 = _level(oc, steps * cols, dims, 0)[: rows * n1].reshape(rows, n1)
        pre = np.empty((rows, A), heads.dtype)
        _mm_nt(out_1, heads[offset : offset + A * n1].reshape(A, n1), pre, scal, False)
        for t in range(n_out):
            for b in range(n):
                for a in range(A):
                    means[t, b, a] = _tanh(pre[t * cols + col0 + b, a] + heads[offset + A * n1 + a])


@njit(**_JIT)
def _block_inputs(obs, next_obs, stored_next_start, x):
    """
    The inputs (T + 1, 2 n or 3 n, D) of the blocks: A, the window then its last next observation;
    B, its first observation then the next ones (or, where ``stored_next_start``, from the stored
    state: the next ones and an unused step); then A again where ``x`` has a third block.
    """
    T, n, D = obs.shape
    stored = stored_next_start.shape[0] > 0
    third = x.shape[1] == 3 * n
    for t in range(T + 1):
        for b in range(n):
            src_a = obs[t, b] if t < T else next_obs[T - 1, b]
            if stored and stored_next_start[b]:
                src_b = next_obs[t, b] if t < T else next_obs[T - 1, b]
            else:
                src_b = obs[0, b] if t == 0 else next_obs[t - 1, b]
            for d in range(D):
                x[t, b, d] = src_a[d]
                x[t, n + b, d] = src_b[d]
                if third:
                    x[t, 2 * n + b, d] = src_a[d]


@njit(**_JIT)
def _pack_state(states, first, n, N, dims, out, rows, row0):
    """Level-major rows ``row0 : row0 + n`` (of ``rows``) of ``out`` from states[first], states[first + 2], ..."""
    for l in range(dims.shape[0]):
        nl = dims[l, 0]
        src = states[first + 2 * l]
        dst = _level(out, rows, dims, l)
        _copy(dst[row0 * nl : (row0 + n) * nl], src.reshape(n * nl))


@njit(**_JIT)
def _rmsprop(param, grad, square, lr, alpha, eps):
    """TF1's RMSProp (``optim.RMSpropTF``) on one flat block, in the arrays' dtype."""
    coef = np.empty(4, param.dtype)
    coef[0] = alpha
    coef[1] = 1.0 - alpha
    coef[2] = lr
    coef[3] = eps
    for i in range(param.shape[0]):
        g = grad[i]
        s = square[i] * coef[0] + coef[1] * g * g
        square[i] = s
        param[i] = param[i] - coef[2] * g / np.sqrt(s + coef[3])


@njit(**_JIT)
def _sum_squares(a):
    total = 0.0
    for i in range(a.shape[0]):
        total += np.float64(a[i]) * np.float64(a[i])
    return total


@njit(**_JIT)
def _scale(a, factor):
    coef = np.empty(1, a.dtype)
    coef[0] = factor
    for i in range(a.shape[0]):
        a[i] = a[i] * coef[0]


@njit(**_JIT)
def _losses_and_head_gradients(
    out_t,
    n_target_cols,
    out_c,
    steps_c,
    cols_c,
    col0_c,
    heads,
    target_heads,
    dims,
    actions,
    rewards,
    dones,
    behaviour_log_probs,
    mask,
    stored_next_start,
    config,
    stats,
    head_grads,
    output_grads,
):
    """
    The heads (in the parameters' dtype), the targets (``update.compute_targets``) and both losses
    (``update.losses``) in float64, then their gradients: the heads' (``head_grads`` (2, H), zeros in) and dLoss_k / dc
    (``output_grads`` (2, T n N), zeros in, level-major over (T, n)). Returns 1 when a loss is not
    finite (the gradients then unset), else 0; the statistics go to ``stats`` either way.

    :param out_t: The target passes' level-major outputs over (T + 1, ``n_target_cols``): block A in
        the columns ``0 : n``, block B in ``n : 2 n``.
    :param out_c, steps_c, cols_c, col0_c: The training pass's outputs: the columns
        ``col0_c : col0_c + n`` of level-major outputs over (``steps_c``, ``cols_c``).
    :param heads, target_heads: The trained and the target network's heads (as the kernels').
    :param dims: The levels' layout (``MTSRNNLayout.dims``; one row for the LSTM).
    :param config, stats: The kernels' ``config`` and ``stats``.
    """
    T, n = mask.shape
    S = T + 1
    A = actions.shape[2]
    L = dims.shape[0]
    dtype = heads.dtype
    stored = stored_next_start.shape[0] > 0
    # ----- the heads and the targets (update.compute_targets), in float64
    gammas = config[:L]
    cfg = config[L:]
    values = np.empty((L, T, n))
    next_values = np.empty((L, S, n))
    means = np.empty((T, n, A))
    _heads(out_t, S, n_target_cols, 0, T, target_heads, dims, A, values, means)
    _heads(out_t, S, n_target_cols, n, S, target_heads, dims, A, next_values, means[:0])
    train_values = np.empty((L, T, n))
    train_means = np.empty((T, n, A))
    _heads(out_c, steps_c, cols_c, col0_c, T, heads, dims, A, train_values, train_means)
    std = cfg[_CFG_STD]
    log_rho_max = cfg[_CFG_LOG_RHO_MAX]
    log_std_terms = A * math.log(std)
    n_live = 0.0
    for t in range(T):
        for b in range(n):
            n_live += mask[t, b]
    n_live = max(n_live, 1.0)
    value_scale = cfg[_CFG_CRITIC_SCALE] / (L * T * n)
    mean_scale = cfg[_CFG_ACTOR_SCALE] / (L * T * n * A)
    clip = cfg[_CFG_ACTOR_CLIP]
    value_grad = np.empty((L, T, n))
    pre_grad = np.empty((T, n, A), dtype)  # dactor_loss / d(pre-tanh mean)
    critic_sum = 0.0
    actor_sum = 0.0
    rho_sum = 0.0
    clipped_sum = 0.0
    distance = 0.0
    value_losses = stats[_N_STATS : _N_STATS + L]
    saturation = stats[_N_STATS + L : _N_STATS + L + A]
    value_losses[:] = 0.0
    saturation[:] = 0.0
    tanh2 = math.tanh(2.0)
    for t in range(T):
        for b in range(n):
            m = np.float64(mask[t, b])
            log_ratio = 0.0
            for a in range(A):
                d = (np.float64(actions[t, b, a]) - means[t, b, a]) / std
                log_ratio += -0.5 * d * d
            log_ratio = log_ratio - log_std_terms - np.float64(behaviour_log_probs[t, b])
            rho = math.exp(min(log_ratio, log_rho_max))
            rho_sum += rho * m
            if log_ratio >= log_rho_max:
                clipped_sum += m
            nb = next_values[:, t, b] if (stored and stored_next_start[b]) else next_values[:, t + 1, b]
            not_done = 1.0 - np.float64(dones[t, b])
            td_1 = 0.0
            for l in range(L):
                td = np.float64(rewards[t, b]) + gammas[l] * not_done * nb[l] - values[l, t, b]
                if l == 0:
                    td_1 = td
                target = values[l, t, b] + rho * td
                if cfg[_CFG_SINGLE_VALUE] != 0.0 and l > 0:
                    target = values[l, t, b]
                err = target - train_values[l, t, b]
                critic_sum += err * err * m
                value_losses[l] += err * err * m
                value_grad[l, t, b] = err * m * (-2.0 * value_scale)
            advantage = rho * td_1
            for a in range(A):
                mu = means[t, b, a]
                target = mu + advantage * (np.float64(actions[t, b, a]) - mu) / (2.0 * std * std)
                if clip < math.inf:
                    target = min(max(target, -clip), clip)
                tm = train_means[t, b, a]
                err = target - tm
                actor_sum += err * err * m
                distance += abs(err) * m
                if abs(tm) > tanh2:
                    saturation[a] += m
                pre_grad[t, b, a] = err * m * (-2.0 * mean_scale) * (1.0 - tm * tm)
    critic_loss = cfg[_CFG_CRITIC_SCALE] * critic_sum / (L * T * n)
    actor_loss = cfg[_CFG_ACTOR_SCALE] * actor_sum / (L * T * n * A)
    stats[_ST_CRITIC_LOSS] = critic_loss
    stats[_ST_ACTOR_LOSS] = actor_loss
    stats[_ST_RHO_MEAN] = rho_sum / n_live
    stats[_ST_RHO_CLIPPED] = clipped_sum / n_live
    stats[_ST_TARGET_DISTANCE] = distance / (n_live * A)
    for l in range(L):
        value_losses[l] /= n_live
    for a in range(A):
        saturation[a] /= n_live
    if not (math.isfinite(critic_loss) and math.isfinite(actor_loss)):
        return 1
    # ----- the heads' gradients and dLoss_k / dc (k = 0 critic, 1 actor), level-major over (T, n)
    offset = 0
    for l in range(L):
        nl = dims[l, 0]
        out_l = _level(out_c, steps_c * cols_c, dims, l)
        w = heads[offset : offset + nl]
        gw = head_grads[0, offset : offset + nl]
        og = _level(output_grads[0], T * n, dims, l)
        bias_grad = 0.0
        for t in range(T):
            for b in range(n):
                g = value_grad[l, t, b]
                bias_grad += g
                row = (t * cols_c + col0_c + b) * nl
                c = out_l[row : row + nl]
                dst = og[(t * n + b) * nl : (t * n + b + 1) * nl]
                for i in range(nl):
                    gw[i] += g * c[i]
                    dst[i] = g * w[i]
        head_grads[0, offset + nl] = bias_grad
        offset += nl + 1
    action_offset = offset
    n1 = dims[0, 0]
    out_1 = _level(out_c, steps_c * cols_c, dims, 0)
    og = _level(output_grads[1], T * n, dims, 0)
    for t in range(T):
        for b in range(n):
            row = (t * cols_c + col0_c + b) * n1
            c = out_1[row : row + n1]
            dst = og[(t * n + b) * n1 : (t * n + b + 1) * n1]
            for a in range(A):
                g = pre_grad[t, b, a]
                w = heads[action_offset + a * n1 : action_offset + (a + 1) * n1]
                gw = head_grads[1, action_offset + a * n1 : action_offset + (a + 1) * n1]
                head_grads[1, action_offset + A * n1 + a] += g
                for i in range(n1):
                    gw[i] += g * c[i]
                    dst[i] += g * w[i]
    return 0


@njit(**_JIT)
def _action_offset(dims):
    """Where the action head starts in ``heads``: after each level's value head (n_l weights, a bias)."""
    offset = 0
    for l in range(dims.shape[0]):
        offset += dims[l, 0] + 1
    return offset


@njit(**_JIT)
def _clip_and_step(
    theta, core_grads, segments, heads, head_grads, action_offset, cfg, square_core, square_heads, stats
):
    """
    The gradient norms (and torch's clipping) and both RMSProp steps, in place: the critic's over
    the core's trained parameters (``theta[start:stop]`` for each row of ``segments``) and the
    value heads (``heads[:action_offset]``), then the actor's over the same and the action head (a
    loss's optimiser steps only the parameters that loss has a gradient for). ``cfg``: the
    ``_CFG_*`` entries of the kernels' ``config``.
    """
    H = heads.shape[0]
    norms = np.empty(2)
    core_squares = np.zeros(2)
    for k in range(2):
        for j in range(segments.shape[0]):
            core_squares[k] += _sum_squares(core_grads[k, segments[j, 0] : segments[j, 1]])
    norms[0] = math.sqrt(core_squares[0] + _sum_squares(head_grads[0, :action_offset]))
    norms[1] = math.sqrt(core_squares[1] + _sum_squares(head_grads[1, action_offset:]))
    stats[_ST_CRITIC_NORM] = norms[0]
    stats[_ST_ACTOR_NORM] = norms[1]
    max_norm = cfg[_CFG_MAX_NORM]
    for k in range(2):
        if max_norm < math.inf:  # torch's clip_grad_norm_
            factor = min(max_norm / (norms[k] + 1e-6), 1.0)
            _scale(core_grads[k], factor)
            _scale(head_grads[k], factor)
        lr = cfg[_CFG_LR_CRITIC + k]
        alpha = cfg[_CFG_ALPHA_CRITIC + k]
        eps = cfg[_CFG_EPS_CRITIC + k]
        for j in range(segments.shape[0]):
            start, stop = segments[j, 0], segments[j, 1]
            _rmsprop(theta[start:stop], core_grads[k, start:stop], square_core[k][start:stop], lr, alpha, eps)
        first, stop = (0, action_offset) if k == 0 else (action_offset, H)
        _rmsprop(heads[first:stop], head_grads[k, first:stop], square_heads[k][first:stop], lr, alpha, eps)


@njit(**_JIT)
def mtsrnn_update_kernel(
    obs,
    next_obs,
    actions,
    rewards,
    dones,
    behaviour_log_probs,
    mask,
    initial_states,
    first_step_states,
    stored_next_start,
    theta,
    heads,
    target_theta,
    target_heads,
    has_target,
    dims,
    leaks,
    noise_scales,
    target_noise_scales,
    noise,
    seed,
    config,
    core_segments,
    square_core,
    square_heads,
    stats,
):
    """
    One ReMASTER update of an MTSRNN policy (the module docstring); returns 0, or 1 when a loss is
    not finite (then no weight and no mean square has changed).

    :param obs, next_obs: (T, n, D) windows' observations and next observations.
    :param actions: (T, n, A) executed (scaled) actions.
    :param rewards, dones, behaviour_log_probs, mask: (T, n) each.
    :param initial_states: (c_1, u_1, ..., c_L, u_L), each (n, n_l): the windows' initial states.
    :param first_step_states: The same after each window's first step (the original's pass B);
        used where ``stored_next_start`` (n,) bool is True (size 0: nowhere).
    :param theta, heads: The trained network's packed core (P,) and heads (H,), updated in place.
        ``heads`` holds per level the value head's weight (n_l,) and bias, then the action head's
        weight (A, n_1) and bias (A,).
    :param target_theta, target_heads: The network of the target passes (the same arrays when
        ``has_target`` is False).
    :param dims, leaks: The core's layout (``MTSRNNLayout.dims``) and 1 / tau per level.
    :param noise_scales, target_noise_scales: (L,) float64, the neuronal noise std per level of the
        trained and the target network.
    :param noise: (3 (T + 1) n N,) given standard-normal noise, level-major over (T + 1, 3 n) (the
        blocks A, B and training side by side, as ``ReMASTERPolicy.replay``), or size 0: drawn here
        from ``seed``.
    :param config: (L + 13,) float64: the discounts, then the ``_CFG_*`` entries.
    :param core_segments: (n, 2) int64: the ranges ``start:stop`` of ``theta`` that are trained
        (the others, frozen, are neither stepped nor counted in the gradient norms).
    :param square_core, square_heads: RMSProp's mean squares of the critic's and the actor's
        optimiser (a pair of (P,) and a pair of (H,) arrays), in place.
    :param stats: (7 + L + A,) float64 out: the ``_ST_*`` entries, the value losses, the saturations.
    """
    T, n, D = obs.shape
    L = dims.shape[0]
    N = _check_layout(theta, dims, D)
    dtype = theta.dtype
    stored = stored_next_start.shape[0] > 0
    with_noise = False
    for l in range(L):
        if noise_scales[l] != 0.0 or target_noise_scales[l] != 0.0:
            with_noise = True
    # Without noise and a target network the training pass is pass A itself: two blocks
    n_blocks = 3 if (with_noise or has_target) else 2
    n_target_cols = 2 * n if has_target else n_blocks * n
    S = T + 1
    # ----- inputs of the blocks: A = the window then its last next observation; B = its first
    # observation then the next ones (or, from the stored state, the next ones and an unused step)
    x = np.empty((S, n_target_cols, D), dtype)
    _block_inputs(obs, next_obs, stored_next_start, x)
    c0 = np.empty(n_target_cols * N, dtype)
    u0 = np.empty(n_target_cols * N, dtype)
    for block in range(n_target_cols // n):
        _pack_state(initial_states, 0, n, N, dims, c0, n_target_cols, block * n)
        _pack_state(initial_states, 1, n, N, dims, u0, n_target_cols, block * n)
    if stored:
        for l in range(L):
            nl = dims[l, 0]
            cl = _level(c0, n_target_cols, dims, l)
            ul = _level(u0, n_target_cols, dims, l)
            for b in range(n):
                if stored_next_start[b]:
                    _copy(cl[(n + b) * nl : (n + b + 1) * nl], first_step_states[2 * l][b])
                    _copy(ul[(n + b) * nl : (n + b + 1) * nl], first_step_states[2 * l + 1][b])
    # ----- the noise
    key, rare = _streams(seed)
    noise_t = np.zeros(S * n_target_cols * N if with_noise else 0, dtype)
    noise_c = np.zeros(T * n * N if (with_noise and has_target) else 0, dtype)
    if with_noise and noise.shape[0] == 0:
        drawn = _fill_level_noise(noise_t, S * n_target_cols, dims, target_noise_scales, key, 0, rare)
        if has_target:
            _fill_level_noise(noise_c, T * n, dims, noise_scales, key, drawn, rare)
    elif with_noise:  # given over (T + 1, 3 n): the target columns, then the training block's steps
        for l in range(L):
            nl = dims[l, 0]
            given = _level(noise, S * 3 * n, dims, l)
            dst = _level(noise_t, S * n_target_cols, dims, l)
            for t in range(S):
                _copy(dst[t * n_target_cols * nl : (t + 1) * n_target_cols * nl],
                      given[t * 3 * n * nl : (t * 3 * n + n_target_cols) * nl])  # fmt: skip
            if has_target:
                dst = _level(noise_c, T * n, dims, l)
                for t in range(T):
                    _copy(dst[t * n * nl : (t + 1) * n * nl], given[(t * 3 * n + 2 * n) * nl : (t + 1) * 3 * n * nl])
    # ----- the passes; the training pass writes its store for the backward
    store = np.empty(T * n * D + (T + 1) * n * N, dtype)
    out_t = np.empty(S * n_target_cols * N, dtype)
    final_u = np.empty(n_target_cols * N, dtype)
    if has_target:
        mtsrnn_forward_kernel(x, c0, u0, target_theta, dims, leaks, noise_t, target_noise_scales, out_t, final_u,
                              store[:0], 0, 0, 0)  # fmt: skip
        x_c = np.empty((T, n, D), dtype)
        for t in range(T):
            for b in range(n):
                for d in range(D):
                    x_c[t, b, d] = obs[t, b, d]
        out_c = np.empty(T * n * N, dtype)
        c0_c = np.empty(n * N, dtype)
        u0_c = np.empty(n * N, dtype)
        _pack_state(initial_states, 0, n, N, dims, c0_c, n, 0)
        _pack_state(initial_states, 1, n, N, dims, u0_c, n, 0)
        mtsrnn_forward_kernel(x_c, c0_c, u0_c, theta, dims, leaks, noise_c, noise_scales, out_c, u0_c, store, 0, n,
                              T)  # fmt: skip
        steps_c, cols_c, col0_c = T, n, 0
    else:
        col0_c = 2 * n if n_blocks == 3 else 0
        mtsrnn_forward_kernel(x, c0, u0, theta, dims, leaks, noise_t, noise_scales, out_t, final_u, store, col0_c, n,
                              T)  # fmt: skip
        out_c = out_t
        steps_c, cols_c = S, n_target_cols
    # ----- the heads, the targets, the losses and their gradients by the heads and the outputs
    head_grads = np.zeros((2, heads.shape[0]), dtype)
    output_grads = np.zeros((2, T * n * N), dtype)
    status = _losses_and_head_gradients(
        out_t, n_target_cols, out_c, steps_c, cols_c, col0_c, heads, target_heads, dims, actions, rewards, dones,
        behaviour_log_probs, mask, stored_next_start, config, stats, head_grads, output_grads,
    )  # fmt: skip
    if status != 0:
        return status
    # ----- backpropagation through time for both losses at once
    core_grads = np.empty((2, theta.shape[0]), dtype)
    mtsrnn_backward_kernel(store, output_grads, theta, dims, leaks, core_grads, T, n)
    _clip_and_step(theta, core_grads, core_segments, heads, head_grads, _action_offset(dims), config[L:], square_core,
                   square_heads, stats)  # fmt: skip
    return 0


@njit(**_JIT)
def _lstm_weights(theta, D, H):
    """Views of weight_ih (4H, D) and weight_hh (4H, H) of a packed LSTM, and the one bias (their sum)."""
    G = 4 * H
    w_ih = theta[: G * D].reshape(G, D)
    w_hh = theta[G * D : G * (D + H)].reshape(G, H)
    bias = theta[G * (D + H) : G * (D + H + 1)] + theta[G * (D + H + 1) : G * (D + H + 2)]
    return w_ih, w_hh, bias


@njit(**_JIT)
def lstm_update_kernel(
    obs,
    next_obs,
    actions,
    rewards,
    dones,
    behaviour_log_probs,
    mask,
    initial_states,
    first_step_states,
    stored_next_start,
    theta,
    heads,
    target_theta,
    target_heads,
    has_target,
    config,
    core_segments,
    square_core,
    square_heads,
    stats,
):
    """
    One ReMASTER update of an LSTM policy, as ``mtsrnn_update_kernel`` (its parameters but for the
    MTSRNN's layout and noise): the LSTM has no neuronal noise, so without a target network the
    training pass is pass A itself (two blocks).

    :param initial_states, first_step_states: (h, c), each (n, H).
    :param theta, target_theta: (P,) the LSTM's parameters packed in ``parameters()`` order:
        weight_ih (4H, D), weight_hh (4H, H), bias_ih (4H,), bias_hh (4H,).
    :param heads, target_heads: As the MTSRNN's, for one level.
    """
    T, n, D = obs.shape
    H = initial_states[0].shape[1]
    G = 4 * H
    if theta.shape[0] != G * (D + H + 2) or target_theta.shape[0] != theta.shape[0]:
        raise ValueError("theta must be the LSTM's weight_ih, weight_hh, bias_ih and bias_hh packed")
    dtype = theta.dtype
    stored = stored_next_start.shape[0] > 0
    S = T + 1
    cols = 2 * n
    dims = np.zeros((1, 6), np.int64)  # the heads' view: one level of H units
    dims[0, 0] = H
    # ----- inputs and initial states of the blocks A and B (as the MTSRNN's)
    x = np.empty((S, cols, D), dtype)
    _block_inputs(obs, next_obs, stored_next_start, x)
    h0 = np.empty((cols, H), dtype)
    c0 = np.empty((cols, H), dtype)
    for b in range(n):
        from_stored = stored and stored_next_start[b]
        for i in range(H):
            h0[b, i] = initial_states[0][b, i]
            c0[b, i] = initial_states[1][b, i]
            h0[n + b, i] = first_step_states[0][b, i] if from_stored else initial_states[0][b, i]
            c0[n + b, i] = first_step_states[1][b, i] if from_stored else initial_states[1][b, i]
    # ----- the passes: the training pass's arrays (T, n) contiguous, for the backward
    w_ih, w_hh, bias = _lstm_weights(target_theta, D, H)
    out_h = np.empty((S, cols, H), dtype)
    out_c = np.empty((S, cols, H), dtype)
    gates = np.empty((4, S, cols, H), dtype)
    lstm_forward_kernel(x, h0, c0, w_ih, w_hh, bias, out_h, out_c, gates)
    x_c = np.ascontiguousarray(obs)
    h0_c = np.ascontiguousarray(initial_states[0])
    c0_c = np.ascontiguousarray(initial_states[1])
    train_h = np.empty((T, n, H), dtype)
    train_c = np.empty((T, n, H), dtype)
    train_gates = np.empty((4, T, n, H), dtype)
    if has_target:
        w_ih, w_hh, bias = _lstm_weights(theta, D, H)
        lstm_forward_kernel(x_c, h0_c, c0_c, w_ih, w_hh, bias, train_h, train_c, train_gates)
    else:  # pass A's first T steps
        for t in range(T):
            _copy(train_h[t].reshape(n * H), out_h[t, :n].reshape(n * H))
            _copy(train_c[t].reshape(n * H), out_c[t, :n].reshape(n * H))
            for g in range(4):
                _copy(train_gates[g, t].reshape(n * H), gates[g, t, :n].reshape(n * H))
    # ----- the heads, the targets, the losses and their gradients by the heads and the outputs
    head_grads = np.zeros((2, heads.shape[0]), dtype)
    output_grads = np.zeros((2, T * n * H), dtype)
    status = _losses_and_head_gradients(
        out_h.reshape(S * cols * H), cols, train_h.reshape(T * n * H), T, n, 0, heads, target_heads, dims, actions,
        rewards, dones, behaviour_log_probs, mask, stored_next_start, config, stats, head_grads, output_grads,
    )  # fmt: skip
    if status != 0:
        return status
    # ----- backpropagation through time for both losses at once; the two biases' gradients are one
    w_hh = theta[G * D : G * (D + H)].reshape(G, H)
    grad_ih = np.empty((2, G, D), dtype)
    grad_hh = np.empty((2, G, H), dtype)
    grad_bias = np.empty((2, G), dtype)
    lstm_backward_kernel(x_c, h0_c, c0_c, train_h, train_c, train_gates, output_grads.reshape(2, T, n, H), w_hh,
                         grad_ih, grad_hh, grad_bias)  # fmt: skip
    core_grads = np.empty((2, theta.shape[0]), dtype)
    for k in range(2):
        _copy(core_grads[k, : G * D], grad_ih[k].reshape(G * D))
        _copy(core_grads[k, G * D : G * (D + H)], grad_hh[k].reshape(G * H))
        _copy(core_grads[k, G * (D + H) : G * (D + H + 1)], grad_bias[k])
        _copy(core_grads[k, G * (D + H + 1) :], grad_bias[k])
    _clip_and_step(theta, core_grads, core_segments, heads, head_grads, _action_offset(dims), config[1:], square_core,
                   square_heads, stats)  # fmt: skip
    return 0


# ----- the Python side ----------------------------------------------------------------------------
def fused_config_size() -> int:
    """
    :return: The entries of the kernel's ``config`` after the L discounts.
    """
    return _N_CFG


def fill_fused_config(
    config: np.ndarray,
    gammas: tuple[float, ...],
    behaviour_std: float,
    rho_max: float,
    single_value: bool,
    actor_target_clip: float,
    critic_loss_scale: float,
    actor_loss_scale: float,
    max_grad_norm: float,
) -> None:
    """
    The kernel's ``config`` in place, but for the optimisers' entries (``FusedUpdate`` fills them).

    :param config: (L + ``fused_config_size()``,) float64.
    :param gammas: The L per-level discounts.
    :param behaviour_std: The Gaussian std of the behaviour and current policies in the importance ratio.
    :param rho_max: Truncation of the importance ratio (``math.inf``: none).
    :param single_value: The "single V" variant.
    :param actor_target_clip: Clip of the actor's targets (``math.inf``: none).
    :param critic_loss_scale: Factor of the critic loss.
    :param actor_loss_scale: Factor of the actor loss.
    :param max_grad_norm: Clip of each loss's global gradient norm (``math.inf``: none).
    """
    n_levels = len(gammas)
    config[:n_levels] = gammas
    cfg = config[n_levels:]
    cfg[_CFG_STD] = behaviour_std
    cfg[_CFG_LOG_RHO_MAX] = math.log(rho_max)
    cfg[_CFG_SINGLE_VALUE] = float(single_value)
    cfg[_CFG_ACTOR_CLIP] = actor_target_clip
    cfg[_CFG_CRITIC_SCALE] = critic_loss_scale
    cfg[_CFG_ACTOR_SCALE] = actor_loss_scale
    cfg[_CFG_MAX_NORM] = max_grad_norm


def fused_stats_size(n_levels: int, action_dim: int) -> int:
    """
    :param n_levels: L, the core's levels (1 for the LSTM).
    :param action_dim: A, the action's size.
    :return: The entries of the kernel's ``stats``.
    """
    return _N_STATS + n_levels + action_dim


def fused_stats(stats: np.ndarray, n_levels: int, dtype: th.dtype) -> UpdateStats:
    """
    :param stats: The kernel's ``stats`` (``fused_stats_size``,) float64.
    :param n_levels: L, the core's levels.
    :param dtype: The policy's dtype.
    :return: ``stats`` as ``UpdateStats`` (tensors of ``dtype``, as the unfused path's).
    """
    s = th.from_numpy(stats.copy()).to(dtype)
    return UpdateStats(
        critic_loss=s[_ST_CRITIC_LOSS],
        actor_loss=s[_ST_ACTOR_LOSS],
        rho_mean=s[_ST_RHO_MEAN],
        rho_clipped_fraction=s[_ST_RHO_CLIPPED],
        value_losses=s[_N_STATS : _N_STATS + n_levels],
        critic_grad_norm=s[_ST_CRITIC_NORM],
        actor_grad_norm=s[_ST_ACTOR_NORM],
        mean_saturation=s[_N_STATS + n_levels :],
        actor_target_distance=s[_ST_TARGET_DISTANCE],
    )


def fused_update_unavailable(policy: ReMASTERPolicy, trained: bool = True) -> str | None:
    """
    Why ``policy`` cannot run the fused update (``ReMASTER(fused_update=...)``).

    :param policy: The policy.
    :param trained: False to ask for it as a target network (its heads and optimisers not stepped).
    :return: The reason (a phrase), or None where it can run.
    """
    if not isinstance(policy.backend, (MTSRNNKernelBackend, LSTMKernelBackend)):
        return f"it needs the CPU kernels (the policy's backend is {policy.backend.name!r})"
    if not policy.hand_backward:
        return "it needs fast_backward=True"
    params, in_order = policy._parameter_list()
    if not in_order:
        return "it needs the parameters in the order core, value heads, action head (the policy's own order)"
    if not trained:
        return None
    if not all(param.requires_grad for param in [*policy.value_heads.parameters(), *policy.action_head.parameters()]):
        return "it needs the heads trained (a frozen core parameter is fine)"
    trainable = [param for param in params if param.requires_grad]
    dtypes = {param.dtype for param in params}
    if len(dtypes) != 1 or dtypes.pop() not in (th.float32, th.float64):
        return "it needs all parameters in one dtype, float32 or float64"
    for name in ("critic_optimizer", "actor_optimizer"):
        optimizer = getattr(policy, name)
        if type(optimizer) is not RMSpropTF:
            return f"it needs RMSpropTF optimisers (the {name} is {type(optimizer).__name__})"
        # as the unfused step: the trained parameters get gradients, the optimiser steps those it holds
        group = {id(param) for param in optimizer.param_groups[0]["params"]}
        if len(optimizer.param_groups) != 1 or not (
            {id(param) for param in trainable} <= group <= {id(param) for param in params}
        ):
            return f"it needs the {name} over the trained parameters (frozen ones may be in it), in one group"
        reason = _step_not_own(optimizer)
        if reason is not None:
            return f"it needs the {name}'s own step: {reason}"
    return None


def _step_not_own(optimizer: th.optim.Optimizer) -> str | None:
    """Why ``optimizer.step`` would do more than RMSpropTF's step (a replaced step, step hooks):
    the fused update steps in the kernel, so these would not run; None: it would not."""
    from torch.optim import optimizer as torch_optimizer

    if "step" in vars(optimizer):
        return "its step is replaced on the instance"
    hooks = (
        optimizer._optimizer_step_pre_hooks,
        optimizer._optimizer_step_post_hooks,
        torch_optimizer._global_optimizer_pre_hooks,
        torch_optimizer._global_optimizer_post_hooks,
    )
    if any(len(h) > 0 for h in hooks):
        return "it has step hooks"
    return None


class FusedUpdate:
    """
    The fused update's view of one policy on the CPU kernels (MTSRNN or LSTM): one flat vector of
    the core (the MTSRNN backend's own; for the LSTM one made here) and one of the heads, which
    their Parameters are views of, and per optimiser one flat mean square that the optimiser's
    state becomes a view of (adopting the values it held), so that the kernel's steps are the
    Parameters' and the optimisers' own.

    :param policy: A policy that ``fused_update_unavailable`` accepts.
    :param trained: False for a target network: its flat vectors only, its optimisers left alone.
    """

    def __init__(self, policy: ReMASTERPolicy, trained: bool = True) -> None:
        reason = fused_update_unavailable(policy, trained)
        if reason is not None:
            raise ValueError(f"the fused update is not available: {reason} (or use fused_update=False)")
        self.policy = policy
        self.is_mtsrnn = isinstance(policy.backend, MTSRNNKernelBackend)
        self.head_params = [*policy.value_heads.parameters(), *policy.action_head.parameters()]
        self.core_params = list(policy.core.parameters())
        self.heads = _flat_views(self.head_params).numpy()
        # per parameter: its (flat vector, offset) in the core's or the heads' layout
        offsets: dict[th.nn.Parameter, tuple[str, int]] = {}
        if self.is_mtsrnn:
            backend = policy.backend
            assert isinstance(backend, MTSRNNKernelBackend)  # the backend's theta: the core's Parameters' own
            self.theta = backend.theta
            self.dims, self.leaks = backend.layout.dims, backend.leaks
            names = dict((param, name) for name, param in policy.core.named_parameters())
            for param in self.core_params:
                offsets[param] = ("core", backend.layout.slices[names[param]][0])
        else:  # the LSTM's weight_ih, weight_hh, bias_ih, bias_hh, packed as lstm_update_kernel reads them
            self.theta = _flat_views(self.core_params).numpy()
            offset = 0
            for param in self.core_params:
                offsets[param] = ("core", offset)
                offset += param.numel()
        offset = 0
        for param in self.head_params:
            offsets[param] = ("heads", offset)
            offset += param.numel()
        self.offsets = offsets
        dtype = self.head_params[0].dtype
        with th.inference_mode(False):  # normal tensors, even when made under inference mode
            # per optimiser its own buffer (its state_dict saves only its own)
            self.square_core = [th.empty(self.theta.shape[0], dtype=dtype) for _ in range(2)]
            self.square_heads = [th.empty(self.heads.shape[0], dtype=dtype) for _ in range(2)]
        self._adopted: list[list[th.Tensor]] = [[], []]
        self.trained = trained
        self.all_params = [*self.core_params, *self.head_params]
        self.optimizers = (policy.critic_optimizer, policy.actor_optimizer)
        self.groups = [_group_ids(optimizer) for optimizer in self.optimizers]
        self.backend = policy.backend
        # where each parameter's values are: a Parameter given other storage (``.data = ...``) is
        # no longer one of the flat vectors the kernel writes
        self.pointers = [param.data_ptr() for param in self.all_params]
        # the trained parameters (the LSTM's bias_ih is frozen by design) and their ranges of theta
        self.requires_grad = [param.requires_grad for param in self.all_params]
        self.trained_params = [param for param in self.all_params if param.requires_grad]
        ranges: list[list[int]] = []
        for param in sorted(self.core_params, key=lambda param: offsets[param][1]):
            start = offsets[param][1]
            if not param.requires_grad:
                continue
            if ranges and ranges[-1][1] == start:  # adjacent: one range
                ranges[-1][1] = start + param.numel()
            else:
                ranges.append([start, start + param.numel()])
        self.core_segments = np.array(ranges, dtype=np.int64).reshape(-1, 2)
        if trained:
            self._adopt_optimizer_state()

    def draws_noise(self, target: FusedUpdate | None = None) -> bool:
        """
        Whether an update draws neuronal noise (a level of the policy's or the target's with a
        nonzero std): where it does not, no seed is taken from torch's generator, as the unfused
        update draws nothing then.

        :param target: The target network's fused update, if there is one.
        """
        return self.is_mtsrnn and any(
            bool(_noise_scales(network.policy).any()) for network in (self, target) if network is not None
        )

    def still_valid(self) -> bool:
        """Whether the policy is still as this object was made for: the same backend, every
        Parameter's values still in the flat vectors, the same parameters trained and the same
        optimisers, with their own steps."""
        policy = self.policy
        if (
            policy.backend is not self.backend
            or not policy.hand_backward
            or [param.data_ptr() for param in self.all_params] != self.pointers
        ):
            return False
        if not self.trained:
            return True
        return (
            policy.critic_optimizer is self.optimizers[0]
            and policy.actor_optimizer is self.optimizers[1]
            and [param.requires_grad for param in self.all_params] == self.requires_grad
            and [_group_ids(optimizer) for optimizer in self.optimizers] == self.groups
            and all(_step_not_own(optimizer) is None for optimizer in self.optimizers)
        )

    def _adopt_optimizer_state(self) -> None:
        """Make each optimiser's mean squares views of the flat ones (taking over their values)."""
        for k, optimizer in enumerate(self.optimizers):
            initial = optimizer.param_groups[0]["initial_square_avg"]
            adopted = []
            for param in self.trained_params:
                part, offset = self.offsets[param]
                flat = (self.square_core if part == "core" else self.square_heads)[k]
                view = flat[offset : offset + param.numel()].view(param.shape)
                state = optimizer.state[param]
                with th.inference_mode(False), th.no_grad():
                    if "square_avg" in state:
                        view.copy_(state["square_avg"])
                    else:
                        view.fill_(initial)
                state["square_avg"] = view
                adopted.append(view)
            self._adopted[k] = adopted

    def _optimizer_state_adopted(self) -> bool:
        if not self.trained:
            return True
        for k, optimizer in enumerate(self.optimizers):
            for param, view in zip(self.trained_params, self._adopted[k]):
                if optimizer.state[param].get("square_avg") is not view:
                    return False
        return True

    def __call__(
        self,
        data: SequenceReplayBufferSamples,
        config: np.ndarray,
        stats: np.ndarray,
        target: FusedUpdate | None = None,
        seed: int = 0,
        noise: np.ndarray | None = None,
    ) -> int:
        """
        One update (``mtsrnn_update_kernel`` or ``lstm_update_kernel``): 0, or 1 when a loss was
        not finite (nothing changed).

        :param data: The windows.
        :param config: The kernel's ``config``, without the learning rates, alphas and epsilons
            (filled in here from the optimisers).
        :param stats: The kernel's ``stats``, out.
        :param target: The target network's fused update, if there is one.
        :param seed: Seed of this update's neuronal noise (MTSRNN).
        :param noise: Given noise (the MTSRNN kernel's ``noise``) instead.
        """
        if not self._optimizer_state_adopted():  # a new optimiser state (load_state_dict)
            self._adopt_optimizer_state()
        _match_blas_threads()  # as the backends: BLAS inside the kernel at torch's thread count
        policy = self.policy
        dtype = self.theta.dtype
        L = policy.core.n_levels
        for k, optimizer in enumerate(self.optimizers):
            group = optimizer.param_groups[0]
            config[L + _CFG_LR_CRITIC + k] = group["lr"]
            config[L + _CFG_ALPHA_CRITIC + k] = group["alpha"]
            config[L + _CFG_EPS_CRITIC + k] = group["eps"]

        def array(tensor: th.Tensor) -> np.ndarray:
            return np.ascontiguousarray(tensor.detach().numpy(), dtype=dtype)

        states = tuple(array(s) for s in data.initial_states)
        stored = data.stored_next_start
        if stored is not None and data.first_step_states is not None:
            first_states = tuple(array(s) for s in data.first_step_states)
            stored_np = np.ascontiguousarray(stored.numpy(), dtype=np.bool_)
        else:
            first_states, stored_np = states, np.zeros(0, np.bool_)
        network = self if target is None else target
        obs = array(data.observations).reshape(*data.observations.shape[:2], -1)
        next_obs = array(data.next_observations).reshape(obs.shape)
        windows = (
            obs,
            next_obs,
            array(data.actions),
            array(data.rewards),
            array(data.dones),
            array(data.behaviour_log_probs),
            array(data.mask),
            states,
            first_states,
            stored_np,
        )
        squares = (
            (self.square_core[0].numpy(), self.square_core[1].numpy()),
            (self.square_heads[0].numpy(), self.square_heads[1].numpy()),
        )
        if not self.is_mtsrnn:
            status = lstm_update_kernel(
                *windows, self.theta, self.heads, network.theta, network.heads, target is not None, config,
                self.core_segments, *squares, stats,
            )  # fmt: skip
            return int(status)
        given = self.theta[:0] if noise is None else np.ascontiguousarray(noise, dtype=dtype)
        status = mtsrnn_update_kernel(
            *windows,
            self.theta,
            self.heads,
            network.theta,
            network.heads,
            target is not None,
            self.dims,
            self.leaks,
            _noise_scales(policy),
            _noise_scales(network.policy),
            given,
            seed,
            config,
            self.core_segments,
            *squares,
            stats,
        )
        return int(status)


def _group_ids(optimizer: th.optim.Optimizer) -> list[list[int]]:
    """The parameters of each of the optimiser's groups (a group added or changed makes the fused update again)."""
    return [[id(param) for param in group["params"]] for group in optimizer.param_groups]


def _flat_views(params: list[th.nn.Parameter]) -> th.Tensor:
    """One flat tensor holding the values of ``params``, which become views of it."""
    with th.inference_mode(False), th.no_grad():  # a normal tensor, even when made under inference mode
        flat = th.empty(sum(p.numel() for p in params), dtype=params[0].dtype)
        offset = 0
        for param in params:
            view = flat[offset : offset + param.numel()].view(param.shape)
            view.copy_(param)
            param.data = view
            offset += param.numel()
    return flat


def _noise_scales(policy: ReMASTERPolicy) -> np.ndarray:
    core: Any = policy.core
    return np.array([std * core.noise_multiplier for std in core.noise_std], dtype=np.float64)
