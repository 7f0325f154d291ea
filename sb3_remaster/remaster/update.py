"""
The maths of one ReMASTER update, written once and used by every backend: the targets from the
replay passes (the paper's Section 2.3; the authors' code's importance-ratio truncation and loss
scales), both losses, and their gradients with respect to the heads' outputs in closed form.
Autograd of the same losses is the tests' oracle (``tests/test_update_oracle.py``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch as th

from sb3_remaster.common.noise import gaussian_log_prob
from sb3_remaster.common.type_aliases import ReplayOutputs, SequenceReplayBufferSamples, TrainingTargets


@th.no_grad()
def compute_targets(
    data: SequenceReplayBufferSamples,
    replay: ReplayOutputs,
    gammas: tuple[float, ...],
    behaviour_std: float,
    rho_max: float,
    single_value: bool = False,
    actor_target_clip: float = math.inf,
) -> TrainingTargets:
    """
    Per level l, the one-step TD error ``delta_l = r + gamma_l (1 - done) V_l(s_t+1) - V_l(s_t)``
    (time-outs have done = 0 and bootstrap), the critic target ``V_l + rho delta_l`` with the
    importance ratio ``rho = pi(a|s) / mu(a|s)`` of the current over the behaviour policy,
    truncated at ``rho_max``, and the actor target, a step of ``rho delta_1 grad log pi`` on the
    mean: ``mean + rho delta_1 (a - mean) / (2 sigma^2)``, clipped to ``actor_target_clip``.

    :param data: The windows.
    :param replay: The target passes over them (pass A's values and means, pass B's next values).
    :param gammas: The discount of each level.
    :param behaviour_std: The Gaussian std of the behaviour and current policies (e + epsilon).
    :param rho_max: The truncation of the importance ratio.
    :param single_value: The higher levels regress on their own value (the authors' ``--singlev``).
    :param actor_target_clip: Clip of the actor targets (``math.inf``: none).
    """
    n_levels = len(gammas)
    values, next_values, means = replay.values, replay.next_values, replay.means
    log_ratio = gaussian_log_prob(data.actions - means, behaviour_std) - data.behaviour_log_probs
    rho = th.exp(th.clamp(log_ratio, max=math.log(rho_max)))
    gamma = th.tensor(gammas, device=values.device, dtype=values.dtype).view(n_levels, 1, 1)
    # One-step TD error per level, (n_levels, seq_len, n_seq); time-outs bootstrap (done = 0)
    td_errors = data.rewards + gamma * (1.0 - data.dones) * next_values - values
    value_targets = values + rho * td_errors
    if single_value:
        value_targets[1:] = values[1:]
    advantage = (rho * td_errors[0]).unsqueeze(-1)
    mean_targets = means + advantage * (data.actions - means) / (2 * behaviour_std**2)
    if actor_target_clip < math.inf:
        mean_targets = mean_targets.clamp(-actor_target_clip, actor_target_clip)
    return TrainingTargets(value_targets, mean_targets, rho, log_ratio >= math.log(rho_max))


class Losses(NamedTuple):
    """Both losses of an update, their gradients with respect to the heads' outputs, and diagnostics."""

    critic_loss: th.Tensor  # 0-d
    actor_loss: th.Tensor  # 0-d
    value_grad: th.Tensor  # (n_levels, seq_len, n_seq): dcritic_loss / dvalues
    mean_grad: th.Tensor  # (seq_len, n_seq, action_dim): dactor_loss / dmeans
    value_losses: th.Tensor  # (n_levels,): mean squared error per level over live entries
    mean_saturation: th.Tensor  # (action_dim,): share of live entries with |pre-tanh mean| > 2
    actor_target_distance: th.Tensor  # 0-d: mean |actor target - mean| over live entries


@th.no_grad()
def losses(
    targets: TrainingTargets,
    values: th.Tensor,
    means: th.Tensor,
    mask: th.Tensor,
    critic_loss_scale: float,
    actor_loss_scale: float,
) -> Losses:
    """
    The critic loss ``beta_v * sum_l mean((target_l - V_l)^2 * mask)`` and the actor loss
    ``beta_a * mean((target_mu - mu)^2 * mask) / n_levels``, means over all entries, masked ones
    included (as the authors' mean squared errors), and their gradients in closed form.

    :param targets: The update's targets.
    :param values: The training pass's values (n_levels, seq_len, n_seq).
    :param means: Its action means (seq_len, n_seq, action_dim).
    :param mask: (seq_len, n_seq), 1 on live entries.
    :param critic_loss_scale: beta_v. :param actor_loss_scale: beta_a.
    """
    n_levels = values.shape[0]
    live = mask.unsqueeze(-1)
    n_live = mask.sum().clamp(min=1.0)
    value_errors = (targets.values - values) ** 2 * mask
    mean_errors = (targets.means - means) ** 2 * live
    critic_loss = critic_loss_scale * value_errors.sum() / value_errors.numel()
    actor_loss = actor_loss_scale * mean_errors.sum() / (n_levels * mean_errors.numel())
    value_grad = (targets.values - values) * mask * (-2.0 * critic_loss_scale / values.numel())
    mean_grad = (targets.means - means) * live * (-2.0 * actor_loss_scale / (n_levels * means.numel()))
    # |pre-tanh| > 2 exactly where |tanh| > tanh(2)
    saturated = (means.abs() > math.tanh(2.0)) * live
    distance = (targets.means - means).abs() * live
    return Losses(
        critic_loss=critic_loss,
        actor_loss=actor_loss,
        value_grad=value_grad,
        mean_grad=mean_grad,
        value_losses=value_errors.sum(dim=(1, 2)) / n_live,
        mean_saturation=saturated.sum(dim=(0, 1)) / n_live,
        actor_target_distance=distance.sum() / (n_live * means.shape[-1]),
    )
