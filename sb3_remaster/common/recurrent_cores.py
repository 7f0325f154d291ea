"""
Recurrent cores of the ReMASTER policy: the multiple-timescale stochastic RNN (MTSRNN) of the paper
and the LSTM baseline. Both expose the same small interface so that the policy, the replay buffer
and the algorithm never depend on which one is used:

- ``level_sizes``: units per level (the value heads attach to each level, the policy to level 1);
- ``timescales``: one tau per level (the algorithm derives each level's discount from it);
- ``state_sizes``: sizes of the tensors of the recurrent state (a tuple, see ``RNNState``);
- ``state_names``: the name of each of those tensors (``named_state`` maps a state to them), so
  that nothing outside the core depends on the tuple's layout;
- ``initial_state(batch_size)``: zeros, the state at every episode start;
- ``forward(x, state, deterministic, noise)``: run a time-major sequence, return every level's
  output at every step and the final state;
- ``has_sequence_gradients`` / ``sequence_gradients``: a hand-written backward through the
  recurrence, where the core has one (the policy uses it instead of autograd).
"""

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch as th
from torch import nn

from sb3_remaster.common.type_aliases import RNNState

_blas_threads: int | None = None
_data_ptr = th.Tensor.data_ptr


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


class _StepState(Sequence):
    """
    The state ``MTSRNN.step_with_kernels`` returns: the sequence of its tensors, made on first access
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
    store it: those a state of ``MTSRNN.step_with_kernels`` already has, views of its tensors.

    :param state: Each tensor (batch, size_i).
    :return: Each (batch, size_i).
    """
    if type(state) is _StepState:
        return state.arrays
    return tuple(tensor.cpu().numpy() for tensor in state)


class RecurrentCore(nn.Module):
    """Base class of the recurrent cores: holds the shared interface and the zero initial state."""

    level_sizes: tuple[int, ...]
    timescales: tuple[float, ...]
    state_sizes: tuple[int, ...]
    #: Name of each state tensor: ``("c_1", "u_1", ..., "c_L", "u_L")`` or ``("h", "c")``.
    state_names: tuple[str, ...]
    #: Whether ``sequence_gradients`` is implemented (a backward by hand instead of autograd).
    has_sequence_gradients: bool = False
    #: Whether ``step_with_kernels`` is implemented (acting on compiled CPU kernels).
    has_step_kernel: bool = False
    #: Whether the core never has neuronal noise, so that a pass over a window from a state always
    #: gives the same outputs (``ReMASTERPolicy.replay`` then reuses pass A as the training pass).
    #: False for the MTSRNN even where its noise is off, so that its passes stay as they are.
    noise_free: bool = False
    #: Multiplies every level's neuronal noise std; the algorithm anneals it per episode.
    noise_multiplier: float = 1.0

    @property
    def n_levels(self) -> int:
        return len(self.level_sizes)

    def initial_state(self, batch_size: int, device: th.device | str = "cpu") -> RNNState:
        return tuple(th.zeros(batch_size, size, device=device) for size in self.state_sizes)

    def named_state(self, state: RNNState) -> dict[str, th.Tensor]:
        """The state's tensors by name (``state_names``)."""
        if len(state) != len(self.state_names):
            raise ValueError(f"state must have {len(self.state_names)} tensors {self.state_names}, got {len(state)}")
        return dict(zip(self.state_names, state))

    def state_from_named(self, named: dict[str, th.Tensor]) -> RNNState:
        """The inverse of ``named_state``."""
        return tuple(named[name] for name in self.state_names)

    def level_output_state_names(self) -> tuple[str, ...]:
        """Per level, the name of the state tensor that is the level's output (c_l, or h)."""
        raise NotImplementedError

    def draw_noise(self, seq_len: int, batch_size: int, device: th.device | str = "cpu") -> list[th.Tensor | None]:
        """Standard-normal neuronal noise for a pass, per level (None where the level has none)."""
        return [None] * self.n_levels

    def sequence_gradients(
        self, x: th.Tensor, state: RNNState, outputs: Sequence[th.Tensor], output_grads: Sequence[th.Tensor]
    ) -> list[th.Tensor]:
        """
        Backpropagation through time by hand for K losses at once (cores with
        ``has_sequence_gradients``).

        :param x: The observations of the forward pass, (seq_len, batch, input_dim).
        :param state: Its initial state.
        :param outputs: Its outputs per level, each (seq_len, batch, size_l), with the same noise.
        :param output_grads: Per level, dLoss_k/doutput_l for each loss k: (K, seq_len, batch, size_l).
        :return: The gradients of the K losses, (K, *param.shape), for each parameter of
            ``self.parameters()`` in that order.
        """
        raise NotImplementedError(f"{type(self).__name__} has no hand-written backward; use autograd")

    def step_with_kernels(
        self,
        x: np.ndarray,
        state: RNNState,
        episode_starts: np.ndarray | None,
        head_weight: th.Tensor,
        head_bias: th.Tensor,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, RNNState]:
        """
        Acting on the compiled kernels (cores with ``has_step_kernel``): one step of ``forward`` for
        a batch of envs and the action head on level 1's output, ``tanh(out_1 @ head_weight.T +
        head_bias)``.

        :param x: Observations (batch, input_dim), numpy.
        :param state: The state before the step, each tensor (batch, size) on the CPU; left unchanged.
        :param episode_starts: (batch,) bool, True where the state is zeroed before the step; None: none.
        :param head_weight: (A, size_1), ``nn.Linear`` layout. :param head_bias: (A,).
        :param deterministic: Switch the neuronal noise off.
        :return: The action means (batch, A), numpy in the parameters' dtype, and the new state.
        """
        raise NotImplementedError(f"{type(self).__name__} has no acting kernel; use forward")

    def forward(
        self,
        x: th.Tensor,
        state: RNNState,
        deterministic: bool = False,
        noise: Sequence[th.Tensor | None] | None = None,
    ) -> tuple[tuple[th.Tensor, ...], RNNState]:
        raise NotImplementedError


class MTSRNN(RecurrentCore):
    """
    Multiple-timescale stochastic RNN (paper Section 2, ``../shared/spec/original-code.md`` 2.1).

    Level ``l`` is a leaky integrator with timescale ``tau_l``::

        u_l(t) = (1 - 1/tau_l) u_l(t-1) + 1/tau_l (W_rec c_l(t-1) + W_up c_{l-1}(t) + W_down c_{l+1}(t-1) + b_l)
        c_l(t) = tanh(u_l(t) + sigma_l * eps),  eps ~ N(0, I)

    Level 1 (index 0) also receives the observation; the bottom-up input comes from the same step,
    the top-down input from the previous step. The integrator carries the noise-free ``u``; the
    noise reaches ``u`` only through ``c`` fed back. The state is ``(c_1, u_1, c_2, u_2, ...)``.

    :param input_dim: Size of the (flattened) observation.
    :param level_sizes: Units per level, lowest first (paper: 100, 50).
    :param timescales: tau per level, each >= 1 (paper: 2, 8).
    :param noise_std: Std of the neuronal noise inside tanh, one value for all levels or one per
        level (0 switches a level's noise off). It is multiplied by ``noise_multiplier``.
    :param input_weight_std: Std of the truncated normal (cut at 2 std) of the input weights.
    :param weight_init_range: Recurrent and inter-level weights start uniform in +-this value.
    """

    has_sequence_gradients = True
    has_step_kernel = True
    #: Run the no-grad passes over windows (the replay passes), ``sequence_gradients`` and the acting
    #: step (``step_with_kernels``) through the compiled CPU kernels of ``sb3_remaster.common.kernels``:
    #: None (default) on a CPU device,
    #: True always (an error off the CPU), False never (PyTorch throughout, the reference; CUDA).
    #: The policy sets it (``cpu_kernels``).
    kernels: bool | None = None

    def __init__(
        self,
        input_dim: int,
        level_sizes: Sequence[int] = (100, 50),
        timescales: Sequence[float] = (2.0, 8.0),
        noise_std: float | Sequence[float] = 0.2,
        input_weight_std: float = 0.5,
        weight_init_range: float = 0.05,
    ) -> None:
        super().__init__()
        level_sizes = tuple(int(size) for size in level_sizes)
        timescales = tuple(float(tau) for tau in timescales)
        if isinstance(noise_std, (int, float)):
            noise_std = (float(noise_std),) * len(level_sizes)
        noise_std = tuple(float(std) for std in noise_std)
        if len(level_sizes) < 1 or any(size < 1 for size in level_sizes):
            raise ValueError(f"level_sizes must be one or more positive integers, got {level_sizes}")
        if len(timescales) != len(level_sizes) or len(noise_std) != len(level_sizes):
            raise ValueError(
                "level_sizes, timescales and noise_std must have one entry per level, got "
                f"level_sizes={level_sizes}, timescales={timescales}, noise_std={noise_std}"
            )
        if any(not tau >= 1.0 for tau in timescales):
            raise ValueError(f"timescales must all be >= 1 (tau = 1 is a plain RNN), got {timescales}")
        if any(not std >= 0.0 for std in noise_std):
            raise ValueError(f"noise_std must all be >= 0, got {noise_std}")
        self.level_sizes = level_sizes
        self.timescales = timescales
        self.noise_std = noise_std
        self.state_sizes = tuple(size for size in level_sizes for _ in ("c", "u"))
        self.state_names = tuple(f"{part}_{level + 1}" for level in range(len(level_sizes)) for part in ("c", "u"))
        self._leaks = tuple(1.0 / tau for tau in timescales)

        n_levels = len(level_sizes)
        self.input_weight = nn.Parameter(th.empty(input_dim, level_sizes[0]))
        self.recurrent_weights = nn.ParameterList(nn.Parameter(th.empty(size, size)) for size in level_sizes)
        # bottom_up_weights[l - 1]: level l-1 -> level l;  top_down_weights[l]: level l+1 -> level l
        self.bottom_up_weights = nn.ParameterList(
            nn.Parameter(th.empty(level_sizes[l - 1], level_sizes[l])) for l in range(1, n_levels)
        )
        self.top_down_weights = nn.ParameterList(
            nn.Parameter(th.empty(level_sizes[l + 1], level_sizes[l])) for l in range(n_levels - 1)
        )
        self.biases = nn.ParameterList(nn.Parameter(th.zeros(size)) for size in level_sizes)

        # Plain lists of the same Parameter objects: indexing ParameterLists costs more than a
        # step's arithmetic when acting (rebuilt after a load or _apply, which may replace them)
        self._parameter_lists: tuple[list[nn.Parameter], ...] | None = self._plain_parameter_lists()

        # Initialisation of the original code (spec 2.1): truncated normal inputs, small uniform rest.
        nn.init.trunc_normal_(self.input_weight, std=input_weight_std, a=-2 * input_weight_std, b=2 * input_weight_std)
        for weight in (*self.recurrent_weights, *self.bottom_up_weights, *self.top_down_weights):
            nn.init.uniform_(weight, -weight_init_range, weight_init_range)

    def _plain_parameter_lists(self) -> tuple[list[nn.Parameter], ...]:
        groups = (self.recurrent_weights, self.bottom_up_weights, self.top_down_weights, self.biases)
        return tuple(list(group) for group in groups)

    def level_output_state_names(self) -> tuple[str, ...]:
        return tuple(f"c_{level + 1}" for level in range(self.n_levels))

    def draw_noise(self, seq_len: int, batch_size: int, device: th.device | str = "cpu") -> list[th.Tensor | None]:
        return [
            th.randn(seq_len, batch_size, size, device=device) if std * self.noise_multiplier > 0 else None
            for size, std in zip(self.level_sizes, self.noise_std)
        ]

    def forward(
        self,
        x: th.Tensor,
        state: RNNState,
        deterministic: bool = False,
        noise: Sequence[th.Tensor | None] | None = None,
        clamp: Mapping[int, tuple[th.Tensor, th.Tensor]] | None = None,
    ) -> tuple[tuple[th.Tensor, ...], RNNState]:
        """
        :param x: Observations, (seq_len, batch, input_dim).
        :param state: ``(c_1, u_1, ..., c_L, u_L)``, each (batch, size_l).
        :param deterministic: Switch the neuronal noise off.
        :param noise: Optional standard-normal draws, one (seq_len, batch, size_l) tensor (or None) per
            level, to make a pass reproducible; drawn fresh when not given.
        :param clamp: Levels (0 = lowest) held at a fixed ``(c, u)`` at every step instead of being
            computed, each tensor (batch, size_l) or (size_l,): the paper's clamping analysis.
        :return: Every level's output c, each (seq_len, batch, size_l), and the final state.
        """
        # Windows go through the kernels; a single step here stays in PyTorch (the glue around the
        # window kernel costs more than the step): acting has its own kernel (step_with_kernels)
        if clamp is None and x.shape[0] > 1 and not th.is_grad_enabled() and self._kernels_for(x):
            return self._forward_with_kernels(x, state, deterministic, noise)
        seq_len, batch_size = x.shape[:2]
        n_levels = self.n_levels
        c = list(state[0::2])
        u = list(state[1::2])
        clamp = {} if clamp is None else clamp
        for level, (clamp_c, clamp_u) in clamp.items():
            c[level] = clamp_c.expand(batch_size, -1)
            u[level] = clamp_u.expand(batch_size, -1)
        if self._parameter_lists is None:  # after a load or _apply that may have replaced Parameters
            self._parameter_lists = self._plain_parameter_lists()
        recurrent, bottom_up, top_down, biases = self._parameter_lists
        # Input projection of the whole window in one product: (seq_len, batch, size_1)
        input_drive = th.addmm(biases[0], x.reshape(seq_len * batch_size, -1), self.input_weight)
        input_drive = input_drive.view(seq_len, batch_size, -1)
        # Scaled noise per level, (seq_len, batch, size_l), or None where the level has none
        scaled_noise: list[th.Tensor | None] = [None] * n_levels
        for level, std in enumerate(self.noise_std):
            std = 0.0 if deterministic else std * self.noise_multiplier
            if std == 0.0:
                continue
            if noise is None:  # drawn here: scale in place
                draw = th.randn(seq_len, batch_size, self.level_sizes[level], device=x.device)
                scaled_noise[level] = draw.mul_(std)
            elif noise[level] is not None:
                scaled_noise[level] = noise[level] * std

        outputs: list[list[th.Tensor]] = [[] for _ in range(n_levels)]
        for t in range(seq_len):
            for level in range(n_levels):
                if level in clamp:
                    outputs[level].append(c[level])
                    continue
                bias = input_drive[t] if level == 0 else biases[level]
                # Later products accumulate in place (no copy of the partial sum; autograd-safe, as
                # addmm's backward keeps only its factors)
                drive = th.addmm(bias, c[level], recurrent[level])
                if level > 0:  # bottom-up: the level below, already at this step
                    drive.addmm_(c[level - 1], bottom_up[level - 1])
                if level < n_levels - 1:  # top-down: the level above, still at the previous step
                    drive.addmm_(c[level + 1], top_down[level])
                u[level] = th.lerp(u[level], drive, self._leaks[level])
                level_noise = scaled_noise[level]
                c[level] = th.tanh(u[level] if level_noise is None else u[level] + level_noise[t])
                outputs[level].append(c[level])
        new_state = tuple(tensor for level in range(n_levels) for tensor in (c[level], u[level]))
        if seq_len == 1:  # acting: a view instead of a copy
            return tuple(level_outputs[0].unsqueeze(0) for level_outputs in outputs), new_state
        return tuple(th.stack(level_outputs) for level_outputs in outputs), new_state


    @th.no_grad()
    def sequence_gradients(
        self, x: th.Tensor, state: RNNState, outputs: Sequence[th.Tensor], output_grads: Sequence[th.Tensor]
    ) -> list[th.Tensor]:
        """
        Backpropagation through time by hand, for several losses at once: the parameter gradients
        of K losses given each loss's gradient with respect to every level's outputs. One reverse
        sweep serves all K losses (their adjoints are stacked along the batch), and the weight
        gradients are summed over the window in one product per weight; this is much cheaper than
        K autograd backward passes through ~10 small ops per step. ``forward`` stays the reference:
        ``tests/test_fast_update.py`` checks both give the same gradients.

        :param x: The observations of the forward pass, (seq_len, batch, input_dim).
        :param state: Its initial state.
        :param outputs: Its outputs c per level, each (seq_len, batch, size_l), with the same noise.
        :param output_grads: Per level, dLoss_k/dc_l for each loss k: (K, seq_len, batch, size_l).
        :return: The gradients of the K losses, (K, *param.shape), for each parameter of
            ``self.parameters()`` in that order.
        """
        if self._kernels_for(x):
            return self._sequence_gradients_with_kernels(x, state, outputs, output_grads)
        seq_len, batch_size = x.shape[:2]
        n_losses = output_grads[0].shape[0]
        n_levels = self.n_levels
        leak = self._leaks
        sizes = self.level_sizes
        # Everything below is (seq_len, K * batch, size): the K losses side by side in the batch
        stacked = n_losses * batch_size
        tanh_slopes = [(1.0 - output**2).repeat(1, n_losses, 1) for output in outputs]
        # Our own copies: the sweep accumulates into them in place
        grads_in = [g.transpose(0, 1).reshape(seq_len, stacked, g.shape[-1]) for g in output_grads]
        grads_in = [
            mine.clone() if mine.untyped_storage().data_ptr() == g.untyped_storage().data_ptr() else mine
            for mine, g in zip(grads_in, output_grads)
        ]
        # Where the gradient of the drive of level l goes, scaled by the leak 1/tau_l
        to_own = [(leak[l] * self.recurrent_weights[l]).t() for l in range(n_levels)]
        to_below = [None] + [(leak[l] * self.bottom_up_weights[l - 1]).t() for l in range(1, n_levels)]
        to_above = [(leak[l] * self.top_down_weights[l]).t() for l in range(n_levels - 1)] + [None]

        pending = [grads_in[l][seq_len - 1] for l in range(n_levels)]  # dL/dc_l(t) gathered so far
        grad_u: list[th.Tensor | None] = [None] * n_levels
        grad_u_steps: list[list[th.Tensor]] = [[] for _ in range(n_levels)]
        for t in range(seq_len - 1, -1, -1):
            earlier = [grads_in[l][t - 1] for l in range(n_levels)] if t > 0 else None
            for l in range(n_levels - 1, -1, -1):  # the reverse of the forward order within a step
                grad_z = pending[l] * tanh_slopes[l][t]
                previous = grad_u[l]
                # u(t+1) = (1 - 1/tau) u(t) + drive / tau
                grad_u[l] = grad_z if previous is None else th.add(grad_z, previous, alpha=1.0 - leak[l])
                grad_u_steps[l].append(grad_u[l])
                if l > 0:  # bottom-up input c_{l-1}(t), same step: still to be processed
                    pending[l - 1].addmm_(grad_u[l], to_below[l])
                if earlier is not None:
                    earlier[l].addmm_(grad_u[l], to_own[l])
                    if l < n_levels - 1:  # top-down input c_{l+1}(t-1)
                        earlier[l + 1].addmm_(grad_u[l], to_above[l])
            if earlier is not None:
                pending = earlier

        # Weight gradients: each one product over all steps, (size_in, T * B) @ (K, T * B, size_out)
        def flat(tensor: th.Tensor) -> th.Tensor:
            return tensor.reshape(seq_len * batch_size, tensor.shape[-1])

        previous_outputs = [
            flat(th.cat([state[2 * l].unsqueeze(0), outputs[l][:-1]], dim=0)) for l in range(n_levels)
        ]
        grads: dict[str, th.Tensor] = {}
        for l in range(n_levels):
            # (seq_len, K * batch, size) in reverse time -> (K, seq_len * batch, size) in time order
            steps = th.stack(grad_u_steps[l][::-1]).view(seq_len, n_losses, batch_size, sizes[l])
            grad_drive = steps.transpose(0, 1).reshape(n_losses, seq_len * batch_size, sizes[l]) * leak[l]
            grads[f"recurrent_weights.{l}"] = th.matmul(previous_outputs[l].t(), grad_drive)
            grads[f"biases.{l}"] = grad_drive.sum(dim=1)
            if l > 0:
                grads[f"bottom_up_weights.{l - 1}"] = th.matmul(flat(outputs[l - 1]).t(), grad_drive)
            if l < n_levels - 1:
                grads[f"top_down_weights.{l}"] = th.matmul(previous_outputs[l + 1].t(), grad_drive)
            if l == 0:
                grads["input_weight"] = th.matmul(flat(x).t(), grad_drive)
        return [grads[name] for name, _ in self.named_parameters()]


    # ----- the compiled CPU path --------------------------------------------------------------------
    def _kernels_for(self, x: th.Tensor) -> bool:
        # is_cpu: a flag, where .device builds an object (this runs every acting step)
        if self.kernels is None:
            return x.is_cpu
        if self.kernels and not x.is_cpu:
            raise ValueError(f"cpu_kernels=True runs on the CPU only, got a tensor on {x.device}")
        return bool(self.kernels)

    def _kernel_theta(self) -> np.ndarray:
        """
        The kernels' packed parameter vector (``kernels.MTSRNNLayout``), as a numpy view of one flat
        tensor that the parameters themselves are views of: the optimisers, ``load_state_dict`` and
        Polyak updates change it in place, so it never needs packing. Rebuilt (and the parameters
        re-pointed into it) when a parameter's storage moved (``.double()``, ``.to()``, a copy) or
        a Parameter was replaced through ``load_state_dict`` or ``_apply``. (A Parameter assigned
        directly, ``core.input_weight = nn.Parameter(...)``, is not seen: load weights with
        ``load_state_dict``.) Not thread-safe: one policy acts and updates in one thread.
        """
        _match_blas_threads()
        layout = getattr(self, "_kernel_layout", None)
        if layout is None:
            from sb3_remaster.common.kernels import MTSRNNLayout

            layout = self._kernel_layout = MTSRNNLayout.from_core(self)
            self._kernel_leaks = np.array(self._leaks, dtype=np.float64)
        if getattr(self, "_kernel_params", None) is None:  # walking the ParameterLists each call is slow
            self._kernel_params = list(self.parameters())
        pointers = list(map(_data_ptr, self._kernel_params))  # every acting step: the leanest loop
        if pointers != getattr(self, "_kernel_pointers", None):
            params = dict(self.named_parameters())
            first = self.input_weight
            # A normal tensor even when first called while acting (under inference_mode): it becomes
            # the parameters' storage, which autograd must be able to use
            with th.inference_mode(False), th.no_grad():
                flat = th.empty(layout.n_params, dtype=first.dtype, device=first.device)
                for name, (offset, shape) in layout.slices.items():
                    view = flat[offset : offset + math.prod(shape)].view(shape)
                    view.copy_(params[name])
                    params[name].data = view
            self._kernel_flat, self._kernel_flat_array = flat, None
            self._kernel_pointers = [p.data_ptr() for p in self._kernel_params]
        array = self.__dict__.get("_kernel_flat_array")
        if array is None:  # kept: .numpy() per call costs ~1 us
            array = self._kernel_flat_array = self._kernel_flat.numpy()
        return array

    def _pack_levels(self, per_level: Sequence[th.Tensor | None], lead: tuple[int, ...], dtype: th.dtype) -> np.ndarray:
        """Per-level tensors (*lead, n_l) packed level after level, the kernels' layout (None: unread)."""
        parts = [
            th.empty(math.prod(lead) * size, dtype=dtype) if t is None else t.reshape(-1)
            for t, size in zip(per_level, self.level_sizes)
        ]
        return th.cat(parts).to(dtype).numpy()

    def _unpack_levels(self, flat: np.ndarray, lead: tuple[int, ...]) -> list[th.Tensor]:
        """The inverse of ``_pack_levels``: per-level views (*lead, n_l)."""
        count, start, views = math.prod(lead), 0, []
        for size in self.level_sizes:  # numpy slices, then from_numpy: cheaper than Tensor.split
            views.append(th.from_numpy(flat[start : start + count * size].reshape(*lead, size)))
            start += count * size
        return views

    def _forward_with_kernels(
        self, x: th.Tensor, state: RNNState, deterministic: bool, noise: Sequence[th.Tensor | None] | None
    ) -> tuple[tuple[th.Tensor, ...], RNNState]:
        from sb3_remaster.common.kernels import mtsrnn_forward_kernel

        theta = self._kernel_theta()
        layout, dtype = self._kernel_layout, self._kernel_flat.dtype
        seq_len, batch_size = x.shape[:2]
        x_np = x.detach().to(dtype).contiguous().numpy()
        c0 = self._pack_levels(state[0::2], (batch_size,), dtype)
        u0 = self._pack_levels(state[1::2], (batch_size,), dtype)
        # The noise drawn as the PyTorch path draws it (the same generator, in the same order)
        draws: list[th.Tensor | None] = [None] * self.n_levels
        scales = np.zeros(self.n_levels)
        for level, std in enumerate(self.noise_std):
            std = 0.0 if deterministic else std * self.noise_multiplier
            if std == 0.0 or (noise is not None and noise[level] is None):
                continue
            draws[level] = th.randn(seq_len, batch_size, self.level_sizes[level]) if noise is None else noise[level]
            scales[level] = std
        packed_noise = self._pack_levels(draws, (seq_len, batch_size), dtype) if scales.any() else theta[:0]
        out_c = np.empty(seq_len * batch_size * layout.state_size, theta.dtype)
        out_u = np.empty(batch_size * layout.state_size, theta.dtype)
        mtsrnn_forward_kernel(
            x_np, c0, u0, theta, layout.dims, self._kernel_leaks, packed_noise, scales, out_c, out_u, theta[:0], 0, 0, 0
        )
        outputs = self._unpack_levels(out_c, (seq_len, batch_size))
        final_u = self._unpack_levels(out_u, (batch_size,))
        new_state = tuple(tensor for level in range(self.n_levels) for tensor in (outputs[level][-1], final_u[level]))
        return tuple(outputs), new_state

    def _sequence_gradients_with_kernels(
        self, x: th.Tensor, state: RNNState, outputs: Sequence[th.Tensor], output_grads: Sequence[th.Tensor]
    ) -> list[th.Tensor]:
        from sb3_remaster.common.kernels import mtsrnn_backward_kernel, mtsrnn_window_store

        theta = self._kernel_theta()
        layout, dtype = self._kernel_layout, self._kernel_flat.dtype
        seq_len, batch_size = x.shape[:2]
        n_losses = output_grads[0].shape[0]
        store = np.empty(layout.store_size(seq_len, batch_size), theta.dtype)
        mtsrnn_window_store(
            x.detach().to(dtype).contiguous().numpy(),
            self._pack_levels(state[0::2], (batch_size,), dtype),
            self._pack_levels(outputs, (seq_len, batch_size), dtype),
            layout.dims,
            store,
        )
        # (K, T * B * N): each loss's row packed level after level
        packed_grads = th.cat([g.reshape(n_losses, -1) for g in output_grads], dim=1).to(dtype).numpy()
        grads = np.empty((n_losses, layout.n_params), theta.dtype)
        mtsrnn_backward_kernel(store, packed_grads, theta, layout.dims, self._kernel_leaks, grads, seq_len, batch_size)
        # The layout lists the parameters in the order of named_parameters()
        return [th.from_numpy(view) for view in layout.unpack(grads).values()]

    def step_with_kernels(
        self,
        x: np.ndarray,
        state: RNNState,
        episode_starts: np.ndarray | None,
        head_weight: th.Tensor,
        head_bias: th.Tensor,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, RNNState]:
        """
        Acting: one step of ``forward`` for a batch of envs and an action head on level 1's output,
        ``tanh(c_1 @ head_weight.T + head_bias)``, in one call of ``kernels.mtsrnn_step_kernel``. The
        neuronal noise is drawn as ``forward`` draws it (torch's generator, ``th.randn(1, batch,
        size_l)`` level after level for the levels with noise), so both paths use the same stream.

        :param x: Observations (batch, input_dim), numpy.
        :param state: ``(c_1, u_1, ..., c_L, u_L)``, each (batch, size_l) on the CPU; left unchanged.
        :param episode_starts: (batch,) bool, True where the state is zeroed before the step; None: none.
        :param head_weight: (A, size_1), ``nn.Linear`` layout. :param head_bias: (A,).
        :param deterministic: Switch the neuronal noise off.
        :return: The action means (batch, A), numpy in the parameters' dtype, and the new state: a
            sequence of tensors, made on first access, views of one array allocated by this call
            (never reused by a later one); passed back as ``state``, the next step starts from it
            with one copy.
        """
        theta = self._kernel_theta()
        batch_size = x.shape[0]
        cache = self.__dict__.get("_kernel_step_cache")
        if cache is None:  # the import here: one per step would cost ~1 us
            from sb3_remaster.common.kernels import mtsrnn_step_kernel

            cache = self._kernel_step_cache = {"kernel": mtsrnn_step_kernel}
        key = (batch_size, theta.dtype)
        buffers = cache.get(key)
        if buffers is None:
            buffers = cache[key] = self._kernel_step_buffers(batch_size, self._kernel_flat.dtype)
        slices, total, noise, noise_views, no_starts = buffers
        multiplier = 0.0 if deterministic else self.noise_multiplier
        noise_key = (multiplier, self.noise_std)
        scales_key, scales, noisy_levels = cache.get("scales", (None, None, None))
        if noise_key != scales_key:  # the multiplier changes once per episode
            scales = np.array([std * multiplier for std in self.noise_std])
            noisy_levels = [level for level, std in enumerate(self.noise_std) if std * multiplier != 0.0]
            cache["scales"] = (noise_key, scales, noisy_levels)
        # The noise first, as forward draws it before the step (th.randn fills by normal_: the same draws)
        for level in noisy_levels:
            noise_views[level].normal_()
        packed_noise = noise if noisy_levels else theta[:0]
        # The new state: the old one copied into a fresh array (c_1 ... c_L, then u_1 ... u_L), which the
        # kernel zeroes at the episode starts and steps in place. One copy when the state is one this
        # method returned (acting's case), whose tensors are views of one such array
        layout_key = (key, self.level_sizes)
        if type(state) is _StepState and state.packed[0] == layout_key:
            new = state.packed[1].copy()
        else:
            new = np.empty(2 * total, theta.dtype)
            for (start, stop, _), tensor in zip(slices, state):
                new[start:stop] = tensor.numpy().reshape(-1)
        # numpy views of the head's parameters (updated in place), refreshed when their storage moves; the
        # views keep the old storage alive, so a new one cannot reuse its address
        pointers = (head_weight.data_ptr(), head_bias.data_ptr())
        head = cache.get("head")
        if head is None or head[0] is not head_weight or head[1] is not head_bias or head[2] != pointers:
            arrays = (head_weight.detach().numpy(), head_bias.detach().numpy())
            head = cache["head"] = (head_weight, head_bias, pointers, *arrays)
        means = np.empty((batch_size, head[3].shape[0]), theta.dtype)
        cache["kernel"](
            np.ascontiguousarray(x.reshape(batch_size, -1), dtype=theta.dtype),
            no_starts if episode_starts is None else np.ascontiguousarray(episode_starts, dtype=np.bool_),
            new[:total],
            new[total:],
            theta,
            self._kernel_layout.dims,
            self._kernel_leaks,
            packed_noise,
            scales,
            head[3],
            head[4],
            means,
        )
        arrays = [new[start:stop].reshape(batch_size, size) for start, stop, size in slices]
        return means, _StepState((layout_key, new), arrays)

    def __getstate__(self) -> dict:
        # Not step_with_kernels' cache nor the parameters' numpy view: their numpy arrays and tensors
        # share memory, which copies would split
        state = super().__getstate__()
        state.pop("_kernel_step_cache", None)
        state.pop("_kernel_flat_array", None)
        return state

    def _forget_kernel_parameters(self) -> None:
        # The Parameter objects may be replaced (load_state_dict(assign=True), .to() with
        # torch.__future__'s overwrite_module_params_on_conversion): look them up again
        self._kernel_params = None
        self._kernel_pointers = None
        self._parameter_lists = None

    def _apply(self, fn, recurse=True):  # type: ignore[override]
        self._forget_kernel_parameters()
        return super()._apply(fn, recurse)

    def _load_from_state_dict(self, *args, **kwargs) -> None:  # type: ignore[override]
        self._forget_kernel_parameters()
        super()._load_from_state_dict(*args, **kwargs)

    def _kernel_step_buffers(self, batch_size: int, dtype: th.dtype) -> tuple:
        """``step_with_kernels``' fixed buffers for one batch size: the state's (start, stop, size) in the
        packed state array, in state order, its c block's size, the noise buffer (level-major, read by
        the kernel only; numpy) with its per-level (1, batch, size_l) tensor views, which torch's
        generator fills, and an empty episode-starts array."""
        total = batch_size * sum(self.level_sizes)
        slices = []
        for level, size in enumerate(self.level_sizes):
            start, stop = batch_size * sum(self.level_sizes[:level]), batch_size * sum(self.level_sizes[: level + 1])
            slices += [(start, stop, size), (total + start, total + stop, size)]  # c_l, u_l
        with th.inference_mode(False):  # normal tensors: written to inside and outside inference mode
            noise = th.zeros(total, dtype=dtype)
            views = [noise[start:stop].view(1, batch_size, size) for start, stop, size in slices[::2]]
        return slices, total, noise.numpy(), views, np.zeros(0, dtype=np.bool_)


class LSTMCore(RecurrentCore):
    """
    Single-layer LSTM baseline (spec 2.2): the state is ``(h, c)``, the only level's output is ``h``.
    It has no neuronal noise. Initialised like TF1's ``BasicLSTMCell``: Glorot-uniform kernel, zero
    bias, forget-gate bias +1.

    :param input_dim: Size of the (flattened) observation.
    :param hidden_size: Units of the LSTM (paper: 75).
    :param timescale: Only sets the discount, gamma = 1 - K / timescale. The default sqrt(2 * 8) = 4
        is the geometric mean of the MTSRNN's timescales and gives the original's gamma of 0.96.
    """

    #: Run the no-grad passes over windows (the replay passes) and ``sequence_gradients`` through the
    #: compiled CPU kernels (``kernels.lstm_forward_kernel``, ``kernels.lstm_backward_kernel``), by
    #: the rule of ``MTSRNN.kernels``: None (default) on a CPU device, True always (an error off the
    #: CPU), False never (``nn.LSTM`` and autograd throughout, the reference; CUDA). Acting (one
    #: step, ``step_with_kernels``) runs the same forward kernel. The policy sets it (``cpu_kernels``).
    kernels: bool | None = None
    noise_free = True
    has_step_kernel = True

    def __init__(self, input_dim: int, hidden_size: int = 75, timescale: float = 4.0) -> None:
        super().__init__()
        if hidden_size < 1:
            raise ValueError(f"level_sizes for rnn_type='lstm' must be one positive size, got {hidden_size}")
        if not timescale >= 1.0:
            raise ValueError(f"timescales must all be >= 1, got {timescale}")
        self.level_sizes = (int(hidden_size),)
        self.timescales = (float(timescale),)
        self.state_sizes = (int(hidden_size), int(hidden_size))
        self.state_names = ("h", "c")
        self.lstm = nn.LSTM(input_dim, hidden_size)
        # PyTorch gate order is (input, forget, cell, output); TF1 initialises the joint kernel
        # [(input + hidden) x 4 hidden] Glorot-uniform.
        limit = math.sqrt(6.0 / (input_dim + hidden_size + 4 * hidden_size))
        with th.no_grad():
            nn.init.uniform_(self.lstm.weight_ih_l0, -limit, limit)
            nn.init.uniform_(self.lstm.weight_hh_l0, -limit, limit)
            self.lstm.bias_ih_l0.zero_()
            self.lstm.bias_hh_l0.zero_()
            self.lstm.bias_hh_l0[hidden_size : 2 * hidden_size] = 1.0
        # TF's cell has one bias vector; PyTorch's second one stays at zero, so that RMSProp does not
        # step the bias twice (26,628 trainable parameters, as the original)
        self.lstm.bias_ih_l0.requires_grad_(False)

    def level_output_state_names(self) -> tuple[str, ...]:
        return ("h",)

    def forward(
        self,
        x: th.Tensor,
        state: RNNState,
        deterministic: bool = False,
        noise: Sequence[th.Tensor | None] | None = None,
    ) -> tuple[tuple[th.Tensor, ...], RNNState]:
        """
        :param x: Observations, (seq_len, batch, input_dim).
        :param state: ``(h, c)``, each (batch, hidden_size).
        :param deterministic: Ignored (the LSTM has no neuronal noise).
        :param noise: Ignored.
        :return: ``(h for every step,)`` with shape (seq_len, batch, hidden_size), and the final ``(h, c)``.
        """
        # Windows without gradient through the kernel; a single step (acting) stays in PyTorch
        if x.shape[0] > 1 and not th.is_grad_enabled() and self._kernels_for(x):
            return self._forward_with_kernels(x, state)
        h, c = state
        # nn.LSTM wants (n_layers, batch, hidden) states
        output, (h_n, c_n) = self.lstm(x, (h.unsqueeze(0).contiguous(), c.unsqueeze(0).contiguous()))
        return (output,), (h_n.squeeze(0), c_n.squeeze(0))

    @property
    def has_sequence_gradients(self) -> bool:  # type: ignore[override]
        """The LSTM's hand-written backward is the CPU kernel: there only where the kernels run."""
        return self._kernels_for(self.lstm.weight_hh_l0)

    @th.no_grad()
    def sequence_gradients(
        self, x: th.Tensor, state: RNNState, outputs: Sequence[th.Tensor], output_grads: Sequence[th.Tensor]
    ) -> list[th.Tensor]:
        """
        Backpropagation through time by hand for K losses at once (``kernels.lstm_backward_kernel``;
        only where the kernels run: ``has_sequence_gradients``). The backward needs the forward's
        cell states and gates: when ``outputs[0]`` is a view of the last kernel forward's output (a
        block of the replay passes, as ``ReMASTERPolicy.replay(..., with_training_pass=True)`` gives
        it) they are taken from that forward, otherwise the forward runs again. autograd through
        ``forward`` stays the reference (``tests/test_fast_update.py``).

        :param x: The observations of the forward pass, (seq_len, batch, input_dim).
        :param state: Its initial state ``(h, c)``.
        :param outputs: ``(h,)`` of that pass, (seq_len, batch, hidden_size).
        :param output_grads: ``(dLoss_k/dh,)``: (K, seq_len, batch, hidden_size).
        :return: The gradients of the K losses, (K, *param.shape), for each parameter of
            ``self.parameters()`` in that order (``bias_ih_l0``'s equals ``bias_hh_l0``'s).
        """
        if not self._kernels_for(x):
            raise NotImplementedError("LSTMCore's hand-written backward runs on the CPU kernels only; use autograd")
        from sb3_remaster.common.kernels import lstm_backward_kernel

        _match_blas_threads()
        w_ih, w_hh, _ = weights = self._kernel_weights()
        dtype = self.lstm.weight_hh_l0.dtype
        x_np, h0, c0 = (tensor.detach().to(dtype).contiguous().numpy() for tensor in (x, *state))
        found = self._last_forward_arrays(outputs[0])
        if found is None:  # not from the last kernel forward: run it again
            found = self._run_forward_kernel(x_np, h0, c0, weights)
        out_h, out_c, gates = found
        grads_h = output_grads[0].detach().to(dtype).contiguous().numpy()
        n_losses = grads_h.shape[0]
        hidden, input_dim = w_hh.shape[1], w_ih.shape[1]
        grad_ih = np.empty((n_losses, 4 * hidden, input_dim), w_hh.dtype)
        grad_hh = np.empty((n_losses, 4 * hidden, hidden), w_hh.dtype)
        grad_bias = np.empty((n_losses, 4 * hidden), w_hh.dtype)
        lstm_backward_kernel(x_np, h0, c0, out_h, out_c, gates, grads_h, w_hh, grad_ih, grad_hh, grad_bias)
        bias_grad = th.from_numpy(grad_bias)
        # Order of parameters(): weight_ih, weight_hh, bias_ih (its own copy: never one tensor for two
        # parameters' .grad, which clipping scales in place), bias_hh
        return [th.from_numpy(grad_ih), th.from_numpy(grad_hh), bias_grad.clone(), bias_grad]

    # ----- the compiled CPU path --------------------------------------------------------------------
    def _kernels_for(self, x: th.Tensor) -> bool:
        if self.kernels is None:
            return x.device.type == "cpu"
        if self.kernels and x.device.type != "cpu":
            raise ValueError(f"cpu_kernels=True runs on the CPU only, got a tensor on {x.device}")
        return bool(self.kernels)

    def _kernel_weights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """numpy views of weight_ih (4H, D) and weight_hh (4H, H), and the one bias bias_ih + bias_hh
        (4H,): read on every call, so nothing follows the parameters (no packed copy to keep)."""
        lstm = self.lstm
        with th.no_grad():
            bias = lstm.bias_ih_l0 + lstm.bias_hh_l0
        return tuple(np.ascontiguousarray(t.detach().numpy()) for t in (lstm.weight_ih_l0, lstm.weight_hh_l0, bias))

    def _run_forward_kernel(
        self, x: np.ndarray, h0: np.ndarray, c0: np.ndarray, weights: tuple[np.ndarray, ...]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from sb3_remaster.common.kernels import lstm_forward_kernel

        seq_len, batch_size = x.shape[:2]
        hidden = weights[1].shape[1]
        out_h = np.empty((seq_len, batch_size, hidden), x.dtype)
        out_c = np.empty_like(out_h)
        gates = np.empty((4, seq_len, batch_size, hidden), x.dtype)
        lstm_forward_kernel(x, h0, c0, *weights, out_h, out_c, gates)
        return out_h, out_c, gates

    def _forward_with_kernels(self, x: th.Tensor, state: RNNState) -> tuple[tuple[th.Tensor, ...], RNNState]:
        _match_blas_threads()
        dtype = self.lstm.weight_hh_l0.dtype
        x_np, h0, c0 = (tensor.detach().to(dtype).contiguous().numpy() for tensor in (x, *state))
        out_h, out_c, gates = arrays = self._run_forward_kernel(x_np, h0, c0, self._kernel_weights())
        h_seq, c_seq = th.from_numpy(out_h), th.from_numpy(out_c)
        # Kept for sequence_gradients on a block of this pass (the replay's training block)
        self._kernel_last_forward = (h_seq.dtype, *arrays)
        return (h_seq,), (h_seq[-1], c_seq[-1])

    def _last_forward_arrays(self, output: th.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """h, c and the gates of the block of the last kernel forward that ``output`` is a view of
        (some steps of some columns of its h), C-contiguous; None where it is no such view."""
        last = self.__dict__.get("_kernel_last_forward")
        if last is None or output.device.type != "cpu" or output.dim() != 3:
            return None
        dtype, out_h, out_c, gates = last
        if output.dtype != dtype or output.untyped_storage().data_ptr() != out_h.ctypes.data:
            return None
        n_steps, n_columns, hidden = out_h.shape
        seq_len, batch_size, size = output.shape
        if size != hidden or output.stride() != (n_columns * hidden, hidden, 1):
            return None
        first_step, rest = divmod(output.storage_offset(), n_columns * hidden)
        first_column, remainder = divmod(rest, hidden)
        if remainder or first_step + seq_len > n_steps or first_column + batch_size > n_columns:
            return None
        block = (slice(first_step, first_step + seq_len), slice(first_column, first_column + batch_size))
        return tuple(np.ascontiguousarray(a) for a in (out_h[block], out_c[block], gates[(slice(None), *block)]))

    def step_with_kernels(
        self,
        x: np.ndarray,
        state: RNNState,
        episode_starts: np.ndarray | None,
        head_weight: th.Tensor,
        head_bias: th.Tensor,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, RNNState]:
        """
        Acting: one step of ``forward`` for a batch of envs (``kernels.lstm_forward_kernel`` over a
        window of one step) and an action head on ``h``, ``tanh(h @ head_weight.T + head_bias)``.

        :param x: Observations (batch, input_dim), numpy.
        :param state: ``(h, c)``, each (batch, hidden_size) on the CPU; left unchanged.
        :param episode_starts: (batch,) bool, True where the state is zeroed before the step; None: none.
        :param head_weight: (A, hidden_size), ``nn.Linear`` layout. :param head_bias: (A,).
        :param deterministic: Ignored (the LSTM has no neuronal noise).
        :return: The action means (batch, A), numpy in the parameters' dtype, and the new ``(h, c)``.
        """
        lstm = self.lstm
        # numpy views of the parameters (updated in place by the optimisers); read again when a
        # storage moves. The bias sum changes with every update, so it is taken per step
        params = (lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0, head_weight, head_bias)
        pointers = tuple(param.data_ptr() for param in params)
        views = self.__dict__.get("_kernel_step_views")
        if views is None or views[0] != pointers:
            views = self._kernel_step_views = (pointers, tuple(param.detach().numpy() for param in params))
        w_ih, w_hh, b_ih, b_hh, head_w, head_b = views[1]
        dtype = w_hh.dtype
        h0, c0 = (np.array(tensor.numpy(), dtype=dtype, order="C") for tensor in state)  # copies
        if episode_starts is not None and episode_starts.any():
            h0[episode_starts] = 0.0
            c0[episode_starts] = 0.0
        batch_size = h0.shape[0]
        x_np = np.ascontiguousarray(x.reshape(1, batch_size, -1), dtype=dtype)
        out_h, out_c, _ = self._run_forward_kernel(x_np, h0, c0, (w_ih, w_hh, b_ih + b_hh))
        means = np.tanh(out_h[0] @ head_w.T + head_b)
        return means, (th.from_numpy(out_h[0]), th.from_numpy(out_c[0]))

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        state.pop("_kernel_last_forward", None)  # a cache (and large)
        state.pop("_kernel_step_views", None)  # numpy views of the parameters: a copy would split them
        return state

    def _apply(self, fn, recurse=True):  # type: ignore[override]
        self.__dict__.pop("_kernel_last_forward", None)
        self.__dict__.pop("_kernel_step_views", None)
        return super()._apply(fn, recurse)
