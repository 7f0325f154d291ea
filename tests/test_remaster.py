"""ReMASTER as an SB3 algorithm: running, predicting, saving, callbacks, vec envs, logging, errors."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_remaster import ReMASTER, SequenceReplayBuffer
from sb3_remaster.remaster import NonFiniteLossError

# The default replay pads episodes; the newest rows it holds back (a whole 128-step episode here)
# would delay the first update past these short runs, so SMALL samples every row
SMALL = dict(learning_starts=64, buffer_size=4000, sequence_length=8, batch_size=4,
             replay_buffer_kwargs=dict(unsampled_newest=0))
CORES = {
    "mtsrnn": dict(level_sizes=(12, 6)),
    "lstm": dict(rnn_type="lstm", level_sizes=(10,)),
}


def small_model(rnn_type: str = "mtsrnn", env="SequentialTargets-v0", n_envs: int = 1, seed: int = 0, **kwargs):
    if isinstance(env, str) and n_envs > 1:
        env = make_vec_env(env, n_envs=n_envs, seed=seed)
    params = {**SMALL, **kwargs}
    policy_kwargs = {**CORES[rnn_type], **params.pop("policy_kwargs", {})}
    return ReMASTER("MtsrnnPolicy", env, policy_kwargs=policy_kwargs, seed=seed, **params)


@pytest.mark.parametrize("rnn_type", ["mtsrnn", "lstm"])
@pytest.mark.parametrize("n_envs", [1, 2])
def test_run(rnn_type, n_envs):
    model = small_model(rnn_type, n_envs=n_envs)
    model.learn(total_timesteps=300, progress_bar=True)
    assert model.num_timesteps >= 300
    assert model._n_updates > 0
    assert model.replay_buffer.stored_transitions == model.num_timesteps
    # one env pads every finished episode with L - 1 rows (the authors' replay); several envs do not
    padding = int(model.replay_buffer.padding.sum())
    assert model.replay_buffer.pos * n_envs == model.num_timesteps + padding
    assert (padding > 0) == (n_envs == 1)


def test_default_construction_matches_paper():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0")
    assert model.level_gammas == pytest.approx((0.92, 0.98))
    assert model.policy.core.level_sizes == (100, 50)
    assert model.policy.core.timescales == (2.0, 8.0)
    assert (model.batch_size, model.sequence_length, model.learning_starts) == (16, 25, 2560)
    assert model.replay_buffer.buffer_size == 500_000
    assert model.action_noise_amplitude == pytest.approx(0.85)
    lstm = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", policy_kwargs=dict(rnn_type="lstm"))
    assert lstm.level_gammas == pytest.approx((0.96,))
    assert lstm.policy.core.level_sizes == (75,)
    # LSTM heads start at zero: mean 0 and value 0 everywhere
    values, means, _ = lstm.policy.forward_sequence(th.rand(3, 2, 12), lstm.policy.initial_state(2))
    assert th.all(values == 0) and th.all(means == 0)


def test_episode_budget_stops_exactly():
    model = small_model()
    model.learn(max_episodes=3, progress_bar=True)
    assert model._episode_num == 3
    model.learn(max_episodes=2, reset_num_timesteps=False)
    assert model._episode_num == 5


def test_any_box_env_and_vecnormalize():
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=2, seed=0))
    model = small_model(env=env)
    model.learn(total_timesteps=200)
    actions, state = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (2, 1) and np.all(np.abs(actions) <= 2.0)


def test_subproc_vec_env():
    # Worker processes do not import sb3_remaster: the "module:" prefix makes gymnasium import it
    env = make_vec_env("sb3_remaster:SequentialTargets-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        small_model(env=env).learn(total_timesteps=150)
    finally:
        env.close()


@pytest.mark.parametrize("rnn_type", ["mtsrnn", "lstm"])
def test_predict_recurrent_api(rnn_type):
    model = small_model(rnn_type)
    model.learn(total_timesteps=200)  # the LSTM's heads start at zero
    env = gym.make("SequentialTargets-v0")
    obs, _ = env.reset(seed=1)
    action, state = model.predict(obs, deterministic=True)
    assert action.shape == (2,)
    assert len(state) == len(model.policy.state_sizes)
    assert all(s.shape == (1, size) for s, size in zip(state, model.policy.state_sizes))
    # The state carries information: the same observation gives another action from another state
    action2, _ = model.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)
    assert not np.allclose(action, action2)
    # episode_start resets the state to zeros
    action3, _ = model.predict(obs, state=state, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_allclose(action, action3, rtol=0, atol=1e-7)
    # deterministic prediction has no noise; stochastic prediction does
    stochastic = [model.predict(obs, deterministic=False)[0] for _ in range(3)]
    assert not np.allclose(stochastic[0], stochastic[1])
    mean_reward, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2)
    assert np.isfinite(mean_reward)
    # a state of another shape is refused, not broadcast or reshaped into the units
    batch = np.stack([obs] * 3)
    _, three = model.predict(batch, deterministic=True)
    for wrong in (tuple(s.T for s in three), tuple(s[:, :1] for s in three), state):
        if all(w.shape == s.shape for w, s in zip(wrong, three)):
            continue  # a square state's transpose has the right shape
        with pytest.raises(ValueError, match=r"state\[\d\] must have shape \(n_envs, \d+\)"):
            model.predict(batch, state=wrong, deterministic=True)


@pytest.mark.parametrize("rnn_type", ["mtsrnn", "lstm"])
def test_save_load(tmp_path, rnn_type):
    model = small_model(rnn_type)
    model.learn(total_timesteps=200)
    obs = np.random.default_rng(0).random((5, 12)).astype(np.float32)
    starts = np.array([True] * 5)
    expected, expected_state = model.predict(obs, episode_start=starts, deterministic=True)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")

    loaded = ReMASTER.load(tmp_path / "model.zip")  # without an env
    actions, state = loaded.predict(obs, episode_start=starts, deterministic=True)
    np.testing.assert_array_equal(actions, expected)
    for a, b in zip(state, expected_state):
        np.testing.assert_array_equal(a, b)
    for key, value in model.policy.critic_optimizer.state_dict()["state"].items():
        loaded_state = loaded.policy.critic_optimizer.state_dict()["state"][key]
        th.testing.assert_close(loaded_state["square_avg"], value["square_avg"])

    # Continue training after load, with the replay buffer back
    loaded = ReMASTER.load(tmp_path / "model.zip", env=gym.make("SequentialTargets-v0"))
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert isinstance(loaded.replay_buffer, SequenceReplayBuffer)
    assert loaded.replay_buffer.pos == model.replay_buffer.pos
    np.testing.assert_array_equal(loaded.replay_buffer.rnn_states[0], model.replay_buffer.rnn_states[0])
    n_updates = loaded._n_updates
    loaded.learn(total_timesteps=50, reset_num_timesteps=False)
    assert loaded._n_updates > n_updates
    assert loaded.replay_buffer.pos == model.replay_buffer.pos + 50


def test_callbacks(tmp_path):
    model = small_model()
    eval_env = make_vec_env("SequentialTargets-v0", n_envs=1, seed=1)
    eval_callback = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=100, log_path=str(tmp_path / "eval"))
    checkpoint = CheckpointCallback(100, str(tmp_path / "ckpt"), save_replay_buffer=True)
    model.learn(total_timesteps=220, callback=[eval_callback, checkpoint])
    assert eval_callback.evaluations_timesteps  # evaluation ran mid-rollout without disturbing it
    assert (tmp_path / "ckpt" / "rl_model_200_steps.zip").exists()
    assert (tmp_path / "ckpt" / "rl_model_replay_buffer_200_steps.pkl").exists()
    # The rollout state was not touched by the evaluation: the stored states continue the stream
    assert model.replay_buffer.stored_transitions == 220


def test_same_seed_same_run():
    params = []
    for _ in range(2):
        model = small_model(seed=3)
        model.learn(total_timesteps=250)
        params.append(th.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone())
    assert th.equal(params[0], params[1])
    other = small_model(seed=4)
    other.learn(total_timesteps=250)
    assert not th.equal(params[0], th.nn.utils.parameters_to_vector(other.policy.parameters()))


def test_state_is_zero_at_every_episode_start():
    """With the noise off, the stored state of an episode's first step is the step from zeros."""
    env = DummyVecEnv([lambda: gym.wrappers.TimeLimit(gym.make("SequentialTargets-v0").unwrapped, 20)] * 2)
    model = small_model(env=env, policy_kwargs=dict(noise_std=0.0))
    model.learn(total_timesteps=200)  # 100 steps per env: 5 time-outs each, auto-reset by the VecEnv
    buffer = model.replay_buffer
    rows, envs = np.nonzero(buffer.episode_starts[: buffer.pos])
    assert len(rows) == 10
    obs = th.as_tensor(buffer.observations[rows, envs])
    _, expected_state = model.policy(obs, model.policy.initial_state(len(rows)), th.ones(len(rows)))
    for stored, expected in zip(buffer.rnn_states, expected_state):
        np.testing.assert_allclose(stored[rows, envs], expected.detach().numpy(), atol=1e-5)
    # ... while every other step continues from the stored state of the step before it
    rows, envs = np.nonzero(~buffer.episode_starts[1 : buffer.pos])
    rows = rows + 1
    previous = tuple(th.as_tensor(s[rows - 1, envs]) for s in buffer.rnn_states)
    _, expected_state = model.policy(th.as_tensor(buffer.observations[rows, envs]), previous, th.zeros(len(rows)))
    for stored, expected in zip(buffer.rnn_states, expected_state):
        np.testing.assert_allclose(stored[rows, envs], expected.detach().numpy(), atol=1e-5)


def test_importance_ratio_is_one_on_policy():
    # No training and a constant exploration scale: behaviour and current policy agree exactly
    model = small_model(learning_starts=10_000, action_noise_decay=0.0, policy_kwargs=dict(noise_std=0.0))
    model.learn(total_timesteps=300)
    data = model.replay_buffer.sample(16)
    live = data.mask > 0  # masked positions may hold padding rows, whose stored action is not the policy's
    targets = model.compute_targets(data)
    th.testing.assert_close(targets.rho[live], th.ones_like(targets.rho[live]), atol=1e-4, rtol=0)
    # ... and differs once the policy has changed
    model.learning_starts = 0
    model.learn(total_timesteps=100, reset_num_timesteps=False)
    targets = model.compute_targets(model.replay_buffer.sample(16))
    assert not th.allclose(targets.rho, th.ones_like(targets.rho), atol=1e-4)


def test_high_level_critic_shapes_low_level():
    model = small_model()
    model.learn(total_timesteps=100)
    data = model.replay_buffer.sample(4)
    values, _, _ = model.policy.forward_sequence(data.observations, data.initial_states)
    model.policy.zero_grad()
    values[1].pow(2).mul(data.mask).sum().backward()  # level-2 value loss only
    core = model.policy.core
    assert core.input_weight.grad.abs().sum() > 0  # through the bottom-up weights and BPTT
    assert core.recurrent_weights[0].grad.abs().sum() > 0
    assert model.policy.value_heads[0].weight.grad is None or model.policy.value_heads[0].weight.grad.abs().sum() == 0


def test_restart_schedules_and_warmup():
    model = small_model(learning_starts=100)
    model.learn(max_episodes=2)
    assert model.action_noise_amplitude < 0.85
    n_updates = model._n_updates
    model.replay_buffer.reset()
    model.restart_schedules(action_noise_decay=1 / 750, neuronal_noise_decay=1 / 750)
    assert model.action_noise_amplitude == pytest.approx(0.85)
    assert model.neuronal_noise_multiplier == 1.0
    model.learn(total_timesteps=100, reset_num_timesteps=False)  # the warm-up again: no update
    assert model._n_updates == n_updates
    assert model.replay_buffer.pos == 100


def test_nan_loss_stops_before_weights_change():
    model = small_model()
    model.learn(total_timesteps=100)
    before = th.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone()
    model.replay_buffer.rewards[:] = np.nan
    # A ValueError, which rl-zoo3's Optuna objective prunes instead of ending the study
    with pytest.raises(ValueError, match="non-finite loss") as raised:
        model.train(gradient_steps=1, batch_size=4)
    assert isinstance(raised.value, NonFiniteLossError)
    assert th.equal(before, th.nn.utils.parameters_to_vector(model.policy.parameters()))


@pytest.mark.parametrize("max_grad_norm", [1e-4, math.inf])
def test_max_grad_norm_clips_each_loss_gradient(max_grad_norm):
    model = small_model(max_grad_norm=max_grad_norm)
    model.learn(total_timesteps=100)
    norms = []
    for optimizer in (model.policy.critic_optimizer, model.policy.actor_optimizer):
        step = optimizer.step

        def recording_step(closure=None, step=step):
            grads = [p.grad for p in model.policy.trainable_parameters() if p.grad is not None]
            norms.append(float(th.linalg.vector_norm(th.stack([th.linalg.vector_norm(g) for g in grads]))))
            return step(closure)

        optimizer.step = recording_step
    model.train(gradient_steps=3, batch_size=4)
    assert len(norms) == 6  # critic and actor, three updates
    if max_grad_norm < math.inf:
        assert max(norms) <= max_grad_norm * (1 + 1e-4)
    else:  # the unclipped gradients are far above the bound, so the clipped case tests something
        assert min(norms) > 1e-3


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(policy_kwargs=dict(rnn_type="gru")), "rnn_type"),
        (dict(policy_kwargs=dict(timescales=(0.5, 8))), "timescales"),
        (dict(policy_kwargs=dict(level_sizes=(10, 5, 3))), "level_sizes"),
        (dict(policy_kwargs=dict(noise_std=(0.2, 0.2, 0.1))), "noise_std"),
        (dict(policy_kwargs=dict(rnn_type="lstm", noise_std=0.2)), "noise_std"),
        (dict(sequence_length=0), "sequence_length"),
        (dict(batch_size=0), "batch_size"),
        (dict(buffer_size=10, sequence_length=25), "buffer_size"),
        (dict(buffer_size=1e5), "buffer_size must be an integer"),
        (dict(buffer_size="100"), "buffer_size must be an integer"),
        (dict(learning_rate=-1.0), "learning_rate must be a finite number >= 0"),
        (dict(actor_learning_rate=-1e-4), "actor_learning_rate must be a finite number >= 0"),
        (dict(actor_learning_rate="1e-4"), "actor_learning_rate must be a finite number >= 0"),
        (dict(learning_rate=math.inf), "learning_rate must be a finite number >= 0"),
        (dict(rho_max=0.5), "rho_max"),
        (dict(max_grad_norm=0.0), "max_grad_norm"),
        (dict(max_grad_norm=None), "max_grad_norm"),
        (dict(actor_target_clip=0.0), "actor_target_clip"),
        (dict(actor_target_clip=None), "actor_target_clip"),
        (dict(target_tau=0.0), "target_tau"),
        (dict(target_tau=1.5), "target_tau"),
        (dict(gamma=(0.9,)), "gamma"),
        (dict(single_value="False"), "single_value must be True or False"),
        (dict(pass_b_from_stored_state=0), "pass_b_from_stored_state must be True or False"),
        (dict(policy_kwargs=dict(fast_backward="no")), "fast_backward must be True or False"),
        (dict(critic_loss_scale=-1.5), "critic_loss_scale must be a finite number >= 0"),
        (dict(actor_loss_scale=math.nan), "actor_loss_scale must be a finite number >= 0"),
        (dict(gradient_steps=-7), "gradient_steps must be an integer >= 0, or -1"),
        (dict(gradient_steps=2.5), "gradient_steps must be an integer >= 0, or -1"),
        (dict(train_freq=0), "train_freq must be an integer >= 1"),
        (dict(train_freq=(0, "step")), "train_freq must be an integer >= 1"),
        # the default unsampled_newest holds back 128 + 25 rows: a smaller buffer would never be sampled
        (dict(buffer_size=150), "unsampled_newest \\(153.*buffer_size // n_envs \\(150 // 1\\)"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", **kwargs)


def test_no_gradient_steps_and_an_empty_episode_budget():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0")
    model.train(gradient_steps=0)  # nothing to do (SB3 calls train only with steps; a user may not)
    assert model._n_updates == 0
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="max_episodes must be an integer >= 1"):
            model.set_episode_budget(0, bad)


def test_a_refused_restart_of_the_schedules_leaves_them_as_they_were():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", action_noise_decay=1 / 3000)
    for bad in (dict(action_noise_decay=-1e-3), dict(neuronal_noise_decay=1e-3, noise_schedule_unit="steps")):
        with pytest.raises(ValueError):
            model.restart_schedules(**bad)
        assert (model.action_noise_decay, model.neuronal_noise_decay) == (1 / 3000, 1 / 3000)
        assert model.noise_schedule_unit == "episode"
    model.restart_schedules(action_noise_decay=1e-3)  # and a good restart still works after them
    assert model.action_noise_decay == 1e-3


def test_an_unknown_policy_name_lists_the_choices():
    with pytest.raises(ValueError, match="policy must be one of 'MtsrnnPolicy'.*got 'MlpPolicy'.*rnn_type='lstm'"):
        ReMASTER("MlpPolicy", "SequentialTargets-v0")


def test_learning_rates_may_be_numpy_numbers():
    model = ReMASTER(
        "MtsrnnPolicy", "SequentialTargets-v0", learning_rate=np.float32(3e-4), actor_learning_rate=np.int64(0)
    )
    assert model.lr_schedule(1.0) == pytest.approx(3e-4) and model.actor_lr_schedule(1.0) == 0.0


def test_learning_rates_may_be_schedules():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", learning_rate=lambda p: 3e-4 * p,
                     actor_learning_rate=lambda p: 1e-4 * p)
    assert model.lr_schedule(0.5) == pytest.approx(1.5e-4) and model.actor_lr_schedule(0.5) == pytest.approx(5e-5)


def test_non_box_action_space_is_rejected():
    with pytest.raises(ValueError, match="action space"):
        ReMASTER("MtsrnnPolicy", "CartPole-v1")


def test_policy_save_load(tmp_path):
    model = small_model()
    model.policy.save(tmp_path / "policy.pth")
    policy = type(model.policy).load(tmp_path / "policy.pth")
    obs = np.random.default_rng(0).random((3, 12)).astype(np.float32)
    np.testing.assert_array_equal(
        policy.predict(obs, deterministic=True)[0], model.policy.predict(obs, deterministic=True)[0]
    )


def test_rmsprop_tf_matches_sb3_tf_like():
    from stable_baselines3.common.sb2_compat.rmsprop_tf_like import RMSpropTFLike

    from sb3_remaster.common.optim import RMSpropTF

    th.manual_seed(0)
    fast, reference = th.nn.Linear(5, 3), th.nn.Linear(5, 3)
    reference.load_state_dict(fast.state_dict())
    optimizers = [RMSpropTF(fast.parameters(), lr=1e-2), RMSpropTFLike(reference.parameters(), lr=1e-2, eps=1e-10)]
    for _ in range(20):
        x = th.randn(8, 5)
        for net, optimizer in zip((fast, reference), optimizers):
            optimizer.zero_grad()
            net(x).pow(2).sum().backward()
            optimizer.step()
    for a, b in zip(fast.parameters(), reference.parameters()):
        th.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_episode_budget_drives_learning_rate_schedule():
    model = small_model(learning_rate=lambda progress: 1e-3 * progress)
    model.learn(max_episodes=4)
    # progress is updated at each step before that step's finished episode is counted
    assert model._current_progress_remaining == pytest.approx(1 - 3 / 4)


def test_update_stats_diagnostics_are_consistent():
    """UpdateStats: the saturation share is that of |pre-tanh| > 2 in the training pass, the grad norms
    are those of the gradients each optimiser received (max_grad_norm off), and the hook sees them."""
    seen = []

    class Recording(ReMASTER):
        def _on_gradient_step(self, data, targets, stats, replay=None):
            seen.append((data, targets, stats))

    model = Recording("MtsrnnPolicy", "SequentialTargets-v0", policy_kwargs=dict(level_sizes=(12, 6), noise_std=0.0),
                      seed=0, **SMALL)
    model.learn(total_timesteps=100)
    data = model.replay_buffer.sample(4)
    # The training pass's pre-activations, computed independently (noise is off)
    with th.no_grad():
        outputs, _ = model.policy.core(model.policy.flatten_observations(data.observations), data.initial_states)
        pre = model.policy.action_head(outputs[0])
        targets = model.compute_targets(data)
        means = th.tanh(pre)
    live = data.mask.bool()
    expected_saturation = [(pre[..., d].abs() > 2)[live].float().mean().item() for d in range(pre.shape[-1])]
    expected_distance = (targets.means - means).abs()[live].mean().item()
    n_before = len(seen)
    stats = model.gradient_step(data)
    assert len(seen) == n_before + 1 and seen[-1][2] is stats
    np.testing.assert_allclose(stats.mean_saturation.numpy(), expected_saturation, atol=1e-6)
    np.testing.assert_allclose(stats.actor_target_distance.item(), expected_distance, rtol=1e-4)
    assert stats.critic_grad_norm.item() > 0 and stats.actor_grad_norm.item() > 0
    assert stats.value_losses.shape == (2,)


def test_gradient_norms_are_measured_before_clipping():
    model = small_model(max_grad_norm=1e-6)
    model.learn(total_timesteps=100)
    stats = model.gradient_step(model.replay_buffer.sample(4))
    assert stats.critic_grad_norm.item() > 1e-3  # the unclipped norm, far above the bound


def test_actor_target_clip_bounds_the_mean_targets():
    model = small_model(actor_target_clip=0.5)
    model.learn(total_timesteps=100)
    data = model.replay_buffer.sample(4)
    data = data._replace(rewards=data.rewards + 100.0)  # large TD errors: unclipped targets go far out
    targets = model.compute_targets(data)
    assert targets.means.abs().max().item() == pytest.approx(0.5)
    model.actor_target_clip = math.inf
    assert model.compute_targets(data).means.abs().max().item() > 1.0


def test_target_network_follows_by_polyak_average(tmp_path):
    assert small_model().target_policy is None  # the default trains against the online network
    model = small_model(target_tau=0.25)
    model.learn(total_timesteps=100)
    flat = th.nn.utils.parameters_to_vector
    online_before = flat(model.policy.parameters()).detach().clone()
    target_before = flat(model.target_policy.parameters()).detach().clone()
    assert not th.equal(online_before, target_before)  # trained online, target behind
    model.gradient_step(model.replay_buffer.sample(4))
    online_after = flat(model.policy.parameters()).detach()
    th.testing.assert_close(flat(model.target_policy.parameters()), 0.25 * online_after + 0.75 * target_before)
    # The targets come from the target network: equal to a policy holding its weights
    data = model.replay_buffer.sample(4)
    noise = [None, None]
    targets = model.compute_targets(data, noise)
    model.save(tmp_path / "model")
    loaded = ReMASTER.load(tmp_path / "model")
    th.testing.assert_close(flat(loaded.target_policy.parameters()), flat(model.target_policy.parameters()))
    loaded.policy.load_state_dict(model.target_policy.state_dict())
    loaded.target_tau, loaded.target_policy = 1.0, None
    loaded.policy.core.noise_multiplier = 0.0
    model.target_policy.core.noise_multiplier = 0.0
    th.testing.assert_close(loaded.compute_targets(data).values, model.compute_targets(data).values)
    assert targets.values.shape == (2, 8, 4)


def test_out_of_bounds_actions_are_logged():
    model = small_model(action_noise_scale=5.0)  # wide noise: many executed actions beyond +-1
    model.learn(total_timesteps=100)
    logged = model.logger.name_to_value.get("rollout/actions_out_of_bounds")
    assert logged is not None and 0.2 < logged <= 1.0


class BoxActionEnv(gym.Env):
    """Random observations of 4 numbers; a Box action of ``action_dim`` components with uneven bounds."""

    def __init__(self, action_dim: int) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        low = -np.linspace(0.5, 2.0, action_dim, dtype=np.float32)
        self.action_space = gym.spaces.Box(low, low + np.float32(3.0), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, bool(self.np_random.random() < 0.1), {}


@pytest.mark.parametrize("action_dim", [1, 2, 3, 9])
@pytest.mark.parametrize("n_envs", [1, 3])
def test_compiled_exploration_is_the_numpy_exploration(action_dim, n_envs):
    """``AnnealedOUNoise.step`` compiled (the kernels backend's) is bit for bit its numpy step: the OU
    noise, actions, behaviour log-densities and counts of actions out of bounds, at restarts, at the
    clip (also at amplitude 0, whose clip bounds are zeros) and beyond the bounds."""
    from copy import deepcopy

    from sb3_remaster.common.noise import AnnealedOUNoise

    ou = AnnealedOUNoise(n_envs, action_dim, theta=0.3, clip=0.5, rng=np.random.default_rng(7))
    space = gym.spaces.Box(-2.0, np.linspace(0.5, 3.0, action_dim).astype(np.float32), dtype=np.float32)
    rng = np.random.default_rng(action_dim)
    counts = [0, 0]
    for step in range(15):
        means = np.tanh(2.0 * rng.standard_normal((n_envs, action_dim)))
        starts = rng.random(n_envs) < 0.3
        amplitude = (0.8, 0.0, 2.5)[step % 3]
        before = (ou.noise, deepcopy(ou.rng))
        results = []
        for compiled in (True, False):
            ou.noise, ou.rng = before[0], deepcopy(before[1])
            explored = ou.step(means, starts, amplitude, amplitude + 1e-3, space.low, space.high, compiled=compiled)
            results.append((*explored[:3], ou.noise, explored.out_of_bounds))
        for compiled_value, numpy_value in zip(results[0], results[1]):
            compiled_array, numpy_array = np.asarray(compiled_value), np.asarray(numpy_value)
            assert compiled_array.dtype == numpy_array.dtype and compiled_array.shape == numpy_array.shape
            assert compiled_array.tobytes() == numpy_array.tobytes()
        counts[0] += results[0][4]
        counts[1] += n_envs * action_dim
    assert 0 < counts[0] < counts[1]


def test_runs_with_the_compiled_exploration_are_the_numpy_runs(monkeypatch):
    """A seeded run on the CPU kernels stores the same steps with the compiled exploration as with the
    numpy one (``compiled_exploration`` of the backend off)."""
    buffers = []
    for compiled in (True, False):
        model = small_model(n_envs=2)
        assert model.policy.backend.compiled_exploration
        if not compiled:
            monkeypatch.setattr(model.policy.backend, "compiled_exploration", False)
        model.learn(total_timesteps=300)
        states = model.acting_inputs.states
        assert type(states) is tuple and [tuple(t.shape) for t in states] == [(2, 12), (2, 12), (2, 6), (2, 6)]
        buffers.append(model.replay_buffer)
    first, second = buffers
    for name in ("observations", "actions", "rewards", "episode_starts", "behaviour_log_probs"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name), err_msg=name)
    for a, b in zip(first.rnn_states, second.rnn_states):
        np.testing.assert_array_equal(a, b)


def test_noise_levels_follow_their_inputs():
    """The noise levels, cached between the steps of an episode, change with the schedule's inputs."""
    model = small_model(action_noise_decay=0.5, neuronal_noise_decay=0.25)
    assert model._apply_noise_schedules() == pytest.approx(0.85)
    model._episode_num = 2
    assert model._apply_noise_schedules() == pytest.approx(0.75 * math.exp(-1.0) + 0.1)
    assert model.policy.core.noise_multiplier == pytest.approx(math.exp(-0.5))
    model.action_noise_floor = 0.3
    assert model._apply_noise_schedules() == pytest.approx(0.75 * math.exp(-1.0) + 0.3)
    model.restart_schedules(action_noise_decay=lambda progress: 0.5)
    model.policy.core.noise_multiplier = 0.0  # set from outside: the next step puts it back
    assert model._apply_noise_schedules() == pytest.approx(0.75 * 0.5 + 0.3)
    assert model.policy.core.noise_multiplier == 1.0 == model.neuronal_noise_multiplier


def test_pass_b_from_stored_state_is_the_originals_pass_b():
    model = small_model(policy_kwargs=dict(noise_std=0.0), pass_b_from_stored_state=True)
    model.learn(total_timesteps=300)
    policy = model.policy
    np.random.seed(0)
    data = model.replay_buffer.sample(200)
    stored = data.stored_next_start
    assert stored.any() and (~stored).any()
    replay = policy.replay(
        data.observations,
        data.next_observations,
        data.initial_states,
        next_start_states=data.first_step_states,
        next_start_stored=stored,
    )
    with th.no_grad():
        from_stored, _, _ = policy.forward_sequence(data.next_observations, data.first_step_states)
        recomputed = policy.replay(data.observations, data.next_observations, data.initial_states).next_values
    th.testing.assert_close(replay.next_values[:, :, stored], from_stored[:, :, stored])
    th.testing.assert_close(replay.next_values[:, :, ~stored], recomputed[:, :, ~stored])
    # The option reaches the targets; without it they are the recomputed pass's
    with_option = model.compute_targets(data)
    model.pass_b_from_stored_state = False
    without = model.compute_targets(data)
    assert not th.allclose(with_option.values[:, :, stored], without.values[:, :, stored])
    th.testing.assert_close(with_option.values[:, :, ~stored], without.values[:, :, ~stored])


def test_the_default_replay_is_the_authors_and_the_ports_is_an_option():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=5000)
    buffer = model.replay_buffer
    # 128-step episodes of the registered task + 25-step windows: the authors' 153 held-back rows
    assert buffer.pad_episodes and buffer.unsampled_newest == 153 and model.pass_b_from_stored_state
    port = ReMASTER(
        "MtsrnnPolicy",
        "SequentialTargets-v0",
        buffer_size=5000,
        replay_buffer_kwargs=dict(pad_episodes=False, unsampled_newest=0),
        pass_b_from_stored_state=False,
    )
    assert not port.replay_buffer.pad_episodes and port.replay_buffer.unsampled_newest == 0
    # other envs: their own time limit (Pendulum's 200 steps), none without one, no padding with several envs
    defaults = dict(replay_buffer_kwargs={})
    assert small_model(env="Pendulum-v1", **defaults).replay_buffer.unsampled_newest == 200 + SMALL["sequence_length"]
    unlimited = gym.make("Pendulum-v1", max_episode_steps=None).unwrapped
    assert small_model(env=unlimited, **defaults).replay_buffer.unsampled_newest == 0
    assert not small_model(env="Pendulum-v1", n_envs=2, **defaults).replay_buffer.pad_episodes


def test_updates_wait_until_the_buffer_holds_a_row_it_may_sample():
    # learning_starts=10, but the default replay holds back the newest 128 + 8 rows (plus padding)
    model = small_model(learning_starts=10, replay_buffer_kwargs={})
    assert model.replay_buffer.unsampled_newest == 136
    model.learn(total_timesteps=120)
    assert model._n_updates == 0 and not model.replay_buffer.can_sample
    model.learn(total_timesteps=200, reset_num_timesteps=False)
    assert model._n_updates > 0 and model.replay_buffer.can_sample
