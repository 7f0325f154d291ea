"""Typed containers passed between the recurrent pieces of ReMASTER."""

from typing import Any, NamedTuple

import numpy as np
import torch as th

# The recurrent state of a core, generic in length and shapes: (c_1, u_1, ..., c_L, u_L) for the
# MTSRNN, (h, c) for the LSTM. Each tensor is (batch, size_i).
RNNState = tuple[th.Tensor, ...]


class SequenceReplayBufferSamples(NamedTuple):
    """
    A minibatch of windows from :class:`~sb3_remaster.common.buffers.SequenceReplayBuffer`.

    Everything is time-major, ``(seq_len, n_seq, ...)``, because the recurrence loops over time.
    """

    observations: th.Tensor  # (seq_len, n_seq, *obs_shape)
    actions: th.Tensor  # (seq_len, n_seq, action_dim), the executed (scaled) actions
    next_observations: th.Tensor  # (seq_len, n_seq, *obs_shape)
    dones: th.Tensor  # (seq_len, n_seq), 1 where the episode terminated (time-outs are 0: they bootstrap)
    rewards: th.Tensor  # (seq_len, n_seq)
    mask: th.Tensor  # (seq_len, n_seq), 1 on positions that are trained on
    behaviour_log_probs: th.Tensor  # (seq_len, n_seq), log-density of the action under the behaviour policy
    initial_states: RNNState  # each (n_seq, size_i): state before the first step of the window
    # each (n_seq, size_i): the stored state after the window's first step (the original's pass-B start)
    first_step_states: RNNState | None = None
    stored_next_start: th.Tensor | None = None  # (n_seq,) bool: where the original starts pass B there


class TrainingTargets(NamedTuple):
    """Targets of one ReMASTER update, computed without gradient."""

    values: th.Tensor  # (n_levels, seq_len, n_seq): V + rho * delta per level
    means: th.Tensor  # (seq_len, n_seq, action_dim): mu + rho * delta_1 * (a - mu) / (2 sigma^2)
    rho: th.Tensor  # (seq_len, n_seq): truncated importance ratio
    rho_clipped: th.Tensor  # (seq_len, n_seq): True where the ratio hit rho_max


class ActingInputs(NamedTuple):
    """What the most recent action of training was chosen from (``ReMASTER.acting_inputs``)."""

    observations: np.ndarray  # (n_envs, *obs_shape), as the policy saw them (normalised if VecNormalize)
    episode_starts: np.ndarray  # (n_envs,) True where that observation began an episode
    states: RNNState  # each (n_envs, size_i): the state after the network consumed the observation


class ReplayOutputs(NamedTuple):
    """What the no-grad replay passes of a batch of windows give (``ReMASTERPolicy.replay``)."""

    values: th.Tensor  # (n_levels, seq_len, n_seq): V(s_t), pass A
    next_values: th.Tensor  # (n_levels, seq_len, n_seq): V(s_t+1), pass B
    means: th.Tensor  # (seq_len, n_seq, action_dim): policy mean at s_t, pass A
    training_outputs: tuple[th.Tensor, ...] | None  # per level (seq_len, n_seq, size_l): the training pass
    training_values: th.Tensor | None = None  # (n_levels, seq_len, n_seq): the training pass's values
    training_means: th.Tensor | None = None  # (seq_len, n_seq, action_dim): and its means
    #: What the backend keeps of the training pass for its backward (``WindowPass.saved``), or None
    training_saved: Any = None


class UpdateStats(NamedTuple):
    """Statistics of one gradient step (``ReMASTER.gradient_step``); 0-d tensors unless noted."""

    critic_loss: th.Tensor
    actor_loss: th.Tensor
    rho_mean: th.Tensor  # mean truncated importance ratio over live entries
    rho_clipped_fraction: th.Tensor  # share of live entries where the ratio hit rho_max
    value_losses: th.Tensor  # (n_levels,): mean squared TD target error per level over live entries
    critic_grad_norm: th.Tensor  # global L2 norm of the critic loss's gradient, before any clipping
    actor_grad_norm: th.Tensor  # same for the actor loss
    mean_saturation: th.Tensor  # (action_dim,): share of live entries with |pre-tanh mean| > 2, training pass
    actor_target_distance: th.Tensor  # mean |actor target - mean| over live entries and action dims
