"""
Recording of episodes for the analyses: the c and u of every level at every step, the actions, the
robot's positions and headings, the targets and the step at which each target was reached.

Conventions (the same as the ``.mat`` files the authors' code records every 50th episode to):

- Step ``t`` (0-based) of an episode: the network sees observation ``o_t`` at position ``p_t``,
  produces ``c_t`` and ``u_t`` of every level, and the env executes action ``a_t``. Row ``t`` of
  ``c``, ``u``, ``actions``, ``means``, ``values``, ``rewards`` and ``observations`` belongs to that
  step. ``positions`` and ``headings`` have one more row per episode (``p_0 ... p_T``).
- ``reach_steps[e, k]`` is the step ``t`` whose action reached the ``k``-th target of the sequence
  (its reward is ``rewards[t]``), or -1. In a completed episode the last reach is the last step.
- ``c`` of a level is the core's state tensor that is the level's output
  (``policy.core.level_output_state_names()``), ``u`` the MTSRNN's pre-activation state ``u_l``;
  for the LSTM (one level) ``c0`` is its output ``h`` and ``u0`` its cell state ``c``.
- ``meta`` holds, besides the labels, the env's ``field_size`` and ``target_radius`` (recordings
  written before they were stored: the env's values for the recorded ``env_kwargs``).

Storage: one ``.npz`` file, plain arrays only (no pickle). Ragged per-step arrays are concatenated
over episodes; ``episode_offsets`` (``n_episodes + 1``) delimits them, and the position arrays use
``episode_offsets + arange(n_episodes + 1)``. Metadata is one JSON string (``meta_json``).
"""

from __future__ import annotations

import inspect
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_remaster.common.recurrent_cores import LSTMCore
from sb3_remaster.envs import COLOURS, ENV_ID, SequentialTargetsEnv

if TYPE_CHECKING:
    from sb3_remaster import ReMASTER

FORMAT_VERSION = 1

Clamp = Mapping[int, tuple[Any, Any]]


def _policy_of(model: Any) -> Any:
    """The ReMASTERPolicy of a ReMASTER model (or the policy itself)."""
    return getattr(model, "policy", model)


def _episodes_done(model: Any, default: int) -> int:
    """The episodes the model has trained (``ReMASTER.episode_num``; ``default`` for a bare policy)."""
    return int(getattr(model, "episode_num", default))


def env_geometry(env_kwargs: Mapping[str, Any] | None = None) -> dict[str, float]:
    """The env's ``field_size`` and ``target_radius`` with these arguments (``gym.make(ENV_ID, ...)``)."""
    env = SequentialTargetsEnv(**dict(env_kwargs or {}))
    try:
        return {"field_size": float(env.field_size), "target_radius": float(env.target_radius)}
    finally:
        env.close()


def can_clamp(policy: Any) -> bool:
    """Whether the policy's core can hold levels fixed (its ``forward`` takes ``clamp``: the MTSRNN)."""
    return "clamp" in inspect.signature(policy.core.forward).parameters


def describe_variant(model: Any) -> str:
    """The paper's name of the model's variant: ReMASTER, ReMASTER-single V, ReMASTER-det. or LSTM."""
    policy = _policy_of(model)
    if isinstance(policy.core, LSTMCore):
        return "LSTM"
    if getattr(model, "single_value", False):
        return "ReMASTER-single V"
    noise_std = getattr(policy.core, "noise_std", None)
    if noise_std is not None and all(float(s) == 0.0 for s in noise_std):
        return "ReMASTER-det."
    return "ReMASTER"


def level_names(n_levels: int) -> list[str]:
    """Readable names of the levels, lowest first: ``["low", "high"]`` for the paper's two levels."""
    if n_levels == 1:
        return ["single"]
    if n_levels == 2:
        return ["low", "high"]
    return [
        f"level {i + 1}" + (" (low)" if i == 0 else " (high)" if i == n_levels - 1 else "")
        for i in range(n_levels)
    ]


@dataclass
class EpisodeRecording:
    """
    Recorded episodes (see the module docstring for the conventions). Build one with
    :func:`record_episodes`, :class:`RecordEpisodesCallback` or :meth:`load`.
    """

    meta: dict[str, Any]
    episode_offsets: np.ndarray  # (E + 1,) int64
    c: list[np.ndarray]  # per level (N, size_l) float32
    u: list[np.ndarray]  # per level (N, size_l) float32
    actions: np.ndarray  # (N, action_dim) executed actions
    means: np.ndarray  # (N, action_dim) policy means
    values: np.ndarray  # (N, n_levels) value of every level
    rewards: np.ndarray  # (N,)
    observations: np.ndarray  # (N, obs_dim)
    positions: np.ndarray  # (N + E, 2)
    headings: np.ndarray  # (N + E,)
    targets: np.ndarray  # (E, 3, 2), colours in R, G, B order
    reach_steps: np.ndarray  # (E, len(sequence)) int64, -1 where not reached
    success: np.ndarray  # (E,) bool: completed within the env's success_steps
    terminated: np.ndarray  # (E,) bool
    episode_index: np.ndarray  # (E,) int64: training episode number, or rollout number
    scene_seed: np.ndarray  # (E,) int64: seed of env.reset (-1: unknown)
    _cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    # ----- shape --------------------------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return len(self.episode_offsets) - 1

    @property
    def n_levels(self) -> int:
        return len(self.c)

    @property
    def sequence(self) -> str:
        return str(self.meta["sequence"])

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.episode_offsets)

    @property
    def completed(self) -> np.ndarray:
        """Episodes in which every target of the sequence was reached (within any number of steps)."""
        return np.all(self.reach_steps >= 0, axis=1)

    def level_name(self, level: int) -> str:
        return level_names(self.n_levels)[level]

    def _geometry(self, key: str) -> float:
        if key in self.meta:
            return float(self.meta[key])
        if "geometry" not in self._cache:  # a recording from before the env's geometry was stored
            self._cache["geometry"] = env_geometry(self.meta.get("env_kwargs"))
        return self._cache["geometry"][key]

    @property
    def field_size(self) -> float:
        """Side of the recorded env's square field."""
        return self._geometry("field_size")

    @property
    def target_radius(self) -> float:
        """The recorded env's target radius: a target is reached strictly within it."""
        return self._geometry("target_radius")

    def steps(self, episode: int) -> slice:
        return slice(int(self.episode_offsets[episode]), int(self.episode_offsets[episode + 1]))

    def position_steps(self, episode: int) -> slice:
        return slice(
            int(self.episode_offsets[episode]) + episode, int(self.episode_offsets[episode + 1]) + episode + 1
        )

    def _take(self, steps: Any, positions: Any, episodes: Any) -> dict[str, Any]:
        """Every per-step, per-position and per-episode array at the given indices (or slices)."""
        return dict(
            c=[c[steps] for c in self.c],
            u=[u[steps] for u in self.u],
            actions=self.actions[steps],
            means=self.means[steps],
            values=self.values[steps],
            rewards=self.rewards[steps],
            observations=self.observations[steps],
            positions=self.positions[positions],
            headings=self.headings[positions],
            targets=self.targets[episodes],
            reach_steps=self.reach_steps[episodes],
            success=self.success[episodes],
            terminated=self.terminated[episodes],
            episode_index=self.episode_index[episodes],
            scene_seed=self.scene_seed[episodes],
        )

    def episode(self, episode: int) -> dict[str, Any]:
        """All arrays of one episode, as a dict (its flags and numbers as Python scalars)."""
        fields = self._take(self.steps(episode), self.position_steps(episode), episode)
        for key, kind in (("success", bool), ("terminated", bool), ("episode_index", int), ("scene_seed", int)):
            fields[key] = kind(fields[key])
        return fields

    # ----- derived per-step quantities ---------------------------------------------------------
    def subgoal_index(self, episode: int) -> np.ndarray:
        """Per step, the place in the sequence of the target being pursued (len(sequence) after the last)."""
        length = int(self.lengths[episode])
        reaches = self.reach_steps[episode]
        t = np.arange(length)
        # Steps up to and including a reach belong to that target's segment
        return np.sum((reaches[None, :] >= 0) & (reaches[None, :] < t[:, None]), axis=1)

    def subgoal_distance(self, episode: int) -> np.ndarray:
        """Per step, the robot's distance (at p_t) to the target being pursued (NaN after the last)."""
        goal = self.subgoal_index(episode)
        pos = self.positions[self.position_steps(episode)][:-1]
        out = np.full(len(goal), np.nan)
        for k, letter in enumerate(self.sequence):
            mask = goal == k
            target = self.targets[episode, COLOURS.index(letter)]
            out[mask] = np.linalg.norm(pos[mask] - target, axis=1)
        return out

    # ----- selection ---------------------------------------------------------------------------
    def subset(self, episodes: Sequence[int] | np.ndarray) -> EpisodeRecording:
        """A recording of the given episodes (in that order)."""
        episodes = np.asarray(episodes, dtype=np.int64).reshape(-1)
        step_idx = [np.arange(*self.steps(int(e)).indices(len(self.rewards))) for e in episodes]
        pos_idx = [np.arange(*self.position_steps(int(e)).indices(len(self.headings))) for e in episodes]
        steps = np.concatenate(step_idx) if step_idx else np.zeros(0, np.int64)
        pos = np.concatenate(pos_idx) if pos_idx else np.zeros(0, np.int64)
        offsets = np.concatenate([[0], np.cumsum([len(i) for i in step_idx], dtype=np.int64)]).astype(
            np.int64
        )
        return EpisodeRecording(meta=dict(self.meta), episode_offsets=offsets, **self._take(steps, pos, episodes))

    def select(
        self, which: str = "successful", last: int | None = None, every: int | None = None
    ) -> tuple[EpisodeRecording, str]:
        """
        Episodes for an analysis.

        :param which: ``"successful"`` (sequence completed within the env's success steps, the
            paper's choice), ``"completed"`` (every target reached, any length) or ``"all"``.
        :param last: Keep only the episodes among the last ``last`` episode numbers of the
            recording (``episode_index >= max - last + 1``), as the paper's "last 1,000 episodes";
            ``None`` keeps all.
        :param every: Keep only episode numbers that are multiples of this (the paper's PCA used
            episodes 11000, 11100, ...: ``every=100``).
        :return: The selected recording and a one-line description of the selection.
        """
        if which not in ("successful", "completed", "all"):
            raise ValueError(f"selection must be 'successful', 'completed' or 'all', got {which!r}")
        mask = np.ones(self.n_episodes, dtype=bool)
        window = ""
        if last is not None and self.n_episodes:
            first = int(self.episode_index.max()) - int(last) + 1
            mask &= self.episode_index >= first
            window = f" with episode number >= {first}"
        if every is not None and every > 1:
            mask &= self.episode_index % int(every) == 0
            window += f" (episode numbers divisible by {int(every)})"
        if which == "successful":
            mask &= self.success
        elif which == "completed":
            mask &= self.completed
        chosen = np.flatnonzero(mask)
        text = f"{len(chosen)} {which} of {self.n_episodes} recorded episodes{window}"
        return self.subset(chosen), text

    # ----- assembling and files ----------------------------------------------------------------
    @classmethod
    def from_episodes(
        cls, episodes: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]
    ) -> EpisodeRecording:
        """Assemble a recording from per-episode dicts (the keys of :meth:`episode`)."""
        meta = dict(meta)
        level_sizes = [int(s) for s in meta["level_sizes"]]
        n_seq = len(meta["sequence"])
        obs_dim = int(meta.get("obs_dim", 12))
        action_dim = int(meta.get("action_dim", 2))
        lengths = [len(ep["rewards"]) for ep in episodes]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)

        def cat(key: str, shape: tuple[int, ...], dtype: Any, level: int | None = None) -> np.ndarray:
            parts = [np.asarray(ep[key] if level is None else ep[key][level], dtype=dtype) for ep in episodes]
            if not parts:
                return np.zeros((0, *shape), dtype=dtype)
            return np.concatenate([p.reshape(-1, *shape) for p in parts]).astype(dtype)

        n_levels = len(level_sizes)
        return cls(
            meta=meta,
            episode_offsets=offsets,
            c=[cat("c", (size,), np.float32, level) for level, size in enumerate(level_sizes)],
            u=[cat("u", (size,), np.float32, level) for level, size in enumerate(level_sizes)],
            actions=cat("actions", (action_dim,), np.float32),
            means=cat("means", (action_dim,), np.float32),
            values=cat("values", (n_levels,), np.float32),
            rewards=cat("rewards", (), np.float32),
            observations=cat("observations", (obs_dim,), np.float32),
            positions=cat("positions", (2,), np.float64),
            headings=cat("headings", (), np.float64),
            targets=np.asarray([ep["targets"] for ep in episodes], dtype=np.float64).reshape(-1, 3, 2),
            reach_steps=np.asarray([ep["reach_steps"] for ep in episodes], dtype=np.int64).reshape(-1, n_seq),
            success=np.asarray([bool(ep["success"]) for ep in episodes], dtype=bool),
            terminated=np.asarray([bool(ep["terminated"]) for ep in episodes], dtype=bool),
            episode_index=np.asarray([int(ep["episode_index"]) for ep in episodes], dtype=np.int64),
            scene_seed=np.asarray([int(ep.get("scene_seed", -1)) for ep in episodes], dtype=np.int64),
        )

    @classmethod
    def concatenate(cls, recordings: Sequence[EpisodeRecording]) -> EpisodeRecording:
        """Join recordings of the same network (the first one's metadata is kept)."""
        if not recordings:
            raise ValueError("nothing to concatenate")
        episodes = [rec.episode(i) for rec in recordings for i in range(rec.n_episodes)]
        return cls.from_episodes(episodes, recordings[0].meta)

    def save(self, path: str | os.PathLike) -> str:
        """Write one compressed ``.npz`` (plain arrays, no pickle); returns the path written."""
        path = os.fspath(path)
        if not path.endswith(".npz"):
            path += ".npz"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        arrays: dict[str, Any] = dict(  # Any: numpy types savez's **kwds as its allow_pickle flag
            meta_json=np.array(json.dumps({**self.meta, "format_version": FORMAT_VERSION})),
            episode_offsets=self.episode_offsets,
            actions=self.actions,
            means=self.means,
            values=self.values,
            rewards=self.rewards,
            observations=self.observations,
            positions=self.positions,
            headings=self.headings,
            targets=self.targets,
            reach_steps=self.reach_steps,
            success=self.success,
            terminated=self.terminated,
            episode_index=self.episode_index,
            scene_seed=self.scene_seed,
        )
        for level in range(self.n_levels):
            arrays[f"c{level}"] = self.c[level]
            arrays[f"u{level}"] = self.u[level]
        tmp = path[: -len(".npz")] + ".tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)  # a reader never sees a half-written file
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> EpisodeRecording:
        with np.load(os.fspath(path), allow_pickle=False) as data:
            meta = json.loads(str(data["meta_json"][()]))
            n_levels = len(meta["level_sizes"])
            return cls(
                meta=meta,
                episode_offsets=data["episode_offsets"],
                c=[data[f"c{level}"] for level in range(n_levels)],
                u=[data[f"u{level}"] for level in range(n_levels)],
                actions=data["actions"],
                means=data["means"],
                values=data["values"],
                rewards=data["rewards"],
                observations=data["observations"],
                positions=data["positions"],
                headings=data["headings"],
                targets=data["targets"],
                reach_steps=data["reach_steps"],
                success=data["success"],
                terminated=data["terminated"],
                episode_index=data["episode_index"],
                scene_seed=data["scene_seed"],
            )


# ----- recording with the policy -----------------------------------------------------------------
def base_meta(model: Any, sequence: str, **extra: Any) -> dict[str, Any]:
    """Metadata of a recording of ``model`` on ``sequence``."""
    policy = _policy_of(model)
    meta: dict[str, Any] = dict(
        sequence=sequence,
        rnn_type=policy.rnn_type,
        level_sizes=[int(s) for s in policy.core.level_sizes],
        timescales=[float(t) for t in policy.core.timescales],
        obs_dim=int(np.prod(policy.observation_space.shape)),
        action_dim=int(np.prod(policy.action_space.shape)),
        variant=describe_variant(model),
        phase=sequence,
        agent=str(getattr(model, "seed", None)),
        training_episodes=_episodes_done(model, -1),
        training_timesteps=int(getattr(model, "num_timesteps", -1)),
        clamp_level=-1,
    )
    meta.update(extra)
    return meta


def _level_state_names(policy: Any) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The names of the core's state tensors that are each level's c (its output) and u (the
    MTSRNN's pre-activation ``u_l``; the LSTM's cell state)."""
    core = policy.core
    outputs = tuple(core.level_output_state_names())
    # the other state tensors, in level order: u_1 .. u_L for the MTSRNN, c for the LSTM
    return outputs, tuple(name for name in core.state_names if name not in outputs)


def level_states(policy: Any, state: Sequence[th.Tensor]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(c per level, u per level) of a state of the policy's core, as arrays (batch, size_l)."""
    named = policy.core.named_state(state)
    outputs, inner = _level_state_names(policy)
    return [named[name].detach().cpu().numpy() for name in outputs], [
        named[name].detach().cpu().numpy() for name in inner
    ]


def _heads(policy: Any, state: Sequence[th.Tensor]) -> tuple[np.ndarray, np.ndarray]:
    """Policy means (batch, action_dim) and per-level values (batch, n_levels) that the policy
    computes from a state of its core (each level's output)."""
    named = policy.core.named_state(state)
    outputs, _ = _level_state_names(policy)
    with th.no_grad():
        values, means = policy.heads([named[name][None] for name in outputs])  # one step
    return means[0].cpu().numpy(), values[:, 0].T.cpu().numpy()


def _clamp_tensors(clamp: Clamp | None, policy: Any) -> dict[int, tuple[th.Tensor, th.Tensor]] | None:
    if not clamp:
        return None
    if not can_clamp(policy):
        name = type(policy.core).__name__
        raise ValueError(f"clamping needs a core whose forward holds levels (clamp=...: the MTSRNN), not {name}")
    n_levels = policy.core.n_levels
    out = {}
    for level, (c_value, u_value) in clamp.items():
        level = int(level)
        if not 0 <= level < n_levels:
            raise ValueError(f"clamp level must be in [0, {n_levels}), got {level}")
        size = policy.core.level_sizes[level]
        c_t = th.as_tensor(np.asarray(c_value, dtype=np.float32), device=policy.device).reshape(-1)
        u_t = th.as_tensor(np.asarray(u_value, dtype=np.float32), device=policy.device).reshape(-1)
        if c_t.numel() != size or u_t.numel() != size:
            raise ValueError(f"clamp of level {level} needs c and u of size {size}")
        out[level] = (c_t, u_t)
    return out


def record_episodes(
    model: Any,
    env_kwargs: Mapping[str, Any] | None = None,
    n_episodes: int = 10,
    seed: int = 0,
    deterministic: bool = False,
    reset_options: Mapping[str, Any] | Sequence[Mapping[str, Any] | None] | None = None,
    clamp: Clamp | None = None,
    *,
    action_std: float | None = None,
    noise_multiplier: float | None = None,
    clip_actions: bool = True,
    max_steps: int | None = None,
    batch_size: int = 32,
    episode_index_start: int = 0,
    meta: Mapping[str, Any] | None = None,
) -> EpisodeRecording:
    """
    Roll out the policy and keep everything the analyses need.

    Exploration is that of evaluation (``policy.predict``): the policy mean plus Gaussian noise of
    std ``policy.action_std`` (the model's current annealed amplitude), clipped to the action
    bounds, and neuronal noise at ``policy.core.noise_multiplier``; ``deterministic=True`` switches
    both off. Episode ``i`` starts from ``env.reset(seed=seed + i, options=...)``, so the same
    ``seed`` gives the same scenes whatever else changes (clamps, noise, model).

    Episodes run in batches of ``batch_size`` envs stepped together (one forward pass per step).

    :param model: A ReMASTER model (or its policy).
    :param env_kwargs: Arguments of ``gym.make("SequentialTargets-v0", ...)``, e.g. ``{"sequence": "RGB"}``.
    :param n_episodes: Episodes to record.
    :param seed: Scene seed of the first episode; also seeds the action and neuronal noise.
    :param deterministic: Policy mean without neuronal noise.
    :param reset_options: Reset options of every episode (one dict) or one per episode (a list).
    :param clamp: ``{level: (c, u)}`` held fixed at every step (0 = low level, MTSRNN only).
    :param action_std: Overrides the std of the Gaussian action noise.
    :param noise_multiplier: Overrides the multiplier of the neuronal noise.
    :param clip_actions: Clip the executed actions to the action bounds (as ``predict`` does).
    :param max_steps: Stop episodes after this many steps (the env's 128-step limit applies too).
    :param batch_size: Envs stepped together.
    :param episode_index_start: ``episode_index`` of the first episode.
    :param meta: Extra metadata (e.g. ``variant``, ``phase``, ``agent``).
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    policy = _policy_of(model)
    env_kwargs = dict(env_kwargs or {})
    if isinstance(reset_options, Mapping) or reset_options is None:
        options_list: list[Mapping[str, Any] | None] = [reset_options] * n_episodes  # type: ignore[list-item]
    else:
        options_list = list(reset_options)
        if len(options_list) != n_episodes:
            raise ValueError(f"reset_options has {len(options_list)} entries for {n_episodes} episodes")
    clamp_t = _clamp_tensors(clamp, policy)
    core_kwargs = {} if clamp_t is None else {"clamp": clamp_t}
    n_levels = policy.core.n_levels
    std = float(policy.action_std if action_std is None else action_std)
    old_multiplier = policy.core.noise_multiplier
    if noise_multiplier is not None:
        policy.core.noise_multiplier = float(noise_multiplier)
    rng = np.random.default_rng(seed)
    low, high = policy.action_space.low, policy.action_space.high
    batch_size = max(1, min(int(batch_size), n_episodes))
    envs = [gym.make(ENV_ID, **env_kwargs) for _ in range(batch_size)]
    scene_env = cast(SequentialTargetsEnv, envs[0].unwrapped)
    sequence = scene_env.sequence
    geometry = {"field_size": scene_env.field_size, "target_radius": scene_env.target_radius}
    episodes: list[dict[str, Any]] = []
    policy.set_training_mode(False)
    try:
        # Seeded noise without touching the global RNG (training's noise stream stays the same)
        device = th.device(policy.device)
        cuda = [device.index or 0] if device.type == "cuda" else []
        with th.random.fork_rng(devices=cuda):
            th.manual_seed(seed)
            for first in range(0, n_episodes, batch_size):
                ids = list(range(first, min(first + batch_size, n_episodes)))
                episodes.extend(
                    _record_batch(
                        policy,
                        envs[: len(ids)],
                        ids,
                        seed,
                        options_list,
                        core_kwargs,
                        n_levels,
                        deterministic,
                        std,
                        rng,
                        clip_actions,
                        low,
                        high,
                        max_steps,
                        sequence,
                        episode_index_start,
                    )
                )
    finally:
        policy.core.noise_multiplier = old_multiplier
        for env in envs:
            env.close()
    info = base_meta(
        model,
        sequence,
        source="rollout",
        env_kwargs=env_kwargs,
        deterministic=bool(deterministic),
        action_std=0.0 if deterministic else std,
        noise_multiplier=0.0
        if deterministic
        else float(policy.core.noise_multiplier if noise_multiplier is None else noise_multiplier),
        seed=int(seed),
        clamp_level=-1 if not clamp else int(next(iter(clamp))),
        max_steps=-1 if max_steps is None else int(max_steps),
        **geometry,
    )
    info.update(meta or {})
    return EpisodeRecording.from_episodes(episodes, info)


def _record_batch(
    policy: Any,
    envs: list[gym.Env],
    ids: list[int],
    seed: int,
    options_list: list[Mapping[str, Any] | None],
    core_kwargs: dict[str, Any],
    n_levels: int,
    deterministic: bool,
    std: float,
    rng: np.random.Generator,
    clip_actions: bool,
    low: np.ndarray,
    high: np.ndarray,
    max_steps: int | None,
    sequence: str,
    episode_index_start: int,
) -> list[dict[str, Any]]:
    b = len(ids)
    obs_list, eps = [], []
    for env, i in zip(envs, ids):
        obs, info = env.reset(seed=seed + i, options=cast("dict[str, Any] | None", options_list[i]))
        obs_list.append(obs)
        eps.append(_new_episode(info, n_levels, episode_index_start + i, seed + i))
    obs_arr = np.stack(obs_list).astype(np.float32)
    state = policy.initial_state(b)
    active = np.ones(b, dtype=bool)
    while active.any():
        obs_t = th.as_tensor(obs_arr, device=policy.device)[None]
        with th.no_grad():
            values, means, state = policy.forward_sequence(
                obs_t, state, deterministic=deterministic, **core_kwargs
            )
        mean = means[0].cpu().numpy().astype(np.float64)
        value = values[:, 0].T.cpu().numpy()
        c_levels, u_levels = level_states(policy, state)
        scaled = mean if (deterministic or std == 0.0) else mean + std * rng.standard_normal(mean.shape)
        action = policy.unscale_action(scaled)
        if clip_actions:
            action = np.clip(action, low, high)
        for j in np.flatnonzero(active):
            ep = eps[j]
            obs_next, reward, terminated, truncated, info = envs[j].step(action[j])
            t = len(ep["rewards"])
            for level in range(n_levels):
                ep["c"][level].append(c_levels[level][j])
                ep["u"][level].append(u_levels[level][j])
            ep["actions"].append(action[j])
            ep["means"].append(mean[j])
            ep["values"].append(value[j])
            ep["rewards"].append(float(reward))
            ep["observations"].append(obs_arr[j].copy())
            _add_info(ep, info, t)
            obs_arr[j] = obs_next
            if terminated or truncated or (max_steps is not None and t + 1 >= max_steps):
                active[j] = False
                ep["terminated"] = bool(terminated)
                ep["success"] = bool(info.get("is_success", False))
    return [_finish_episode(ep, sequence) for ep in eps]


def _new_episode(
    info: Mapping[str, Any], n_levels: int, episode_index: int, scene_seed: int
) -> dict[str, Any]:
    targets = info.get("target_positions")
    return dict(
        c=[[] for _ in range(n_levels)],
        u=[[] for _ in range(n_levels)],
        actions=[],
        means=[],
        values=[],
        rewards=[],
        observations=[],
        positions=[tuple(info.get("robot_position", (np.nan, np.nan)))],
        headings=[float(info.get("heading", np.nan))],
        targets=None if targets is None else [targets[c] for c in COLOURS],
        reach_list=[],
        n_reached=int(info.get("n_reached", 0)),
        success=False,
        terminated=False,
        episode_index=episode_index,
        scene_seed=scene_seed,
    )


def _add_info(ep: dict[str, Any], info: Mapping[str, Any], t: int) -> None:
    ep["positions"].append(tuple(info["robot_position"]))
    ep["headings"].append(float(info["heading"]))
    if ep["targets"] is None and "target_positions" in info:
        ep["targets"] = [info["target_positions"][c] for c in COLOURS]
    n_reached = int(info["n_reached"])
    while ep["n_reached"] < n_reached:  # at most one per step in this env
        ep["reach_list"].append(t)
        ep["n_reached"] += 1


def _finish_episode(ep: dict[str, Any], sequence: str) -> dict[str, Any]:
    reaches = list(ep["reach_list"])[: len(sequence)]
    reaches += [-1] * (len(sequence) - len(reaches))
    out = {key: ep[key] for key in ("c", "u", "actions", "means", "values", "rewards", "observations")}
    out.update(
        positions=np.asarray(ep["positions"], dtype=np.float64),
        headings=np.asarray(ep["headings"], dtype=np.float64),
        targets=np.full((3, 2), np.nan)
        if ep["targets"] is None
        else np.asarray(ep["targets"], dtype=np.float64),
        reach_steps=np.asarray(reaches, dtype=np.int64),
        success=bool(ep["success"]),  # the env's is_success at the last step
        terminated=bool(ep["terminated"]),
        episode_index=int(ep["episode_index"]),
        scene_seed=int(ep["scene_seed"]),
    )
    return out


# ----- recording during training ----------------------------------------------------------------
class RecordEpisodesCallback(BaseCallback):
    """
    Record every ``every_k_episodes``-th training episode (episode numbers 0, k, 2k, ... counted
    from the start of this ``learn`` call plus the model's episodes before it), as the authors
    saved every 50th episode.

    ``mode="training"`` (default) keeps the training episode itself: its c and u are the rollout
    state that produced each action (``model.acting_inputs``), its actions the executed ones
    (with the training's OU exploration) and no extra env steps are spent. This is what the paper
    analysed ("the last 1,000 episodes of each phase", "episodes 11000, 11100, ..."). The episode in
    progress when ``learn`` starts is skipped if it did not start with this call.

    ``mode="rollout"`` instead rolls out ``n_rollout_episodes`` separate episodes with the current
    policy after every k-th training episode ends (:func:`record_episodes`, evaluation-style
    exploration, scenes seeded by ``seed + episode number``); use it to record a fixed evaluation
    protocol during training. It leaves the training env untouched.

    The file is (re)written every ``save_every`` recorded episodes and at the end of training.

    :param every_k_episodes: Record episodes whose number is a multiple of this.
    :param path: The ``.npz`` file to write.
    :param mode: ``"training"`` or ``"rollout"``.
    :param sequence: The training env's sequence (``None``: read from the env).
    :param n_rollout_episodes: Episodes per recording in ``"rollout"`` mode.
    :param deterministic: ``"rollout"`` mode only: record without noise.
    :param seed: ``"rollout"`` mode only: base scene seed.
    :param save_every: Write the file after this many new recorded episodes.
    :param meta: Extra metadata (``variant``, ``phase``, ``agent``).
    """

    model: ReMASTER

    def __init__(
        self,
        every_k_episodes: int,
        path: str | os.PathLike,
        mode: str = "training",
        sequence: str | None = None,
        n_rollout_episodes: int = 1,
        deterministic: bool = False,
        seed: int = 0,
        save_every: int = 50,
        meta: Mapping[str, Any] | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if every_k_episodes < 1:
            raise ValueError(f"every_k_episodes must be >= 1, got {every_k_episodes}")
        if mode not in ("training", "rollout"):
            raise ValueError(f"mode must be 'training' or 'rollout', got {mode!r}")
        self.every_k_episodes = int(every_k_episodes)
        self.path = os.fspath(path)
        self.mode = mode
        self.sequence = sequence
        self.n_rollout_episodes = int(n_rollout_episodes)
        self.deterministic = deterministic
        self.seed = int(seed)
        self.save_every = max(1, int(save_every))
        self.extra_meta = dict(meta or {})
        self.episodes: list[dict[str, Any]] = []
        self._unsaved = 0
        self._current: list[dict[str, Any] | None] = []
        self._reset_infos: list[dict[str, Any]] | None = None
        self._episode_counter = 0
        self._env_kwargs: dict[str, Any] = {}
        self._geometry: dict[str, float] = {}

    def _env_sequence(self) -> str:
        if self.sequence is not None:
            return self.sequence
        try:
            return str(self.training_env.get_attr("sequence")[0])
        except Exception:  # noqa: BLE001  (an env without the attribute)
            return "RGB"

    def _env_geometry(self) -> dict[str, float]:
        try:
            return {key: float(self.training_env.get_attr(key)[0]) for key in ("field_size", "target_radius")}
        except Exception:  # noqa: BLE001  (an env without the attributes)
            return env_geometry({"sequence": self.sequence})

    def _on_training_start(self) -> None:
        self.sequence = self._env_sequence()
        self._env_kwargs = {"sequence": self.sequence}
        self._geometry = self._env_geometry()
        self._episode_counter = _episodes_done(self.model, 0)
        n_envs = self.training_env.num_envs
        reset_infos = getattr(self.training_env, "reset_infos", None)
        self._n_levels = self.model.policy.core.n_levels
        # The episodes in progress are known at the first step (``acting_inputs``): keep the infos
        # of their starts until then (the env may reset one in that step)
        infos = list(reset_infos) if reset_infos is not None else []
        self._reset_infos = [dict(infos[i]) if i < len(infos) else {} for i in range(n_envs)]
        self._current = [None] * n_envs

    def _begin_recording(self, episode_starts: np.ndarray) -> None:
        """At the first step of ``learn``: start recording the episodes that start with it."""
        starts = np.asarray(episode_starts, dtype=bool).reshape(-1)
        infos, self._reset_infos = self._reset_infos or [], None
        self._current = [
            self._start(info) if i < len(starts) and starts[i] else None for i, info in enumerate(infos)
        ]

    def _start(self, info: Mapping[str, Any]) -> dict[str, Any]:
        return _new_episode(info, self._n_levels, -1, -1)

    def _on_step(self) -> bool:
        dones = self.locals["dones"]
        infos = self.locals["infos"]
        if self.mode == "training":
            rewards = self.locals["rewards"]
            actions = np.asarray(self.locals["actions"], dtype=np.float64)
            # The observation, episode starts and state behind this step's action
            acting = self.model.acting_inputs
            if self._reset_infos is not None:
                self._begin_recording(acting.episode_starts)
            c_levels, u_levels = level_states(self.model.policy, acting.states)
            means, values = _heads(self.model.policy, acting.states)
            obs = acting.observations
            for i, ep in enumerate(self._current):
                if ep is None:
                    continue
                t = len(ep["rewards"])
                for level in range(self._n_levels):
                    ep["c"][level].append(c_levels[level][i])
                    ep["u"][level].append(u_levels[level][i])
                ep["actions"].append(actions[i])
                ep["means"].append(means[i])
                ep["values"].append(values[i])
                ep["rewards"].append(float(rewards[i]))
                ep["observations"].append(np.asarray(obs[i], dtype=np.float32).reshape(-1))
                _add_info(ep, infos[i], t)
        for i, done in enumerate(dones):
            if not done:
                continue
            number = self._episode_counter
            self._episode_counter += 1
            if number % self.every_k_episodes == 0:
                finished = self._current[i] if self.mode == "training" else None
                if finished is not None:
                    finished["terminated"] = not bool(infos[i].get("TimeLimit.truncated", False))
                    finished["success"] = bool(infos[i].get("is_success", False))
                    finished["episode_index"] = number
                    self.episodes.append(_finish_episode(finished, self._env_kwargs["sequence"]))
                    self._unsaved += 1
                elif self.mode == "rollout":
                    rec = record_episodes(
                        self.model,
                        self._env_kwargs,
                        self.n_rollout_episodes,
                        seed=self.seed + number * 1000,
                        deterministic=self.deterministic,
                        episode_index_start=number,
                    )
                    self.episodes.extend(rec.episode(k) for k in range(rec.n_episodes))
                    self._unsaved += rec.n_episodes
            if self.mode == "training":
                reset_infos = getattr(self.training_env, "reset_infos", None)
                info = reset_infos[i] if reset_infos is not None and i < len(reset_infos) else {}
                self._current[i] = self._start(info)
        if self._unsaved >= self.save_every:
            self.save()
        return True

    def _on_training_end(self) -> None:
        if self._unsaved or not os.path.exists(
            self.path if self.path.endswith(".npz") else self.path + ".npz"
        ):
            self.save()

    def recording(self) -> EpisodeRecording:
        meta = base_meta(
            self.model,
            self.sequence or "RGB",
            source=f"RecordEpisodesCallback(mode={self.mode!r}), every {self.every_k_episodes} episodes",
            **(self._geometry or env_geometry({"sequence": self.sequence or "RGB"})),
        )
        meta.update(self.extra_meta)
        return EpisodeRecording.from_episodes(self.episodes, meta)

    def save(self) -> str:
        self._unsaved = 0
        return self.recording().save(self.path)
