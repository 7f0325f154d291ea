"""Typed containers passed between the recurrent pieces of ReMASTER."""

from typing import NamedTuple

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


class TrainingTargets(NamedTuple):
    """Targets of one ReMASTER update, computed without gradient."""

    values: th.Tensor  # (n_levels, seq_len, n_seq): V + rho * delta per level
    means: th.Tensor  # (seq_len, n_seq, action_dim): mu + rho * delta_1 * (a - mu) / (2 sigma^2)
    rho: th.Tensor  # (seq_len, n_seq): truncated importance ratio
    rho_clipped: th.Tensor  # (seq_len, n_seq): True where the ratio hit rho_max
