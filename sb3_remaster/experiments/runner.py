"""
Run one agent through the consecutive relearning protocol, with a per-episode CSV, TensorBoard logs
and checkpoints it resumes from.

Layout of a run directory ``OUT/<variant>/seed_<S>/``:

- ``config.json``: the variant, seed, protocol, overrides and the resolved arguments; a restart
  with different ones is refused.
- ``episodes.csv``: one row per finished episode (``CSV_COLUMNS``).
- ``tb/``: TensorBoard logs (SB3's ``rollout/``, ``train/`` and ``protocol/phase``), x = env steps.
- ``model_phase<k>.zip``: the model (with optimiser state) at the end of phase k;
  ``model_final.zip`` the last one.
- ``checkpoint/``: the latest checkpoint (model, replay buffer, ``state.json``), removed when the
  run finishes.
- ``progress.json``: phase and episode counts, for the sweep's progress display.
- ``done.json``: written last; a run that has it is skipped, unless it is rerun with more phases
  (the same protocol with phases added at the end), when it continues into them.
"""

from __future__ import annotations

import contextlib
import csv
import inspect
import json
import math
import os
import shutil
import signal
import time
import traceback
import warnings
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import sb3_remaster
from sb3_remaster.experiments.protocol import PAPER_PROTOCOL, Phase, Protocol, derive_seed
from sb3_remaster.experiments.variants import PHASE_HOOKS, VARIANTS, Variant, get_variant
from sb3_remaster.remaster import ReMASTER, ReMASTERPolicy

try:
    import fcntl
except ImportError:  # pragma: no cover  (Windows: no run-directory lock)
    fcntl = None  # type: ignore[assignment]

ENV_ID = "SequentialTargets-v0"
CONFIG_FILE = "config.json"
CSV_FILE = "episodes.csv"
DONE_FILE = "done.json"
PROGRESS_FILE = "progress.json"
ERROR_FILE = "error.txt"
CHECKPOINT_DIR = "checkpoint"
TB_DIR = "tb"
#: Episodes between two TensorBoard dumps; a dump holds the last update's ``train/`` statistics.
LOG_INTERVAL_EPISODES = 10
FINAL_MODEL = "model_final.zip"

#: Columns of ``episodes.csv``, one row per finished episode.
CSV_COLUMNS = (
    "phase",  # protocol phase, 1-based
    "sequence",  # its target order
    "phase_episode",  # episode index within the phase, 0-based
    "episode",  # episode index within the run, 0-based
    "timesteps",  # env steps of the run so far, this episode included
    "steps",  # length of the episode
    "return",  # undiscounted return
    "success",  # 1 if the sequence was completed within 50 steps (info["is_success"])
    "action_noise",  # OU amplitude e of the episode
    "neuronal_noise_low",  # neuronal noise std of level 1 in the episode (schedule included)
    "neuronal_noise_high",  # same for the top level (= low for one-level cores; 0 for the LSTM)
    "wall_time",  # Unix time at the end of the episode
)

#: ReMASTER arguments the runner sets itself (the protocol owns the noise decays).
RESERVED_MODEL_KEYS = frozenset(
    {
        "policy",
        "env",
        "seed",
        "device",
        "verbose",
        "tensorboard_log",
        "policy_kwargs",
        "_init_setup_model",
        "action_noise_decay",
        "neuronal_noise_decay",
    }
)
#: Compared between a run directory's ``config.json`` and a restart.
COMPARED_CONFIG_KEYS = ("variant", "seed", "protocol", "model_kwargs", "policy_kwargs", "env_kwargs")


def _parameter_names(function: Callable[..., Any], skip: set[str]) -> frozenset[str]:
    return frozenset(name for name in inspect.signature(function).parameters if name not in skip)


MODEL_KEYS = _parameter_names(ReMASTER.__init__, {"self"}) - RESERVED_MODEL_KEYS
POLICY_KEYS = _parameter_names(
    ReMASTERPolicy.__init__, {"self", "observation_space", "action_space", "lr_schedule"}
)


# ----- settings ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Settings:
    """The arguments of one run: ReMASTER's, the policy's and the env's (besides ``sequence``)."""

    model_kwargs: dict[str, Any]
    policy_kwargs: dict[str, Any]
    env_kwargs: dict[str, Any]
    applied_overrides: dict[str, Any]


def resolve_settings(variant: Variant, overrides: Mapping[str, Any] | None = None) -> Settings:
    """
    A variant's arguments with ``overrides`` on top.

    Override keys: ``name`` for a ReMASTER argument (``buffer_size``, ``learning_starts``, ...),
    ``policy.name`` for a policy argument (``policy.level_sizes``), ``env.name`` for an env argument
    (``env.obs_scale``, ``env.max_episode_steps``). ``VARIANT:key`` applies to that variant only
    (and wins over the unscoped key), e.g. ``lstm:policy.level_sizes``.
    """
    model_kwargs = dict(variant.model_kwargs)
    policy_kwargs = dict(variant.policy_kwargs)
    env_kwargs: dict[str, Any] = {}
    applied: dict[str, Any] = {}
    unscoped, scoped = [], []
    for key, value in (overrides or {}).items():
        scope, _, name = str(key).rpartition(":")
        if scope and scope not in VARIANTS and scope != variant.name:
            raise ValueError(f"override {key!r}: unknown variant {scope!r}")
        (scoped if scope else unscoped).append((scope, name, value))
    for scope, name, value in unscoped + scoped:
        if scope and scope != variant.name:
            continue
        if name.startswith("policy."):
            target, short = policy_kwargs, name[len("policy.") :]
            if short not in POLICY_KEYS:
                raise ValueError(
                    f"override {name!r}: the policy has no argument {short!r} ({', '.join(sorted(POLICY_KEYS))})"
                )
        elif name.startswith("env."):
            target, short = env_kwargs, name[len("env.") :]
            if short in ("sequence", "id") or not short:
                raise ValueError(f"override {name!r}: the protocol sets the env's sequence (use --sequences)")
        else:
            target, short = model_kwargs, name
            if short in RESERVED_MODEL_KEYS:
                hint = "--decay-episodes" if "decay" in short else "the runner's own options"
                raise ValueError(f"override {name!r}: the runner sets {short!r} (use {hint})")
            if short not in MODEL_KEYS:
                raise ValueError(f"override {name!r}: ReMASTER has no argument {short!r}")
        target[short] = value
        applied[name] = value
    return Settings(model_kwargs, policy_kwargs, env_kwargs, applied)


def _plain(data: Any) -> Any:
    """JSON-compatible copy (tuples become lists), for configs and their comparison."""
    return json.loads(json.dumps(data, default=repr))


def make_config(variant: Variant, seed: int, protocol: Protocol, settings: Settings) -> dict[str, Any]:
    return {
        "variant": variant.to_dict(),
        "seed": int(seed),
        "protocol": protocol.to_dict(),
        "overrides": _plain(settings.applied_overrides),
        "model_kwargs": _plain(settings.model_kwargs),
        "policy_kwargs": _plain(settings.policy_kwargs),
        "env_kwargs": _plain(settings.env_kwargs),
        "sb3_remaster_version": sb3_remaster.__version__,
    }


def run_dir_for(out: str | os.PathLike[str], variant: str | Variant, seed: int) -> Path:
    """Where ``run_experiment`` writes a run: ``out/<variant>/seed_<seed>``."""
    return Path(out) / get_variant(variant).name / f"seed_{int(seed)}"


def _phases(config: Mapping[str, Any] | None) -> list[Any]:
    return _plain((config or {}).get("protocol") or {}).get("phases", [])


def _extends_protocol(stored: Mapping[str, Any], config: Mapping[str, Any]) -> bool:
    """Whether ``config`` only adds phases after the stored run's, all else equal."""
    if any(_plain(stored.get(key)) != _plain(config.get(key)) for key in COMPARED_CONFIG_KEYS if key != "protocol"):
        return False
    stored_phases, new_phases = _phases(stored), _phases(config)
    return len(stored_phases) < len(new_phases) and new_phases[: len(stored_phases)] == stored_phases


def check_run_dir(run_dir: Path, config: Mapping[str, Any]) -> str:
    """
    ``"new"``, ``"resume"``, ``"done"`` or ``"extend"`` for a run directory and the config of a
    (re)start. ``"extend"``: the directory holds the same run with fewer phases (say phase 1 of the
    protocol), which continues into the added ones (also when such an extension was cut short).

    :raises ValueError: if the directory holds a run with another config.
    """
    config_path = run_dir / CONFIG_FILE
    if not config_path.exists():
        return "new"
    stored = json.loads(config_path.read_text())
    if _extends_protocol(stored, config):
        return "extend"
    differences = [key for key in COMPARED_CONFIG_KEYS if _plain(stored.get(key)) != _plain(config.get(key))]
    if differences:
        details = "; ".join(
            f"{key}: stored {stored.get(key)!r}, now {config.get(key)!r}" for key in differences
        )
        raise ValueError(
            f"{run_dir} holds a run with other settings ({details}). Use another --out, or delete the "
            "directory to start over."
        )
    done = read_json(run_dir / DONE_FILE)
    if done is None:
        return "resume"
    # done.json of the shorter protocol of an extension that was killed before removing it
    if "protocol" in done and _extends_protocol({**stored, "protocol": done["protocol"]}, config):
        return "extend"
    return "done"


# ----- files -----------------------------------------------------------------------------------------
def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Write JSON to a temporary file, then rename it over ``path`` (readers never see half a file)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as file:
        json.dump(data, file, indent=1, default=repr)
        file.write("\n")
    os.replace(tmp, path)


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def read_episode_log(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """``episodes.csv`` as one array per column (``sequence`` as strings, the rest as floats)."""
    with open(path, newline="") as file:
        # A run that is being written may end in half a row: leave incomplete rows out
        rows = [row for row in csv.DictReader(file) if row.get(CSV_COLUMNS[-1])]
    columns: dict[str, np.ndarray] = {}
    for column in CSV_COLUMNS:
        values = [row.get(column) or "nan" for row in rows]
        columns[column] = np.asarray(values, dtype=str if column == "sequence" else np.float64)
    return columns


class EpisodeLog:
    """Appends rows to ``episodes.csv``; opening it keeps the first ``keep_rows`` rows only."""

    def __init__(self, path: Path, keep_rows: int) -> None:
        self.path = path
        lines = path.read_text().splitlines(keepends=True) if path.exists() else []
        header = ",".join(CSV_COLUMNS) + "\n"
        if lines and lines[0] != header:
            raise ValueError(f"{path} does not have the columns of this version ({', '.join(CSV_COLUMNS)})")
        complete = [line for line in lines[1:] if line.endswith("\n")]
        if len(complete) < keep_rows:
            raise ValueError(f"{path} has {len(complete)} rows but the checkpoint expects {keep_rows}")
        if len(lines) != keep_rows + 1:  # rows after the checkpoint (or none yet): rewrite
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_text(header + "".join(complete[:keep_rows]))
            os.replace(tmp, path)
        self.rows = keep_rows
        self._file = open(path, "a", newline="")
        self._writer = csv.writer(self._file)

    def append(self, row: Mapping[str, Any]) -> None:
        self._writer.writerow([row[column] for column in CSV_COLUMNS])
        self._file.flush()
        self.rows += 1

    def sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


class Checkpoints:
    """
    Checkpoints in ``root``: each is written into its own ``ckpt-N`` folder, then ``state.json``
    (renamed into place) points to it, then older folders are removed; a kill at any moment leaves
    the previous checkpoint or the new one, never a mix.
    """

    def __init__(self, root: Path) -> None:
        self.root = root

    def latest(self) -> dict[str, Any] | None:
        state = read_json(self.root / "state.json")
        if state is None:
            return None
        if not (self.root / state["dir"] / "model.zip").exists():
            raise RuntimeError(f"checkpoint {self.root / state['dir']} named by state.json is missing")
        return state

    def path(self, state: Mapping[str, Any], name: str) -> Path:
        return self.root / state["dir"] / name

    def save(self, model: ReMASTER, state: Mapping[str, Any], with_buffer: bool) -> dict[str, Any]:
        previous = read_json(self.root / "state.json")
        counter = (previous["counter"] if previous else 0) + 1
        name = f"ckpt-{counter:06d}"
        tmp = self.root / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        start = time.perf_counter()
        model.save(tmp / "model.zip")
        if with_buffer:
            model.save_replay_buffer(tmp / "replay_buffer.pkl")
        # A kill after the rename but before state.json leaves this folder behind: replace it
        shutil.rmtree(self.root / name, ignore_errors=True)
        os.replace(tmp, self.root / name)
        full_state = {
            **state,
            "dir": name,
            "counter": counter,
            "buffer": with_buffer,
            "saved_at": time.time(),
            "save_seconds": round(time.perf_counter() - start, 3),
        }
        write_json_atomic(self.root / "state.json", full_state)
        for entry in self.root.iterdir():
            if entry.name != name and entry.name.lstrip(".").startswith("ckpt-"):
                shutil.rmtree(entry, ignore_errors=True)
        return full_state

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


# ----- building blocks ----------------------------------------------------------------------------
def make_env(sequence: str, env_kwargs: Mapping[str, Any] | None = None, seed: int | None = None) -> VecEnv:
    """One ``SequentialTargets-v0`` env with the given target order, in a Monitor and a DummyVecEnv."""
    kwargs = dict(env_kwargs or {})

    def make() -> gym.Env:
        return Monitor(gym.make(ENV_ID, sequence=sequence, **kwargs))

    env = DummyVecEnv([make])
    if seed is not None:
        env.seed(seed)
    return env


def build_model(settings: Settings, env: VecEnv, seed: int, phase: Phase, device: str = "cpu") -> ReMASTER:
    """A fresh ReMASTER for ``settings``, with the noise decays of ``phase``."""
    return ReMASTER(
        "MtsrnnPolicy",
        env,
        seed=seed,
        device=device,
        verbose=0,
        action_noise_decay=phase.decay_rate,
        neuronal_noise_decay=phase.decay_rate,
        policy_kwargs=dict(settings.policy_kwargs),
        **settings.model_kwargs,
    )


def begin_phase(model: ReMASTER, env: VecEnv, phase: Phase) -> None:
    """
    The protocol's reset at the start of a phase: the env with the phase's sequence, an empty
    replay buffer, both noise schedules and the warm-up restarted with the phase's decay. Weights
    and optimiser state are left as they are. SB3's 100-episode statistics (``rollout/success_rate``
    and the rest) start over too, so that they describe this phase only.
    """
    model.set_env(env)
    model.replay_buffer.reset()
    model.restart_schedules(action_noise_decay=phase.decay_rate, neuronal_noise_decay=phase.decay_rate)
    for statistics in (model.ep_info_buffer, model.ep_success_buffer):
        if statistics is not None:
            statistics.clear()


def neuronal_noise_stds(model: ReMASTER) -> tuple[float, ...]:
    """The effective neuronal noise std of every level now (0 for the LSTM)."""
    core = model.policy.core
    stds = getattr(core, "noise_std", None) or (0.0,) * core.n_levels
    return tuple(float(std) * float(core.noise_multiplier) for std in stds)


@dataclass(frozen=True)
class RunResult:
    """What ``run_experiment`` did: ``status`` is ``"finished"``, ``"skipped"`` (already done) or
    ``"interrupted"`` (stopped by a signal after a checkpoint)."""

    status: str
    run_dir: Path
    episodes: int
    timesteps: int
    seconds: float


PhaseCallback = Callable[[str, ReMASTER, Phase], None]


class _ProtocolCallback(BaseCallback):
    """Logs every finished episode and checkpoints at the next step (an episode boundary)."""

    def __init__(self, run: _Run, phase: Phase) -> None:
        super().__init__()
        self.run = run
        self.phase = phase
        self._after_episode = False

    def _on_step(self) -> bool:
        run = self.run
        if self._after_episode:
            # The previous step ended an episode and is stored; this step is not yet (the checkpoint
            # leaves it out, and a resume starts a new episode).
            self._after_episode = False
            if run.stop_requested or run.checkpoint_due():
                run.checkpoint(self.model, mid_phase=True)
                if run.stop_requested:
                    return False
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done and run.phase_episodes < self.phase.episodes:
                run.log_episode(self.model, self.phase, info)
                self.logger.record("protocol/phase", self.phase.index)
                self._after_episode = True
        return True


class _Run:
    def __init__(
        self,
        variant: Variant,
        seed: int,
        run_dir: Path,
        protocol: Protocol,
        settings: Settings,
        config: dict[str, Any],
        device: str,
        checkpoint_minutes: float,
        progress_bar: bool,
        verbose: int,
        phase_callback: PhaseCallback | None,
        callbacks: Callable[[ReMASTER, Phase], list[BaseCallback]] | None,
    ) -> None:
        self.variant = variant
        self.seed = int(seed)
        self.run_dir = run_dir
        self.protocol = protocol
        self.settings = settings
        self.config = config
        self.device = device
        self.checkpoint_seconds = 60.0 * checkpoint_minutes
        self.progress_bar = progress_bar
        self.verbose = verbose
        self.phase_callback = phase_callback
        self.extra_callbacks = callbacks
        self.checkpoints = Checkpoints(run_dir / CHECKPOINT_DIR)
        self.phases = [phase for phase in protocol if variant.runs_phase(phase.index)]
        self.stop_requested = False
        self.stop_signal: int | None = None
        self.phase_episodes = 0
        self.phase_started = False
        self.phase_index = self.phases[0].index
        self.recent_success: deque[bool] = deque(maxlen=100)
        self._last_checkpoint = time.monotonic()
        self._last_progress = 0.0
        self.started = time.time()
        self.episode_log: EpisodeLog | None = None
        self.logger: Logger | None = None

    # -- bookkeeping --
    def checkpoint_due(self) -> bool:
        return time.monotonic() - self._last_checkpoint >= self.checkpoint_seconds

    def log_episode(self, model: ReMASTER, phase: Phase, info: Mapping[str, Any]) -> None:
        assert self.episode_log is not None
        episode = info.get("episode")
        if episode is None:
            raise RuntimeError("the env must be wrapped in a Monitor (info['episode'] is missing)")
        stds = neuronal_noise_stds(model)
        success = bool(info.get("is_success", False))
        self.episode_log.append(
            {
                "phase": phase.index,
                "sequence": phase.sequence,
                "phase_episode": self.phase_episodes,
                "episode": self.episode_log.rows,
                "timesteps": model.num_timesteps,
                "steps": int(episode["l"]),
                "return": round(float(episode["r"]), 6),
                "success": int(success),
                "action_noise": f"{model.action_noise_amplitude:.6g}",
                "neuronal_noise_low": f"{stds[0]:.6g}",
                "neuronal_noise_high": f"{stds[-1]:.6g}",
                "wall_time": f"{time.time():.3f}",
            }
        )
        self.phase_episodes += 1
        self.recent_success.append(success)
        self.write_progress("running")

    def write_progress(self, status: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_progress < 2.0:
            return
        self._last_progress = now
        phase = self.protocol.phase(self.phase_index)
        done_before = sum(p.episodes for p in self.phases if p.index < self.phase_index)
        write_json_atomic(
            self.run_dir / PROGRESS_FILE,
            {
                "status": status,
                "variant": self.variant.name,
                "seed": self.seed,
                "phase": self.phase_index,
                "sequence": phase.sequence,
                "phase_position": [p.index for p in self.phases].index(self.phase_index) + 1,
                "n_phases": len(self.phases),
                "phase_episodes": self.phase_episodes,
                "phase_budget": phase.episodes,
                "episodes": done_before + self.phase_episodes,
                "episodes_total": sum(p.episodes for p in self.phases),
                "success_rate_100": float(np.mean(self.recent_success)) if self.recent_success else None,
                "pid": os.getpid(),
                "started": self.started,
                "updated": time.time(),
            },
        )

    def checkpoint(self, model: ReMASTER, mid_phase: bool) -> None:
        assert self.episode_log is not None
        self.episode_log.sync()
        state = {
            "phase": self.phase_index,
            "phase_started": self.phase_started,
            "phase_episodes": self.phase_episodes,
            "csv_rows": self.episode_log.rows,
        }
        if mid_phase:
            # Called during a step whose transition is not stored yet: leave it out of the count.
            model.num_timesteps -= model.n_envs
        try:
            self.checkpoints.save(
                model, {**state, "num_timesteps": model.num_timesteps}, with_buffer=mid_phase
            )
        finally:
            if mid_phase:
                model.num_timesteps += model.n_envs
        self._last_checkpoint = time.monotonic()

    def _save_model(self, model: ReMASTER, name: str) -> None:
        tmp = self.run_dir / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        model.save(tmp / name)
        os.replace(tmp / name, self.run_dir / name)
        shutil.rmtree(tmp, ignore_errors=True)

    # -- the run --
    def _state_without_checkpoint(self) -> dict[str, Any] | None:
        """
        Where to restart a run whose ``checkpoint/`` is gone (checkpoints are not kept in git, so a
        clone of a run in progress has none): at the start of the phase after its last finished one,
        from that phase's model, keeping the finished phases' episodes. ``None`` for a run that has
        logged nothing, or that has no finished phase to restart after: it starts over, and its log
        is kept beside as ``episodes.csv.abandoned-<time>``, never overwritten.
        """
        csv_path = self.run_dir / CSV_FILE
        log = read_episode_log(csv_path) if csv_path.exists() else None
        if log is None or not log["phase"].size:
            return None
        current = int((read_json(self.run_dir / PROGRESS_FILE) or {}).get("phase") or 0)
        finished = [
            phase
            for phase in self.phases
            if phase.index < current
            and int(np.sum(log["phase"] == phase.index)) == phase.episodes
            and (self.run_dir / f"model_phase{phase.index}.zip").exists()
        ]
        if not finished:
            kept = csv_path.with_name(f"{CSV_FILE}.abandoned-{int(time.time())}")
            os.replace(csv_path, kept)
            warnings.warn(
                f"{self.run_dir}: no checkpoint and no finished phase to resume from; starting over "
                f"(the {log['phase'].size} episodes logged so far are kept in {kept.name})",
                stacklevel=2,
            )
            return None
        last = finished[-1]
        model = ReMASTER.load(self.run_dir / f"model_phase{last.index}.zip", device=self.device)
        state = {
            "phase": self.phases[self.phases.index(last) + 1].index,
            "phase_started": False,
            "phase_episodes": 0,
            "csv_rows": int(np.sum(np.isin(log["phase"], [p.index for p in finished]))),
            "num_timesteps": model.num_timesteps,
        }
        return self.checkpoints.save(model, state, with_buffer=False)

    def execute(self) -> RunResult:
        start = time.perf_counter()
        state = self.checkpoints.latest() or self._state_without_checkpoint()
        self.episode_log = EpisodeLog(
            self.run_dir / CSV_FILE, keep_rows=0 if state is None else state["csv_rows"]
        )
        formats = ["tensorboard"] + (["stdout"] if self.verbose else [])
        self.logger = configure(str(self.run_dir / TB_DIR), formats)
        model: ReMASTER | None = None
        try:
            if state is not None:
                self.phase_index = int(state["phase"])
                self.phase_started = bool(state["phase_started"])
                self.phase_episodes = int(state["phase_episodes"])
                model = self._load(state)
            positions = [phase.index for phase in self.phases]
            for phase in self.phases[positions.index(self.phase_index) :]:
                self.phase_index = phase.index
                if not self.phase_started:
                    env = make_env(
                        phase.sequence, self.settings.env_kwargs, derive_seed(self.seed, phase.index)
                    )
                    if model is None:
                        model = build_model(self.settings, env, self.seed, phase, self.device)
                        model.set_logger(self.logger)
                    elif model.env is not None and model.env is not env:
                        model.env.close()
                    begin_phase(model, env, phase)
                    self.phase_started = True
                    self.phase_episodes = 0
                    self.recent_success.clear()
                assert model is not None
                for hook in self.variant.hooks_for(phase.index):
                    PHASE_HOOKS[hook](model)
                if self.phase_callback is not None:
                    self.phase_callback("phase_start", model, phase)
                self.write_progress("running", force=True)
                remaining = phase.episodes - self.phase_episodes
                if remaining > 0:
                    callbacks: list[BaseCallback] = [_ProtocolCallback(self, phase)]
                    if self.extra_callbacks is not None:
                        callbacks += self.extra_callbacks(model, phase)
                    model.learn(
                        max_episodes=remaining,
                        callback=callbacks,
                        log_interval=LOG_INTERVAL_EPISODES,
                        reset_num_timesteps=False,
                        progress_bar=self.progress_bar,
                    )
                if self.phase_episodes < phase.episodes:  # stopped by a signal, after a checkpoint
                    self.write_progress("interrupted", force=True)
                    return self._result("interrupted", model, start)
                self._save_model(model, f"model_phase{phase.index}.zip")
                if self.phase_callback is not None:
                    self.phase_callback("phase_end", model, phase)
                if phase is not self.phases[-1]:
                    self.phase_index = self.phases[self.phases.index(phase) + 1].index
                    self.phase_started = False
                    self.phase_episodes = 0
                    self.checkpoint(model, mid_phase=False)
                    if self.stop_requested:
                        self.write_progress("interrupted", force=True)
                        return self._result("interrupted", model, start)
            assert model is not None
            self._finish(model, time.perf_counter() - start)
            return self._result("finished", model, start)
        finally:
            self.episode_log.close()
            self.logger.close()
            if model is not None and model.env is not None:
                model.env.close()

    def _load(self, state: Mapping[str, Any]) -> ReMASTER:
        phase = self.protocol.phase(int(state["phase"]))
        resume_seed = derive_seed(self.seed, phase.index, int(state["phase_episodes"]), int(state["counter"]))
        env = make_env(phase.sequence, self.settings.env_kwargs, derive_seed(self.seed, phase.index))
        # A new seed for the resumed part, so that it does not replay the random streams of the start
        model = ReMASTER.load(
            self.checkpoints.path(state, "model.zip"), env=env, device=self.device, seed=resume_seed
        )
        if state.get("buffer"):
            model.load_replay_buffer(self.checkpoints.path(state, "replay_buffer.pkl"))
        model.set_logger(self.logger)  # type: ignore[arg-type]
        return model

    def _finish(self, model: ReMASTER, seconds: float) -> None:
        last = self.phases[-1].index
        shutil.copyfile(self.run_dir / f"model_phase{last}.zip", self.run_dir / f".{FINAL_MODEL}.tmp")
        os.replace(self.run_dir / f".{FINAL_MODEL}.tmp", self.run_dir / FINAL_MODEL)
        log = read_episode_log(self.run_dir / CSV_FILE)
        final = {}
        for phase in self.phases:
            success = log["success"][log["phase"] == phase.index]
            final[str(phase.index)] = float(np.mean(success[-1000:])) if len(success) else None
        write_json_atomic(
            self.run_dir / DONE_FILE,
            {
                "variant": self.variant.name,
                "seed": self.seed,
                "protocol": self.protocol.to_dict(),
                "episodes": len(log["phase"]),
                "timesteps": int(model.num_timesteps),
                "final_success_last_1000": final,
                "finished_at": time.time(),
                "seconds_this_session": round(seconds, 1),
            },
        )
        # Only after done.json: a kill in between must not leave a run without both
        self.checkpoints.remove()
        self.write_progress("done", force=True)

    def _result(self, status: str, model: ReMASTER | None, start: float) -> RunResult:
        assert self.episode_log is not None
        timesteps = 0 if model is None else int(model.num_timesteps)
        return RunResult(status, self.run_dir, self.episode_log.rows, timesteps, time.perf_counter() - start)


@contextlib.contextmanager
def _lock(run_dir: Path):
    if fcntl is None:  # pragma: no cover
        yield
        return
    with open(run_dir / ".lock", "w") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"another process is running {run_dir}") from None
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def _stop_on_signals(run: _Run, enabled: bool):
    """SIGINT / SIGTERM ask the run to stop at the next episode boundary, after a checkpoint; a
    second signal acts as usual."""
    if not enabled:
        yield
        return
    previous: dict[int, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        run.stop_requested = True
        run.stop_signal = signum
        signal.signal(signum, previous.get(signum, signal.SIG_DFL))

    for signum in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[signum] = signal.signal(signum, handler)
        except ValueError:  # not the main thread
            pass
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def _extend_run(run_dir: Path, config: Mapping[str, Any], device: str) -> None:
    """
    Turn a run of the first phases of ``config``'s protocol into a run of all of them. A finished
    run gets a checkpoint at the boundary to the first added phase, made from its last phase's model
    (with the optimiser state; the buffer is emptied at a phase start anyway). The steps go in an
    order that a rerun after a kill at any point completes: the checkpoint, the new config (the old
    protocol and ``done.json`` kept under ``extended_from``), then ``done.json`` goes.
    """
    stored = json.loads((run_dir / CONFIG_FILE).read_text())
    done = read_json(run_dir / DONE_FILE)
    if done is not None and "protocol" not in done:  # written by an older version: say what it finished
        done = {**done, "protocol": stored["protocol"]}
        write_json_atomic(run_dir / DONE_FILE, done)
    extended_from = list(stored.get("extended_from", []))
    if _extends_protocol(stored, config):
        extended_from.append(
            {"protocol": stored["protocol"], "sb3_remaster_version": stored.get("sb3_remaster_version"), "done": done}
        )
    if done is not None:
        done_phases = _phases(done)
        next_phase = _phases(config)[len(done_phases)]
        model = ReMASTER.load(run_dir / f"model_phase{done_phases[-1]['index']}.zip", device=device)
        state = {
            "phase": next_phase["index"],
            "phase_started": False,
            "phase_episodes": 0,
            "csv_rows": int(done["episodes"]),
            "num_timesteps": model.num_timesteps,
        }
        Checkpoints(run_dir / CHECKPOINT_DIR).save(model, state, with_buffer=False)
    write_json_atomic(
        run_dir / CONFIG_FILE, {**config, "created": stored.get("created"), "extended_from": extended_from}
    )
    (run_dir / DONE_FILE).unlink(missing_ok=True)


def check_plan(variant: Variant, protocol: Protocol, settings: Settings) -> None:
    """Refuse a variant whose phases or hooks do not fit the protocol or its network."""
    indices = {phase.index for phase in protocol}
    if not any(variant.runs_phase(index) for index in indices):
        raise ValueError(
            f"variant {variant.name!r} runs phases {variant.phases}; the protocol has {len(protocol)}"
        )
    for hook_phase, hook in variant.hooks:
        if hook_phase not in indices:
            raise ValueError(
                f"variant {variant.name!r} applies {hook!r} in phase {hook_phase}; the protocol has only "
                f"{len(protocol)} phase(s)"
            )
    if variant.hooks and settings.policy_kwargs.get("rnn_type", "mtsrnn") != "mtsrnn":
        raise ValueError(f"variant {variant.name!r} freezes the MTSRNN's low level; it cannot run an LSTM")


def run_experiment(
    variant: str | Variant,
    seed: int,
    out: str | os.PathLike[str],
    protocol: Protocol | None = None,
    overrides: Mapping[str, Any] | None = None,
    device: str = "cpu",
    checkpoint_minutes: float = 5.0,
    progress_bar: bool = False,
    verbose: int = 0,
    torch_threads: int | None = None,
    handle_signals: bool = False,
    phase_callback: PhaseCallback | None = None,
    callbacks: Callable[[ReMASTER, Phase], list[BaseCallback]] | None = None,
) -> RunResult:
    """
    Run one agent of ``variant`` through ``protocol`` into ``out/<variant>/seed_<seed>``, resuming
    from its last checkpoint if it has one and skipping it if it is done.

    :param variant: A variant name (``VARIANTS``) or a ``Variant``.
    :param seed: Seed of the model; the phases' envs and any resume get seeds derived from it.
    :param out: Root directory of the results.
    :param protocol: The phases (default: the paper's, ``PAPER_PROTOCOL``).
    :param overrides: Arguments over the variant's (see ``resolve_settings``), e.g.
        ``{"buffer_size": 50_000, "policy.level_sizes": (20, 10)}``.
    :param device: Torch device of the model.
    :param checkpoint_minutes: Checkpoint (model and replay buffer) at the first episode end after
        this many minutes since the last one; 0 checkpoints after every episode. A checkpoint is
        also written at every phase end.
    :param progress_bar: Show an episode progress bar per phase.
    :param verbose: 1 also prints SB3's logs.
    :param torch_threads: ``torch.set_num_threads`` for the run (``None`` leaves it).
    :param handle_signals: Stop cleanly on SIGINT / SIGTERM (main thread only): checkpoint at the
        next episode end and return ``"interrupted"``.
    :param phase_callback: Called as ``phase_callback(event, model, phase)`` with event
        ``"phase_start"`` (after the phase's reset and hooks, also on resume) and ``"phase_end"``.
    :param callbacks: ``callbacks(model, phase)`` returns extra SB3 callbacks for a phase's ``learn``.
    :return: What happened (``RunResult``).
    """
    variant = get_variant(variant)
    protocol = PAPER_PROTOCOL if protocol is None else protocol
    if not checkpoint_minutes >= 0:
        raise ValueError(f"checkpoint_minutes must be >= 0, got {checkpoint_minutes}")
    settings = resolve_settings(variant, overrides)
    check_plan(variant, protocol, settings)
    config = make_config(variant, seed, protocol, settings)
    run_dir = run_dir_for(out, variant, seed)
    status = check_run_dir(run_dir, config)
    if status == "done":
        done = read_json(run_dir / DONE_FILE) or {}
        return RunResult("skipped", run_dir, int(done.get("episodes", 0)), int(done.get("timesteps", 0)), 0.0)
    if status == "extend" and variant.phases is not None:
        raise ValueError(
            f"variant {variant.name!r} runs only phases {variant.phases}; only runs of every phase can be "
            "extended with more phases"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    if torch_threads is not None:
        th.set_num_threads(torch_threads)
    with _lock(run_dir):
        status = check_run_dir(run_dir, config)  # again: another process may have got here first
        if status == "done":
            done = read_json(run_dir / DONE_FILE) or {}
            return RunResult("skipped", run_dir, int(done.get("episodes", 0)), int(done.get("timesteps", 0)), 0.0)
        if status == "extend":
            _extend_run(run_dir, config, device)
        if not (run_dir / CONFIG_FILE).exists():
            write_json_atomic(run_dir / CONFIG_FILE, {**config, "created": time.time()})
        (run_dir / ERROR_FILE).unlink(missing_ok=True)
        run = _Run(
            variant,
            seed,
            run_dir,
            protocol,
            settings,
            config,
            device,
            checkpoint_minutes,
            progress_bar,
            verbose,
            phase_callback,
            callbacks,
        )
        try:
            with _stop_on_signals(run, handle_signals):
                return run.execute()
        except BaseException as error:
            if not isinstance(error, KeyboardInterrupt):
                (run_dir / ERROR_FILE).write_text("".join(traceback.format_exception(error)))
                with contextlib.suppress(Exception):
                    progress = read_json(run_dir / PROGRESS_FILE) or {}
                    write_json_atomic(
                        run_dir / PROGRESS_FILE, {**progress, "status": "failed", "error": repr(error)}
                    )
            raise


def final_success_rates(log: Mapping[str, np.ndarray], last: int = 1000) -> dict[int, float]:
    """Mean success over the last ``last`` episodes of each phase in an episode log."""
    rates = {}
    for phase in np.unique(log["phase"]):
        success = log["success"][log["phase"] == phase]
        rates[int(phase)] = float(np.mean(success[-last:])) if len(success) else math.nan
    return rates
