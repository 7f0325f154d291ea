"""
Oracle tests of the ReMASTER update.

Everything the update computes is recomputed here by a plain, loop-per-window implementation
written from the equations (the paper's and the authors' code's: the networks, targets, losses and
optimiser, and the docstrings
of ``ReMASTER``, ``ReMASTERPolicy``, ``MTSRNN``, ``LSTMCore`` and ``RMSpropTF``), with no helper of
the package: the MTSRNN and LSTM steps, the heads, the passes A and B, the importance ratio, the
per-level TD errors, the critic and actor targets, both losses, their gradients (autograd on the
oracle's own forward) and TF1's RMSProp. The batches are built by hand, so every case the update
has to get right is present on purpose (see ``make_batch``). All in float64 with the neuronal noise
off (one test feeds explicit noise), so the package must agree to rounding.

``ALGORITHM`` is the class under test: a mutation script can swap in a subclass with a deliberate
mistake and check that some test here fails.
"""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import configure

from sb3_remaster import ReMASTER
from sb3_remaster.common.type_aliases import SequenceReplayBufferSamples

ALGORITHM = ReMASTER

OBS_DIM, ACTION_DIM, SEQ_LEN, N_SEQ = 5, 2, 5, 4
MTSRNN_SIZES, MTSRNN_TAUS, LSTM_SIZE = (6, 4), (2.0, 8.0), 5

# The paper's settings as the authors' code runs them (its targets, loss scales and optimiser): the oracle's own copy
PAPER = dict(
    discount_k=0.16,
    rho_max=16.0,
    critic_loss_scale=1.5,
    actor_loss_scale=0.5,
    action_noise_scale=0.75,
    action_noise_floor=0.1,
    action_noise_decay=1.0 / 3000,
    behaviour_std_eps=1e-3,
    neuronal_noise_decay=1.0 / 3000,
    alpha=0.99,
    rmsprop_eps=1e-10,
)
# Log importance ratios well above log(16) (so truncated at rho_max = 4 and 16) at these live (t, b)
HIGH_RATIO_AT = ((0, 0), (3, 0), (1, 1), (2, 2), (0, 3))
HIGH_LOG_RATIO = 3.5


class BoxEnv(gym.Env):
    """Only gives the model its spaces: the tests feed hand-made batches."""

    observation_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(OBS_DIM, np.float32), {}

    def step(self, action):
        return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}


@pytest.fixture(autouse=True)
def float64():
    # The models are built (policy, target network, optimiser state) and run in float64
    old = th.get_default_dtype()
    th.set_default_dtype(th.float64)
    yield
    th.set_default_dtype(old)


# ----- the model under test --------------------------------------------------------------------


def make_model(rnn_type="mtsrnn", episode=0, param_seed=0, mean_bias=None, policy_kwargs=None, **kwargs):
    """A small model with random (not the initial: biases and LSTM heads start at 0) float64
    weights, the target network's (if any) equal to them, at ``episode`` finished episodes (which
    sets the exploration scale); ``mean_bias`` sets the policy head's bias."""
    if rnn_type == "mtsrnn":
        core_kwargs = dict(level_sizes=MTSRNN_SIZES, timescales=MTSRNN_TAUS, noise_std=0.0)
    else:
        core_kwargs = dict(rnn_type="lstm", level_sizes=(LSTM_SIZE,))
    model = ALGORITHM(
        "MtsrnnPolicy",
        BoxEnv(),
        buffer_size=64,
        learning_starts=0,
        batch_size=N_SEQ,
        sequence_length=SEQ_LEN,
        seed=0,
        policy_kwargs={**core_kwargs, **(policy_kwargs or {})},
        **kwargs,
    )
    policy = model.policy
    assert next(policy.parameters()).dtype == th.float64
    gen = th.Generator().manual_seed(100 + param_seed)
    with th.no_grad():
        for name, param in policy.named_parameters():
            scale = 0.2 if "bias" in name else (0.6 if "input" in name or "head" in name else 0.4)
            param.copy_(scale * th.randn(param.shape, generator=gen))
        if mean_bias is not None:
            policy.action_head.bias.copy_(th.tensor(mean_bias))
    if model.target_policy is not None:
        model.target_policy.load_state_dict(policy.state_dict())
    model._episode_num = episode
    model._apply_noise_schedules()
    model.set_logger(configure(folder=None, format_strings=[]))
    return model


def plain_params(model, target=False):
    network = model.target_policy if target else model.policy
    return {name: p.detach().clone() for name, p in network.named_parameters()}


def step_entry(model):
    """The package's per-update entry point, public or (before it existed) private."""
    return getattr(model, "gradient_step", None) or model._gradient_step


# ----- the oracle: networks --------------------------------------------------------------------


def mtsrnn_outputs(P, taus, x, state, noise=None, noise_std=None):
    """One window (T, obs_dim) from state (c_1, u_1, c_2, u_2, ...), each (size_l,): every level's c.

    u_l(t) = (1 - 1/tau_l) u_l(t-1) + (W_rec c_l(t-1) + W_up c_{l-1}(t) + W_down c_{l+1}(t-1) + b_l)/tau_l,
    level 1 with the input x_t W_in; c_l(t) = tanh(u_l(t) + std_l * eps).
    """
    n_levels = len(taus)
    c = [state[2 * level] for level in range(n_levels)]
    u = [state[2 * level + 1] for level in range(n_levels)]
    outputs = [[] for _ in range(n_levels)]
    for t in range(x.shape[0]):
        for level in range(n_levels):
            drive = c[level] @ P[f"core.recurrent_weights.{level}"] + P[f"core.biases.{level}"]
            if level == 0:
                drive = drive + x[t] @ P["core.input_weight"]
            else:  # the level below, already at step t
                drive = drive + c[level - 1] @ P[f"core.bottom_up_weights.{level - 1}"]
            if level < n_levels - 1:  # the level above, still at step t - 1
                drive = drive + c[level + 1] @ P[f"core.top_down_weights.{level}"]
            u[level] = (1.0 - 1.0 / taus[level]) * u[level] + drive / taus[level]
            z = u[level] if noise is None else u[level] + noise_std[level] * noise[level][t]
            c[level] = th.tanh(z)
            outputs[level].append(c[level])
    return [th.stack(out) for out in outputs]


def lstm_outputs(P, x, state):
    """nn.LSTM's documented cell, gates (i, f, g, o), state (h, c): the sequence of h."""
    h, c = state
    w_ih, w_hh = P["core.lstm.weight_ih_l0"], P["core.lstm.weight_hh_l0"]
    b_ih, b_hh = P["core.lstm.bias_ih_l0"], P["core.lstm.bias_hh_l0"]
    hs = []
    for t in range(x.shape[0]):
        gates = w_ih @ x[t] + b_ih + w_hh @ h + b_hh
        i, f, g, o = gates.chunk(4)
        c = th.sigmoid(f) * c + th.sigmoid(i) * th.tanh(g)
        h = th.sigmoid(o) * th.tanh(c)
        hs.append(h)
    return [th.stack(hs)]


def network(P, cfg, x, state, noise=None):
    """Values per level (n_levels, T) and means (T, action_dim) of one window."""
    if cfg["rnn_type"] == "lstm":
        outputs = lstm_outputs(P, x, state)
    else:
        outputs = mtsrnn_outputs(P, cfg["taus"], x, state, noise, cfg.get("noise_std"))
    values = th.stack(
        [
            out @ P[f"value_heads.{level}.weight"][0] + P[f"value_heads.{level}.bias"][0]
            for level, out in enumerate(outputs)
        ]
    )
    means = th.tanh(outputs[0] @ P["action_head.weight"].T + P["action_head.bias"])
    return values, means


# ----- the oracle: targets, losses, optimiser --------------------------------------------------


def oracle_config(rnn_type="mtsrnn", episode=0, gamma=None, rho_max=PAPER["rho_max"], single_value=False,
                  discount_k=PAPER["discount_k"], noise_std=None, actor_target_clip=math.inf, target_tau=1.0,
                  pass_b_from_stored_state=True, max_grad_norm=math.inf):
    taus = MTSRNN_TAUS if rnn_type == "mtsrnn" else (4.0,)  # the LSTM's default tau: gamma 0.96
    if gamma is None:
        gammas = tuple(1.0 - discount_k / tau for tau in taus)
    elif isinstance(gamma, float):
        gammas = (gamma,) * len(taus)
    else:
        gammas = tuple(gamma)
    amplitude = PAPER["action_noise_scale"] * math.exp(-PAPER["action_noise_decay"] * episode)
    cfg = dict(
        rnn_type=rnn_type,
        taus=taus,
        gammas=gammas,
        rho_max=rho_max,
        single_value=single_value,
        sigma=amplitude + PAPER["action_noise_floor"] + PAPER["behaviour_std_eps"],
        critic_loss_scale=PAPER["critic_loss_scale"],
        actor_loss_scale=PAPER["actor_loss_scale"],
        actor_target_clip=actor_target_clip,
        target_tau=target_tau,
        pass_b_from_stored_state=pass_b_from_stored_state,
        max_grad_norm=max_grad_norm,
    )
    if noise_std is not None:
        cfg["noise_std"] = [std * math.exp(-PAPER["neuronal_noise_decay"] * episode) for std in noise_std]
    return cfg


def window(data, b):
    return [s[b] for s in data.initial_states]


def oracle_targets(P, cfg, data, noise=None):
    """Per window and position, as the original's numpy loop (the authors' code's targets), with pass A over the
    window and pass B over its first observation and then the next observations, both from the
    window's initial state (the package's documented pass B); noise columns: A then B. With
    ``pass_b_from_stored_state`` (the original's pass B), windows flagged ``stored_next_start``
    run pass B from the stored state after their first step over the next observations, V(s_t+1)
    then at position t. The mean targets are clipped to +-actor_target_clip (infinite by default,
    as the original)."""
    n_levels = len(cfg["gammas"])
    sigma, rho_max = cfg["sigma"], cfg["rho_max"]
    values = th.zeros(n_levels, SEQ_LEN, N_SEQ)
    value_targets = th.zeros(n_levels, SEQ_LEN, N_SEQ)
    means = th.zeros(SEQ_LEN, N_SEQ, ACTION_DIM)
    mean_targets = th.zeros(SEQ_LEN, N_SEQ, ACTION_DIM)
    rho = th.zeros(SEQ_LEN, N_SEQ)
    clipped = th.zeros(SEQ_LEN, N_SEQ, dtype=th.bool)
    for b in range(N_SEQ):
        noise_a = None if noise is None else [n[:, b] for n in noise]
        noise_b = None if noise is None else [n[:, N_SEQ + b] for n in noise]
        v_a, mu_a = network(P, cfg, data.observations[:, b], window(data, b), noise_a)
        if cfg["pass_b_from_stored_state"] and bool(data.stored_next_start[b]):
            stored_state = [s[b] for s in data.first_step_states]
            v_b, _ = network(P, cfg, data.next_observations[:, b], stored_state, noise_b)
            v_b = th.cat([th.full((v_b.shape[0], 1), th.nan), v_b], dim=1)  # V(s_t+1) at t + 1, as below
        else:
            x_b = th.cat([data.observations[:1, b], data.next_observations[:, b]])
            v_b, _ = network(P, cfg, x_b, window(data, b), noise_b)
        for t in range(SEQ_LEN):
            a, mu = data.actions[t, b], mu_a[t]
            # rho = prod_d N(a_d; mu_d, sigma) / behaviour density, sqrt(2 pi) cancelling
            density = th.prod(th.exp(-0.5 * ((a - mu) / sigma) ** 2) / sigma)
            ratio = density / th.exp(data.behaviour_log_probs[t, b])
            clipped[t, b] = bool(ratio >= rho_max)
            rho[t, b] = min(float(ratio), rho_max)
            deltas = []
            for level in range(n_levels):
                bootstrap = 0.0 if data.dones[t, b] == 1 else cfg["gammas"][level] * v_b[level, t + 1]
                delta = data.rewards[t, b] + bootstrap - v_a[level, t]
                deltas.append(delta)
                own = cfg["single_value"] and level > 0
                value_targets[level, t, b] = v_a[level, t] if own else v_a[level, t] + rho[t, b] * delta
            values[:, t, b] = v_a[:, t]
            means[t, b] = mu
            step = mu + rho[t, b] * deltas[0] * (a - mu) / (2.0 * sigma**2)
            bound = cfg["actor_target_clip"]
            mean_targets[t, b] = th.clamp(step, -bound, bound)
    return dict(values=values, value_targets=value_targets, means=means, mean_targets=mean_targets,
                rho=rho, rho_clipped=clipped)


def trained_names(P):
    # The LSTM's input-side bias is frozen (TF's cell has one bias vector, as the authors' LSTM)
    return [name for name in P if name != "core.lstm.bias_ih_l0"]


def oracle_step(P, TP, ms, cfg, data, lrs):
    """One update: targets (from the target network's parameters TP where there is one), both
    losses on the training pass, each loss's gradient over all parameters, a TF1 RMSProp step per
    loss with its own mean squares (start 1, eps inside the root) after the optional clipping of
    each loss's gradient to max_grad_norm (none by default, as the original), then the Polyak step of the
    target network. Returns new parameters, target parameters, mean squares and the statistics."""
    targets = oracle_targets(P if TP is None else TP, cfg, data)
    n_levels = len(cfg["gammas"])
    names = trained_names(P)
    leaves = {name: P[name].clone().requires_grad_(name in names) for name in P}
    values, means = [], []
    for b in range(N_SEQ):
        v, mu = network(leaves, cfg, data.observations[:, b], window(data, b))
        values.append(v)
        means.append(mu)
    values, means = th.stack(values, dim=-1), th.stack(means, dim=1)
    m = data.mask
    value_sq = m * (targets["value_targets"] - values) ** 2
    mean_sq = m.unsqueeze(-1) * (targets["mean_targets"] - means) ** 2
    critic_loss = cfg["critic_loss_scale"] * value_sq.sum() / (n_levels * SEQ_LEN * N_SEQ)
    actor_loss = cfg["actor_loss_scale"] * mean_sq.sum() / (n_levels * SEQ_LEN * N_SEQ * ACTION_DIM)
    new_P = dict(P)
    new_ms = {}
    grad_norms = {}
    for key, loss in (("critic", critic_loss), ("actor", actor_loss)):
        grads = th.autograd.grad(loss, [leaves[n] for n in names], retain_graph=True, allow_unused=True)
        grads = [th.zeros_like(P[name]) if grad is None else grad for name, grad in zip(names, grads)]
        grad_norms[key] = th.sqrt(sum((grad**2).sum() for grad in grads))
        # Optional clipping to a global norm, with torch's clip_grad_norm_ coefficient
        grads = [grad * min(1.0, cfg["max_grad_norm"] / (float(grad_norms[key]) + 1e-6)) for grad in grads]
        for name, grad in zip(names, grads):
            square = PAPER["alpha"] * ms.get((key, name), th.ones_like(grad)) + (1 - PAPER["alpha"]) * grad**2
            new_ms[(key, name)] = square
            new_P[name] = new_P[name] - lrs[key] * grad / th.sqrt(square + PAPER["rmsprop_eps"])
    new_P = {k: v.detach() for k, v in new_P.items()}
    if TP is not None:
        tau = cfg["target_tau"]
        TP = {name: tau * new_P[name] + (1.0 - tau) * TP[name] for name in TP}
    n_live = m.sum()
    means = means.detach()
    stats = dict(
        critic_loss=critic_loss.detach(),
        actor_loss=actor_loss.detach(),
        rho_mean=(m * targets["rho"]).sum() / n_live,
        rho_clipped_fraction=(m * targets["rho_clipped"]).sum() / n_live,
        value_losses=value_sq.detach().sum(dim=(1, 2)) / n_live,
        critic_grad_norm=grad_norms["critic"].detach(),
        actor_grad_norm=grad_norms["actor"].detach(),
        mean_saturation=(m.unsqueeze(-1) * (means.abs() > math.tanh(2.0))).sum(dim=(0, 1)) / n_live,
        actor_target_distance=(m.unsqueeze(-1) * (targets["mean_targets"] - means).abs()).sum()
        / (n_live * ACTION_DIM),
    )
    return new_P, TP, new_ms, stats


# ----- hand-made batches -----------------------------------------------------------------------


def make_batch(model_params, cfg, seed=0):
    """Four windows of five steps, each a case the update must handle:

    - 0: mid-episode, stored (non-zero) initial state, all five steps live;
    - 1: mid-episode, terminates at step 2 (done = 1: no bootstrap), later steps masked junk;
    - 2: mid-episode, times out at step 3 (done = 0, the next observation is the terminal one,
      different from the following row's reset observation), later steps masked;
    - 3: an episode start: zero initial state, a drawn length of 2 (mask 1, 1, 0, 0, 0).

    The stored states after each window's first step (the original's pass-B start) are random, not
    those the current weights give, as after training; the original starts pass B from them in
    windows 0-2, not in window 3 (at an episode start and shorter than L).

    Behaviour log-densities are set from the current means so that the log ratio is
    ``HIGH_LOG_RATIO`` (> log 16) at ``HIGH_RATIO_AT`` and in (-1.5, 1) elsewhere.
    """
    rng = np.random.default_rng(seed)

    def randn(*shape, scale=1.0):
        return th.as_tensor(scale * rng.standard_normal(shape))

    obs = randn(SEQ_LEN + 1, N_SEQ, OBS_DIM)  # row SEQ_LEN: the observation after the window
    next_obs = obs[1:].clone()
    next_obs[2, 1] = randn(OBS_DIM)  # window 1's terminal observation
    next_obs[3, 2] = randn(OBS_DIM)  # window 2's time-out observation (obs[4, 2] is a reset one)
    obs = obs[:-1]
    dones = th.zeros(SEQ_LEN, N_SEQ)
    dones[2, 1] = 1.0
    dones[4, 3] = 1.0  # a terminal of some later episode in a masked position: changes nothing
    mask = th.ones(SEQ_LEN, N_SEQ)
    mask[3:, 1] = 0.0
    mask[4:, 2] = 0.0
    mask[2:, 3] = 0.0
    if cfg["rnn_type"] == "lstm":
        sizes = (LSTM_SIZE, LSTM_SIZE)
    else:
        sizes = tuple(size for size in MTSRNN_SIZES for _ in "cu")
    initial_states = []
    for k, size in enumerate(sizes):
        state = randn(N_SEQ, size, scale=0.7)
        state = th.tanh(state) if cfg["rnn_type"] == "mtsrnn" and k % 2 == 0 else state  # c = tanh(.)
        state[3] = 0.0  # window 3 starts an episode
        initial_states.append(state)
    extra = {}
    if "first_step_states" in SequenceReplayBufferSamples._fields:
        first_step = [randn(N_SEQ, size, scale=0.7) for size in sizes]
        stored_next_start = th.tensor([True, True, True, False])
        extra = dict(first_step_states=tuple(first_step), stored_next_start=stored_next_start)
    data = SequenceReplayBufferSamples(
        **extra,
        observations=obs,
        actions=randn(SEQ_LEN, N_SEQ, ACTION_DIM, scale=0.7),
        next_observations=next_obs,
        dones=dones,
        rewards=randn(SEQ_LEN, N_SEQ),
        mask=mask,
        behaviour_log_probs=th.zeros(SEQ_LEN, N_SEQ),
        initial_states=tuple(initial_states),
    )
    means = oracle_targets(model_params, cfg, data)["means"]
    sigma = cfg["sigma"]
    log_density = (-0.5 * ((data.actions - means) / sigma) ** 2).sum(-1) - ACTION_DIM * math.log(sigma)
    log_ratio = th.as_tensor(rng.uniform(-1.5, 1.0, (SEQ_LEN, N_SEQ)))
    for t, b in HIGH_RATIO_AT:
        log_ratio[t, b] = HIGH_LOG_RATIO
    return data._replace(behaviour_log_probs=log_density - log_ratio)


def assert_targets_match(model, cfg, data, noise=None, P=None):
    """The package's targets against the oracle's (from parameters P, by default the model's), at
    the live positions (the others are never used: any value is right there)."""
    P = plain_params(model) if P is None else P
    expected = oracle_targets(P, cfg, data, noise)
    got = model.compute_targets(data, noise)
    tol = dict(rtol=1e-12, atol=1e-12)
    m = data.mask.bool()
    th.testing.assert_close(got.rho, expected["rho"], **tol, msg="rho")
    assert th.equal(got.rho_clipped.bool(), expected["rho_clipped"]), "rho_clipped"
    th.testing.assert_close(got.values[:, m], expected["value_targets"][:, m], **tol, msg="value targets")
    th.testing.assert_close(got.means[m], expected["mean_targets"][m], **tol, msg="mean targets")
    return expected


# ----- tests: targets --------------------------------------------------------------------------


@pytest.mark.parametrize("rnn_type", ["mtsrnn", "lstm"])
def test_forward_pass_matches_plain_equations(rnn_type):
    """The policy's values and means over a window from a stored state are the plain MTSRNN (or
    LSTM) recurrence and heads: the ground the other oracles stand on."""
    model = make_model(rnn_type)
    cfg = oracle_config(rnn_type)
    P = plain_params(model)
    data = make_batch(P, cfg)
    values, means, _ = model.policy.forward_sequence(data.observations, data.initial_states)
    expected = oracle_targets(P, cfg, data)
    th.testing.assert_close(values, expected["values"], rtol=1e-12, atol=1e-12)
    th.testing.assert_close(means, expected["means"], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("rho_max", [4.0, 16.0, math.inf])
@pytest.mark.parametrize("episode", [0, 2000])
def test_targets_match_oracle(rho_max, episode):
    """Value targets V + rho * delta_l with the paper's per-level discounts 1 - K / tau_l, no
    bootstrap at the terminal, a bootstrap from the terminal observation at the time-out, the
    ratio truncated at rho_max (entries above it flagged), and the actor target
    mu + rho * delta_1 * (a - mu) / (2 sigma^2) with sigma the current amplitude + 1e-3."""
    model = make_model(episode=episode, rho_max=rho_max)
    cfg = oracle_config(episode=episode, rho_max=rho_max)
    data = make_batch(plain_params(model), cfg)
    expected = assert_targets_match(model, cfg, data)
    # The batch exercises what it is meant to
    m = data.mask.bool()
    assert expected["rho_clipped"][m].any() == (rho_max < math.inf)
    assert (expected["rho"][m] < 1.0).any() and (expected["rho"][m] > 1.0).any()
    if rho_max == math.inf:
        assert expected["rho"][m].max() > 16.0


@pytest.mark.parametrize(
    "kwargs", [dict(gamma=(0.5, 0.9)), dict(gamma=(0.9, 0.5)), dict(gamma=0.7), dict(discount_k=0.5)]
)
def test_targets_with_other_discounts(kwargs):
    """Per-level discounts given one per level (either order), one for all, or derived from
    another K: each level's TD error uses its own."""
    model = make_model(rho_max=4.0, **kwargs)
    cfg = oracle_config(rho_max=4.0, **kwargs)
    assert_targets_match(model, cfg, make_batch(plain_params(model), cfg, seed=1))


def test_single_value_targets():
    """single_value=True: level 1 regresses on V + rho * delta_1, the higher levels on their own
    pass-A output."""
    model = make_model(single_value=True, rho_max=4.0, gamma=(0.5, 0.9))
    cfg = oracle_config(single_value=True, rho_max=4.0, gamma=(0.5, 0.9))
    expected = assert_targets_match(model, cfg, make_batch(plain_params(model), cfg, seed=2))
    th.testing.assert_close(expected["value_targets"][1], expected["values"][1], rtol=0, atol=0)


def test_lstm_targets():
    """The LSTM baseline: one level, gamma = 1 - 0.16 / 4 = 0.96, the same targets."""
    model = make_model("lstm", rho_max=4.0, episode=500)
    cfg = oracle_config("lstm", rho_max=4.0, episode=500)
    assert model.level_gammas == pytest.approx((0.96,), abs=1e-15)
    assert_targets_match(model, cfg, make_batch(plain_params(model), cfg, seed=3))


def test_targets_with_explicit_neuronal_noise():
    """With neuronal noise on (annealed by the episode count) and given: pass A takes the first
    n_seq columns, pass B the next n_seq, each scaled by the level's current std."""
    noise_std = (0.3, 0.5)
    model = make_model(episode=1500, rho_max=4.0, policy_kwargs=dict(noise_std=noise_std))
    cfg = oracle_config(episode=1500, rho_max=4.0, noise_std=noise_std)
    data = make_batch(plain_params(model), cfg, seed=4)
    gen = th.Generator().manual_seed(7)
    noise = [th.randn(SEQ_LEN + 1, 2 * N_SEQ, size, generator=gen) for size in MTSRNN_SIZES]
    expected = assert_targets_match(model, cfg, data, noise)
    # ... and the noise mattered
    noiseless = oracle_targets(plain_params(model), cfg, data)
    assert not th.allclose(expected["value_targets"], noiseless["value_targets"])


def test_actor_targets_clipped():
    """actor_target_clip: the mean targets are the unclipped step clipped to +-clip."""
    model = make_model(rho_max=4.0, actor_target_clip=0.4)
    cfg = oracle_config(rho_max=4.0, actor_target_clip=0.4)
    data = make_batch(plain_params(model), cfg, seed=5)
    expected = assert_targets_match(model, cfg, data)
    live_targets = expected["mean_targets"][data.mask.bool()]
    assert (live_targets.abs() == 0.4).any() and (live_targets.abs() < 0.4).any()


@pytest.mark.skipif(
    "first_step_states" not in SequenceReplayBufferSamples._fields, reason="no pass_b_from_stored_state yet"
)
@pytest.mark.parametrize("rnn_type", ["mtsrnn", "lstm"])
def test_targets_with_original_pass_b(rnn_type):
    """pass_b_from_stored_state: pass B from the stored state after the first step (the original's),
    except in the short window at an episode start."""
    model = make_model(rnn_type, rho_max=4.0, pass_b_from_stored_state=True)
    cfg = oracle_config(rnn_type, rho_max=4.0, pass_b_from_stored_state=True)
    data = make_batch(plain_params(model), cfg, seed=7)
    expected = assert_targets_match(model, cfg, data)
    recomputed = oracle_targets(plain_params(model), {**cfg, "pass_b_from_stored_state": False}, data)
    differs = (expected["value_targets"] != recomputed["value_targets"]).any(dim=(0, 1))
    assert differs.tolist() == data.stored_next_start.tolist()


@pytest.mark.parametrize("rnn_type", ["mtsrnn", "lstm"])
def test_targets_with_recomputed_pass_b(rnn_type):
    """pass_b_from_stored_state=False (the port's replay): pass B's first step recomputed with the current weights."""
    model = make_model(rnn_type, rho_max=4.0, pass_b_from_stored_state=False)
    cfg = oracle_config(rnn_type, rho_max=4.0, pass_b_from_stored_state=False)
    assert_targets_match(model, cfg, make_batch(plain_params(model), cfg, seed=7))


def test_targets_from_target_network():
    """target_tau < 1: both target passes run the target network, not the network being trained."""
    model = make_model(rho_max=4.0, target_tau=0.5)
    with th.no_grad():
        for param in model.policy.parameters():
            param.mul_(1.3)
    cfg = oracle_config(rho_max=4.0, target_tau=0.5)
    target_params = plain_params(model, target=True)
    data = make_batch(target_params, cfg, seed=6)
    expected = assert_targets_match(model, cfg, data, P=target_params)
    online = oracle_targets(plain_params(model), cfg, data)
    assert not th.allclose(expected["value_targets"], online["value_targets"])


# ----- tests: the whole update -----------------------------------------------------------------

AUTOGRAD = dict(policy_kwargs=dict(fast_backward=False))
STEP_CASES = {
    "mtsrnn-fast": dict(),  # the fused update (one compiled call), the default on the CPU kernels
    "mtsrnn-unfused": dict(fused_update=False),  # the kernels' passes and backward, the rest in PyTorch
    "mtsrnn-autograd": dict(AUTOGRAD),
    "mtsrnn-fast-singlev-gammas": dict(single_value=True, gamma=(0.5, 0.9)),
    "mtsrnn-autograd-singlev-gammas": dict(single_value=True, gamma=(0.5, 0.9), **AUTOGRAD),
    "mtsrnn-fast-target-net-clip": dict(target_tau=0.3, actor_target_clip=0.6),
    "mtsrnn-unfused-target-net-clip": dict(target_tau=0.3, actor_target_clip=0.6, fused_update=False),
    "mtsrnn-fast-grad-clip": dict(max_grad_norm=1.0),  # clips the critic gradient (norm ~2), not the actor
    "lstm-fast": dict(rnn_type="lstm"),  # the fused update, the default on the CPU kernels
    "lstm-unfused": dict(rnn_type="lstm", fused_update=False),  # the kernels' pass and backward
    "lstm-fast-target-net-clip": dict(rnn_type="lstm", target_tau=0.3, actor_target_clip=0.6, max_grad_norm=0.01),
    "lstm-pytorch": dict(rnn_type="lstm", policy_kwargs=dict(cpu_kernels=False)),  # nn.LSTM and autograd
}
if "first_step_states" in SequenceReplayBufferSamples._fields:  # the original's pass B, where there is one
    STEP_CASES["mtsrnn-fast-original-pass-b"] = dict(pass_b_from_stored_state=True)
    STEP_CASES["mtsrnn-unfused-original-pass-b"] = dict(pass_b_from_stored_state=True, fused_update=False)
    STEP_CASES["mtsrnn-autograd-original-pass-b"] = dict(pass_b_from_stored_state=True, **AUTOGRAD)
LRS = dict(critic=2e-3, actor=5e-3)  # distinct, and the actor's the larger: a swap shows


def step_setup(case, episode=700):
    kwargs = dict(STEP_CASES[case])
    rnn_type = kwargs.pop("rnn_type", "mtsrnn")
    model = make_model(
        rnn_type, episode=episode, rho_max=4.0, learning_rate=LRS["critic"], actor_learning_rate=LRS["actor"],
        mean_bias=(1.9, -0.2), **kwargs  # some means saturated (|pre-tanh| > 2), for the statistics
    )
    kwargs.pop("policy_kwargs", None)
    kwargs.pop("fused_update", None)
    # The fused update runs wherever it can: either core on the kernels with its backward by hand
    fused = "-fast" in case
    assert (getattr(model, "_fused_update", lambda: None)() is not None) == fused, case
    cfg = oracle_config(rnn_type, episode=episode, rho_max=4.0, **kwargs)
    P = plain_params(model)
    batches = [make_batch(P, cfg, seed=10), make_batch(P, cfg, seed=11)]
    return model, cfg, batches


def run_oracle_updates(model, cfg, batches):
    P, ms = plain_params(model), {}
    TP = None if model.target_policy is None else plain_params(model, target=True)
    stats = []
    for data in batches:
        P, TP, ms, step_stats = oracle_step(P, TP, ms, cfg, data, LRS)
        stats.append(step_stats)
    return P, TP, stats


def assert_params_match(got_network, before, expected):
    """Compares the updates (after - before, small next to the weights) and the weights."""
    for name, param in got_network.named_parameters():
        got_delta = param.detach() - before[name]
        want_delta = expected[name] - before[name]
        th.testing.assert_close(got_delta, want_delta, rtol=1e-9, atol=1e-15, msg=f"update of {name}")
        th.testing.assert_close(param.detach(), expected[name], rtol=1e-12, atol=1e-15, msg=name)


@pytest.mark.parametrize("case", list(STEP_CASES))
def test_train_matches_oracle(case):
    """Two updates through ``train`` (batches fed through the replay buffer's ``sample``): the
    critic loss 1.5 * mean over all entries (masked included) of mask * (target - V)^2, the actor
    loss 0.5 * sum mask * (target - mu)^2 / (n_levels * numel), each loss's gradient over all
    parameters (the LSTM's input bias frozen), TF1 RMSProp per loss from mean square 1, at the
    model's two learning rates (as ``train`` sets them); the target network's Polyak step; and the
    logged means of the statistics."""
    model, cfg, batches = step_setup(case)
    feed = iter(batches)
    model.replay_buffer.sample = lambda batch_size, env=None: next(feed)
    before = plain_params(model)
    expected, expected_target, stats = run_oracle_updates(model, cfg, batches)
    model.train(gradient_steps=2, batch_size=N_SEQ)
    assert_params_match(model.policy, before, expected)
    if expected_target is not None:
        assert_params_match(model.target_policy, plain_params(model, target=True), expected_target)
        assert not th.allclose(model.target_policy.action_head.weight, model.policy.action_head.weight)
    if "lstm" in case:
        assert th.equal(model.policy.core.lstm.bias_ih_l0, before["core.lstm.bias_ih_l0"])
        assert model.policy.hand_backward == (case != "lstm-pytorch")  # the kernels' backward, or autograd
    logged = model.logger.name_to_value
    for key in ("critic_loss", "actor_loss", "rho_mean", "rho_clipped_fraction", "critic_grad_norm"):
        want = float(th.stack([s[key] for s in stats]).mean())
        assert logged[f"train/{key}"] == pytest.approx(want, rel=1e-10), key
    for level, want in enumerate(th.stack([s["value_losses"] for s in stats]).mean(0).tolist()):
        assert logged[f"train/value_loss_level_{level + 1}"] == pytest.approx(want, rel=1e-10)


@pytest.mark.parametrize(
    "case", ["mtsrnn-fast", "mtsrnn-unfused", "mtsrnn-autograd", "lstm-fast", "lstm-unfused", "lstm-pytorch"]
)
def test_gradient_step_matches_oracle(case):
    """The per-update entry point on its own, at the optimisers' current rates (set here as
    ``train`` sets them), and every statistic it returns; with two different global seeds, for
    the neuronal noise it draws is off."""
    results = []
    for torch_seed in (1, 2):
        model, cfg, batches = step_setup(case)
        policy = model.policy
        for optimizer, key in ((policy.critic_optimizer, "critic"), (policy.actor_optimizer, "actor")):
            for group in optimizer.param_groups:
                group["lr"] = LRS[key]
        before = plain_params(model)
        expected, _, stats = run_oracle_updates(model, cfg, batches[:1])
        th.manual_seed(torch_seed)
        got = step_entry(model)(batches[0])
        assert_params_match(model.policy, before, expected)
        for key, want in stats[0].items():
            th.testing.assert_close(getattr(got, key), want, rtol=1e-10, atol=1e-14, msg=key)
        results.append(plain_params(model))
    for name in results[0]:
        assert th.equal(results[0][name], results[1][name]), name
