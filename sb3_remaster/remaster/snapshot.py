"""
The exact-resume snapshot of a ReMASTER run (``get_collection_state`` / ``set_collection_state``):
everything collection and training draw on besides the weights, the optimiser state and the replay
buffer, so that a run stopped and resumed goes on step for step. A mixin of ``ReMASTER``.
"""

from __future__ import annotations

from copy import deepcopy
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_remaster.common.noise import AnnealedOUNoise


class CollectionState:
    """The snapshot's part of ``ReMASTER``."""

    num_timesteps: int
    _episode_num: int
    _n_updates: int
    _current_progress_remaining: float
    _schedule_start_episode: int
    _warmup_start_timestep: int
    _last_obs: Any
    _last_original_obs: Any
    _last_episode_starts: Any
    _rollout_state: Any
    _ou_noise: AnnealedOUNoise
    _noise_rng: np.random.Generator
    _stats_window_size: int
    ep_info_buffer: Any
    ep_success_buffer: Any
    action_space: Any
    observation_space: Any
    env: Any
    device: th.device
    ou_theta: float
    ou_clip: float

    if TYPE_CHECKING:  # ReMASTER's (SB3's set_env, NoiseSchedules'), declared for the type checker only

        def set_env(self, env: Any, force_reset: bool = True) -> None: ...

        def _apply_noise_schedules(self) -> float: ...

    def get_collection_state(self, include_env: bool = True) -> dict[str, Any]:
        """
        A snapshot of what collection and training draw on besides the weights and optimiser state
        (``save``) and the replay buffer (``save_replay_buffer``): the step, episode and update
        counters and the progress, the last observation and episode starts, the recurrent rollout
        state, the OU noise process and its generator, SB3's episode statistics, the generators of
        the action and observation spaces, the global generators the replay sampling and the
        neuronal noise draw from (NumPy's, Python's ``random``, torch's CPU and, once initialised,
        CUDA ones), and with ``include_env`` a copy of the env, with its generator and the episode
        in progress.

        Taken between two rollouts (after ``train``, e.g. in a callback's ``_on_rollout_start``)
        together with ``save`` (and ``save_replay_buffer``), and given back to the loaded model with
        ``set_collection_state``, ``learn(..., reset_num_timesteps=False)`` goes on step for step as
        the uninterrupted ``learn`` would have, also from the middle of an episode (under an
        episode budget pass the episodes left as ``max_episodes``, and ``set_episode_budget`` for
        the schedules' progress). Taking it changes nothing in the model or the run.

        :param include_env: Include a deep copy of ``self.env`` (it must deep-copy and pickle, as a
            ``DummyVecEnv`` of ordinary envs does; a ``SubprocVecEnv`` does not).
        :return: A deep copy that pickles (with the env, if it pickles).
        """
        import random

        def generator(space: spaces.Space | None) -> np.random.Generator | None:
            return deepcopy(getattr(space, "_np_random", None))

        cuda = th.cuda.is_available() and th.cuda.is_initialized()
        state = {
            "num_timesteps": int(self.num_timesteps),
            "episode_num": int(self._episode_num),
            "n_updates": int(self._n_updates),
            "progress_remaining": float(self._current_progress_remaining),
            "schedule_start_episode": int(self._schedule_start_episode),
            "warmup_start_timestep": int(self._warmup_start_timestep),
            "last_obs": deepcopy(self._last_obs),
            "last_original_obs": deepcopy(self._last_original_obs),
            "last_episode_starts": deepcopy(self._last_episode_starts),
            "rollout_state": tuple(tensor.detach().cpu().numpy().copy() for tensor in self._rollout_state),
            "ou_noise": self._ou_noise.noise.copy(),
            "ou_rng": deepcopy(self._ou_noise.rng),
            "ep_info_buffer": None if self.ep_info_buffer is None else list(deepcopy(self.ep_info_buffer)),
            "ep_success_buffer": None if self.ep_success_buffer is None else list(self.ep_success_buffer),
            "action_space_rng": generator(self.action_space),
            "observation_space_rng": generator(self.observation_space),
            "global_rngs": {
                "python": random.getstate(),
                "numpy": np.random.get_state(),
                "torch": th.get_rng_state(),
                "cuda": th.cuda.get_rng_state_all() if cuda else None,
            },
        }
        if include_env:
            state["env"] = deepcopy(self.env)
        return state

    def set_collection_state(self, state: dict[str, Any]) -> None:
        """
        Put back a ``get_collection_state`` snapshot, on a model loaded from the ``save`` made with
        it (and its replay buffer): the env of the snapshot (if it has one) becomes the model's
        env, without a reset, and the global generators are set as they were. ``state`` is not
        changed (it can be given back again).

        :param state: What ``get_collection_state`` returned (or its unpickled copy).
        """
        import random
        from collections import deque

        if state.get("env") is not None:
            self.set_env(deepcopy(state["env"]), force_reset=False)
        self.num_timesteps = int(state["num_timesteps"])
        self._episode_num = int(state["episode_num"])
        self._n_updates = int(state["n_updates"])
        self._current_progress_remaining = float(state["progress_remaining"])
        self._schedule_start_episode = int(state["schedule_start_episode"])
        self._warmup_start_timestep = int(state["warmup_start_timestep"])
        self._last_obs = deepcopy(state["last_obs"])
        self._last_original_obs = deepcopy(state["last_original_obs"])
        self._last_episode_starts = deepcopy(state["last_episode_starts"])
        self._rollout_state = tuple(
            th.as_tensor(array, device=self.device).clone() for array in state["rollout_state"]
        )
        noise = np.array(state["ou_noise"], dtype=np.float64)
        self._noise_rng = deepcopy(state["ou_rng"])
        n_envs, action_dim = noise.shape
        self._ou_noise = AnnealedOUNoise(n_envs, action_dim, self.ou_theta, self.ou_clip, self._noise_rng)
        self._ou_noise.noise = noise
        for name in ("ep_info_buffer", "ep_success_buffer"):
            if state[name] is not None:
                setattr(self, name, deque(deepcopy(state[name]), maxlen=self._stats_window_size))
        spaces_rngs = ((self.action_space, "action_space_rng"), (self.observation_space, "observation_space_rng"))
        for space, key in spaces_rngs:
            if state[key] is not None and space is not None:
                space._np_random = deepcopy(state[key])  # gymnasium has no public setter for it
        self._apply_noise_schedules()
        rngs = state["global_rngs"]
        random.setstate(rngs["python"])
        np.random.set_state(rngs["numpy"])
        th.set_rng_state(rngs["torch"])
        if rngs["cuda"] is not None and th.cuda.is_available():
            th.cuda.set_rng_state_all(rngs["cuda"])
