"""
Compiled CPU kernels of the recurrent cores: the MTSRNN's forward over a window,
its backward through time for K losses at once, a one-step acting kernel, and the same for the
LSTM baseline. Numba (``fastmath=False``) over preallocated buffers: every matrix product is one
BLAS call (scipy's BLAS, through numba's own wrapper, accumulating into its output so that no input
is ever copied together), every element-wise operation of a step is one flat loop that the compiler
vectorises, and nothing is allocated per step (each call allocates its small workspaces once).

Nothing compiles at import: each kernel compiles on its first call, once per dtype (float32 and
float64 both work; all float arrays of one call share the dtype; all arrays C-contiguous), and is
cached on disk (``cache=True``, in ``__pycache__``) so that later processes load it instead.

Numerics
--------
float64 follows the torch reference to rounding (tests: relative error < 1e-10, in practice
~1e-15). float32 uses its own tanh: a rational approximation (below), because ``libm``'s ``tanhf``
is a scalar call of ~13 ns that the compiler cannot vectorise and that would cost more than all
the matrix products; its largest relative error over all float32 inputs is 4.1e-7 (0.34 ulp on
average), against ~1 ulp for torch's. The LSTM's float32 sigmoid is ``0.5 + 0.5 tanh(x / 2)`` on
the same tanh (absolute error < 3e-7). float64 uses ``libm``'s tanh and exp (slow, exact).

MTSRNN packed layouts
---------------------
Parameters: one flat vector ``theta`` (P,), structure: an int64 array ``dims`` (L, 6), both from
:class:`MTSRNNLayout`. Level ``l`` (of L) with ``n_l`` units owns a stacked weight matrix ``W_l``
(in_l, n_l), stored row-major at ``theta[w_off : w_off + in_l * n_l]``, whose rows are in order

- ``below``: ``input_weight`` (input_dim, n_1) for the lowest level, else ``bottom_up_weights[l-1]``
  (n_{l-1}, n_l);
- ``own``: ``recurrent_weights[l]`` (n_l, n_l);
- ``above``: ``top_down_weights[l]`` (n_{l+1}, n_l), absent for the top level;

followed by ``biases[l]`` (n_l,) at ``b_off``; level after level.
``dims[l] = (n_l, below width, above width, w_off, b_off, s_l)`` with ``s_l = n_1 + ... + n_{l-1}``.
Gradients come in the same layout, (K, P); :meth:`MTSRNNLayout.unpack` gives per-parameter views
(K, *shape) under the names of ``MTSRNN.named_parameters()`` and :meth:`MTSRNNLayout.pack` does
the reverse.

Per-level arrays are packed level after level into one flat array: for a per-level shape
(*lead, n_l), level l's block is the contiguous ``flat[lead * s_l : lead * (s_l + n_l)]``, i.e. the
concatenation of the levels' flattened arrays (``MTSRNNLayout.join`` / ``split``; N = sum n_l).
So the state c or u of B rows is (B * N,), the outputs of T steps (T * B * N,), the noise
(T * B * N,) standard normal with one scale per level ``noise_scales`` (L,) float64 (std times the
noise multiplier; 0: the level has no noise and its block is not read; a size-0 array when no level
has noise), and dLoss_k/dc is (K, T * B * N), one packed row per loss.

Equations (those of ``MTSRNN.forward``), level after level at each step::

    drive_l(t) = below_l(t) @ W_below + c_l(t-1) @ W_own + c_{l+1}(t-1) @ W_above + b_l
    u_l(t) = u_l(t-1) + 1/tau_l (drive_l(t) - u_l(t-1)),  c_l(t) = tanh(u_l(t) + scale_l * eps_l(t))

with ``below_1(t) = x(t)`` (one product for all steps) and ``below_l(t) = c_{l-1}(t)``.

The backward (``MTSRNN.sequence_gradients``) reads a window's *store*: its observations (T, B, D),
then per level its c from the initial one on, (T + 1, B, n_l) (``MTSRNNLayout.store_size``;
dc/du = 1 - c^2, so u is not needed). The forward writes it for a block of columns while it runs
(its ``store`` arguments), or :func:`mtsrnn_window_store` builds it from x, the initial c and the
outputs (what ``backends.MTSRNNKernelBackend`` does).

Entry points
------------
Every function here runs in production, through ``sb3_remaster.common.backends`` (the kernel
backends) and ``sb3_remaster.common.noise`` (the compiled exploration); Python drivers of them for
tests and benchmarks are in ``tests/kernel_drivers.py``.

- :func:`mtsrnn_forward_kernel`, :func:`mtsrnn_window_store`, :func:`mtsrnn_backward_kernel`;
- :func:`mtsrnn_step_kernel`: one acting step for a batch of envs, the state in place, with the
  action head;
- :func:`ou_exploration_kernel`: the exploration of ReMASTER's acting step on the means (the OU
  noise, the executed action, its behaviour log-density, the action unscaled to the bounds);
- :func:`lstm_forward_kernel`, :func:`lstm_backward_kernel`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numba import njit, types
from numba.extending import overload

#: Compilation options of every kernel. ``error_model="numpy"`` keeps IEEE semantics (no check
#: for a division by zero per element, which would stop the loops from vectorising); no fastmath.
_JIT = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True}

# ----- element-wise functions ------------------------------------------------------------------------
# tanh(x) ~ x P(x^2) / Q(x^2) on |x| <= 9, P and Q of degree 4, both with positive coefficients (so
# Horner's rule has no cancellation). Fitted for this module (Loeb's linearised least squares with
# Lawson's reweighting toward the minimax relative error on [0, 9]; 2.98e-8 in exact arithmetic).
# Beyond 9, tanh rounds to +-1 in float32.
_TANH_CLIP = 9.0
_TANH_P = (1.0, 0.13390782350303085, 0.0035069695070332678, 2.0786591376921358e-05, 1.357912075186389e-08)
_TANH_Q = (1.0, 0.4672410568254141, 0.02592083056227353, 0.0003303846501284461, 7.873134474435587e-07)
_P1, _P2, _P3, _P4 = (np.float32(v) for v in _TANH_P[1:])
_Q1, _Q2, _Q3, _Q4 = (np.float32(v) for v in _TANH_Q[1:])
_F32_CLIP = np.float32(_TANH_CLIP)
_F32_ONE = np.float32(1.0)
_F32_HALF = np.float32(0.5)


def tanh_f32_reference(x: np.ndarray) -> np.ndarray:
    """The float32 tanh of the kernels, in numpy (for tests and for reading)."""
    x = np.clip(np.asarray(x, dtype=np.float32), -_F32_CLIP, _F32_CLIP)
    s = x * x
    p = (((_P4 * s + _P3) * s + _P2) * s + _P1) * s + _F32_ONE
    q = (((_Q4 * s + _Q3) * s + _Q2) * s + _Q1) * s + _F32_ONE
    return np.clip(x * p / q, -_F32_ONE, _F32_ONE)


def _tanh(x):  # pragma: no cover - replaced by the overload inside compiled code
    return np.tanh(x)


def _sigmoid(x):  # pragma: no cover - replaced by the overload inside compiled code
    return 1.0 / (1.0 + np.exp(-x))


@overload(_tanh)
def _tanh_overload(x):
    if x == types.float32:

        def tanh_f32(x):
            xc = min(max(x, -_F32_CLIP), _F32_CLIP)
            s = xc * xc
            p = (((_P4 * s + _P3) * s + _P2) * s + _P1) * s + _F32_ONE
            q = (((_Q4 * s + _Q3) * s + _Q2) * s + _Q1) * s + _F32_ONE
            return min(max(xc * p / q, -_F32_ONE), _F32_ONE)

        return tanh_f32
    if isinstance(x, types.Float):
        return lambda x: np.tanh(x)
    return None


@overload(_sigmoid)
def _sigmoid_overload(x):
    if x == types.float32:
        return lambda x: _F32_HALF + _F32_HALF * _tanh(_F32_HALF * x)
    if isinstance(x, types.Float):
        return lambda x: 1.0 / (1.0 + np.exp(-x))
    return None


# ----- BLAS -------------------------------------------------------------------------------------------
# numba's np.dot has no accumulating form; its BLAS wrapper (numba_xxgemm, which calls scipy's BLAS)
# has: c = alpha op(a) op(b) + beta c, column-major. The helpers below take row-major 2-D arrays.
_N_CHAR, _T_CHAR = ord("N"), ord("T")


def _xgemm(ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc):  # pragma: no cover - overloaded
    raise NotImplementedError


@overload(_xgemm)
def _xgemm_overload(ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc):
    from numba.np.linalg import ensure_blas

    dtype = c.dtype
    if dtype not in (types.float32, types.float64):
        return None
    ensure_blas()
    pointer = types.CPointer(dtype)
    gemm = types.ExternalFunction(
        "numba_xxgemm",
        types.intc(
            types.char, types.char, types.char, types.intp, types.intp, types.intp,
            pointer, pointer, types.intp, pointer, types.intp, pointer, pointer, types.intp,
        ),
    )  # fmt: skip
    kind = ord("s") if dtype == types.float32 else ord("d")

    def impl(ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc):
        status = gemm(kind, ta, tb, m, n, k, alpha.ctypes, a.ctypes, lda, b.ctypes, ldb, beta.ctypes, c.ctypes, ldc)
        if status != 0:
            raise RuntimeError("BLAS gemm failed (numba needs scipy for BLAS)")

    return impl


@njit(**_JIT)
def _mm_nn(a, b, c, scal, accumulate):
    """c = a @ b (+ c if accumulate); a (m, k), b (k, n), c (m, n), C-contiguous; scal = [1, 0]."""
    m, k = a.shape
    n = b.shape[1]
    if m > 0 and n > 0 and k > 0:
        beta = scal[0:1] if accumulate else scal[1:2]
        _xgemm(_N_CHAR, _N_CHAR, n, m, k, scal[0:1], b, n, a, k, beta, c, n)
    elif k == 0 and not accumulate:
        c[:, :] = 0.0


@njit(**_JIT)
def _mm_nt(a, b, c, scal, accumulate):
    """c = a @ b.T (+ c); a (m, k), b (n, k), c (m, n)."""
    m, k = a.shape
    n = b.shape[0]
    if m > 0 and n > 0 and k > 0:
        beta = scal[0:1] if accumulate else scal[1:2]
        _xgemm(_T_CHAR, _N_CHAR, n, m, k, scal[0:1], b, k, a, k, beta, c, n)
    elif k == 0 and not accumulate:
        c[:, :] = 0.0


@njit(**_JIT)
def _mm_tn(a, b, c, scal, accumulate):
    """c = a.T @ b (+ c); a (k, m), b (k, n), c (m, n)."""
    k, m = a.shape
    n = b.shape[1]
    if m > 0 and n > 0 and k > 0:
        beta = scal[0:1] if accumulate else scal[1:2]
        _xgemm(_N_CHAR, _T_CHAR, n, m, k, scal[0:1], b, n, a, m, beta, c, n)
    elif k == 0 and not accumulate:
        c[:, :] = 0.0


@njit(**_JIT)
def _copy(dst, src):
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@njit(**_JIT)
def _transpose(src, dst):
    """dst (c, r) = src (r, c).T, both C-contiguous: BLAS is much slower on a transposed small operand."""
    r, c = src.shape
    for i in range(r):
        row = src[i]
        for j in range(c):
            dst[j, i] = row[j]


def _as(array, dtype=None) -> np.ndarray:
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    return np.ascontiguousarray(array, dtype=dtype)


# ----- MTSRNN: layout ---------------------------------------------------------------------------------
_N, _BELOW, _ABOVE, _WOFF, _BOFF, _SOFF = range(6)


class MTSRNNLayout:
    """
    The packed layouts of an MTSRNN's parameters and per-level arrays (see the module docstring).

    :param input_dim: Size of the observation.
    :param level_sizes: Units per level, lowest first.
    :param timescales: tau per level (gives ``leaks`` = 1 / tau); optional.
    """

    def __init__(self, input_dim: int, level_sizes: Sequence[int], timescales: Sequence[float] | None = None) -> None:
        sizes = tuple(int(n) for n in level_sizes)
        n_levels = len(sizes)
        if n_levels < 1 or min(sizes) < 1 or input_dim < 1:
            raise ValueError(f"bad MTSRNN sizes: input_dim={input_dim}, level_sizes={level_sizes}")
        self.input_dim = int(input_dim)
        self.level_sizes = sizes
        self.n_levels = n_levels
        #: N: units of all levels
        self.state_size = sum(sizes)
        dims = np.zeros((n_levels, 6), dtype=np.int64)
        offset, column = 0, 0
        by_name: dict[str, tuple[int, tuple[int, ...]]] = {}
        for l, n in enumerate(sizes):
            below = self.input_dim if l == 0 else sizes[l - 1]
            above = sizes[l + 1] if l + 1 < n_levels else 0
            width = below + n + above
            dims[l] = (n, below, above, offset, offset + width * n, column)
            by_name["input_weight" if l == 0 else f"bottom_up_weights.{l - 1}"] = (offset, (below, n))
            by_name[f"recurrent_weights.{l}"] = (offset + below * n, (n, n))
            if above:
                by_name[f"top_down_weights.{l}"] = (offset + (below + n) * n, (above, n))
            by_name[f"biases.{l}"] = (offset + width * n, (n,))
            offset += width * n + n
            column += n
        order = (
            ["input_weight"]
            + [f"recurrent_weights.{l}" for l in range(n_levels)]
            + [f"bottom_up_weights.{l}" for l in range(n_levels - 1)]
            + [f"top_down_weights.{l}" for l in range(n_levels - 1)]
            + [f"biases.{l}" for l in range(n_levels)]
        )
        #: name -> (offset, shape) of every parameter, in the order of ``MTSRNN.named_parameters()``
        self.slices: dict[str, tuple[int, tuple[int, ...]]] = {name: by_name[name] for name in order}
        #: (L, 6) int64: n_l, below width, above width, w_off, b_off, s_l (the kernels' ``dims``)
        self.dims = dims
        #: P: length of ``theta``
        self.n_params = offset
        self.leaks = None if timescales is None else np.array([1.0 / float(tau) for tau in timescales])

    @classmethod
    def from_core(cls, core) -> MTSRNNLayout:
        """The layout of an ``MTSRNN`` module."""
        return cls(core.input_weight.shape[0], core.level_sizes, core.timescales)

    # -- parameters --
    def unpack(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """Views of a packed (..., P) array per parameter name, each (..., *shape)."""
        lead = flat.shape[:-1]
        return {
            name: flat[..., offset : offset + math.prod(shape)].reshape(*lead, *shape)
            for name, (offset, shape) in self.slices.items()
        }

    def pack(self, params: Mapping[str, object], dtype=np.float32, out: np.ndarray | None = None) -> np.ndarray:
        """Pack parameters (a name -> array or tensor mapping, e.g. ``dict(core.named_parameters())``)."""
        theta = np.empty(self.n_params, dtype=dtype) if out is None else out
        for name, view in self.unpack(theta).items():
            value = params[name]
            if hasattr(value, "detach"):
                value = value.detach().cpu().numpy()
            view[...] = value
        return theta

    def pack_core(self, core, dtype=None, out: np.ndarray | None = None) -> np.ndarray:
        """Pack an ``MTSRNN``'s parameters (dtype: the core's by default)."""
        if dtype is None:
            dtype = core.input_weight.detach().cpu().numpy().dtype
        return self.pack(dict(core.named_parameters()), dtype, out)

    # -- per-level arrays, packed level after level --
    def split(self, flat: np.ndarray, lead_shape: Sequence[int]) -> list[np.ndarray]:
        """Per-level views ``(*lead_shape, n_l)`` of a packed flat array."""
        lead = int(np.prod(lead_shape))
        return [
            flat[lead * int(d[_SOFF]) : lead * int(d[_SOFF] + d[_N])].reshape(*lead_shape, int(d[_N]))
            for d in self.dims
        ]

    def join(self, per_level: Sequence, lead_shape: Sequence[int] | None = None, dtype=None, out=None) -> np.ndarray:
        """Pack per-level arrays (or tensors; None: zeros) of shape ``(*lead_shape, n_l)``."""
        arrays = [None if a is None else _as(a, dtype) for a in per_level]
        first = next(a for a in arrays if a is not None)
        lead_shape = first.shape[:-1] if lead_shape is None else tuple(lead_shape)
        if out is None:
            out = np.empty(int(np.prod(lead_shape)) * self.state_size, dtype=dtype or first.dtype)
        for view, a in zip(self.split(out, lead_shape), arrays):
            view[...] = 0.0 if a is None else a
        return out

    def store_size(self, seq_len: int, batch_size: int) -> int:
        """Elements of a window's store: x (T, B, D), then per level c from the initial one (T + 1, B, n_l)."""
        return seq_len * batch_size * self.input_dim + (seq_len + 1) * batch_size * self.state_size

    def store_views(self, store: np.ndarray, seq_len: int, batch_size: int) -> tuple[np.ndarray, list[np.ndarray]]:
        """The x (T, B, D) and the per-level (T + 1, B, n_l) views of a store."""
        n_x = seq_len * batch_size * self.input_dim
        x = store[:n_x].reshape(seq_len, batch_size, self.input_dim)
        return x, self.split(store[n_x:], (seq_len + 1, batch_size))


# ----- MTSRNN: compiled kernels -----------------------------------------------------------------------
# Per-level arrays are level-major (level l's block of a (lead, N) array is the contiguous
# (lead, n_l) at lead * s_l), so that every operand of a product is a contiguous block (the products
# accumulate into the drive: no copies of the inputs) and every element-wise loop is one flat loop.
# Inner loops index 1-D views with the bare loop counter: an offset index (``a[s + i]``) gets
# numba's negative-index wrap-around, which the vectoriser cannot see through.
@njit(**_JIT)
def _level(flat, lead, dims, l):
    """Level l's block (lead * n_l,) of a level-major flat array with ``lead`` rows per level."""
    return flat[lead * dims[l, 5] : lead * (dims[l, 5] + dims[l, 0])]


@njit(**_JIT)
def _weight_rows(theta, dims, l, first, count):
    """Rows ``first : first + count`` of level l's stacked weight (in_l, n_l), as a (count, n_l) array."""
    n = dims[l, 0]
    start = dims[l, 3] + first * n
    return theta[start : start + count * n].reshape(count, n)


@njit(**_JIT)
def _check_layout(theta, dims, input_dim):
    """N (units of all levels), after checking theta and the input size against dims."""
    L = dims.shape[0]
    if theta.shape[0] != dims[L - 1, 4] + dims[L - 1, 0]:
        raise ValueError("theta does not have the size of this layout")
    if dims[0, 1] != input_dim:
        raise ValueError("the observations do not have the layout's input size")
    return dims[L - 1, 5] + dims[L - 1, 0]


@njit(**_JIT)
def _check_forward(x, c0, u0, noise, noise_scales, out_c, out_u, store, store_col0, store_cols, store_steps, N):
    T, B, D = x.shape
    if c0.shape[0] != B * N or u0.shape[0] != B * N or out_u.shape[0] != B * N or out_c.shape[0] != T * B * N:
        raise ValueError("c0, u0, out_u must be (B * N,) and out_c (T * B * N,)")
    if store.shape[0] > 0 and (
        store.shape[0] != store_steps * store_cols * D + (store_steps + 1) * store_cols * N
        or store_col0 + store_cols > B
        or store_steps > T
    ):
        raise ValueError("the store does not fit its columns and steps")
    for l in range(noise_scales.shape[0]):
        if noise_scales[l] != 0.0 and noise.shape[0] != T * B * N:
            raise ValueError("a level has noise: noise must be (T * B * N,)")


@njit(**_JIT)
def mtsrnn_forward_kernel(
    x,
    c0,
    u0,
    theta,
    dims,
    leaks,
    noise,
    noise_scales,
    out_c,
    out_u,
    store,
    store_col0,
    store_cols,
    store_steps,
):
    """
    The MTSRNN over a window (the equations of ``MTSRNN.forward``). Per-level arrays level-major.

    :param x: (T, B, D) observations, C-contiguous.
    :param c0: (B * N,) initial outputs c. :param u0: (B * N,) initial potentials u.
    :param theta: (P,) packed parameters. :param dims: (L, 6) int64, from ``MTSRNNLayout``.
    :param leaks: (L,) float64, 1 / tau per level.
    :param noise: (T * B * N,) standard-normal noise, level l's block (T, B, n_l); read only for
        levels whose scale is not 0 (size 0: no level has noise).
    :param noise_scales: (L,) float64, the noise std per level (0: no noise).
    :param out_c: (T * B * N,) output: c per step, level l's block (T, B, n_l).
    :param out_u: (B * N,) output: the final u (may be ``u0`` itself: updated in place).
    :param store: the store of the window of columns ``store_col0 : store_col0 + store_cols`` and
        the first ``store_steps`` steps (``MTSRNNLayout.store_size``), written here for the
        backward (size 0: none).
    """
    T, B, D = x.shape
    L = dims.shape[0]
    N = _check_layout(theta, dims, D)
    _check_forward(x, c0, u0, noise, noise_scales, out_c, out_u, store, store_col0, store_cols, store_steps, N)
    dtype = theta.dtype
    scal = np.zeros(2, dtype)
    scal[0] = 1.0
    coef = np.empty(2 * L, dtype)  # leaks and noise scales in the array's dtype
    max_n = 0
    for l in range(L):
        coef[l] = leaks[l]
        coef[L + l] = noise_scales[l]
        max_n = max(max_n, dims[l, 0])
    n0 = dims[0, 0]
    # The input part of level 1's drive for every step in one product
    x_drive = np.empty((T * B, n0), dtype)
    _mm_nn(x.reshape(T * B, D), _weight_rows(theta, dims, 0, 0, D), x_drive, scal, False)
    drive_buf = np.empty(B * max_n, dtype)
    bias_tile = np.empty(B * N, dtype)  # each level's bias repeated per row
    for l in range(L):
        n = dims[l, 0]
        bias = theta[dims[l, 4] : dims[l, 4] + n]
        tile = _level(bias_tile, B, dims, l)
        for b in range(B):
            _copy(tile[b * n : (b + 1) * n], bias)
    if out_u.ctypes.data != u0.ctypes.data:
        _copy(out_u, u0)
    S = store_steps if store.shape[0] > 0 else 0
    nb = store_cols
    if S > 0:  # x and the initial c of the stored columns
        for t in range(S):
            _copy(store[t * nb * D : (t + 1) * nb * D], x[t, store_col0 : store_col0 + nb].reshape(nb * D))
        for l in range(L):
            n = dims[l, 0]
            hist = _level(store[S * nb * D :], (S + 1) * nb, dims, l)
            _copy(hist[: nb * n], _level(c0, B, dims, l)[store_col0 * n : (store_col0 + nb) * n])
    for t in range(T):
        for l in range(L):
            n = dims[l, 0]
            below = dims[l, 1]
            above = dims[l, 2]
            out_l = _level(out_c, T * B, dims, l)
            own_prev = _level(c0, B, dims, l) if t == 0 else out_l[(t - 1) * B * n : t * B * n]
            if l == 0:
                drive = x_drive[t * B : (t + 1) * B]
            else:
                drive = drive_buf[: B * n].reshape(B, n)
                n_below = dims[l - 1, 0]
                below_now = _level(out_c, T * B, dims, l - 1)[t * B * n_below : (t + 1) * B * n_below]
                _mm_nn(below_now.reshape(B, n_below), _weight_rows(theta, dims, l, 0, below), drive, scal, False)
            _mm_nn(own_prev.reshape(B, n), _weight_rows(theta, dims, l, below, n), drive, scal, True)
            if above > 0:
                above_l = _level(out_c, T * B, dims, l + 1)
                above_prev = _level(c0, B, dims, l + 1) if t == 0 else above_l[(t - 1) * B * above : t * B * above]
                _mm_nn(
                    above_prev.reshape(B, above),
                    _weight_rows(theta, dims, l, below + n, above),
                    drive,
                    scal,
                    True,
                )
            # u <- u + (drive + b - u) / tau;  c = tanh(u + scale * eps): one flat loop
            dr = drive.reshape(B * n)
            u = _level(out_u, B, dims, l)
            tile = _level(bias_tile, B, dims, l)
            c = out_l[t * B * n : (t + 1) * B * n]
            leak = coef[l]
            scale = coef[L + l]
            if noise_scales[l] != 0.0:
                eps = _level(noise, T * B, dims, l)[t * B * n : (t + 1) * B * n]
                for i in range(B * n):
                    v = u[i]
                    v = v + leak * (dr[i] + tile[i] - v)
                    u[i] = v
                    c[i] = _tanh(v + scale * eps[i])
            else:
                for i in range(B * n):
                    v = u[i]
                    v = v + leak * (dr[i] + tile[i] - v)
                    u[i] = v
                    c[i] = _tanh(v)
            if t < S:
                hist = _level(store[S * nb * D :], (S + 1) * nb, dims, l)
                _copy(hist[(t + 1) * nb * n : (t + 2) * nb * n], c[store_col0 * n : (store_col0 + nb) * n])


@njit(**_JIT)
def _check_window_store(x, c0, outputs, store, N):
    T, B, D = x.shape
    if c0.shape[0] != B * N or outputs.shape[0] != T * B * N or store.shape[0] != T * B * D + (T + 1) * B * N:
        raise ValueError("c0 must be (B * N,), outputs (T * B * N,) and the store of T steps of B columns")


@njit(**_JIT)
def mtsrnn_window_store(x, c0, outputs, dims, store):
    """
    The store of a window for the backward, from its observations ``x`` (T, B, D), initial c
    ``c0`` (B * N,) and outputs ``outputs`` (T * B * N,), per-level arrays level-major.
    """
    T, B, D = x.shape
    L = dims.shape[0]
    N = dims[L - 1, 5] + dims[L - 1, 0]
    _check_window_store(x, c0, outputs, store, N)
    _copy(store[: T * B * D], x.reshape(T * B * D))
    for l in range(L):
        n = dims[l, 0]
        hist = _level(store[T * B * D :], (T + 1) * B, dims, l)
        _copy(hist[: B * n], _level(c0, B, dims, l))
        _copy(hist[B * n :], _level(outputs, T * B, dims, l))


@njit(**_JIT)
def _check_backward(store, output_grads, grads, theta, T, B, D, N):
    K = output_grads.shape[0]
    if output_grads.shape[1] != T * B * N or store.shape[0] != T * B * D + (T + 1) * B * N:
        raise ValueError("output_grads must be (K, T * B * N) and the store of T steps of B columns")
    if grads.shape[0] != K or grads.shape[1] != theta.shape[0]:
        raise ValueError("grads must be (K, P)")


@njit(**_JIT)
def mtsrnn_backward_kernel(store, output_grads, theta, dims, leaks, grads, seq_len, batch_size):
    """
    Backpropagation through time for K losses at once (``MTSRNN.sequence_gradients``).

    :param store: the window's store (written by the forward or by ``mtsrnn_window_store``).
    :param output_grads: (K, T * B * N) dLoss_k / dc, each row level-major (level l: (T, B, n_l)).
    :param theta, dims, leaks: as the forward.
    :param grads: (K, P) output: the parameter gradients of each loss, packed like ``theta``.
    :param seq_len, batch_size: T and B of the window.
    """
    T = seq_len
    B = batch_size
    K = output_grads.shape[0]
    L = dims.shape[0]
    N = dims[L - 1, 5] + dims[L - 1, 0]
    D = dims[0, 1]
    _check_layout(theta, dims, D)
    _check_backward(store, output_grads, grads, theta, T, B, D, N)
    R = K * B  # rows of the sweep: the K losses' adjoints stacked, row k * B + b
    dtype = theta.dtype
    scal = np.zeros(2, dtype)
    scal[0] = 1.0
    coef = np.empty(2 * L + 1, dtype)
    for l in range(L):
        coef[l] = leaks[l]
        coef[L + l] = 1.0 - leaks[l]
    coef[2 * L] = 1.0
    one = coef[2 * L]
    x = store[: T * B * D].reshape(T * B, D)
    hist_all = store[T * B * D :]
    # The weights transposed, part by part (level l: below^T (n_l, below), own^T, above^T), for
    # the sweep's products
    wt = np.empty(dims[L - 1, 4] + dims[L - 1, 0], dtype)
    wt_off = np.empty((L, 3), np.int64)
    offset = 0
    for l in range(L):
        n = dims[l, 0]
        first = 0
        for part in range(3):
            width = dims[l, 1] if part == 0 else (n if part == 1 else dims[l, 2])
            wt_off[l, part] = offset
            if width > 0 and (part > 0 or l > 0):
                _transpose(
                    _weight_rows(theta, dims, l, first, width),
                    wt[offset : offset + n * width].reshape(n, width),
                )
                offset += n * width
            first += width
    g_all = np.empty(K * T * B * N, dtype)  # level l: (K, T * B, n_l), leak * dLoss/du at every step
    pend = np.empty(R * N, dtype)  # dLoss/dc(t), being gathered (level l: (R, n_l))
    earl = np.empty(R * N, dtype)  # dLoss/dc(t - 1), being gathered
    grad_u = np.zeros(R * N, dtype)
    gd = np.empty(R * N, dtype)  # leak * dLoss/du(t)
    for l in range(L):
        n = dims[l, 0]
        p = _level(pend, R, dims, l)
        for k in range(K):
            og = _level(output_grads[k], T * B, dims, l)  # (T, B, n_l)
            _copy(p[k * B * n : (k + 1) * B * n], og[(T - 1) * B * n :])
    for t in range(T - 1, -1, -1):
        if t > 0:
            for l in range(L):
                n = dims[l, 0]
                e = _level(earl, R, dims, l)
                for k in range(K):
                    og = _level(output_grads[k], T * B, dims, l)
                    _copy(e[k * B * n : (k + 1) * B * n], og[(t - 1) * B * n : t * B * n])
        for l in range(L - 1, -1, -1):  # the reverse of the forward's order within a step
            n = dims[l, 0]
            below = dims[l, 1]
            above = dims[l, 2]
            leak = coef[l]
            keep = coef[L + l]
            c = _level(hist_all, (T + 1) * B, dims, l)[(t + 1) * B * n : (t + 2) * B * n]
            p = _level(pend, R, dims, l)
            gu = _level(grad_u, R, dims, l)
            gdl = _level(gd, R, dims, l)
            g_level = _level(g_all, K * T * B, dims, l)
            for k in range(K):
                pk = p[k * B * n : (k + 1) * B * n]
                uk = gu[k * B * n : (k + 1) * B * n]
                dk = gdl[k * B * n : (k + 1) * B * n]
                for i in range(B * n):
                    g = pk[i] * (one - c[i] * c[i]) + keep * uk[i]
                    uk[i] = g
                    dk[i] = leak * g
                _copy(g_level[(k * T + t) * B * n : (k * T + t + 1) * B * n], dk)
            gd2 = gdl.reshape(R, n)
            if l > 0:  # bottom-up input c_{l-1}(t): same step, still to come
                w_below = wt[wt_off[l, 0] : wt_off[l, 0] + n * below].reshape(n, below)
                _mm_nn(gd2, w_below, _level(pend, R, dims, l - 1).reshape(R, below), scal, True)
            if t > 0:  # own c_l(t - 1) and top-down c_{l+1}(t - 1)
                w_own = wt[wt_off[l, 1] : wt_off[l, 1] + n * n].reshape(n, n)
                _mm_nn(gd2, w_own, _level(earl, R, dims, l).reshape(R, n), scal, True)
                if above > 0:
                    w_above = wt[wt_off[l, 2] : wt_off[l, 2] + n * above].reshape(n, above)
                    _mm_nn(gd2, w_above, _level(earl, R, dims, l + 1).reshape(R, above), scal, True)
        pend, earl = earl, pend
    # Weight gradients: one product per part, level and loss over the whole window
    ones = np.ones((T * B, 1), dtype)
    for l in range(L):
        n = dims[l, 0]
        below = dims[l, 1]
        above = dims[l, 2]
        woff = dims[l, 3]
        boff = dims[l, 4]
        g_level = _level(g_all, K * T * B, dims, l)
        hist = _level(hist_all, (T + 1) * B, dims, l)
        for k in range(K):
            g = g_level[k * T * B * n : (k + 1) * T * B * n].reshape(T * B, n)
            gk = grads[k]
            if l == 0:
                below_in = x
            else:
                nb_ = dims[l - 1, 0]
                below_in = _level(hist_all, (T + 1) * B, dims, l - 1)[B * nb_ :].reshape(T * B, nb_)
            _mm_tn(below_in, g, gk[woff : woff + below * n].reshape(below, n), scal, False)
            _mm_tn(
                hist[: T * B * n].reshape(T * B, n),
                g,
                gk[woff + below * n : woff + (below + n) * n].reshape(n, n),
                scal,
                False,
            )
            if above > 0:
                above_in = _level(hist_all, (T + 1) * B, dims, l + 1)[: T * B * above].reshape(T * B, above)
                start = woff + (below + n) * n
                _mm_tn(above_in, g, gk[start : start + above * n].reshape(above, n), scal, False)
            _mm_tn(ones, g, gk[boff : boff + n].reshape(1, n), scal, False)


@njit(**_JIT)
def _check_step(starts, c, u, noise, head_weight, means, dims, B, N):
    if c.shape[0] != B * N or u.shape[0] != B * N or (starts.shape[0] > 0 and starts.shape[0] != B):
        raise ValueError("c and u must be (B * N,), starts (B,) or empty")
    if noise.shape[0] > 0 and noise.shape[0] != B * N:
        raise ValueError("noise must be (B * N,) or empty")
    if head_weight.shape[0] > 0 and (head_weight.shape[1] != dims[0, 0] or means.shape[0] != B):
        raise ValueError("head_weight must be (A, n_1) and means (B, A)")


@njit(**_JIT)
def _step_update(dr, bias, u, c, eps, leak, scale):
    """The acting step's element-wise update of one level, row by row (the bias per row)."""
    n = bias.shape[0]
    B = dr.shape[0] // n
    coef = np.empty(2, bias.dtype)
    coef[0] = leak
    coef[1] = scale
    a = coef[0]
    sc = coef[1]
    for b in range(B):
        ub = u[b * n : (b + 1) * n]
        cb = c[b * n : (b + 1) * n]
        db = dr[b * n : (b + 1) * n]
        if eps.shape[0] > 0:
            eb = eps[b * n : (b + 1) * n]
            for j in range(n):
                v = ub[j]
                v = v + a * (db[j] + bias[j] - v)
                ub[j] = v
                cb[j] = _tanh(v + sc * eb[j])
        else:
            for j in range(n):
                v = ub[j]
                v = v + a * (db[j] + bias[j] - v)
                ub[j] = v
                cb[j] = _tanh(v)


@njit(**_JIT)
def mtsrnn_step_kernel(x, starts, c, u, theta, dims, leaks, noise, noise_scales, head_weight, head_bias, means):
    """
    One step of the MTSRNN for a batch of envs, the state updated in place, and the action head.

    :param x: (B, D) observations.
    :param starts: (B,) bool, True where an episode starts (the state is zeroed first); size 0: none.
    :param c: (B * N,) outputs, level-major, in place. :param u: (B * N,) potentials, in place.
    :param theta, dims, leaks, noise_scales: as the forward.
    :param noise: (B * N,) standard normal, level-major; size 0 draws it here (numba's generator,
        see ``seed_step_noise``) for the levels with a nonzero scale.
    :param head_weight: (A, n_1) action head (``nn.Linear`` layout), (0, n_1) for none.
    :param head_bias: (A,).
    :param means: (B, A) output: tanh(c_1 @ head_weight.T + head_bias).
    """
    B, D = x.shape
    L = dims.shape[0]
    N = _check_layout(theta, dims, D)
    _check_step(starts, c, u, noise, head_weight, means, dims, B, N)
    dtype = theta.dtype
    scal = np.zeros(2, dtype)
    scal[0] = 1.0
    if starts.shape[0] > 0:
        for l in range(L):
            n = dims[l, 0]
            cl = _level(c, B, dims, l)
            ul = _level(u, B, dims, l)
            for b in range(B):
                if starts[b]:
                    cl[b * n : (b + 1) * n] = 0.0
                    ul[b * n : (b + 1) * n] = 0.0
    max_n = 0
    for l in range(L):
        max_n = max(max_n, dims[l, 0])
    drive_buf = np.empty(B * max_n, dtype)
    eps_all = noise
    if noise.shape[0] == 0:  # draw the noise here, in the array's dtype
        eps_all = np.zeros(B * N, dtype)
        for l in range(L):
            if noise_scales[l] != 0.0:
                e = _level(eps_all, B, dims, l)
                for i in range(e.shape[0]):
                    e[i] = np.random.standard_normal()
    for l in range(L):
        n = dims[l, 0]
        below = dims[l, 1]
        above = dims[l, 2]
        drive = drive_buf[: B * n].reshape(B, n)
        # c_l and c_{l+1} still hold the previous step (levels are done in order), c_{l-1} this one
        if l == 0:
            _mm_nn(x, _weight_rows(theta, dims, 0, 0, D), drive, scal, False)
        else:
            _mm_nn(
                _level(c, B, dims, l - 1).reshape(B, below),
                _weight_rows(theta, dims, l, 0, below),
                drive,
                scal,
                False,
            )
        _mm_nn(_level(c, B, dims, l).reshape(B, n), _weight_rows(theta, dims, l, below, n), drive, scal, True)
        if above > 0:
            _mm_nn(
                _level(c, B, dims, l + 1).reshape(B, above),
                _weight_rows(theta, dims, l, below + n, above),
                drive,
                scal,
                True,
            )
        dr = drive.reshape(B * n)
        ul = _level(u, B, dims, l)
        cl = _level(c, B, dims, l)
        bias = theta[dims[l, 4] : dims[l, 4] + n]
        eps = _level(eps_all, B, dims, l) if noise_scales[l] != 0.0 else eps_all[:0]
        _step_update(dr, bias, ul, cl, eps, leaks[l], noise_scales[l])
    A = head_weight.shape[0]
    if A > 0:
        n = dims[0, 0]
        _mm_nt(_level(c, B, dims, 0).reshape(B, n), head_weight, means, scal, False)
        for b in range(B):
            mb = means[b]
            for a in range(A):
                mb[a] = _tanh(mb[a] + head_bias[a])


# ----- exploration of an acting step (ReMASTER) ------------------------------------------------------
@njit(**_JIT)
def _clip_like_numpy(x, low, high):
    # np.clip's rule for floats, down to the sign of a zero bound: a NaN or a tie passes through
    if x < low:
        return low
    if x > high:
        return high
    return x


@njit(**_JIT)
def ou_exploration_kernel(means, xi, noise, starts, coefs, low, span, out, log_probs, counts):
    """
    The exploration of one acting step on the policy's means, the same operations in the same order
    as ReMASTER's numpy code (so bit for bit the same): the OU step of ``AnnealedOUNoise.__call__``,
    the executed action ``means + noise``, ``gaussian_log_prob`` of the noise and
    ``BasePolicy.unscale_action``. All float arrays float64 but ``means`` (float32 or float64).

    :param means: (B, A) policy means. :param xi: (B, A) the OU process's standard-normal draws.
    :param noise: (B, A) the OU noise before the step. :param starts: (B,) bool, True: restart.
    :param coefs: (6,): 1 - theta, scale * sqrt(2 theta), clip * scale, scale, the log-density's
        std and its normalisation A * log(std).
    :param low: (A,) action low bound. :param span: (A,) ``high - low`` (in the space's dtype).
    :param out: (4, B, A) out: the OU noise after the step, the executed action, the log-density's
        terms ``-0.5 * (noise / std) ** 2`` and the action unscaled to the bounds.
    :param log_probs: (B,) out: the log-density, only for A <= 2: numpy sums more terms in an
        order of its own (pairwise, from -0.0 in numpy 2), which the caller leaves to numpy.
    :param counts: (2,) int64, in place: adds the action components outside [-1, 1] and all of them.
    """
    B, A = xi.shape
    decay, kick, bound, scale, std, log_norm = coefs[0], coefs[1], coefs[2], coefs[3], coefs[4], coefs[5]
    new_noise, scaled, terms, actions = out[0], out[1], out[2], out[3]
    outside = 0
    for b in range(B):
        total = -0.0
        for a in range(A):
            if starts[b]:
                n = scale * xi[b, a]
            else:
                n = _clip_like_numpy(decay * noise[b, a] + kick * xi[b, a], -bound, bound)
            new_noise[b, a] = n
            s = np.float64(means[b, a]) + n
            scaled[b, a] = s
            if abs(s) > 1.0:
                outside += 1
            d = n / std
            term = -0.5 * (d * d)
            terms[b, a] = term
            total += term
            actions[b, a] = low[a] + 0.5 * (s + 1.0) * span[a]
        if A <= 2:
            log_probs[b] = total - log_norm
    counts[0] += outside
    counts[1] += B * A


# ----- LSTM -------------------------------------------------------------------------------------------
# Gate-major: the gates of step t are four contiguous (B, H) blocks (i, f, g, o), so that each gate's
# product accumulates into its block and every element-wise loop is flat.
@njit(**_JIT)
def _check_lstm_forward(x, h0, c0, weight_ih, weight_hh, bias, out_h, out_c, gates):
    # (checks in their own function: raised inside a kernel, they slowed its loops down 3x)
    T, B, D = x.shape
    H = h0.shape[1]
    if weight_ih.shape != (4 * H, D) or weight_hh.shape != (4 * H, H) or bias.shape[0] != 4 * H:
        raise ValueError("weight_ih must be (4H, D), weight_hh (4H, H), bias (4H,)")
    if out_h.shape != (T, B, H) or out_c.shape != (T, B, H) or gates.shape != (4, T, B, H) or c0.shape != (B, H):
        raise ValueError("out_h, out_c must be (T, B, H), gates (4, T, B, H), h0 and c0 (B, H)")


@njit(**_JIT)
def lstm_forward_kernel(x, h0, c0, weight_ih, weight_hh, bias, out_h, out_c, gates):
    """
    ``nn.LSTM`` (one layer, gate order i, f, g, o) over a window::

        i, f, g, o = sigmoid, sigmoid, tanh, sigmoid of x W_ih^T + h W_hh^T + bias
        c' = f c + i g,  h' = o tanh(c')

    :param x: (T, B, D), C-contiguous. :param h0, c0: (B, H).
    :param weight_ih: (4H, D). :param weight_hh: (4H, H).
    :param bias: (4H,): ``bias_ih + bias_hh``.
    :param out_h, out_c: (T, B, H) outputs: h and c per step (the final state is their last step).
    :param gates: (4, T, B, H) output: the gates after their nonlinearities (for the backward).
    """
    T, B, D = x.shape
    H = h0.shape[1]
    M = B * H
    _check_lstm_forward(x, h0, c0, weight_ih, weight_hh, bias, out_h, out_c, gates)
    dtype = x.dtype
    scal = np.zeros(2, dtype)
    scal[0] = 1.0
    xf = x.reshape(T * B, D)
    bias_tile = np.empty((4, M), dtype)
    w_ih_t = np.empty((4, D, H), dtype)  # per gate W^T: BLAS is slow on a transposed small operand
    w_hh_t = np.empty((4, H, H), dtype)
    for g in range(4):  # the input part of every step in one product per gate
        _transpose(weight_ih[g * H : (g + 1) * H], w_ih_t[g])
        _transpose(weight_hh[g * H : (g + 1) * H], w_hh_t[g])
        _mm_nn(xf, w_ih_t[g], gates[g].reshape(T * B, H), scal, False)
        for b in range(B):
            _copy(bias_tile[g, b * H : (b + 1) * H], bias[g * H : (g + 1) * H])
    for t in range(T):
        h_prev = h0 if t == 0 else out_h[t - 1]
        c_prev = (c0 if t == 0 else out_c[t - 1]).reshape(M)
        for g in range(4):
            pre = gates[g, t]
            _mm_nn(h_prev, w_hh_t[g], pre, scal, True)
            v = pre.reshape(M)
            tile = bias_tile[g]
            if g == 2:
                for i in range(M):
                    v[i] = _tanh(v[i] + tile[i])
            else:
                for i in range(M):
                    v[i] = _sigmoid(v[i] + tile[i])
        gi = gates[0, t].reshape(M)
        gf = gates[1, t].reshape(M)
        gg = gates[2, t].reshape(M)
        go = gates[3, t].reshape(M)
        c = out_c[t].reshape(M)
        h = out_h[t].reshape(M)
        for i in range(M):
            c[i] = gf[i] * c_prev[i] + gi[i] * gg[i]
        for i in range(M):
            h[i] = go[i] * _tanh(c[i])


@njit(**_JIT)
def _check_lstm_backward(x, out_c, gates, output_grads, grad_ih, grad_hh, grad_bias):
    K, T, B, H = output_grads.shape
    D = x.shape[2]
    if x.shape[0] != T or x.shape[1] != B or gates.shape != (4, T, B, H) or out_c.shape != (T, B, H):
        raise ValueError("the forward's arrays do not match output_grads (K, T, B, H)")
    if grad_ih.shape != (K, 4 * H, D) or grad_hh.shape != (K, 4 * H, H) or grad_bias.shape != (K, 4 * H):
        raise ValueError("grad_ih must be (K, 4H, D), grad_hh (K, 4H, H), grad_bias (K, 4H)")


@njit(**_JIT)
def lstm_backward_kernel(x, h0, c0, out_h, out_c, gates, output_grads, weight_hh, grad_ih, grad_hh, grad_bias):
    """
    Backpropagation through time of the LSTM for K losses at once.

    :param x, h0, c0, out_h, out_c, gates: the forward's inputs and outputs.
    :param output_grads: (K, T, B, H) dLoss_k / dh per step.
    :param weight_hh: (4H, H).
    :param grad_ih: (K, 4H, D), :param grad_hh: (K, 4H, H), :param grad_bias: (K, 4H): outputs.
    """
    K, T, B, H = output_grads.shape
    D = x.shape[2]
    M = B * H
    R = K * B
    _check_lstm_backward(x, out_c, gates, output_grads, grad_ih, grad_hh, grad_bias)
    dtype = x.dtype
    scal = np.zeros(2, dtype)
    scal[0] = 1.0
    coef = np.ones(1, dtype)
    one = coef[0]
    G = 4 * H
    # dLoss/d(pre-activation gates) per loss, row (t, b), the gates side by side (i, f, g, o), so that
    # every product below is one BLAS call over all four gates
    g_all = np.empty((K, T * B, G), dtype)
    g_step = np.empty((R, G), dtype)  # the same at this step, the K losses stacked (rows k * B + b)
    pend = np.empty((R, H), dtype)  # dLoss/dh(t)
    dc = np.zeros((R, H), dtype)  # dLoss/dc(t) carried from t + 1
    tc = np.empty((B, H), dtype)
    dcn = np.empty(H, dtype)
    for k in range(K):
        _copy(pend[k * B : (k + 1) * B].reshape(M), output_grads[k, T - 1].reshape(M))
    for t in range(T - 1, -1, -1):
        cp = c0 if t == 0 else out_c[t - 1]
        for b in range(B):
            cb = out_c[t, b]
            tb = tc[b]
            for i in range(H):
                tb[i] = _tanh(cb[i])
        for k in range(K):
            for b in range(B):
                r = k * B + b
                dh = pend[r]
                dck = dc[r]
                row = g_step[r]
                gi = gates[0, t, b]
                gf = gates[1, t, b]
                gg = gates[2, t, b]
                go = gates[3, t, b]
                tb = tc[b]
                cpb = cp[b]
                # Loops of one written array each, so that they vectorise
                for i in range(H):
                    dcn[i] = dck[i] + dh[i] * go[i] * (one - tb[i] * tb[i])
                for i in range(H):
                    row[i] = dcn[i] * gg[i] * gi[i] * (one - gi[i])
                for i in range(H):
                    row[H + i] = dcn[i] * cpb[i] * gf[i] * (one - gf[i])
                for i in range(H):
                    row[2 * H + i] = dcn[i] * gi[i] * (one - gg[i] * gg[i])
                for i in range(H):
                    row[3 * H + i] = dh[i] * tb[i] * go[i] * (one - go[i])
                for i in range(H):
                    dck[i] = dcn[i] * gf[i]
            _copy(g_all[k, t * B : (t + 1) * B].reshape(B * G), g_step[k * B : (k + 1) * B].reshape(B * G))
        if t > 0:
            for k in range(K):
                _copy(pend[k * B : (k + 1) * B].reshape(M), output_grads[k, t - 1].reshape(M))
            _mm_nn(g_step, weight_hh, pend, scal, True)  # dh(t-1) += dgates(t) @ W_hh, all gates at once
    xf = x.reshape(T * B, D)
    ones = np.ones((T * B, 1), dtype)
    for k in range(K):
        gk = g_all[k]
        _mm_tn(gk, xf, grad_ih[k], scal, False)
        _mm_tn(gk[:B], h0, grad_hh[k], scal, False)
        if T > 1:
            _mm_tn(gk[B:], out_h[: T - 1].reshape((T - 1) * B, H), grad_hh[k], scal, True)
        _mm_tn(ones, gk, grad_bias[k].reshape(1, G), scal, False)
