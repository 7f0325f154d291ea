"""Replay buffer that keeps every step in order, with the recurrent state, for replaying windows."""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_remaster.common.type_aliases import SequenceReplayBufferSamples


class SequenceReplayBuffer(ReplayBuffer):
    """
    SB3 replay buffer that also stores, for every step, the recurrent state that produced the
    action, the episode-start flag and the behaviour policy's log-density of the action, and samples
    windows of consecutive steps of one env (the paper's "dispersed replay").

    Layout: as in ``ReplayBuffer``, row ``pos`` holds one step of every env, so each env column is
    that env's time stream. ``rnn_states[i][row, env]`` is tensor ``i`` of the state *after* the
    network consumed ``observations[row, env]``: the state that produced ``actions[row, env]``.

    Sampling (what the original's padding of L-1 slots after each episode achieves, without
    spending capacity on padding): a window of ``sequence_length`` steps starts at a uniformly drawn
    step of one env column, and positions past the episode's last step or past the write head are
    masked out. A start at an episode's first step is drawn ``sequence_length`` times as often and
    then keeps a uniformly drawn length 1..L. Together this trains every stored transition in the
    same expected number of windows, and every window starts either from a zero state (episode
    start) or from the stored state of the step before it. Windows never cross an episode boundary
    or the write head, and never start at the oldest stored step unless it begins an episode (its
    predecessor is gone).

    :param buffer_size: Max number of steps stored, over all envs (as in SB3).
    :param observation_space: Observation space (a ``Box``).
    :param action_space: Action space.
    :param state_sizes: Size of each tensor of the recurrent state (``RecurrentCore.state_sizes``).
    :param sequence_length: Length L of the sampled windows (paper: 25).
    :param device: PyTorch device for the sampled tensors.
    :param n_envs: Number of parallel environments.
    :param optimize_memory_usage: Not supported (next observations are needed per row); must be False.
    :param handle_timeout_termination: Treat time-outs as non-terminal (bootstrap), see SB3 issue #284.
    :param pad_episodes: Charge ``sequence_length - 1`` rows of capacity after every finished
        episode, as the authors' padding slots do (they are never sampled), so an episode of T steps
        takes T + L - 1 rows; one env only. ``None`` (default): True with one env, False with several
        (their rows are shared, so there is nothing to pad). False: capacity counts real transitions
        (the port's accounting, which holds more and older episodes at the same ``buffer_size``).
    :param unsampled_newest: Never sample the newest this many rows (padding rows included): windows
        are masked as if the write head were that far back, as the authors' code, which samples a
        step only once its episode's length is known. ``None`` (default): ``max_episode_steps +
        sequence_length`` (153 on the paper's task), or 0 when ``max_episode_steps`` is not known.
        0: every stored row can be sampled. It must be below ``buffer_size // n_envs``, the rows per
        env (else nothing could ever be sampled).
    :param max_episode_steps: The env's episode limit (its ``TimeLimit``), for ``unsampled_newest=None``;
        ``ReMASTER`` passes the env's.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        state_sizes: tuple[int, ...],
        sequence_length: int = 25,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        pad_episodes: bool | None = None,
        unsampled_newest: int | None = None,
        max_episode_steps: int | None = None,
    ) -> None:
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(f"SequenceReplayBuffer needs a Box observation_space, got {observation_space}")
        if optimize_memory_usage:
            raise ValueError("optimize_memory_usage=True is not supported by SequenceReplayBuffer; use False")
        if (
            not (isinstance(sequence_length, (int, np.integer)) and not isinstance(sequence_length, bool))
            or sequence_length < 1
        ):
            raise ValueError(f"sequence_length must be an integer >= 1, got {sequence_length!r}")
        if pad_episodes not in (None, True, False):
            raise ValueError(f"pad_episodes must be None (pad with one env), True or False, got {pad_episodes!r}")
        if pad_episodes is None:
            pad_episodes = n_envs == 1
        if pad_episodes and n_envs != 1:
            raise ValueError(f"pad_episodes=True needs n_envs=1 (rows are shared by the envs), got n_envs={n_envs}")
        if max_episode_steps is not None and not (
            isinstance(max_episode_steps, (int, np.integer)) and max_episode_steps >= 1
        ):
            raise ValueError(f"max_episode_steps must be None or an integer >= 1, got {max_episode_steps!r}")
        if unsampled_newest is None:
            unsampled_newest = 0 if max_episode_steps is None else int(max_episode_steps) + int(sequence_length)
        if not (isinstance(unsampled_newest, (int, np.integer)) and unsampled_newest >= 0):
            raise ValueError(
                f"unsampled_newest must be None (max_episode_steps + sequence_length) or an integer >= 0, "
                f"got {unsampled_newest!r}"
            )
        if buffer_size // n_envs < sequence_length:
            raise ValueError(
                f"buffer_size ({buffer_size}) must hold at least one window of sequence_length "
                f"({sequence_length}) steps per env (n_envs={n_envs}): use buffer_size >= {sequence_length * n_envs}"
            )
        if unsampled_newest >= buffer_size // n_envs:  # else no row is ever sampleable: training never starts
            raise ValueError(
                f"unsampled_newest ({unsampled_newest}, None gives max_episode_steps + sequence_length) must be "
                f"below the rows per env, buffer_size // n_envs ({buffer_size} // {n_envs}): use a larger "
                "buffer_size or a smaller unsampled_newest"
            )
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.sequence_length = int(sequence_length)
        self.state_sizes = tuple(int(size) for size in state_sizes)
        self.rnn_states = tuple(
            np.zeros((self.buffer_size, self.n_envs, size), dtype=np.float32) for size in self.state_sizes
        )
        self.episode_starts = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        self.behaviour_log_probs = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.pad_episodes = bool(pad_episodes)
        self.unsampled_newest = int(unsampled_newest)
        #: Rows that hold padding (pad_episodes), never a window's start
        self.padding = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        #: Per row, the episodes finished (over all envs) since the last ``reset`` when it was written:
        #: the age of the data, ``mean_stored_episode``, without a pass over the buffer
        self.stored_at_episode = np.zeros((self.buffer_size, self.n_envs), dtype=np.int64)
        self.finished_episodes = 0
        self._stored_episode_sum = 0
        self._stored_transitions = 0

    def __getstate__(self) -> dict[str, Any]:
        # Pickle (save_replay_buffer, checkpoints) only the rows written so far: at the paper's size
        # the arrays take ~660 MB, most of it still zeros early in a phase
        state = self.__dict__.copy()
        if not self.full:
            trimmed = [k for k, v in state.items() if isinstance(v, np.ndarray) and v.shape[:1] == (self.buffer_size,)]
            for key in trimmed:
                state[key] = state[key][: self.pos].copy()
            state["rnn_states"] = tuple(array[: self.pos].copy() for array in self.rnn_states)
            state["_trimmed_arrays"] = trimmed
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        trimmed = state.pop("_trimmed_arrays", None)
        if trimmed is not None:

            def padded(array: np.ndarray) -> np.ndarray:
                full = np.zeros((state["buffer_size"], *array.shape[1:]), dtype=array.dtype)
                full[: len(array)] = array
                return full

            for key in trimmed:
                state[key] = padded(state[key])
            state["rnn_states"] = tuple(padded(array) for array in state["rnn_states"])
        # Buffers pickled before the original's replay options existed
        state.setdefault("pad_episodes", False)
        state.setdefault("unsampled_newest", 0)
        state.setdefault("padding", np.zeros((state["buffer_size"], state["n_envs"]), dtype=bool))
        if "stored_at_episode" not in state:  # buffers pickled before the age of data was kept
            state["stored_at_episode"] = np.zeros((state["buffer_size"], state["n_envs"]), dtype=np.int64)
            written = state["buffer_size"] if state["full"] else state["pos"]
            state["finished_episodes"] = 0
            state["_stored_episode_sum"] = 0
            state["_stored_transitions"] = int((~state["padding"][:written]).sum())
        self.__dict__.update(state)

    def reset(self) -> None:
        super().reset()
        self.finished_episodes = 0
        self._stored_episode_sum = 0
        self._stored_transitions = 0

    @property
    def stored_transitions(self) -> int:
        """Real transitions stored (padding rows left out), over all envs."""
        return self._stored_transitions

    @property
    def mean_stored_episode(self) -> float:
        """Mean, over the stored transitions, of the episodes finished when each was written (nan if empty):
        with ``finished_episodes``, the age of the data in episodes."""
        return self._stored_episode_sum / self._stored_transitions if self._stored_transitions else float("nan")

    @property
    def can_sample(self) -> bool:
        """Whether a row is stored beyond the newest ``unsampled_newest`` ones (``sample`` needs one)."""
        return (self.buffer_size if self.full else self.pos) > self.unsampled_newest

    def _forget_row(self) -> None:
        """Take row ``pos``, about to be overwritten, out of the running sums of the age of data."""
        if self.full and not self.padding[self.pos, 0]:
            self._stored_episode_sum -= int(self.stored_at_episode[self.pos].sum())
            self._stored_transitions -= self.n_envs

    def add(  # type: ignore[override]
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        rnn_state: tuple[np.ndarray, ...],
        episode_start: np.ndarray,
        behaviour_log_prob: np.ndarray,
    ) -> None:
        """
        Store one step of every env.

        :param rnn_state: The state that produced ``action``, each tensor (n_envs, size_i).
        :param episode_start: (n_envs,) True where ``obs`` is the first observation of an episode.
        :param behaviour_log_prob: (n_envs,) log-density of ``action`` under the behaviour policy.
        """
        if len(rnn_state) != len(self.rnn_states):
            raise ValueError(f"rnn_state must have {len(self.rnn_states)} tensors, got {len(rnn_state)}")
        for storage, tensor in zip(self.rnn_states, rnn_state):
            storage[self.pos] = tensor
        self.episode_starts[self.pos] = episode_start
        self.behaviour_log_probs[self.pos] = behaviour_log_prob
        self._forget_row()
        self.padding[self.pos] = False
        self.stored_at_episode[self.pos] = self.finished_episodes
        self._stored_episode_sum += self.finished_episodes * self.n_envs
        self._stored_transitions += self.n_envs
        self.finished_episodes += int(np.count_nonzero(done))
        super().add(obs, next_obs, action, reward, done, infos)  # writes row `pos`, then advances it
        if self.pad_episodes and done[0]:
            # The original's L - 1 padding slots: rows that end every window reaching them (done)
            for _ in range(self.sequence_length - 1):
                self._forget_row()
                self.padding[self.pos] = True
                self.episode_starts[self.pos] = False
                self.dones[self.pos] = 1.0
                self.timeouts[self.pos] = 0.0
                self.pos += 1
                if self.pos == self.buffer_size:
                    self.full, self.pos = True, 0

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> SequenceReplayBufferSamples:  # type: ignore[override]
        """
        Sample windows.

        :param batch_size: Number of **windows** (sequences), each of ``sequence_length`` steps; the
            paper's 16 sequences of 25 steps are ``batch_size=16``.
        :param env: VecNormalize to normalise the observations and rewards at sample time.
        """
        if not (isinstance(batch_size, (int, np.integer)) and not isinstance(batch_size, bool)) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        n_stored = self.buffer_size if self.full else self.pos
        oldest = self.pos if self.full else 0
        # Rows the original would not sample yet count as not stored (unsampled_newest)
        held_back = min(n_stored, self.unsampled_newest)
        n_stored -= held_back
        if n_stored == 0:
            raise RuntimeError(
                "Cannot sample from an empty SequenceReplayBuffer"
                + (f" (its {held_back} rows are all held back by unsampled_newest)" if held_back else "")
            )
        starts, env_indices, lengths = self._sample_window_starts(batch_size, n_stored, oldest)
        return self._get_windows(starts, env_indices, lengths, n_stored, oldest, env)

    def _sample_window_starts(
        self, n_windows: int, n_stored: int, oldest: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw window starts (as ages: 0 = oldest stored step) by rejection, see the class docstring."""
        seq_len = self.sequence_length
        ages, envs, lengths = [], [], []
        n_found = 0
        for _ in range(1_000):
            n_candidates = 4 * n_windows * seq_len
            age = np.random.randint(0, n_stored, size=n_candidates)
            env_index = np.random.randint(0, self.n_envs, size=n_candidates)
            rows = (oldest + age) % self.buffer_size
            is_start = self.episode_starts[rows, env_index]
            # An episode start has weight L (accepted always), any other step weight 1 (accepted
            # with probability 1/L) and needs its predecessor, so it cannot be the oldest step.
            accept = is_start | ((np.random.randint(0, seq_len, size=n_candidates) == 0) & (age > 0))
            if self.pad_episodes:
                accept &= ~self.padding[rows, env_index]
            length = np.where(is_start, np.random.randint(1, seq_len + 1, size=n_candidates), seq_len)
            ages.append(age[accept])
            envs.append(env_index[accept])
            lengths.append(length[accept])
            n_found += int(accept.sum())
            if n_found >= n_windows:
                return (
                    np.concatenate(ages)[:n_windows],
                    np.concatenate(envs)[:n_windows],
                    np.concatenate(lengths)[:n_windows],
                )
        raise RuntimeError(
            "SequenceReplayBuffer found no valid window start: it holds only the middle of an episode "
            "whose first step is gone; add more steps before sampling"
        )

    def _get_windows(  # type: ignore[override]
        self,
        start_ages: np.ndarray,
        env_indices: np.ndarray,
        lengths: np.ndarray,
        n_stored: int,
        oldest: int,
        env: VecNormalize | None = None,
    ) -> SequenceReplayBufferSamples:
        seq_len = self.sequence_length
        offsets = np.arange(seq_len)[:, None]
        ages = start_ages[None, :] + offsets  # (seq_len, n_seq)
        inside = ages < n_stored  # positions not past the write head
        rows = (oldest + np.minimum(ages, n_stored - 1)) % self.buffer_size
        # Each (row, env) as one index into the arrays' first two axes flattened (one take per array
        # instead of indexing with two broadcast index arrays)
        index = rows * self.n_envs + env_indices
        previous_index = (rows[0] - 1) % self.buffer_size * self.n_envs + env_indices

        def gather(array: np.ndarray, where: np.ndarray = index) -> np.ndarray:
            return array.reshape(-1, *array.shape[2:]).take(where, axis=0)

        dones, episode_starts = gather(self.dones), gather(self.episode_starts)
        # A position is live if no episode boundary lies before it: a done (time-outs included) on
        # an earlier position, or an episode start after position 0 (an episode cut short without
        # a done, e.g. by an env reset at the start of `learn`).
        boundary = np.zeros(rows.shape, dtype=bool)
        boundary[1:] = (dones[:-1] > 0) | episode_starts[1:]
        ended_before = np.cumsum(boundary, axis=0) > 0
        mask = inside & ~ended_before & (offsets < lengths[None, :])

        starts_episode = episode_starts[0][:, None]
        initial_states = tuple(
            np.where(starts_episode, 0.0, gather(storage, previous_index)) for storage in self.rnn_states
        )
        first_step_states = tuple(gather(storage, index[0]) for storage in self.rnn_states)
        # The original starts pass B from the stored state after the first step, except in windows
        # at an episode start shorter than L (its "s <= 23" windows, whose pass B starts from zeros)
        stored_next_start = ~(starts_episode[:, 0] & (lengths < seq_len))

        terminal = dones * (1.0 - gather(self.timeouts))
        data = (
            self._normalize_obs(gather(self.observations), env),
            gather(self.actions),
            self._normalize_obs(gather(self.next_observations), env),
            terminal,
            self._normalize_reward(gather(self.rewards), env),
            mask,
            gather(self.behaviour_log_probs),
        )

        def to_torch(array: Any, dtype: type = np.float32) -> th.Tensor:
            # Every array here is a new one: shared on the CPU (from_numpy is the cheapest), copied elsewhere
            return th.from_numpy(np.asarray(array, dtype=dtype)).to(self.device)

        observations, actions, next_observations, dones_, rewards, mask_, log_probs = (to_torch(a) for a in data)
        return SequenceReplayBufferSamples(
            observations=observations,
            actions=actions,
            next_observations=next_observations,
            dones=dones_,
            rewards=rewards,
            mask=mask_,
            behaviour_log_probs=log_probs,
            initial_states=tuple(to_torch(state) for state in initial_states),
            first_step_states=tuple(to_torch(state) for state in first_step_states),
            stored_next_start=to_torch(stored_next_start, np.bool_),
        )
