"""
Where a recurrent core's computations run. A **backend** is chosen once per policy
(``make_backend``, from the device and ``cpu_kernels``) and owns every path-specific piece; nothing
else in the package asks which path it is on. Each backend gives the same four operations:

- ``replay(x, state, noise)``: a no-grad pass over windows (the update's replay passes), returning
  a ``WindowPass`` (every level's outputs, and what the backend's backward needs of the pass);
- ``sequence_gradients(x, state, window, output_grads)``: backpropagation through time by hand for
  several losses at once (``has_sequence_gradients``; otherwise the policy uses autograd);
- ``step(observation, state, episode_starts, head, deterministic)``: one acting step with the
  action head, for collection, ``predict`` and recording;
- ``compiled_exploration``: whether the OU exploration runs compiled too (``AnnealedOUNoise.step``).

Two implementations: ``TorchBackend`` (the reference, any device: the core's own PyTorch
``forward`` and, where it has one, its PyTorch ``sequence_gradients``) and the compiled CPU kernels
of ``sb3_remaster.common.kernels`` (``MTSRNNKernelBackend``, ``LSTMKernelBackend``). A kernel backend
owns its packed parameters and buffers explicitly: built at construction, rebuilt by the policy's
``_apply`` and ``load_state_dict`` (``rebuild``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_remaster.common import kernels
from sb3_remaster.common.recurrent_cores import MTSRNN, LSTMCore, RecurrentCore
from sb3_remaster.common.type_aliases import RNNState

_blas_threads: int | None = None


def _match_blas_threads() -> None:
    """The kernels' BLAS (scipy's OpenBLAS, through numba) with torch's thread count: by default it
    starts one thread per core, which, beside a second run or a one-thread torch, spins against
    the other work (measured: a phase-1 run at a fraction of its speed)."""
    global _blas_threads
    threads = th.get_num_threads()
    if threads != _blas_threads:
        import scipy.linalg.cython_blas  # noqa: F401  (loads the BLAS the kernels call, so that the limit reaches it)
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=threads, user_api="blas")
        _blas_threads = threads


class WindowPass(NamedTuple):
    """A no-grad pass over windows (``CoreBackend.replay``)."""

    outputs: tuple[th.Tensor, ...]  # per level (seq_len, batch, size_l)
    final_state: RNNState
    #: What the backend's ``sequence_gradients`` needs of the pass beyond its outputs (the LSTM
    #: kernels' cell states and gates), or None; ``block`` cuts it as the outputs are cut
    saved: Any = None

    def block(self, steps: slice, columns: slice) -> WindowPass:
        """The pass of some steps of some columns (a block of the replay: the training pass), without
        a final state (the whole pass's is not the block's)."""
        saved = None if self.saved is None else self.saved.block(steps, columns)
        outputs = tuple(output[steps, columns] for output in self.outputs)
        return WindowPass(outputs, (), saved)


class CoreBackend:
    """The computations of one core on one path (see the module docstring)."""

    #: ``"pytorch"`` or ``"cpu-kernels"`` (recorded with every run)
    name: str
    #: Whether ``sequence_gradients`` is implemented
    has_sequence_gradients: bool = False
    #: Whether ``AnnealedOUNoise.step`` runs compiled beside this backend's acting step
    compiled_exploration: bool = False

    def __init__(self, core: RecurrentCore) -> None:
        self.core = core

    def rebuild(self) -> None:
        """Called after the core's parameters were replaced or moved (``_apply``, ``load_state_dict``)."""

    def replay(self, x: th.Tensor, state: RNNState, noise: Sequence[th.Tensor | None] | None = None) -> WindowPass:
        """
        A no-grad pass over windows.

        :param x: Flat observations, (seq_len, batch, input_dim), in the parameters' dtype.
        :param state: The initial state, each (batch, size_i).
        :param noise: Optional standard-normal neuronal noise per level, (seq_len, batch, size_l).
        """
        with th.no_grad():
            outputs, final_state = self.core(x, state, noise=noise)
        return WindowPass(tuple(outputs), final_state)

    def sequence_gradients(
        self, x: th.Tensor, state: RNNState, window: WindowPass, output_grads: Sequence[th.Tensor]
    ) -> list[th.Tensor]:
        """
        Backpropagation through time by hand for K losses at once (``has_sequence_gradients``).

        :param x: The observations of the pass, (seq_len, batch, input_dim).
        :param state: Its initial state.
        :param window: The pass (``replay``, or a block of one).
        :param output_grads: Per level, dLoss_k/doutput_l for each loss k: (K, seq_len, batch, size_l).
        :return: The gradients of the K losses, (K, *param.shape), for each of ``core.parameters()``.
        """
        raise NotImplementedError(f"{type(self).__name__} has no hand-written backward; use autograd")

    def step(
        self,
        observation: np.ndarray,
        state: RNNState,
        episode_starts: np.ndarray | None,
        head: nn.Linear,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, RNNState]:
        """
        One acting step for a batch of envs: zero the state where an episode starts, one step of
        the core, and the action head on level 1's output, ``tanh(head(out_1))``.

        :param observation: (batch, *obs_shape), numpy.
        :param state: The state before the step, each (batch, size_i); left unchanged.
        :param episode_starts: (batch,) bool, True where the state is zeroed first; None: none.
        :param head: The action head.
        :param deterministic: Switch the neuronal noise off.
        :return: The action means (batch, action_dim), numpy float64, and the new state.
        """
        raise NotImplementedError


class TorchBackend(CoreBackend):
    """PyTorch throughout: the reference, on any device. The core's own ``sequence_gradients``
    (PyTorch) where it has one, autograd otherwise."""

    name = "pytorch"

    def __init__(self, core: RecurrentCore) -> None:
        super().__init__(core)
        self.has_sequence_gradients = core.has_sequence_gradients

    def sequence_gradients(
        self, x: th.Tensor, state: RNNState, window: WindowPass, output_grads: Sequence[th.Tensor]
    ) -> list[th.Tensor]:
        return self.core.sequence_gradients(x, state, window.outputs, output_grads)

    def step(
        self,
        observation: np.ndarray,
        state: RNNState,
        episode_starts: np.ndarray | None,
        head: nn.Linear,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, RNNState]:
        device = head.weight.device  # cheaper than a module's .device, which walks the modules
        with th.inference_mode():
            x = th.as_tensor(observation, device=device).reshape(1, observation.shape[0], -1).to(head.weight.dtype)
            if episode_starts is not None and episode_starts.any():
                keep = th.as_tensor(~episode_starts, dtype=head.weight.dtype, device=device).unsqueeze(-1)
                state = tuple(tensor * keep for tensor in state)
            level_outputs, new_state = self.core(x, state, deterministic=deterministic)
            means = th.tanh(F.linear(level_outputs[0][0], head.weight, head.bias))
        return means.cpu().numpy().astype(np.float64), new_state


# ----- the compiled CPU kernels --------------------------------------------------------------------
class _StepState(Sequence):
    """
    The state ``MTSRNNKernelBackend.step`` returns: the sequence of its tensors, made on first access
    (acting itself needs none), views of one packed array, which it keeps (``packed``: the step's
    batch size, dtype and level sizes, and the array) so that the next step starts from one copy of
    it; ``arrays`` are the same views in numpy (``state_arrays``). A copy or a pickle is a plain
    tuple of tensors (which no longer view that array).
    """

    __slots__ = ("packed", "arrays", "_tensors")

    def __init__(self, packed: tuple[tuple, np.ndarray], arrays: list[np.ndarray]) -> None:
        self.packed = packed
        self.arrays = arrays
        self._tensors: tuple[th.Tensor, ...] | None = None

    @property
    def tensors(self) -> tuple[th.Tensor, ...]:
        """The state as a tuple of tensors (``RNNState``), views of ``arrays``."""
        if self._tensors is None:
            self._tensors = tuple(th.from_numpy(array) for array in self.arrays)
        return self._tensors

    def __getitem__(self, index):
        return self.tensors[index]

    def __len__(self) -> int:
        return len(self.arrays)

    def __iter__(self):
        return iter(self.tensors)

    def __reduce__(self):
        return tuple, (self.tensors,)

    def __repr__(self) -> str:
        return repr(self.tensors)


def state_arrays(state: RNNState) -> tuple[np.ndarray, ...] | list[np.ndarray]:
    """
    The tensors of a recurrent state as numpy arrays (CPU copies of tensors elsewhere), e.g. to
    store it: those a state of ``MTSRNNKernelBackend.step`` already has, views of its tensors.

    :param state: Each tensor (batch, size_i).
    :return: Each (batch, size_i).
    """
    if type(state) is _StepState:
        return state.arrays
    return tuple(tensor.cpu().numpy() for tensor in state)


class _StepBuffers(NamedTuple):
    """``MTSRNNKernelBackend.step``'s fixed buffers for one batch size."""

    slices: list[tuple[int, int, int]]  # each state tensor's (start, stop, size) in the packed state
    total: int  # the c block's size
    noise: np.ndarray  # level-major noise, read by the kernel only
    noise_views: list[th.Tensor]  # per level (1, batch, size_l) views of it, which torch's generator fills


class MTSRNNKernelBackend(CoreBackend):
    """
    The MTSRNN on the compiled CPU kernels. The parameters live in one flat tensor that the
    core's Parameters are views of (``rebuild`` makes it), so the optimisers, ``load_state_dict``
    and Polyak updates change the kernels' packed vector in place and nothing is ever packed per
    call. The neuronal noise is drawn by torch's generator in the order the PyTorch path draws it
    (the fused update, ``common.fused_update``, draws its own).
    """

    name = "cpu-kernels"
    has_sequence_gradients = True
    compiled_exploration = True
    core: MTSRNN

    def __init__(self, core: MTSRNN) -> None:
        super().__init__(core)
        self.layout = kernels.MTSRNNLayout.from_core(core)
        self.leaks = np.array(core._leaks, dtype=np.float64)
        self._no_starts = np.zeros(0, dtype=np.bool_)
        self.rebuild()

    def rebuild(self) -> None:
        core = self.core
        params = dict(core.named_parameters())
        first = core.input_weight
        # A normal tensor even when first called under inference_mode: it becomes the parameters'
        # storage, which autograd must be able to use
        with th.inference_mode(False), th.no_grad():
            flat = th.empty(self.layout.n_params, dtype=first.dtype, device=first.device)
            for name, (offset, shape) in self.layout.slices.items():
                view = flat[offset : offset + math.prod(shape)].view(shape)
                view.copy_(params[name])
                params[name].data = view
        self.flat = flat
        self.theta = flat.numpy()
        self.step_buffers: dict[int, _StepBuffers] = {}
        self._head_views: tuple | None = None

    # -- packing --
    def _pack_levels(self, per_level: Sequence[th.Tensor | None], lead: tuple[int, ...]) -> np.ndarray:
        """Per-level tensors (*lead, n_l) packed level after level, the kernels' layout (None: unread)."""
        dtype = self.flat.dtype
        parts = [
            th.empty(math.prod(lead) * size, dtype=dtype) if t is None else t.reshape(-1)
            for t, size in zip(per_level, self.core.level_sizes)
        ]
        return th.cat(parts).to(dtype).numpy()

    def _unpack_levels(self, flat: np.ndarray, lead: tuple[int, ...]) -> list[th.Tensor]:
        """The inverse of ``_pack_levels``: per-level views (*lead, n_l)."""
        count, start, views = math.prod(lead), 0, []
        for size in self.core.level_sizes:  # numpy slices, then from_numpy: cheaper than Tensor.split
            views.append(th.from_numpy(flat[start : start + count * size].reshape(*lead, size)))
            start += count * size
        return views

    # -- the operations --
    def replay(self, x: th.Tensor, state: RNNState, noise: Sequence[th.Tensor | None] | None = None) -> WindowPass:
        _match_blas_threads()
        core, theta, layout = self.core, self.theta, self.layout
        seq_len, batch_size = x.shape[:2]
        x_np = x.detach().to(self.flat.dtype).contiguous().numpy()
        c0 = self._pack_levels(state[0::2], (batch_size,))
        u0 = self._pack_levels(state[1::2], (batch_size,))
        # The noise drawn as the PyTorch path draws it (the same generator, in the same order)
        draws: list[th.Tensor | None] = [None] * core.n_levels
        scales = np.zeros(core.n_levels)
        for level, std in enumerate(core.noise_std):
            std = std * core.noise_multiplier
            if std == 0.0 or (noise is not None and noise[level] is None):
                continue
            draws[level] = th.randn(seq_len, batch_size, core.level_sizes[level]) if noise is None else noise[level]
            scales[level] = std
        packed_noise = self._pack_levels(draws, (seq_len, batch_size)) if scales.any() else theta[:0]
        out_c = np.empty(seq_len * batch_size * layout.state_size, theta.dtype)
        out_u = np.empty(batch_size * layout.state_size, theta.dtype)
        kernels.mtsrnn_forward_kernel(
            x_np, c0, u0, theta, layout.dims, self.leaks, packed_noise, scales, out_c, out_u, theta[:0], 0, 0, 0
        )
        outputs = self._unpack_levels(out_c, (seq_len, batch_size))
        final_u = self._unpack_levels(out_u, (batch_size,))
        final_state = tuple(tensor for level in range(core.n_levels) for tensor in (outputs[level][-1], final_u[level]))
        return WindowPass(tuple(outputs), final_state)

    def sequence_gradients(
        self, x: th.Tensor, state: RNNState, window: WindowPass, output_grads: Sequence[th.Tensor]
    ) -> list[th.Tensor]:
        _match_blas_threads()
        theta, layout = self.theta, self.layout
        seq_len, batch_size = x.shape[:2]
        n_losses = output_grads[0].shape[0]
        store = np.empty(layout.store_size(seq_len, batch_size), theta.dtype)
        kernels.mtsrnn_window_store(
            x.detach().to(self.flat.dtype).contiguous().numpy(),
            self._pack_levels(state[0::2], (batch_size,)),
            self._pack_levels(window.outputs, (seq_len, batch_size)),
            layout.dims,
            store,
        )
        # (K, T * B * N): each loss's row packed level after level
        packed_grads = th.cat([g.reshape(n_losses, -1) for g in output_grads], dim=1).to(self.flat.dtype).numpy()
        grads = np.empty((n_losses, layout.n_params), theta.dtype)
        kernels.mtsrnn_backward_kernel(store, packed_grads, theta, layout.dims, self.leaks, grads, seq_len, batch_size)
        # The layout lists the parameters in the order of named_parameters()
        return [th.from_numpy(view) for view in layout.unpack(grads).values()]

    def _step_buffers(self, batch_size: int) -> _StepBuffers:
        level_sizes = self.core.level_sizes
        total = batch_size * sum(level_sizes)
        slices = []
        for level, size in enumerate(level_sizes):
            start, stop = batch_size * sum(level_sizes[:level]), batch_size * sum(level_sizes[: level + 1])
            slices += [(start, stop, size), (total + start, total + stop, size)]  # c_l, u_l
        with th.inference_mode(False):  # normal tensors: written to inside and outside inference mode
            noise = th.zeros(total, dtype=self.flat.dtype)
            views = [noise[start:stop].view(1, batch_size, size) for start, stop, size in slices[::2]]
        buffers = self.step_buffers[batch_size] = _StepBuffers(slices, total, noise.numpy(), views)
        return buffers

    def step(
        self,
        observation: np.ndarray,
        state: RNNState,
        episode_starts: np.ndarray | None,
        head: nn.Linear,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, RNNState]:  # the state: a _StepState, a sequence of tensors
        """
        One step in one call of ``kernels.mtsrnn_step_kernel``. The neuronal noise is drawn as the
        PyTorch path draws it (``th.randn(1, batch, size_l)`` level after level for the levels with
        noise), so both paths use the same stream. The new state is a sequence of tensors made on
        first access, views of one array allocated by this call; passed back as ``state``, the next
        step starts from it with one copy.
        """
        core, theta = self.core, self.theta
        batch_size = observation.shape[0]
        buffers = self.step_buffers.get(batch_size) or self._step_buffers(batch_size)
        multiplier = 0.0 if deterministic else core.noise_multiplier
        scales = np.array([std * multiplier for std in core.noise_std])
        # The noise first, as the PyTorch path draws it before the step (th.randn fills by normal_)
        noisy = False
        for level, scale in enumerate(scales):
            if scale != 0.0:
                buffers.noise_views[level].normal_()
                noisy = True
        packed_noise = buffers.noise if noisy else theta[:0]
        # The new state: the old one copied into a fresh array (c_1 ... c_L, then u_1 ... u_L), which
        # the kernel zeroes at the episode starts and steps in place; one copy when the state is one
        # this method returned (acting's case), whose tensors are views of one such array
        layout_key = (batch_size, theta.dtype, core.level_sizes)
        if type(state) is _StepState and state.packed[0] == layout_key:
            new = state.packed[1].copy()
        else:
            new = np.empty(2 * buffers.total, theta.dtype)
            for (start, stop, _), tensor in zip(buffers.slices, state):
                new[start:stop] = tensor.numpy().reshape(-1)
        head_weight, head_bias = self._head_arrays(head)
        means = np.empty((batch_size, head_weight.shape[0]), theta.dtype)
        kernels.mtsrnn_step_kernel(
            np.ascontiguousarray(observation.reshape(batch_size, -1), dtype=theta.dtype),
            self._no_starts if episode_starts is None else np.ascontiguousarray(episode_starts, dtype=np.bool_),
            new[: buffers.total],
            new[buffers.total :],
            theta,
            self.layout.dims,
            self.leaks,
            packed_noise,
            scales,
            head_weight,
            head_bias,
            means,
        )
        arrays = [new[start:stop].reshape(batch_size, size) for start, stop, size in buffers.slices]
        return means.astype(np.float64), _StepState((layout_key, new), arrays)  # type: ignore[return-value]

    def _head_arrays(self, head: nn.Linear) -> tuple[np.ndarray, np.ndarray]:
        """numpy views of the action head's parameters (updated in place by the optimisers), taken
        again when the head or its storage changes; the views keep that storage alive, so a new
        one cannot reuse its address."""
        weight, bias = head.weight, head.bias
        key = (weight, bias, weight.data_ptr(), bias.data_ptr())
        views = self._head_views
        if views is None or views[0] is not weight or views[1] is not bias or views[2:4] != key[2:]:
            views = self._head_views = (*key, weight.detach().numpy(), bias.detach().numpy())
        return views[4], views[5]


class _LSTMSaved(NamedTuple):
    """What the LSTM kernels' backward needs of a forward: h, c and the gates (numpy)."""

    out_h: np.ndarray  # (seq_len, batch, hidden)
    out_c: np.ndarray  # (seq_len, batch, hidden)
    gates: np.ndarray  # (4, seq_len, batch, hidden)

    def block(self, steps: slice, columns: slice) -> _LSTMSaved:
        return _LSTMSaved(
            np.ascontiguousarray(self.out_h[steps, columns]),
            np.ascontiguousarray(self.out_c[steps, columns]),
            np.ascontiguousarray(self.gates[:, steps, columns]),
        )


class LSTMKernelBackend(CoreBackend):
    """
    The LSTM on the compiled CPU kernels: the window forward (``kernels.lstm_forward_kernel``),
    which keeps the cell states and gates for the backward (``kernels.lstm_backward_kernel``),
    and acting as that forward over one step. The weights are read as numpy views on every call
    (the one bias is their sum), so nothing has to follow the parameters.
    """

    name = "cpu-kernels"
    has_sequence_gradients = True
    compiled_exploration = True
    core: LSTMCore

    def __init__(self, core: LSTMCore) -> None:
        super().__init__(core)
        self.rebuild()

    def rebuild(self) -> None:
        self._step_views: tuple | None = None

    def _weights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """weight_ih (4H, D), weight_hh (4H, H) and the one bias bias_ih + bias_hh (4H,), numpy."""
        w_ih, w_hh, b_ih, b_hh = self._parameters()
        with th.no_grad():
            bias = b_ih + b_hh
        w_ih_np, w_hh_np, bias_np = (np.ascontiguousarray(t.detach().numpy()) for t in (w_ih, w_hh, bias))
        return w_ih_np, w_hh_np, bias_np

    def _parameters(self) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """``nn.LSTM``'s one layer: weight_ih, weight_hh, bias_ih, bias_hh (it names them at run time)."""
        w_ih, w_hh, b_ih, b_hh = self.core.lstm.all_weights[0]
        return w_ih, w_hh, b_ih, b_hh

    @staticmethod
    def _forward(x: np.ndarray, h0: np.ndarray, c0: np.ndarray, weights: tuple[np.ndarray, ...]) -> _LSTMSaved:
        seq_len, batch_size = x.shape[:2]
        hidden = weights[1].shape[1]
        out_h = np.empty((seq_len, batch_size, hidden), x.dtype)
        out_c = np.empty_like(out_h)
        gates = np.empty((4, seq_len, batch_size, hidden), x.dtype)
        kernels.lstm_forward_kernel(x, h0, c0, *weights, out_h, out_c, gates)
        return _LSTMSaved(out_h, out_c, gates)

    def _arrays(self, x: th.Tensor, state: RNNState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dtype = self._parameters()[1].dtype
        x_np, h0, c0 = (tensor.detach().to(dtype).contiguous().numpy() for tensor in (x, *state))
        return x_np, h0, c0

    def replay(self, x: th.Tensor, state: RNNState, noise: Sequence[th.Tensor | None] | None = None) -> WindowPass:
        _match_blas_threads()
        saved = self._forward(*self._arrays(x, state), self._weights())
        h_seq, c_seq = th.from_numpy(saved.out_h), th.from_numpy(saved.out_c)
        return WindowPass((h_seq,), (h_seq[-1], c_seq[-1]), saved)

    def sequence_gradients(
        self, x: th.Tensor, state: RNNState, window: WindowPass, output_grads: Sequence[th.Tensor]
    ) -> list[th.Tensor]:
        """The backward from the pass's saved gates (a pass without them, e.g. not from ``replay``,
        runs the forward again)."""
        _match_blas_threads()
        w_ih, w_hh, _ = weights = self._weights()
        x_np, h0, c0 = self._arrays(x, state)
        saved = window.saved if isinstance(window.saved, _LSTMSaved) else self._forward(x_np, h0, c0, weights)
        grads_h = output_grads[0].detach().to(self._parameters()[1].dtype).contiguous().numpy()
        n_losses = grads_h.shape[0]
        hidden, input_dim = w_hh.shape[1], w_ih.shape[1]
        grad_ih = np.empty((n_losses, 4 * hidden, input_dim), w_hh.dtype)
        grad_hh = np.empty((n_losses, 4 * hidden, hidden), w_hh.dtype)
        grad_bias = np.empty((n_losses, 4 * hidden), w_hh.dtype)
        kernels.lstm_backward_kernel(
            x_np, h0, c0, saved.out_h, saved.out_c, saved.gates, grads_h, w_hh, grad_ih, grad_hh, grad_bias
        )
        bias_grad = th.from_numpy(grad_bias)
        # Order of parameters(): weight_ih, weight_hh, bias_ih (its own copy: never one tensor for two
        # parameters' .grad, which clipping scales in place), bias_hh
        return [th.from_numpy(grad_ih), th.from_numpy(grad_hh), bias_grad.clone(), bias_grad]

    def step(
        self,
        observation: np.ndarray,
        state: RNNState,
        episode_starts: np.ndarray | None,
        head: nn.Linear,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, RNNState]:
        # numpy views of the parameters (updated in place by the optimisers), taken again when a
        # storage moves; the bias sum changes with every update, so it is taken per step
        params = (*self._parameters(), head.weight, head.bias)
        pointers = tuple(param.data_ptr() for param in params)
        views = self._step_views
        if views is None or views[0] != pointers:
            views = self._step_views = (pointers, tuple(param.detach().numpy() for param in params))
        w_ih, w_hh, b_ih, b_hh, head_w, head_b = views[1]
        dtype = w_hh.dtype
        h0, c0 = (np.array(tensor.numpy(), dtype=dtype, order="C") for tensor in state)  # copies
        if episode_starts is not None and episode_starts.any():
            h0[episode_starts] = 0.0
            c0[episode_starts] = 0.0
        batch_size = h0.shape[0]
        x_np = np.ascontiguousarray(observation.reshape(1, batch_size, -1), dtype=dtype)
        saved = self._forward(x_np, h0, c0, (w_ih, w_hh, b_ih + b_hh))
        means = np.tanh(saved.out_h[0] @ head_w.T + head_b)
        return means.astype(np.float64), (th.from_numpy(saved.out_h[0]), th.from_numpy(saved.out_c[0]))


#: The kernel backend of each core class that has one
KERNEL_BACKENDS: dict[type[RecurrentCore], type[CoreBackend]] = {
    MTSRNN: MTSRNNKernelBackend,
    LSTMCore: LSTMKernelBackend,
}


def make_backend(core: RecurrentCore, device: th.device | str, cpu_kernels: bool | None) -> CoreBackend:
    """
    The one place that decides a core's path.

    :param core: The core (its parameters already on ``device``).
    :param device: Where the policy runs.
    :param cpu_kernels: None: the compiled kernels on the CPU where the core has them, PyTorch
        elsewhere; True: the kernels (an error off the CPU or for a core without them); False: PyTorch.
    :raises ValueError: for ``cpu_kernels=True`` off the CPU or on a core without kernels.
    """
    if cpu_kernels not in (None, True, False):
        raise ValueError(f"cpu_kernels must be None (on the CPU), True or False, got {cpu_kernels!r}")
    on_cpu = th.device(device).type == "cpu"
    kernel_backend = KERNEL_BACKENDS.get(type(core))
    if cpu_kernels and not on_cpu:
        raise ValueError(f"cpu_kernels=True runs on the CPU only, the policy is on {device}")
    if cpu_kernels and kernel_backend is None:
        raise ValueError(f"cpu_kernels=True: {type(core).__name__} has no compiled kernels; use None or False")
    use_kernels = on_cpu and kernel_backend is not None if cpu_kernels is None else bool(cpu_kernels)
    return kernel_backend(core) if use_kernels else TorchBackend(core)  # type: ignore[call-arg,misc]
