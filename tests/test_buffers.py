"""Tests of SequenceReplayBuffer: window validity, masks, states, coverage, reset, pickling, VecNormalize.

Every stored row is identifiable: the observation is ``[env, k, episode_id, t]`` where ``k`` is the global
step index (one per ``add`` call) and ``t`` the step within the episode, and the recurrent state, reward,
action and behaviour log-prob are all functions of ``(env, k)``.
"""

import pickle
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_remaster.common.buffers import SequenceReplayBuffer

L = 5
STATE_SIZES = (3, 2)
OBS_SPACE = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
ACT_SPACE = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

# Episode lengths per env (cycled): shorter than L, equal to L, longer than 2L.
EPISODE_LENGTHS = ([1, 3, 5, 12, 2, 7, 11, 4, 6, 1, 14], [8, 1, 2, 13, 5, 3, 9, 1, 4, 16])


def is_timeout_episode(index: int) -> bool:
    return index % 3 == 2


# ----------------------------------------------------------------------------- stream of encoded steps


def encoded_state(env: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.array([env + 1, k + 1, 7], dtype=np.float32),
        np.array([-(env + 1), -(k + 1)], dtype=np.float32),
    )


def encoded_reward(env: int, k: int) -> float:
    return 1000.0 * env + k


def encoded_log_prob(env: int, k: int) -> float:
    return -(1000.0 * env + k) - 0.25


def encoded_action(env: int, k: int) -> float:
    return ((k + 3 * env) % 9 - 4) / 5.0


@dataclass
class Step:
    episode: int  # unique id within env
    t: int  # step within the episode
    first_k: int  # k of the episode's first step
    length: int  # full length of the episode (may extend past the write head)
    timeout: bool  # episode ended by time-out


@dataclass
class Stream:
    n_envs: int
    k0: int = 0
    n_added: int = 0
    steps: dict = field(default_factory=dict)  # (env, k) -> Step
    _episode_index: list = field(default_factory=list)
    _t: list = field(default_factory=list)

    def __post_init__(self):
        self._episode_index = [0] * self.n_envs
        self._t = [0] * self.n_envs

    def _length(self, env: int) -> int:
        lengths = EPISODE_LENGTHS[env]
        return lengths[self._episode_index[env] % len(lengths)]

    def add_to(self, buffer: SequenceReplayBuffer, n_steps: int) -> None:
        for _ in range(n_steps):
            k = self.k0 + self.n_added
            obs = np.zeros((self.n_envs, 4), dtype=np.float32)
            next_obs = np.zeros((self.n_envs, 4), dtype=np.float32)
            action = np.zeros((self.n_envs, 1), dtype=np.float32)
            reward = np.zeros(self.n_envs, dtype=np.float32)
            done = np.zeros(self.n_envs, dtype=bool)
            start = np.zeros(self.n_envs, dtype=bool)
            log_prob = np.zeros(self.n_envs, dtype=np.float32)
            states = [np.zeros((self.n_envs, size), dtype=np.float32) for size in STATE_SIZES]
            infos = []
            for env in range(self.n_envs):
                t, index, length = self._t[env], self._episode_index[env], self._length(env)
                episode = 1000 * env + index
                timeout = is_timeout_episode(index)
                self.steps[(env, k)] = Step(episode, t, k - t, length, timeout)
                obs[env] = [env, k, episode, t]
                next_obs[env] = [env, k + 0.5, episode, t + 1]
                action[env] = encoded_action(env, k)
                reward[env] = encoded_reward(env, k)
                log_prob[env] = encoded_log_prob(env, k)
                for storage, value in zip(states, encoded_state(env, k)):
                    storage[env] = value
                start[env] = t == 0
                done[env] = t == length - 1
                infos.append({"TimeLimit.truncated": True} if done[env] and timeout else {})
                if done[env]:
                    self._t[env], self._episode_index[env] = 0, index + 1
                else:
                    self._t[env] = t + 1
            buffer.add(obs, next_obs, action, reward, done, infos, tuple(states), start, log_prob)
            self.n_added += 1

    @property
    def newest_k(self) -> int:
        return self.k0 + self.n_added - 1


def make_buffer(n_rows: int, n_envs: int, **kwargs) -> SequenceReplayBuffer:
    """A buffer of ``n_rows`` rows per env; the port's accounting (a row per step, every row sampled)
    unless ``kwargs`` say otherwise: the window tests below count rows as steps. The default replay's
    padding and held-back rows have their own tests."""
    kwargs = {"pad_episodes": False, "unsampled_newest": 0, **kwargs}
    return SequenceReplayBuffer(
        n_rows * n_envs,
        OBS_SPACE,
        ACT_SPACE,
        STATE_SIZES,
        sequence_length=L,
        device="cpu",
        n_envs=n_envs,
        **kwargs,
    )


# (n_envs, rows, steps added): not full, and wrapped around (full) with the write head mid-array.
CONFIGS = {
    "1env-notfull": (1, 60, 47),
    "2env-notfull": (2, 60, 47),
    "1env-wrapped": (1, 40, 117),
    "2env-wrapped": (2, 40, 117),
}


@pytest.fixture(params=list(CONFIGS))
def filled(request):
    n_envs, n_rows, n_steps = CONFIGS[request.param]
    buffer = make_buffer(n_rows, n_envs)
    stream = Stream(n_envs)
    stream.add_to(buffer, n_steps)
    assert buffer.full == (n_steps >= n_rows)
    assert buffer.pos == n_steps % n_rows
    return buffer, stream


def oldest_k(buffer: SequenceReplayBuffer, stream: Stream) -> int:
    return stream.newest_k - buffer.buffer_size + 1 if buffer.full else stream.k0


def decode(samples):
    obs = samples.observations.numpy()
    return obs[..., 0].round().astype(int), obs[..., 1].round().astype(int), samples.mask.numpy()


def mask_lengths(mask: np.ndarray) -> np.ndarray:
    return mask.sum(axis=0).round().astype(int)


def expected_mask_bound(stream: Stream, env: int, k0: int) -> int:
    """Longest masked-in prefix allowed from (env, k0): the episode's end, the write head and L."""
    step = stream.steps[(env, k0)]
    episode_last_k = step.first_k + step.length - 1
    return min(L, episode_last_k - k0 + 1, stream.newest_k - k0 + 1)


def sample(buffer, n, seed=0, **kwargs):
    np.random.seed(seed)
    return buffer.sample(n, **kwargs)


# ----------------------------------------------------------------------------- 1. episode boundaries


def test_windows_stay_in_one_episode_and_mask_is_a_prefix(filled):
    buffer, stream = filled
    samples = sample(buffer, 3000)
    envs, ks, mask = decode(samples)
    assert set(np.unique(mask)) <= {0.0, 1.0}
    lengths = mask_lengths(mask)
    assert lengths.min() >= 1, "every window trains at least its first step"
    positions = np.arange(L)[:, None]
    # A contiguous prefix.
    np.testing.assert_array_equal(mask, (positions < lengths[None, :]).astype(np.float32))
    for i in range(mask.shape[1]):
        m = lengths[i]
        assert np.all(envs[:m, i] == envs[0, i]), "one env column per window"
        np.testing.assert_array_equal(ks[:m, i], ks[0, i] + np.arange(m))  # consecutive steps
        episodes = {stream.steps[(envs[0, i], k)].episode for k in ks[:m, i]}
        assert len(episodes) == 1, f"window {i} crosses an episode boundary: {ks[:m, i]}"
    # Both env columns are used.
    assert set(np.unique(envs[0])) == set(range(buffer.n_envs))


# ----------------------------------------------------------------------------- 2. write head


def test_windows_never_cross_the_write_head(filled):
    buffer, stream = filled
    samples = sample(buffer, 3000, seed=1)
    envs, ks, mask = decode(samples)
    live = mask > 0
    lo, hi = oldest_k(buffer, stream), stream.newest_k
    assert ks[live].min() >= lo and ks[live].max() <= hi
    # Consecutive k inside every window (checked above) plus this range means no window runs from
    # the newest row into the oldest one. Check the newest in-progress episode is really sampled up
    # to the head (so a crossing would have shown), and that it is cut there.
    ends_at_head = (ks[0] + mask_lengths(mask) - 1) == hi
    assert ends_at_head.any()
    if buffer.full:
        # The physical end of the array is crossed by valid windows (time goes on in row 0).
        rows = ks % buffer.buffer_size
        crosses_physical_end = np.any(live[1:] & (rows[1:] < rows[:-1]), axis=0)
        assert crosses_physical_end.any()
    else:
        assert np.all((ks[live] % buffer.buffer_size) < buffer.pos)


def test_no_window_starts_at_the_oldest_row_unless_it_begins_an_episode(filled):
    buffer, stream = filled
    samples = sample(buffer, 4000, seed=2)
    envs, ks, _ = decode(samples)
    lo = oldest_k(buffer, stream)
    at_oldest = ks[0] == lo
    for env in range(buffer.n_envs):
        if stream.steps[(env, lo)].t != 0:
            assert not np.any(at_oldest & (envs[0] == env))
    if buffer.full:
        # The wrapped configs have a partial oldest episode in env 0 (its predecessor is overwritten).
        assert stream.steps[(0, lo)].t != 0


# ----------------------------------------------------------------------------- 3. masks


def test_mask_stops_at_episode_end_and_write_head(filled):
    buffer, stream = filled
    samples = sample(buffer, 4000, seed=3)
    envs, ks, mask = decode(samples)
    lengths = mask_lengths(mask)
    n_start, n_other = 0, 0
    for i in range(mask.shape[1]):
        env, k0 = envs[0, i], ks[0, i]
        bound = expected_mask_bound(stream, env, k0)
        if stream.steps[(env, k0)].t == 0:
            assert 1 <= lengths[i] <= bound
            n_start += 1
        else:
            assert lengths[i] == bound, f"window from {(env, k0)}: mask length {lengths[i]} != {bound}"
            n_other += 1
    assert n_start > 0 and n_other > 0


def test_windows_from_episode_start_have_uniform_length_1_to_L():
    buffer = make_buffer(80, 1)
    stream = Stream(1)
    stream.add_to(buffer, 75)
    samples = sample(buffer, 20_000, seed=4)
    envs, ks, mask = decode(samples)
    lengths = mask_lengths(mask)
    from_long_starts = np.array(
        [
            stream.steps[(0, k)].t == 0 and expected_mask_bound(stream, 0, k) == L
            for k in ks[0]
        ]
    )
    counts = np.bincount(lengths[from_long_starts], minlength=L + 1)[1:]
    assert counts.sum() > 2000
    np.testing.assert_allclose(counts / counts.sum(), np.full(L, 1 / L), atol=0.03)


# ----------------------------------------------------------------------------- 4. initial states


def test_initial_states_zero_at_episode_start_else_stored_state_of_previous_row(filled):
    buffer, stream = filled
    samples = sample(buffer, 3000, seed=5)
    envs, ks, _ = decode(samples)
    assert len(samples.initial_states) == len(STATE_SIZES)
    initial = [s.numpy() for s in samples.initial_states]
    lo = oldest_k(buffer, stream)
    for i in range(ks.shape[1]):
        env, k0 = envs[0, i], ks[0, i]
        if stream.steps[(env, k0)].t == 0:
            expected = [np.zeros(size, dtype=np.float32) for size in STATE_SIZES]
        else:
            assert k0 - 1 >= lo, "the previous row must still be stored"
            expected = encoded_state(env, k0 - 1)
        for j in range(len(STATE_SIZES)):
            np.testing.assert_array_equal(initial[j][i], expected[j])
    for j, size in enumerate(STATE_SIZES):
        assert samples.initial_states[j].shape == (ks.shape[1], size)


# ----------------------------------------------------------------------------- 5. next obs, dones, rest


def test_next_observations_dones_rewards_actions_log_probs(filled):
    buffer, stream = filled
    samples = sample(buffer, 3000, seed=6)
    envs, ks, mask = decode(samples)
    live = mask > 0
    next_obs = samples.next_observations.numpy()
    dones = samples.dones.numpy()
    rewards = samples.rewards.numpy()
    actions = samples.actions.numpy()
    log_probs = samples.behaviour_log_probs.numpy()
    obs = samples.observations.numpy()
    saw_termination = saw_timeout = False
    for t, i in zip(*np.nonzero(live)):
        env, k = envs[t, i], ks[t, i]
        step = stream.steps[(env, k)]
        np.testing.assert_array_equal(obs[t, i], [env, k, step.episode, step.t])
        expected_next = np.array([env, k + 0.5, step.episode, step.t + 1], np.float32)
        np.testing.assert_array_equal(next_obs[t, i], expected_next)
        is_last = step.t == step.length - 1
        assert dones[t, i] == float(is_last and not step.timeout), (env, k, step)
        saw_termination |= is_last and not step.timeout
        saw_timeout |= is_last and step.timeout
        assert rewards[t, i] == np.float32(encoded_reward(env, k))
        assert log_probs[t, i] == np.float32(encoded_log_prob(env, k))
        assert actions[t, i, 0] == np.float32(encoded_action(env, k))
    assert saw_termination and saw_timeout


def test_without_timeout_handling_timeouts_count_as_terminal():
    buffer = make_buffer(60, 2, handle_timeout_termination=False)
    stream = Stream(2)
    stream.add_to(buffer, 47)
    samples = sample(buffer, 3000, seed=7)
    envs, ks, mask = decode(samples)
    dones = samples.dones.numpy()
    saw_timeout = False
    for t, i in zip(*np.nonzero(mask > 0)):
        step = stream.steps[(envs[t, i], ks[t, i])]
        is_last = step.t == step.length - 1
        assert dones[t, i] == float(is_last)
        saw_timeout |= is_last and step.timeout
    assert saw_timeout


# ----------------------------------------------------------------------------- 6. uniform coverage


def test_a_padded_buffer_trains_every_stored_transition_equally_often():
    """The default replay's padding rows are never sampled and change nothing of the coverage."""
    buffer = make_buffer(400, 1, pad_episodes=True)
    stream = Stream(1)
    stream.add_to(buffer, 200)
    assert buffer.padding.any() and not buffer.full
    _, ks, mask = decode(sample(buffer, 40_000, seed=8))
    counts = np.bincount(ks[mask > 0], minlength=200)
    assert counts.size == 200  # every live position is a real step, never a padding row
    worst = np.abs(counts / counts.mean() - 1).max()
    assert worst < 0.12, f"not uniform: counts {counts.min()}..{counts.max()} around {counts.mean():.1f}"


@pytest.mark.parametrize("config", list(CONFIGS))
def test_every_stored_transition_is_trained_equally_often(config):
    n_envs, n_rows, n_steps = CONFIGS[config]
    buffer = make_buffer(n_rows, n_envs)
    stream = Stream(n_envs)
    stream.add_to(buffer, n_steps)
    n_windows = 40_000
    samples = sample(buffer, n_windows, seed=8)
    envs, ks, mask = decode(samples)
    live = mask > 0
    lo, hi = oldest_k(buffer, stream), stream.newest_k
    counts = np.zeros((n_envs, hi - lo + 1))
    np.add.at(counts, (envs[live], ks[live] - lo), 1)

    # Excluded (class docstring): the partial oldest episode, whose first step is overwritten.
    included = np.ones_like(counts, dtype=bool)
    n_excluded = 0
    for env in range(n_envs):
        for k in range(lo, hi + 1):
            step = stream.steps[(env, k)]
            if step.first_k < lo:
                included[env, k - lo] = False
                n_excluded += 1
    if not buffer.full:
        assert n_excluded == 0
    else:
        assert n_excluded > 0

    if not buffer.full:
        # Exact expectation: a start has weight L, any other step weight 1, each covers on average
        # L transitions, so each transition is covered W / (n_starts + n_others / L) times.
        n_total = counts.size
        n_starts = sum(stream.steps[(e, k)].t == 0 for e in range(n_envs) for k in range(lo, hi + 1))
        expected = n_windows / (n_starts + (n_total - n_starts) / L)
        np.testing.assert_allclose(counts.mean(), expected, rtol=0.02)
    covered = counts[included]
    mean = covered.mean()
    worst = np.abs(covered / mean - 1).max()
    assert worst < 0.12, f"not uniform: counts {covered.min()}..{covered.max()} around {mean:.1f}"
    # The first and last step of every (included) episode are among those checked.
    firsts = [(e, k) for (e, k), s in stream.steps.items() if lo <= k and s.t == 0 and s.first_k >= lo]
    lasts = [(e, k) for (e, k), s in stream.steps.items() if s.first_k >= lo and s.t == s.length - 1]
    assert len(firsts) >= 4 and len(lasts) >= 4
    for e, k in firsts + lasts:
        assert abs(counts[e, k - lo] / mean - 1) < 0.12


# ----------------------------------------------------------------------------- 7. reset


def test_reset_empties_the_buffer():
    buffer = make_buffer(40, 2)
    stream = Stream(2)
    stream.add_to(buffer, 117)
    assert buffer.full
    buffer.reset()
    assert buffer.pos == 0 and not buffer.full and buffer.size() == 0
    with pytest.raises(RuntimeError):
        buffer.sample(3)
    fresh = Stream(2, k0=10_000)
    fresh.add_to(buffer, 23)
    assert buffer.pos == 23 and not buffer.full
    samples = sample(buffer, 2000, seed=9)
    envs, ks, mask = decode(samples)
    # Every position (masked in or not) reads one of the new rows.
    assert ks.min() >= 10_000 and ks.max() <= fresh.newest_k
    for i in range(ks.shape[1]):
        env, k0 = envs[0, i], ks[0, i]
        if fresh.steps[(env, k0)].t == 0:
            expected = [np.zeros(size, np.float32) for size in STATE_SIZES]
        else:
            expected = encoded_state(env, k0 - 1)
        for j in range(len(STATE_SIZES)):
            np.testing.assert_array_equal(samples.initial_states[j].numpy()[i], expected[j])
        assert mask_lengths(mask[:, i : i + 1])[0] <= expected_mask_bound(fresh, env, k0)


# ----------------------------------------------------------------------------- 8. batch size


@pytest.mark.parametrize("n_envs", [1, 2])
def test_batch_size_counts_sequences(n_envs):
    buffer = make_buffer(30, n_envs)
    Stream(n_envs).add_to(buffer, 25)
    samples = buffer.sample(7)
    assert samples.observations.shape == (L, 7, 4)
    assert samples.next_observations.shape == (L, 7, 4)
    assert samples.actions.shape == (L, 7, 1)
    for name in ("dones", "rewards", "mask", "behaviour_log_probs"):
        assert getattr(samples, name).shape == (L, 7), name
    assert [s.shape for s in samples.initial_states] == [(7, 3), (7, 2)]
    assert samples.observations.device.type == "cpu"
    assert samples.observations.dtype == samples.mask.dtype == samples.initial_states[0].dtype


def test_is_an_sb3_replay_buffer():
    buffer = make_buffer(10, 1)
    assert isinstance(buffer, ReplayBuffer)
    assert buffer.handle_timeout_termination
    assert buffer.buffer_size == 10 and buffer.n_envs == 1 and buffer.sequence_length == L
    assert buffer.rnn_states[0].shape == (10, 1, 3) and buffer.rnn_states[1].shape == (10, 1, 2)


# ----------------------------------------------------------------------------- 9. bad arguments


@pytest.mark.parametrize("sequence_length", [0, -1, 2.5])
def test_bad_sequence_length(sequence_length):
    with pytest.raises(ValueError, match="sequence_length"):
        SequenceReplayBuffer(100, OBS_SPACE, ACT_SPACE, STATE_SIZES, sequence_length=sequence_length)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_buffer_smaller_than_one_window(n_envs):
    with pytest.raises(ValueError, match="buffer_size"):
        SequenceReplayBuffer(
            L * n_envs - 1, OBS_SPACE, ACT_SPACE, STATE_SIZES, sequence_length=L, n_envs=n_envs
        )
    # Exactly one window per env is fine.
    SequenceReplayBuffer(L * n_envs, OBS_SPACE, ACT_SPACE, STATE_SIZES, sequence_length=L, n_envs=n_envs)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_a_buffer_that_holds_back_every_row_is_refused(n_envs):
    # unsampled_newest rows per env are never sampled: with as many rows, training would never start
    with pytest.raises(ValueError, match=r"unsampled_newest \(100.*below the rows per env"):
        SequenceReplayBuffer(
            100 * n_envs, OBS_SPACE, ACT_SPACE, STATE_SIZES, sequence_length=L, n_envs=n_envs, unsampled_newest=100
        )
    with pytest.raises(ValueError, match=r"unsampled_newest \(105, None gives"):  # the default: 100 + L
        SequenceReplayBuffer(100, OBS_SPACE, ACT_SPACE, STATE_SIZES, sequence_length=L, max_episode_steps=100)
    buffer = SequenceReplayBuffer(
        101 * n_envs, OBS_SPACE, ACT_SPACE, STATE_SIZES, sequence_length=L, n_envs=n_envs, unsampled_newest=100
    )
    assert buffer.unsampled_newest == 100  # one row beyond them is enough


def test_optimize_memory_usage_refused():
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        SequenceReplayBuffer(
            100, OBS_SPACE, ACT_SPACE, STATE_SIZES, sequence_length=L, optimize_memory_usage=True
        )


@pytest.mark.parametrize("space", [spaces.Discrete(4), spaces.Dict({"x": OBS_SPACE})])
def test_non_box_observation_space_refused(space):
    with pytest.raises(ValueError, match="observation_space"):
        SequenceReplayBuffer(100, space, ACT_SPACE, STATE_SIZES, sequence_length=L)


@pytest.mark.parametrize("batch_size", [0, -3, 2.0])
def test_bad_batch_size(batch_size):
    buffer = make_buffer(30, 1)
    Stream(1).add_to(buffer, 10)
    with pytest.raises(ValueError, match="batch_size"):
        buffer.sample(batch_size)


def test_wrong_number_of_state_tensors_refused():
    buffer = make_buffer(30, 1)
    with pytest.raises(ValueError, match="rnn_state"):
        buffer.add(
            np.zeros((1, 4)), np.zeros((1, 4)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}],
            (np.zeros((1, 3)),), np.ones(1, dtype=bool), np.zeros(1),
        )


def test_empty_buffer_cannot_be_sampled():
    with pytest.raises(RuntimeError):
        make_buffer(30, 1).sample(4)


# ----------------------------------------------------------------------------- 10. pickling


ARRAYS = (
    "observations", "next_observations", "actions", "rewards", "dones", "timeouts",
    "episode_starts", "behaviour_log_probs",
)


def test_pickle_round_trip_keeps_everything(tmp_path):
    buffer = make_buffer(40, 2)
    Stream(2).add_to(buffer, 117)
    path = tmp_path / "buffer.pkl"
    save_to_pkl(path, buffer)
    loaded = load_from_pkl(path)
    assert isinstance(loaded, SequenceReplayBuffer)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(buffer, name), err_msg=name)
        assert getattr(loaded, name).dtype == getattr(buffer, name).dtype
    assert len(loaded.rnn_states) == len(buffer.rnn_states)
    for stored, original in zip(loaded.rnn_states, buffer.rnn_states):
        np.testing.assert_array_equal(stored, original)
    for name in ("pos", "full", "buffer_size", "n_envs", "sequence_length", "state_sizes",
                 "handle_timeout_termination"):
        assert getattr(loaded, name) == getattr(buffer, name), name
    # Same draws give the same windows.
    a, b = sample(buffer, 50, seed=10), sample(loaded, 50, seed=10)
    for x, y in zip(a, b):
        if isinstance(x, tuple):
            for u, v in zip(x, y):
                np.testing.assert_array_equal(u.numpy(), v.numpy())
        else:
            np.testing.assert_array_equal(x.numpy(), y.numpy())
    # Plain pickle too (CheckpointCallback and load_replay_buffer go through save_util).
    again = pickle.loads(pickle.dumps(buffer))
    np.testing.assert_array_equal(again.rnn_states[1], buffer.rnn_states[1])


# ----------------------------------------------------------------------------- 11. VecNormalize


def test_sample_normalises_with_vec_normalize():
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), gamma=0.9)
    venv.seed(0)
    venv.action_space.seed(0)
    obs_space, act_space = venv.observation_space, venv.action_space
    buffer = SequenceReplayBuffer(200, obs_space, act_space, (3, 2), sequence_length=L, device="cpu")
    venv.reset()
    raw_obs = venv.get_original_obs()
    start = np.ones(1, dtype=bool)
    for i in range(60):
        action = np.array([act_space.sample()])
        _, _, done, infos = venv.step(action)
        raw_next = venv.get_original_obs()
        reward = venv.get_original_reward()
        states = (np.full((1, 3), i, np.float32), np.full((1, 2), -i, np.float32))
        buffer.add(raw_obs, raw_next, action, reward, done, infos, states, start, np.zeros(1))
        raw_obs, start = raw_next, done
    raw = sample(buffer, 64, seed=11)
    normalised = sample(buffer, 64, seed=11, env=venv)
    expected_obs = venv.normalize_obs(raw.observations.numpy())
    assert not np.allclose(expected_obs, raw.observations.numpy())
    np.testing.assert_allclose(normalised.observations.numpy(), expected_obs, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        normalised.next_observations.numpy(),
        venv.normalize_obs(raw.next_observations.numpy()),
        rtol=1e-5,
        atol=1e-5,
    )
    expected_rewards = venv.normalize_reward(raw.rewards.numpy())
    assert not np.allclose(expected_rewards, raw.rewards.numpy())
    np.testing.assert_allclose(normalised.rewards.numpy(), expected_rewards, rtol=1e-5, atol=1e-5)
    # Everything else is untouched.
    for name in ("actions", "dones", "mask", "behaviour_log_probs"):
        np.testing.assert_array_equal(
            getattr(normalised, name).numpy(), getattr(raw, name).numpy(), err_msg=name
        )
    np.testing.assert_array_equal(normalised.initial_states[0].numpy(), raw.initial_states[0].numpy())


# ----------------------------------------------------------------------------- interrupted episodes


def test_windows_stop_before_an_episode_start_even_without_a_done():
    buffer = make_buffer(40, 1)
    stream = Stream(1)
    stream.add_to(buffer, 20)  # episodes of 1, 3, 5 steps, then 11 of the 12-step episode: interrupted
    interrupted_at = stream.newest_k
    fresh = Stream(1, k0=interrupted_at + 1)
    fresh.add_to(buffer, 10)  # new episode starts (episode_start True), the row before has done False
    assert buffer.episode_starts[interrupted_at + 1, 0] and not buffer.dones[interrupted_at, 0]
    samples = sample(buffer, 2000, seed=12)
    _, ks, mask = decode(samples)
    live = mask > 0
    crossing = (ks[0] <= interrupted_at) & np.any(live & (ks > interrupted_at), axis=0)
    assert not crossing.any(), f"{crossing.sum()} windows cross, e.g. steps {ks[:, crossing][:, 0]}"


def test_pickle_keeps_only_written_rows_until_full():
    """Checkpoints of a partly filled buffer are small; loading restores the full-size arrays."""
    import pickle

    buffer = make_buffer(4000, 1)
    Stream(1).add_to(buffer, 30)
    full_size = sum(v.nbytes for v in vars(buffer).values() if isinstance(v, np.ndarray))
    full_size += sum(a.nbytes for a in buffer.rnn_states)
    data = pickle.dumps(buffer)
    assert len(data) < full_size / 20
    restored = pickle.loads(data)
    for key, value in vars(buffer).items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(getattr(restored, key), value)
            assert getattr(restored, key).dtype == value.dtype
    for stored, back in zip(buffer.rnn_states, restored.rnn_states):
        np.testing.assert_array_equal(stored, back)
    assert restored.pos == buffer.pos and not restored.full
    Stream(1, k0=30).add_to(restored, 5)  # it keeps working
    assert restored.pos == 35


# ----------------------------------------------------------------------------- the original's replay
def test_pad_episodes_charges_L_minus_1_rows_per_episode_and_never_samples_them():
    buffer = make_buffer(60, 1, pad_episodes=True)
    stream = Stream(1)
    stream.add_to(buffer, 20)  # episodes of 1, 3, 5, 12 steps: four ends, (L - 1) rows each
    finished = 4 if sum(EPISODE_LENGTHS[0][:4]) <= 20 else 3
    assert buffer.pos == 20 + finished * (L - 1)
    assert buffer.padding[: buffer.pos, 0].sum() == finished * (L - 1)
    samples = sample(buffer, 400)
    env, k, mask = decode(samples)
    live = mask > 0
    # Nothing live was ever a padding row: after a wrap those hold stale steps, so every live
    # position must be a step newer than the oldest one kept
    wrapped = make_buffer(40, 1, pad_episodes=True)
    wrapped_stream = Stream(1)
    wrapped_stream.add_to(wrapped, 117)
    _, k_wrapped, mask_wrapped = decode(sample(wrapped, 400))
    assert wrapped.full and (k_wrapped[mask_wrapped > 0] > wrapped_stream.newest_k - 40).all()
    # Every live position is a real step of one episode, masked at its end as without padding
    for j in range(k.shape[1]):
        k0 = k[0, j]
        assert mask_lengths(mask[:, j : j + 1])[0] <= expected_mask_bound(stream, 0, k0)
        assert (np.diff(k[live[:, j], j]) == 1).all()
    # Capacity: a small padded buffer wraps (drops old episodes) earlier than an unpadded one
    small_padded, small = make_buffer(30, 1, pad_episodes=True), make_buffer(30, 1)
    Stream(1).add_to(small_padded, 25)
    Stream(1).add_to(small, 25)
    assert small_padded.full and not small.full


def test_unsampled_newest_rows_are_never_live():
    buffer = make_buffer(60, 1, unsampled_newest=7)
    stream = Stream(1)
    stream.add_to(buffer, 47)
    _, k, mask = decode(sample(buffer, 500))
    assert k[mask > 0].max() <= stream.newest_k - 7
    assert k[mask > 0].max() == stream.newest_k - 7  # and the rows before them still are


def test_the_default_replay_is_the_authors_with_one_env_and_unpadded_with_several():
    defaults = dict(pad_episodes=None, unsampled_newest=None)  # SequenceReplayBuffer's own defaults
    one = make_buffer(60, 1, max_episode_steps=20, **defaults)
    assert one.pad_episodes and one.unsampled_newest == 20 + L
    several = make_buffer(60, 2, max_episode_steps=20, **defaults)
    assert not several.pad_episodes and several.unsampled_newest == 20 + L
    # without a known episode limit nothing is held back; the port's replay is two arguments away
    assert make_buffer(60, 1, **defaults).unsampled_newest == 0
    port = make_buffer(60, 1, max_episode_steps=20, pad_episodes=False, unsampled_newest=0)
    assert not port.pad_episodes and port.unsampled_newest == 0
    # the default pads: the same steps fill a padded buffer's rows sooner, and the newest rows are never live
    stream = Stream(1)
    stream.add_to(one, 40)
    stream_port = Stream(1)
    stream_port.add_to(port, 40)
    assert one.full and not port.full
    _, k, mask = decode(sample(one, 400))
    # the newest 25 rows: episode 6's 10 steps (k 30-39), 4 padding rows, episode 5's 7 steps
    # (k 23-29) and the 4 padding rows after episode 4, which ends at k = 22
    assert k[mask > 0].max() == 22


@pytest.mark.parametrize("kwargs, match", [
    (dict(pad_episodes=True, n_envs=2), "pad_episodes"),
    (dict(pad_episodes="yes"), "pad_episodes must be None"),
    (dict(unsampled_newest=-1), "unsampled_newest"),
    (dict(max_episode_steps=0), "max_episode_steps"),
])
def test_original_replay_options_are_checked(kwargs, match):
    n_envs = kwargs.pop("n_envs", 1)
    with pytest.raises(ValueError, match=match):
        make_buffer(60, n_envs, **kwargs)


def test_first_step_states_are_the_stored_states_of_the_first_row(filled):
    buffer, stream = filled
    samples = sample(buffer, 64)
    env, k, mask = decode(samples)
    lengths = mask_lengths(mask)
    for j in range(k.shape[1]):
        expected = encoded_state(env[0, j], k[0, j])
        for stored, value in zip(samples.first_step_states, expected):
            np.testing.assert_array_equal(stored[j].numpy(), value)
        step = stream.steps[(env[0, j], k[0, j])]
        # the original starts pass B from zeros only in windows at an episode start shorter than L
        short_start = step.t == 0 and samples.initial_states[0][j].abs().sum() == 0 and lengths[j] < L
        if step.t != 0:
            assert bool(samples.stored_next_start[j])
        elif short_start and expected_mask_bound(stream, env[0, j], k[0, j]) == L:
            assert not bool(samples.stored_next_start[j])
