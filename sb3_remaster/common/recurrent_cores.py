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
  recurrence in PyTorch, where the core has one (the policy uses it instead of autograd).

A core is plain PyTorch. Where its computations run (PyTorch, or compiled CPU kernels) is its
backend's business (``sb3_remaster.common.backends``), which the policy chooses once.
"""

import math
from collections.abc import Mapping, Sequence

import torch as th
from torch import nn

from sb3_remaster.common.type_aliases import RNNState


def parameters_replaced_after_load(module: nn.Module, incompatible_keys: object) -> None:
    """A ``load_state_dict`` post hook (a function, so that the module still pickles): the
    Parameters may be new objects (``assign=True``), so what follows them is made again."""
    getattr(module, "_parameters_replaced")()  # noqa: B009  (nn.Module's attributes type as tensors)


class RecurrentCore(nn.Module):
    """Base class of the recurrent cores: holds the shared interface and the zero initial state."""

    level_sizes: tuple[int, ...]
    timescales: tuple[float, ...]
    state_sizes: tuple[int, ...]
    #: Name of each state tensor: ``("c_1", "u_1", ..., "c_L", "u_L")`` or ``("h", "c")``.
    state_names: tuple[str, ...]
    #: Whether ``sequence_gradients`` is implemented (a backward by hand instead of autograd).
    has_sequence_gradients: bool = False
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

    def level_output_state_names(self) -> tuple[str, ...]:
        """Per level, the name of the state tensor that is the level's output (c_l, or h)."""
        raise NotImplementedError

    def level_parameter_names(self, level: int) -> tuple[str, ...]:
        """
        The names (of ``named_parameters()``) of the parameters that belong to one level: its input
        from below, its recurrence and its bias; not the connections from the level above.

        :param level: 0 for the lowest level.
        """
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
    Multiple-timescale stochastic RNN (paper Section 2, as the authors' code implements it).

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
        # step's arithmetic (made again after _apply or a load, which may replace them)
        self._parameter_lists = self._plain_parameter_lists()
        self.register_load_state_dict_post_hook(parameters_replaced_after_load)

        # Initialisation of the authors' code: truncated normal inputs, small uniform rest.
        nn.init.trunc_normal_(self.input_weight, std=input_weight_std, a=-2 * input_weight_std, b=2 * input_weight_std)
        for weight in (*self.recurrent_weights, *self.bottom_up_weights, *self.top_down_weights):
            nn.init.uniform_(weight, -weight_init_range, weight_init_range)

    def _plain_parameter_lists(self) -> tuple[list[nn.Parameter], ...]:
        groups = (self.recurrent_weights, self.bottom_up_weights, self.top_down_weights, self.biases)
        return tuple(list(group) for group in groups)

    def level_output_state_names(self) -> tuple[str, ...]:
        return tuple(f"c_{level + 1}" for level in range(self.n_levels))

    def level_parameter_names(self, level: int) -> tuple[str, ...]:
        if not 0 <= level < self.n_levels:
            raise ValueError(f"level must be in 0..{self.n_levels - 1}, got {level}")
        below = "input_weight" if level == 0 else f"bottom_up_weights.{level - 1}"
        return (below, f"recurrent_weights.{level}", f"biases.{level}")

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
        seq_len, batch_size = x.shape[:2]
        n_levels = self.n_levels
        c = list(state[0::2])
        u = list(state[1::2])
        clamp = {} if clamp is None else clamp
        for level, (clamp_c, clamp_u) in clamp.items():
            c[level] = clamp_c.expand(batch_size, -1)
            u[level] = clamp_u.expand(batch_size, -1)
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
            elif (given := noise[level]) is not None:
                scaled_noise[level] = given * std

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
        # (index 0 of to_below and the top level's to_above are never read)
        to_below = [to_own[0]] + [(leak[l] * self.bottom_up_weights[l - 1]).t() for l in range(1, n_levels)]
        to_above = [(leak[l] * self.top_down_weights[l]).t() for l in range(n_levels - 1)] + [to_own[-1]]

        pending = [grads_in[l][seq_len - 1] for l in range(n_levels)]  # dL/dc_l(t) gathered so far
        grad_u: list[th.Tensor | None] = [None] * n_levels
        grad_u_steps: list[list[th.Tensor]] = [[] for _ in range(n_levels)]
        for t in range(seq_len - 1, -1, -1):
            earlier = [grads_in[l][t - 1] for l in range(n_levels)] if t > 0 else None
            for l in range(n_levels - 1, -1, -1):  # the reverse of the forward order within a step
                grad_z = pending[l] * tanh_slopes[l][t]
                previous = grad_u[l]
                # u(t+1) = (1 - 1/tau) u(t) + drive / tau
                step = grad_z if previous is None else th.add(grad_z, previous, alpha=1.0 - leak[l])
                grad_u[l] = step
                grad_u_steps[l].append(step)
                if l > 0:  # bottom-up input c_{l-1}(t), same step: still to be processed
                    pending[l - 1].addmm_(step, to_below[l])
                if earlier is not None:
                    earlier[l].addmm_(step, to_own[l])
                    if l < n_levels - 1:  # top-down input c_{l+1}(t-1)
                        earlier[l + 1].addmm_(step, to_above[l])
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


    def _parameters_replaced(self) -> None:
        self._parameter_lists = self._plain_parameter_lists()

    def _apply(self, fn, recurse=True):  # type: ignore[override]
        result = super()._apply(fn, recurse)
        self._parameters_replaced()  # the Parameters may have been replaced
        return result



class LSTMCore(RecurrentCore):
    """
    Single-layer LSTM baseline (the authors' code's baseline): the state is ``(h, c)``, the only level's
    output is ``h``.
    It has no neuronal noise. Initialised like TF1's ``BasicLSTMCell``: Glorot-uniform kernel, zero
    bias, forget-gate bias +1.

    :param input_dim: Size of the (flattened) observation.
    :param hidden_size: Units of the LSTM (paper: 75).
    :param timescale: Only sets the discount, gamma = 1 - K / timescale. The default sqrt(2 * 8) = 4
        is the geometric mean of the MTSRNN's timescales and gives the original's gamma of 0.96.
    """

    noise_free = True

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
        weight_ih, weight_hh, bias_ih, bias_hh = self.lstm.all_weights[0]  # (nn.LSTM names them at run time)
        with th.no_grad():
            nn.init.uniform_(weight_ih, -limit, limit)
            nn.init.uniform_(weight_hh, -limit, limit)
            bias_ih.zero_()
            bias_hh.zero_()
            bias_hh[hidden_size : 2 * hidden_size] = 1.0
        # TF's cell has one bias vector; PyTorch's second one stays at zero, so that RMSProp does not
        # step the bias twice (26,628 trainable parameters, as the original)
        bias_ih.requires_grad_(False)

    def level_output_state_names(self) -> tuple[str, ...]:
        return ("h",)

    def level_parameter_names(self, level: int) -> tuple[str, ...]:
        if level != 0:
            raise ValueError(f"the LSTM has one level (0), got {level}")
        return tuple(name for name, _ in self.named_parameters())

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
        h, c = state
        # nn.LSTM wants (n_layers, batch, hidden) states
        output, (h_n, c_n) = self.lstm(x, (h.unsqueeze(0).contiguous(), c.unsqueeze(0).contiguous()))
        return (output,), (h_n.squeeze(0), c_n.squeeze(0))
