"""The ReMASTER policy: a recurrent core, a value head per level and a Gaussian policy head."""

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_remaster.common.backends import CoreBackend, WindowPass, make_backend
from sb3_remaster.common.fused_update import FusedUpdate, fused_update_unavailable
from sb3_remaster.common.optim import RMSpropTF
from sb3_remaster.common.recurrent_cores import MTSRNN, LSTMCore, RecurrentCore, parameters_replaced_after_load
from sb3_remaster.common.type_aliases import ReplayOutputs, RNNState

RNN_TYPES = ("mtsrnn", "lstm")


class ReMASTERPolicy(BasePolicy):
    """
    Recurrent actor-critic of ReMASTER. A recurrent core (the MTSRNN, or an LSTM for the baseline)
    feeds a linear value head on every level and the Gaussian policy mean ``tanh(W c_1 + b)`` on
    the lowest level. The action std is not learned: it is the algorithm's annealed exploration
    scale (``action_std``).

    Two optimisers, both over **all** parameters as in the authors' code: the critic
    loss trains the core and the value heads, the actor loss the core and the policy head; each
    keeps its own RMSProp statistics.

    :param observation_space: Observation space (a ``Box``; flattened before the core).
    :param action_space: Action space (a ``Box``).
    :param lr_schedule: Learning-rate schedule; the algorithm sets each optimiser's rate before a step.
    :param rnn_type: ``"mtsrnn"`` (the paper's network) or ``"lstm"`` (the baseline).
    :param level_sizes: Units per level, lowest first. Default (100, 50) for the MTSRNN and (75,)
        for the LSTM, which has exactly one level.
    :param timescales: tau per level, each >= 1. Default (2, 8); for the LSTM (4,), which only sets
        its discount (1 - 0.16 / 4 = 0.96, as the original).
    :param noise_std: Neuronal noise std inside tanh, one value or one per level, before annealing
        (default 0.2; 0 switches a level's noise off). The LSTM has none (default 0; anything else
        is an error).
    :param optimizer_class: Optimiser of both losses. Default: ``RMSpropTF``, TF1's RMSProp (mean
        square starts at 1) on PyTorch's multi-tensor kernels.
    :param optimizer_kwargs: Extra arguments of the optimiser. Default ``alpha=0.99, eps=1e-10``.
    :param fast_backward: Differentiate the recurrence by hand in updates where the backend can
        (``CoreBackend.has_sequence_gradients``: the MTSRNN on either backend, the LSTM on the CPU
        kernels; the same gradients as autograd, faster); False uses autograd through the core.
    :param cpu_kernels: The core's backend (``sb3_remaster.common.backends.make_backend``): its
        replay passes, hand-written backward and acting step on compiled CPU kernels (numba,
        ``sb3_remaster.common.kernels``; compiled on first use and cached on disk) or in PyTorch.
        None (default): the kernels whenever the policy is on the CPU; True: always (an error off
        the CPU); False: PyTorch throughout (the reference, and the path on CUDA).
    :param normalize_images: Unused (observations are vectors); kept for SB3's ``BasePolicy.load``.
    """

    core: RecurrentCore

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        rnn_type: str = "mtsrnn",
        level_sizes: Sequence[int] | None = None,
        timescales: Sequence[float] | None = None,
        noise_std: float | Sequence[float] | None = None,
        optimizer_class: type[th.optim.Optimizer] = RMSpropTF,
        optimizer_kwargs: dict[str, Any] | None = None,
        fast_backward: bool = True,
        cpu_kernels: bool | None = None,
        normalize_images: bool = True,
    ) -> None:
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(f"ReMASTERPolicy needs a Box observation_space, got {observation_space}")
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"ReMASTERPolicy needs a Box action_space, got {action_space}")
        if rnn_type not in RNN_TYPES:
            raise ValueError(f"rnn_type must be one of {RNN_TYPES}, got {rnn_type!r}")
        if optimizer_kwargs is None:
            optimizer_kwargs = dict(alpha=0.99, eps=1e-10)
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
            squash_output=True,  # the mean is tanh-bounded: predict() rescales it to the action bounds
        )
        self.rnn_type = rnn_type
        self.level_sizes = level_sizes
        self.timescales = timescales
        self.noise_std = noise_std
        self.lr_schedule = lr_schedule
        if not isinstance(fast_backward, (bool, np.bool_)):  # a string such as "no" would count as True
            raise ValueError(f"fast_backward must be True or False, got {fast_backward!r}")
        self.fast_backward = bool(fast_backward)
        self.cpu_kernels = cpu_kernels
        #: Std of the Gaussian exploration in stochastic ``predict``; the algorithm keeps it on schedule.
        self.action_std = 0.0
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        input_dim = int(np.prod(self.observation_space.shape or ()))  # Box spaces (checked in __init__)
        action_dim = int(np.prod(self.action_space.shape or ()))
        if self.rnn_type == "mtsrnn":
            self.core = MTSRNN(
                input_dim,
                level_sizes=(100, 50) if self.level_sizes is None else self.level_sizes,
                timescales=(2.0, 8.0) if self.timescales is None else self.timescales,
                noise_std=0.2 if self.noise_std is None else self.noise_std,
            )
        else:
            sizes = (75,) if self.level_sizes is None else tuple(self.level_sizes)
            taus = (4.0,) if self.timescales is None else tuple(self.timescales)
            if len(sizes) != 1 or len(taus) != 1:
                raise ValueError(
                    f"rnn_type='lstm' has one level: level_sizes and timescales need one entry, got {sizes}, {taus}"
                )
            if self.noise_std not in (None, 0, 0.0, (0.0,), [0.0]):
                raise ValueError(f"rnn_type='lstm' has no neuronal noise: noise_std must be 0, got {self.noise_std}")
            self.core = LSTMCore(input_dim, hidden_size=sizes[0], timescale=taus[0])
        self.value_heads = nn.ModuleList(nn.Linear(size, 1) for size in self.core.level_sizes)
        self.action_head = nn.Linear(self.core.level_sizes[0], action_dim)
        with th.no_grad():
            for head in (*self.value_heads, self.action_head):
                if self.rnn_type == "mtsrnn":  # U(+-0.05) in the authors' code, zeros for its LSTM
                    nn.init.uniform_(head.weight, -0.05, 0.05)
                    nn.init.uniform_(head.bias, -0.05, 0.05)
                else:
                    head.weight.zero_()
                    head.bias.zero_()
        optimizer_class: Any = self.optimizer_class  # any torch optimiser, with a learning rate
        self.critic_optimizer = optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
        self.actor_optimizer = optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
        #: Where the core's computations run, chosen here and on every move (``_apply``)
        self.backend: CoreBackend = make_backend(self.core, self.action_head.weight.device, self.cpu_kernels)
        self._parameter_list_cache = self._make_parameter_list()
        self.register_load_state_dict_post_hook(parameters_replaced_after_load)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            lr_schedule=self.lr_schedule,
            rnn_type=self.rnn_type,
            level_sizes=self.level_sizes,
            timescales=self.timescales,
            noise_std=self.noise_std,
            fast_backward=self.fast_backward,
            cpu_kernels=self.cpu_kernels,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    @property
    def state_sizes(self) -> tuple[int, ...]:
        return self.core.state_sizes

    def initial_state(self, batch_size: int) -> RNNState:
        """The zero state of every episode start, each tensor (batch_size, size_i)."""
        return self.core.initial_state(batch_size, self.device)

    def forward_sequence(
        self,
        observations: th.Tensor,
        state: RNNState,
        deterministic: bool = False,
        noise: Sequence[th.Tensor | None] | None = None,
        **core_kwargs: Any,
    ) -> tuple[th.Tensor, th.Tensor, RNNState]:
        """
        Run a window through the network.

        :param observations: (seq_len, batch, *obs_shape)
        :param state: Initial state, each tensor (batch, size_i).
        :param deterministic: Switch the neuronal noise off.
        :param noise: Optional standard-normal neuronal noise per level (see ``MTSRNN.forward``).
        :param core_kwargs: Passed to the core, e.g. ``clamp`` for the MTSRNN.
        :return: values (n_levels, seq_len, batch), action means (seq_len, batch, action_dim) in
            [-1, 1], and the final state.
        """
        level_outputs, final_state = self.core(
            self.flatten_observations(observations), state, deterministic=deterministic, noise=noise, **core_kwargs
        )
        values, means = self.heads(level_outputs)
        return values, means, final_state

    def flatten_observations(self, observations: th.Tensor) -> th.Tensor:
        """(seq_len, batch, *obs_shape) -> (seq_len, batch, obs_dim), in the parameters' dtype."""
        seq_len, batch_size = observations.shape[:2]
        return observations.reshape(seq_len, batch_size, -1).to(self.action_head.weight.dtype)

    def heads(self, level_outputs: Sequence[th.Tensor]) -> tuple[th.Tensor, th.Tensor]:
        """
        The value heads and the policy head on the core's outputs.

        :param level_outputs: Per level, (seq_len, batch, size_l).
        :return: Values (n_levels, seq_len, batch) and action means (seq_len, batch, action_dim) in [-1, 1].
        """
        values = th.stack([head(output).squeeze(-1) for head, output in zip(self.value_heads, level_outputs)])
        return values, th.tanh(self.action_head(level_outputs[0]))

    @th.no_grad()
    def replay(
        self,
        observations: th.Tensor,
        next_observations: th.Tensor,
        initial_states: RNNState,
        noise: Sequence[th.Tensor | None] | None = None,
        with_training_pass: bool = False,
        next_start_states: RNNState | None = None,
        next_start_stored: th.Tensor | None = None,
    ) -> ReplayOutputs:
        """
        The no-grad passes of an update over a batch of windows, as one pass of the core over
        L + 1 steps from each window's initial state, in column blocks of n_seq, each block with its
        own neuronal noise: pass A over the window's observations (then its last next observation)
        gives V(s_t) and the means; pass B over its first observation and then the next
        observations gives V(s_t+1). The original's pass B is the same only for windows at an
        episode start shorter than L (both start from zeros); on every other window, the full-length
        ones at an episode start included, it starts from the stored state after the window's
        first step (stale, from the network that acted), where ours recomputes that step with the
        current weights.
        With ``with_training_pass`` a third block runs the window itself, whose level outputs (and
        values and means) then feed the hand-written backward (``loss_gradients(...,
        level_outputs=...)`` or ``gradients_from_heads``); for a core without neuronal noise
        (``RecurrentCore.noise_free``: the LSTM) that pass is pass A itself, so no block is added.
        With ``next_start_states``, pass B instead starts, where ``next_start_stored`` is True, from
        those states (the stored states after each window's first step) over the next observations:
        the original's pass B.

        :param observations: (seq_len, n_seq, *obs_shape)
        :param next_observations: (seq_len, n_seq, *obs_shape)
        :param initial_states: The windows' initial states, each (n_seq, size_i).
        :param noise: Optional standard-normal neuronal noise per level, (seq_len + 1, n_blocks * n_seq, size_l).
        :param with_training_pass: Also run the training pass.
        :param next_start_states: Each (n_seq, size_i): where pass B may start instead.
        :param next_start_stored: (n_seq,) bool: the windows whose pass B starts from ``next_start_states``.
        """
        n_seq = observations.shape[1]
        inputs_a = th.cat([observations, next_observations[-1:]], dim=0)
        inputs_b = th.cat([observations[:1], next_observations], dim=0)
        states_b = initial_states
        if next_start_states is not None:
            assert next_start_stored is not None
            stored = next_start_stored.view(1, n_seq, *([1] * (observations.dim() - 2)))
            # From the stored state on: the next observations, then a step whose output is unused
            inputs_b = th.where(stored, th.cat([next_observations, next_observations[-1:]], dim=0), inputs_b)
            states_b = tuple(
                th.where(next_start_stored.unsqueeze(-1), stored_state, state)
                for stored_state, state in zip(next_start_states, initial_states)
            )
        # A core without neuronal noise (the LSTM) gives the training pass exactly as pass A: one block less
        shared = with_training_pass and self.core.noise_free
        blocks = [inputs_a, inputs_b, inputs_a] if with_training_pass and not shared else [inputs_a, inputs_b]
        x = self.flatten_observations(th.cat(blocks, dim=1))  # (seq_len + 1, n_blocks * n_seq, obs_dim)
        block_states = [initial_states, states_b, initial_states][: len(blocks)]
        state = tuple(th.cat(parts, dim=0) for parts in zip(*block_states))
        window = self.backend.replay(x, state, noise=noise)
        level_outputs = window.outputs
        values_all, means_all = self.heads(level_outputs)  # every block at once (cheaper than slices)
        next_values = values_all[:, 1:, n_seq : 2 * n_seq]
        if next_start_states is not None:  # V(s_t+1) at step t of a pass started after the first step
            assert next_start_stored is not None
            stored = next_start_stored.view(1, 1, n_seq)
            next_values = th.where(stored, values_all[:, :-1, n_seq : 2 * n_seq], next_values)
        training = None if not with_training_pass else slice(0, n_seq) if shared else slice(2 * n_seq, None)
        training_pass = None if training is None else window.block(slice(0, -1), training)
        return ReplayOutputs(
            values=values_all[:, :-1, :n_seq],
            next_values=next_values,
            means=means_all[:-1, :n_seq],
            training_outputs=None if training_pass is None else training_pass.outputs,
            training_values=None if training is None else values_all[:, :-1, training],
            training_means=None if training is None else means_all[:-1, training],
            training_saved=None if training_pass is None else training_pass.saved,
        )

    @th.no_grad()
    def training_pass(
        self, observations: th.Tensor, state: RNNState, noise: Sequence[th.Tensor | None] | None = None
    ) -> dict[str, Any]:
        """
        The training pass alone, without gradient, for an update whose replay passes ran on another
        network (a target network): the ``training_*`` fields of ``ReplayOutputs``.

        :param observations: (seq_len, n_seq, *obs_shape)
        :param state: The windows' initial states.
        :param noise: Optional standard-normal neuronal noise per level, (seq_len, n_seq, size_l).
        """
        window = self.backend.replay(self.flatten_observations(observations), state, noise=noise)
        values, means = self.heads(window.outputs)
        return dict(
            training_outputs=window.outputs, training_values=values, training_means=means, training_saved=window.saved
        )

    @property
    def hand_backward(self) -> bool:
        """Whether updates differentiate the recurrence by hand (``fast_backward`` and a backend that can)."""
        return self.fast_backward and self.backend.has_sequence_gradients

    def loss_gradients(
        self,
        observations: th.Tensor,
        state: RNNState,
        losses_fn: Callable[[th.Tensor, th.Tensor], Sequence[th.Tensor]],
        noise: Sequence[th.Tensor | None] | None = None,
        level_outputs: Sequence[th.Tensor] | None = None,
    ) -> tuple[list[th.Tensor], list[list[th.Tensor | None]]]:
        """
        Run one training pass over a window and return the gradient of each of several losses
        separately, with respect to every trainable parameter (ReMASTER's two optimisers each
        need their own loss's gradient, both from the same pass).

        With ``hand_backward`` autograd differentiates only the losses with respect to the values
        and means; the heads and the recurrence are differentiated by hand
        (``gradients_from_heads``). Otherwise autograd runs throughout (the reference).

        :param observations: (seq_len, batch, *obs_shape)
        :param state: Initial state of the window.
        :param losses_fn: Maps (values, means) of ``forward_sequence`` to the K losses.
        :param noise: Optional standard-normal neuronal noise per level (see ``MTSRNN.forward``).
        :param level_outputs: The core's outputs of this pass, already computed without gradient
            (``replay(..., with_training_pass=True)``); only with ``hand_backward``.
        :return: The K losses (detached) and, per loss, the gradients in the order of
            ``trainable_parameters()`` (None where a parameter does not affect that loss).
        """
        if not self.hand_backward:
            params = self.trainable_parameters()
            if level_outputs is not None:
                raise ValueError("level_outputs can only be given to a policy with hand_backward")
            values, means, _ = self.forward_sequence(observations, state, noise=noise)
            losses = list(losses_fn(values, means))
            autograd: list[list[th.Tensor | None]] = [
                list(th.autograd.grad(loss, params, retain_graph=k < len(losses) - 1, allow_unused=True))
                for k, loss in enumerate(losses)
            ]
            return [loss.detach() for loss in losses], autograd

        saved = None
        with th.no_grad():
            if level_outputs is None:
                window = self.backend.replay(self.flatten_observations(observations), state, noise=noise)
                level_outputs, saved = window.outputs, window.saved
            values, means = self.heads(level_outputs)
        # Autograd through the losses only, from the heads' outputs on
        values.requires_grad_()
        means.requires_grad_()
        losses = list(losses_fn(values, means))
        value_grads, mean_grads = [], []
        for k, loss in enumerate(losses):
            value_grad, mean_grad = th.autograd.grad(
                loss, (values, means), retain_graph=k < len(losses) - 1, allow_unused=True
            )
            value_grads.append(value_grad)
            mean_grads.append(mean_grad)
        grads = self.gradients_from_heads(
            observations, state, level_outputs, means.detach(), value_grads, mean_grads, saved=saved
        )
        return [loss.detach() for loss in losses], grads

    @th.no_grad()
    def gradients_from_heads(
        self,
        observations: th.Tensor,
        state: RNNState,
        level_outputs: Sequence[th.Tensor],
        means: th.Tensor,
        value_grads: Sequence[th.Tensor | None],
        mean_grads: Sequence[th.Tensor | None],
        saved: Any = None,
    ) -> list[list[th.Tensor | None]]:
        """
        The parameter gradients of K losses of a training pass from their gradients with respect
        to the heads' outputs, all by hand (``hand_backward`` only): through the heads in closed
        form (the value heads are linear, the mean ``tanh`` of a linear map), then through the
        recurrence by the backend's ``sequence_gradients``. ``loss_gradients`` gets the heads'
        gradients from autograd; an algorithm that knows them in closed form calls this directly.

        :param observations: (seq_len, batch, *obs_shape) of the pass.
        :param state: Its initial state.
        :param level_outputs: The core's outputs of the pass, per level (seq_len, batch, size_l).
        :param means: Its action means, ``heads(level_outputs)[1]``: (seq_len, batch, action_dim).
        :param value_grads: Per loss, dLoss_k/dvalues (n_levels, seq_len, batch), or None where the
            loss does not depend on the values.
        :param mean_grads: Per loss, dLoss_k/dmeans (seq_len, batch, action_dim), or None where the
            loss does not depend on the means.
        :param saved: What the backend kept of the pass (``ReplayOutputs.training_saved``), if any.
        :return: Per loss, the gradients in the order of ``trainable_parameters()`` (None where a
            parameter does not affect that loss).
        """
        if not self.hand_backward:
            raise ValueError("gradients_from_heads needs a policy with hand_backward")
        params, in_order = self._parameter_list()
        if not in_order:
            raise RuntimeError("gradients_from_heads needs parameters(): the core's, the value heads', the action's")
        n_losses, seq_len, batch_size = len(value_grads), *level_outputs[0].shape[:2]
        rows = seq_len * batch_size
        flat_outputs = [output.reshape(rows, -1) for output in level_outputs]
        # Per level, dLoss_k/dc_l for every loss k: (K, seq_len, batch, size_l)
        output_grads = [output.new_zeros(n_losses, *output.shape) for output in level_outputs]
        # Per loss, the heads' gradients in the order of their parameters()
        head_grads: list[list[th.Tensor | None]] = []
        for k, (value_grad, mean_grad) in enumerate(zip(value_grads, mean_grads)):
            grads: list[th.Tensor | None] = []
            for level, (head, flat_output) in enumerate(zip(self.value_heads, flat_outputs)):
                if value_grad is None:
                    grads += [None, None]
                    continue
                # value_l = c_l w_l^T + b_l
                flat_grad = value_grad[level].reshape(1, rows)
                grads += [flat_grad @ flat_output, flat_grad.sum(1)]
                output_grads[level][k].addcmul_(value_grad[level].unsqueeze(-1), head.weight)  # type: ignore[arg-type]
            if mean_grad is None:
                grads += [None, None]
            else:  # mean = tanh(c_1 W^T + b)
                pre_grad = (mean_grad * (1.0 - means * means)).reshape(rows, -1)
                grads += [pre_grad.t() @ flat_outputs[0], pre_grad.sum(0)]
                output_grads[0][k].view(rows, -1).addmm_(pre_grad, self.action_head.weight)
            head_grads.append(grads)
        x = self.flatten_observations(observations)
        window = WindowPass(tuple(level_outputs), (), saved)
        core_grads = self.backend.sequence_gradients(x, state, window, output_grads)
        return [
            [grad for param, grad in zip(params, [*(g[k] for g in core_grads), *head_grads[k]]) if param.requires_grad]
            for k in range(n_losses)
        ]

    def training_gradients(
        self,
        observations: th.Tensor,
        state: RNNState,
        head_gradients: Callable[
            [th.Tensor, th.Tensor], tuple[Sequence[th.Tensor], Sequence[th.Tensor | None], Sequence[th.Tensor | None]]
        ],
        training: ReplayOutputs | None = None,
        noise: Sequence[th.Tensor | None] | None = None,
    ) -> tuple[list[th.Tensor], list[list[th.Tensor | None]]]:
        """
        The update's gradients of K losses from one training pass, given the losses' gradients with
        respect to the heads' outputs in closed form (``head_gradients``). With ``hand_backward`` the
        pass is the replay's training block (``training``) and everything after the heads is by hand
        (``gradients_from_heads``); otherwise the pass runs again with gradient (with ``noise``, the
        training block's noise) and autograd takes the heads' gradients back through the network.

        :param observations: (seq_len, n_seq, *obs_shape)
        :param state: The windows' initial states.
        :param head_gradients: Maps the pass's (values, means) to the K losses and, per loss,
            dLoss_k/dvalues and dLoss_k/dmeans (None where a loss does not depend on one).
        :param training: The replay with its training pass (``replay(..., with_training_pass=True)``
            or ``training_pass``); needed with ``hand_backward``.
        :param noise: The training pass's standard-normal neuronal noise per level (seq_len, n_seq, size_l).
        :return: The K losses and, per loss, the gradients in the order of ``trainable_parameters()``.
        """
        if self.hand_backward:
            if training is None or training.training_outputs is None:
                raise ValueError("hand_backward needs the replay's training pass (training=...)")
            values, means = training.training_values, training.training_means
            assert values is not None and means is not None
            losses, value_grads, mean_grads = head_gradients(values, means)
            grads = self.gradients_from_heads(
                observations, state, training.training_outputs, means, value_grads, mean_grads, training.training_saved
            )
            return list(losses), grads
        params = self.trainable_parameters()
        values, means, _ = self.forward_sequence(observations, state, noise=noise)
        with th.no_grad():
            losses, value_grads, mean_grads = head_gradients(values.detach(), means.detach())
        grads = []
        for k, (value_grad, mean_grad) in enumerate(zip(value_grads, mean_grads)):
            outputs = [out for out, grad in ((values, value_grad), (means, mean_grad)) if grad is not None]
            grad_outputs = [grad for grad in (value_grad, mean_grad) if grad is not None]
            grads.append(
                list(
                    th.autograd.grad(
                        outputs, params, grad_outputs, retain_graph=k < len(value_grads) - 1, allow_unused=True
                    )
                )
            )
        return list(losses), grads

    def trainable_parameters(self) -> list[th.nn.Parameter]:
        """The parameters both optimisers step (those with ``requires_grad``)."""
        return [p for p in self._parameter_list()[0] if p.requires_grad]

    def _parameter_list(self) -> tuple[list[th.nn.Parameter], bool]:
        """``list(parameters())`` (walking the modules costs ~0.1 ms per call), and whether it is the
        core's parameters, then the value heads', then the action head's (``gradients_from_heads``
        relies on it); made again when the Parameters may have been replaced (``_parameters_replaced``)."""
        return self._parameter_list_cache

    def _make_parameter_list(self) -> tuple[list[th.nn.Parameter], bool]:
        params = list(self.parameters())
        by_module = [*self.core.parameters(), *self.value_heads.parameters(), *self.action_head.parameters()]
        return params, len(params) == len(by_module) and all(a is b for a, b in zip(params, by_module))

    def fused_update(self, trained: bool = True) -> FusedUpdate | None:
        """
        The whole update as one compiled call (``common.fused_update``), made once per set of
        Parameters, or None where this policy cannot run it (``fused_update_unavailable`` says why).

        :param trained: False for a target network (its optimisers are not stepped).
        :return: The policy's ``FusedUpdate`` (made again after a change), or None.
        """
        fused = self.__dict__.get("_fused_update_cache")
        if fused is not None and fused.trained == trained and fused.still_valid():
            return fused
        # Made again after a change (a frozen parameter, a new optimiser); None is not kept
        fused = None if fused_update_unavailable(self, trained) is not None else FusedUpdate(self, trained)
        self._fused_update_cache = fused
        return fused

    def set_cpu_kernels(self, cpu_kernels: bool | None) -> None:
        """Choose the backend again, as ``cpu_kernels`` at construction would (e.g. to time both on one model)."""
        self.cpu_kernels = cpu_kernels
        self._parameters_replaced()

    def _parameters_replaced(self) -> None:
        """After ``_apply`` (a move or a dtype change) or ``load_state_dict``: the Parameter objects
        and their storage may be new, so the parameter list and the backend are made again (a
        Parameter assigned by hand, ``core.input_weight = nn.Parameter(...)``, is not seen: load
        weights with ``load_state_dict``)."""
        self._parameter_list_cache = self._make_parameter_list()
        self.backend = make_backend(self.core, self.action_head.weight.device, self.cpu_kernels)
        self._fused_update_cache = None

    def _apply(self, fn, recurse=True):  # type: ignore[override]
        result = super()._apply(fn, recurse)
        if "backend" in self.__dict__:  # not while nn.Module builds itself
            self._parameters_replaced()
        return result

    def __getstate__(self) -> dict[str, Any]:
        # The backend holds views of the parameters: a copy or a pickle makes its own (__setstate__)
        state = self.__dict__.copy()
        state.pop("backend", None)
        state.pop("_fused_update_cache", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self._parameters_replaced()

    def forward(
        self, observation: th.Tensor, state: RNNState, episode_starts: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, RNNState]:
        """
        One step for a batch of envs (``act``): zero the state where an episode starts, then act.

        :param observation: (batch, *obs_shape)
        :param state: State before this step, each tensor (batch, size_i).
        :param episode_starts: (batch,) 1 where ``observation`` is the first of an episode.
        :param deterministic: Switch the neuronal noise off.
        :return: action means (batch, action_dim) in [-1, 1] and the new state (the one that produced them).
        """
        weight = self.action_head.weight
        starts = episode_starts.detach().cpu().numpy().astype(bool)
        means, new_state = self.act(observation.detach().cpu().numpy(), state, starts, deterministic)
        return th.as_tensor(means, dtype=weight.dtype, device=weight.device), tuple(new_state)

    def set_training_mode(self, mode: bool) -> None:
        # SB3 switches modes around every rollout (every 2 steps here); walking the submodules each
        # time costs more than a step of the network, so only switch on a change
        if mode != self.training:
            super().set_training_mode(mode)

    def act(
        self, observation: np.ndarray, state: RNNState, episode_starts: np.ndarray, deterministic: bool = False
    ) -> tuple[np.ndarray, RNNState]:
        """
        The acting step of training, ``predict`` and recording: the backend's ``step`` (without the
        value heads, the state reset only where an episode starts).

        :param observation: (n_envs, *obs_shape), numpy.
        :param state: State before this step, each tensor (n_envs, size_i).
        :param episode_starts: (n_envs,) True where ``observation`` is the first of an episode.
        :param deterministic: Switch the neuronal noise off.
        :return: Action means (n_envs, action_dim) in [-1, 1] (float64) and the new state (on the
            kernels a sequence of tensors made on first access).
        """
        return self.backend.step(observation, state, episode_starts, self.action_head, deterministic)

    def _predict(  # type: ignore[override]
        self, observation: th.Tensor, state: RNNState, episode_starts: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, RNNState]:
        means, new_state = self(observation, state, episode_starts, deterministic)
        if deterministic or self.action_std == 0.0:
            return means, new_state
        return means + self.action_std * th.randn_like(means), new_state

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """
        Get the action for an observation and the recurrent state, in the style of RecurrentPPO.

        ``deterministic=True`` gives the policy mean with the neuronal noise off. Otherwise the mean
        of a noisy pass plus Gaussian noise of the current exploration scale (the OU correlation of
        training is not kept across calls). Actions are rescaled to the bounds and clipped to them.

        :param observation: The observation, one env or a batch of envs.
        :param state: The state returned by the previous call; ``None`` means zeros.
        :param episode_start: Per env, True where ``observation`` starts an episode (state is zeroed).
        :param deterministic: Whether to return deterministic actions.
        :return: The actions and the new state (a tuple of arrays, each (n_envs, size_i)).
        """
        self.set_training_mode(False)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        assert isinstance(obs_tensor, th.Tensor)  # a Box observation space
        space = self.action_space
        assert isinstance(space, spaces.Box)
        n_envs = obs_tensor.shape[0]
        if state is None:
            state_tensors = self.initial_state(n_envs)
        else:
            if len(state) != len(self.state_sizes):
                raise ValueError(f"state must be a tuple of {len(self.state_sizes)} arrays, got {len(state)}")
            arrays = [np.asarray(s) for s in state]
            for i, (array, size) in enumerate(zip(arrays, self.state_sizes)):
                if array.shape != (n_envs, size):  # else it would be broadcast or scrambled without a word
                    raise ValueError(
                        f"state[{i}] must have shape (n_envs, {size}) = {(n_envs, size)} as predict returns it, "
                        f"got {array.shape}"
                    )
            state_tensors = tuple(th.as_tensor(a, dtype=th.float32, device=self.device) for a in arrays)
        if episode_start is None:
            episode_start = np.zeros(n_envs, dtype=bool)
        starts = th.as_tensor(np.asarray(episode_start, dtype=np.float32).reshape(n_envs), device=self.device)
        with th.no_grad():
            actions, new_state = self._predict(obs_tensor, state_tensors, starts, deterministic)
        actions_np = actions.cpu().numpy().reshape((-1, *space.shape))
        actions_np = np.clip(self.unscale_action(actions_np), space.low, space.high)
        if not vectorized_env:
            actions_np = actions_np.squeeze(axis=0)
        return actions_np, tuple(tensor.cpu().numpy() for tensor in new_state)


MtsrnnPolicy = ReMASTERPolicy
