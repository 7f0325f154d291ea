"""
Run one agent through the consecutive relearning protocol, with a per-episode CSV, TensorBoard logs
and checkpoints it resumes from.

The pieces: the run directory and its files (``run_dir.RunDir``, layout there), the checkpoints
(``checkpoint.Checkpoints`` of ``checkpoint.CheckpointState``), the overrides of a variant's
arguments (``overrides``); this module keeps the phase loop (``run_experiment``).

A resumed run is the same run: a checkpoint is taken between two rollouts (after an update, before
the next step) and holds, besides the model and the replay buffer, the env with its episode in
progress and every random generator the run draws from (``ReMASTER.get_collection_state``), so a
run stopped and resumed any number of times writes the ``episodes.csv`` of the uninterrupted run
(``wall_time`` aside).
"""

from __future__ import annotations

import contextlib
import os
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
from remaster_lab.experiments.checkpoint import BUFFER_FILE, MODEL_FILE, Checkpoints, CheckpointState
from remaster_lab.experiments.overrides import (
    Settings,
    resolve_settings,
)
from remaster_lab.experiments.protocol import PAPER_PROTOCOL, Phase, Protocol, derive_seed
from remaster_lab.experiments.provenance import provenance
from remaster_lab.experiments.run_dir import (
    CHECKPOINT_ROOT_ENV,
    CURRENT_REPLAY_DEFAULTS,
    LOG_INTERVAL_EPISODES,
    EpisodeLog,
    RunDir,
    config_phases,
    extends_protocol,
    plain,
    read_episode_log,
)
from remaster_lab.experiments.variants import PHASE_HOOKS, Variant, get_variant
from remaster_lab.reporting.statistics import final_success
from sb3_remaster.envs import ENV_ID
from sb3_remaster.remaster import ReMASTER


# ----- identity of a run ---------------------------------------------------------------------------
def model_class_name(model_class: type) -> str:
    """How ``config.json`` names a model class (``module.QualName``)."""
    return f"{model_class.__module__}.{model_class.__qualname__}"


def make_config(
    variant: Variant,
    seed: int,
    protocol: Protocol,
    settings: Settings,
    model_class: type[ReMASTER] = ReMASTER,
) -> dict[str, Any]:
    return {
        "variant": variant.to_dict(),
        "seed": int(seed),
        "protocol": protocol.to_dict(),
        "overrides": plain(settings.applied_overrides),
        "model_kwargs": plain(settings.model_kwargs),
        "policy_kwargs": plain(settings.policy_kwargs),
        "env_kwargs": plain(settings.env_kwargs),
        "model_class": model_class_name(model_class),
        "replay_defaults": CURRENT_REPLAY_DEFAULTS,
        "sb3_remaster_version": sb3_remaster.__version__,
    }


def run_dir_for(out: str | os.PathLike[str], variant: str | Variant, seed: int) -> Path:
    """Where ``run_experiment`` writes a run: ``out/<variant>/seed_<seed>``."""
    return RunDir.of(out, get_variant(variant).name, seed).root


def check_run_dir(run_dir: str | os.PathLike[str] | RunDir, config: Mapping[str, Any]) -> str:
    """``RunDir(run_dir).status(config)``: ``"new"``, ``"resume"``, ``"done"`` or ``"extend"``."""
    return (run_dir if isinstance(run_dir, RunDir) else RunDir(Path(run_dir))).status(config)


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


def build_model(
    settings: Settings,
    env: VecEnv,
    seed: int,
    phase: Phase,
    device: str = "cpu",
    model_class: type[ReMASTER] = ReMASTER,
) -> ReMASTER:
    """A fresh ``model_class`` for ``settings``, with the noise decays of ``phase``."""
    return model_class(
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
    """What ``run_experiment`` did: ``status`` is ``"finished"``, ``"skipped"`` (already done),
    ``"interrupted"`` (stopped by a signal or ``stop_at_timesteps`` after a checkpoint) or
    ``"stopped"`` (by ``stop_when``, after a checkpoint)."""

    status: str
    run_dir: Path
    episodes: int
    timesteps: int
    seconds: float

    @property
    def files(self) -> RunDir:
        """The run directory as a ``RunDir`` (its paths)."""
        return RunDir(self.run_dir)


PhaseCallback = Callable[[str, ReMASTER, Phase], None]
#: ``stop_when(phase, success)``: True stops the run; ``success`` is the phase's per-episode 0/1 so far
StopCondition = Callable[[Phase, np.ndarray], bool]


# ----- the phase loop ------------------------------------------------------------------------------
class _ProtocolCallback(BaseCallback):
    """
    Logs every finished episode, and checkpoints between two rollouts (``_on_rollout_start``: after
    the previous update, before the next step, where nothing is half done): at the first such point
    after an episode end once a checkpoint is due, and at the next one after a stop was asked for;
    then it ends ``learn`` at the step after (which is neither logged nor stored).
    """

    model: ReMASTER

    def __init__(self, run: _Run, phase: Phase) -> None:
        super().__init__()
        self.run = run
        self.phase = phase
        self._episode_ended = False
        self._stopping = False
        self._budget: tuple[int, int] | None = None

    def _on_training_start(self) -> None:
        # The phase's episode budget as a learn() from the phase's start counts it (a resumed
        # learn() gets only the episodes left), for the progress the schedules read
        self._budget = (self.model.episode_num - self.run.phase_episodes, self.phase.episodes)

    def _on_rollout_start(self) -> None:
        assert self._budget is not None
        self.model.set_episode_budget(*self._budget)
        run = self.run
        if run.stop_at_timesteps is not None and self.model.num_timesteps >= run.stop_at_timesteps:
            run.stop_requested = True
        if run.stop_requested or (self._episode_ended and run.checkpoint_due()):
            run.checkpoint(self.model, mid_phase=True)
            self._episode_ended = False
            self._stopping = run.stop_requested

    def _on_step(self) -> bool:
        if self._stopping:  # a step after the stop's checkpoint: drop it
            return False
        run = self.run
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done and run.phase_episodes < self.phase.episodes:
                run.log_episode(self.model, self.phase, info)
                self.logger.record("protocol/phase", self.phase.index)
                self._episode_ended = True
                if run.stop_when is not None and run.stop_when(self.phase, np.asarray(run.phase_success)):
                    run.stop_requested = run.stopped_by_condition = True
        return True


class _Run:
    def __init__(
        self,
        variant: Variant,
        seed: int,
        run_dir: RunDir,
        protocol: Protocol,
        settings: Settings,
        config: dict[str, Any],
        device: str,
        checkpoint_minutes: float,
        progress_bar: bool,
        verbose: int,
        phase_callback: PhaseCallback | None,
        callbacks: Callable[[ReMASTER, Phase], list[BaseCallback]] | None,
        model_class: type[ReMASTER] = ReMASTER,
        stop_at_timesteps: int | None = None,
        stop_when: StopCondition | None = None,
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
        self.model_class = model_class
        self.stop_at_timesteps = stop_at_timesteps
        self.stop_when = stop_when
        self.stopped_by_condition = False
        self.checkpoints = Checkpoints(run_dir.checkpoint_dir)
        self.phases = [phase for phase in protocol if variant.runs_phase(phase.index)]
        self.stop_requested = False
        self.stop_signal: int | None = None
        self.phase_episodes = 0
        self.phase_started = False
        self.phase_index = self.phases[0].index
        self.recent_success: deque[bool] = deque(maxlen=100)
        self.phase_success: list[bool] = []  # every episode of the phase so far, for stop_when
        self._last_checkpoint = time.monotonic()
        self._last_progress = 0.0
        self.started = time.time()
        self.episode_log: EpisodeLog | None = None
        self.logger: Logger | None = None
        self._checkpoint_timesteps: int | None = None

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
        self.phase_success.append(success)
        self.write_progress("running")

    def write_progress(self, status: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_progress < 2.0:
            return
        self._last_progress = now
        phase = self.protocol.phase(self.phase_index)
        done_before = sum(p.episodes for p in self.phases if p.index < self.phase_index)
        self.run_dir.write_progress(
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
        """
        Checkpoint between two rollouts (``mid_phase``: with the replay buffer and the env) or at a
        phase boundary (the next phase makes its own env and empties the buffer). Either way with
        the collection state, so that the resume continues the same run.
        """
        assert self.episode_log is not None
        self.episode_log.sync()
        state = CheckpointState(
            phase=self.phase_index,
            phase_started=self.phase_started,
            phase_episodes=self.phase_episodes,
            csv_rows=self.episode_log.rows,
            num_timesteps=int(model.num_timesteps),
            recent_success=tuple(self.recent_success),
        )
        collection = {"model": model.get_collection_state(include_env=mid_phase)}
        self.checkpoints.save(
            model,
            state,
            with_buffer=mid_phase,
            collection=collection,
            config=self.config,
            episodes=self.run_dir.episodes_path,
        )
        self._last_checkpoint = time.monotonic()
        self._checkpoint_timesteps = state.num_timesteps

    def _save_model(self, model: ReMASTER, path: Path) -> None:
        self.run_dir.save_model(model, path)

    # -- the run --
    def _state_without_checkpoint(self) -> CheckpointState | None:
        """
        Where to restart a run whose ``checkpoint/`` is gone (checkpoints are not kept in git, so a
        clone of a run in progress has none): at the start of the phase after its last finished one,
        from that phase's model, keeping the finished phases' episodes. ``None`` for a run that has
        logged nothing, or that has no finished phase to restart after: it starts over, and its log
        is kept beside as ``episodes.csv.abandoned-<time>``, never overwritten. The generators of
        the finished phase's end are not kept with its model: the restart draws from new seeds.

        :raises FileNotFoundError: if ``episodes.csv`` is gone from a run whose ``progress.json`` says it
            logged episodes (say a copy of the run without its log): a start-over would look like a
            new run and lose them.
        """
        log = self.run_dir.read_episodes()
        progress = self.run_dir.read_progress() or {}
        logged = int(progress.get("episodes") or 0)
        if log is None and logged:
            raise FileNotFoundError(
                f"{self.run_dir.episodes_path} is missing, but {self.run_dir.progress_path.name} records {logged:,} "
                f"logged episodes: restore the log (e.g. from git) to resume the run, or remove {self.run_dir.root} "
                "to start it over"
            )
        if log is None or not log["phase"].size:
            return None
        current = int(progress.get("phase") or 0)
        finished = [
            phase
            for phase in self.phases
            if phase.index < current
            and int(np.sum(log["phase"] == phase.index)) == phase.episodes
            and self.run_dir.phase_model(phase.index).exists()
        ]
        if not finished:
            # the episode log, opened at 0 rows, keeps the whole log beside before it empties it
            warnings.warn(
                f"{self.run_dir}: no checkpoint and no finished phase to resume from; starting over "
                f"(the {log['phase'].size} episodes logged so far are kept as episodes.csv.abandoned-<time>)",
                stacklevel=2,
            )
            return None
        last = finished[-1]
        model = self.model_class.load(self.run_dir.phase_model(last.index), device=self.device)
        state = CheckpointState(
            phase=self.phases[self.phases.index(last) + 1].index,
            phase_started=False,
            phase_episodes=0,
            csv_rows=int(np.sum(np.isin(log["phase"], [p.index for p in finished]))),
            num_timesteps=int(model.num_timesteps),
        )
        return self.checkpoints.save(model, state, with_buffer=False, config=self.config)

    def _record_session(self, model: ReMASTER, state: CheckpointState | None) -> None:
        """Append this session (its start, where it starts from, and ``provenance``) to ``config.json``."""
        stored = self.run_dir.read_config() or dict(self.config)
        session = {
            "started": time.time(),
            "from_episode": 0 if state is None else state.csv_rows,
            "from_timesteps": 0 if state is None else state.num_timesteps,
            **provenance(model.policy.backend.name, model.fused_update_in_use),
        }
        self.run_dir.write_config({**stored, "sessions": [*stored.get("sessions", []), session]})

    def execute(self) -> RunResult:
        start = time.perf_counter()
        state = self.checkpoints.latest()
        if state is not None:
            self.checkpoints.check_identity(state, self.config)
            if self.checkpoints.restore_episodes(state, self.run_dir.episodes_path):
                warnings.warn(
                    f"{self.run_dir.episodes_path} was behind its checkpoint ({self.checkpoints.root}): brought up "
                    f"to its {state.csv_rows} episodes from the checkpoint's copy",
                    stacklevel=2,
                )
        else:
            state = self._state_without_checkpoint()
        self.episode_log = self.run_dir.open_episode_log(keep_rows=0 if state is None else state.csv_rows)
        formats = ["tensorboard"] + (["stdout"] if self.verbose else [])
        self.logger = configure(str(self.run_dir.tb_dir), formats)
        model: ReMASTER | None = None
        session_recorded = False
        try:
            if state is not None:
                self.phase_index = state.phase
                self.phase_started = state.phase_started
                self.phase_episodes = state.phase_episodes
                if state.phase_started:  # the kept rows of the phase, for stop_when
                    log = read_episode_log(self.run_dir.episodes_path)
                    self.phase_success = [bool(x) for x in log["success"][log["phase"] == state.phase]]
                model = self._load(state)
            positions = [phase.index for phase in self.phases]
            for phase in self.phases[positions.index(self.phase_index) :]:
                self.phase_index = phase.index
                if not self.phase_started:
                    env = make_env(
                        phase.sequence, self.settings.env_kwargs, derive_seed(self.seed, phase.index)
                    )
                    if model is None:
                        model = build_model(
                            self.settings, env, self.seed, phase, self.device, model_class=self.model_class
                        )
                        model.set_logger(self.logger)
                    elif model.env is not None and model.env is not env:
                        model.env.close()
                    begin_phase(model, env, phase)
                    self.phase_started = True
                    self.phase_episodes = 0
                    self.recent_success.clear()
                    self.phase_success.clear()
                assert model is not None
                if not session_recorded:
                    self._record_session(model, state)
                    session_recorded = True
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
                    self.write_progress(self._stop_status(), force=True)
                    return self._result(self._stop_status(), model, start)
                self._save_model(model, self.run_dir.phase_model(phase.index))
                if self.phase_callback is not None:
                    self.phase_callback("phase_end", model, phase)
                if phase is not self.phases[-1]:
                    self.phase_index = self.phases[self.phases.index(phase) + 1].index
                    self.phase_started = False
                    self.phase_episodes = 0
                    self.checkpoint(model, mid_phase=False)
                    if self.stop_requested:
                        self.write_progress(self._stop_status(), force=True)
                        return self._result(self._stop_status(), model, start)
            assert model is not None
            self._finish(model, time.perf_counter() - start)
            return self._result("finished", model, start)
        finally:
            self.episode_log.close()
            self.logger.close()
            if model is not None and model.env is not None:
                model.env.close()

    def _load(self, state: CheckpointState) -> ReMASTER:
        phase = self.protocol.phase(state.phase)
        model_path = self.checkpoints.path(state, MODEL_FILE)
        if state.collection:
            # The same run: the model, its buffer, and the env, observation, recurrent and noise
            # states and every generator as they were at the checkpoint
            model = self.model_class.load(model_path, device=self.device)
            if state.buffer:
                model.load_replay_buffer(self.checkpoints.path(state, BUFFER_FILE))
            model.set_collection_state(self.checkpoints.load_collection(state)["model"])
            self.recent_success.extend(state.recent_success)
        else:
            # A checkpoint of an earlier version, or one made from a phase model: a new seed for the
            # resumed part, so that it does not replay the random streams of the start
            resume_seed = derive_seed(self.seed, phase.index, state.phase_episodes, state.counter)
            env = make_env(phase.sequence, self.settings.env_kwargs, derive_seed(self.seed, phase.index))
            model = self.model_class.load(model_path, env=env, device=self.device, seed=resume_seed)
            if state.buffer:
                model.load_replay_buffer(self.checkpoints.path(state, BUFFER_FILE))
        model.set_logger(self.logger)  # type: ignore[arg-type]
        return model

    def _finish(self, model: ReMASTER, seconds: float) -> None:
        self.run_dir.publish_final_model(self.phases[-1].index)
        log = read_episode_log(self.run_dir.episodes_path)
        final = {}
        for phase in self.phases:
            success = log["success"][log["phase"] == phase.index]
            final[str(phase.index)] = final_success(success) if len(success) else None
        self.run_dir.write_done(
            {
                "variant": self.variant.name,
                "seed": self.seed,
                "protocol": self.protocol.to_dict(),
                "episodes": len(log["phase"]),
                "timesteps": int(model.num_timesteps),
                "final_success_last_1000": final,
                "finished_at": time.time(),
                "seconds_this_session": round(seconds, 1),
                "provenance": provenance(model.policy.backend.name, model.fused_update_in_use),
            },
        )
        # Only after done.json: a kill in between must not leave a run without both
        self.checkpoints.remove()
        self.write_progress("done", force=True)

    def _stop_status(self) -> str:
        return "stopped" if self.stopped_by_condition else "interrupted"

    def _result(self, status: str, model: ReMASTER | None, start: float) -> RunResult:
        assert self.episode_log is not None
        timesteps = 0 if model is None else int(model.num_timesteps)
        if status in ("interrupted", "stopped") and self._checkpoint_timesteps is not None:
            timesteps = self._checkpoint_timesteps  # not the step taken after the checkpoint
        seconds = time.perf_counter() - start
        return RunResult(status, self.run_dir.root, self.episode_log.rows, timesteps, seconds)


@contextlib.contextmanager
def _stop_on_signals(run: _Run, enabled: bool):
    """SIGINT / SIGTERM ask the run to stop at the next point between two rollouts, after a
    checkpoint; a second signal acts as usual."""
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
        for number, old in previous.items():
            signal.signal(number, old)


def _extend_run(
    run_dir: RunDir, config: Mapping[str, Any], device: str, model_class: type[ReMASTER] = ReMASTER
) -> None:
    """
    Turn a run of the first phases of ``config``'s protocol into a run of all of them. A finished
    run gets a checkpoint at the boundary to the first added phase, made from its last phase's model
    (with the optimiser state; the buffer is emptied at a phase start anyway; the generators of its
    end are not kept, so the added phases draw from new seeds). The steps go in an order that a
    rerun after a kill at any point completes: the checkpoint, the new config (the old protocol and
    ``done.json`` kept under ``extended_from``), then ``done.json`` goes.
    """
    stored = run_dir.read_config()
    assert stored is not None
    done = run_dir.read_done()
    if done is not None and "protocol" not in done:  # written by an older version: say what it finished
        done = {**done, "protocol": stored["protocol"]}
        run_dir.write_done(done)
    extended_from = list(stored.get("extended_from", []))
    if extends_protocol(stored, config):
        extended_from.append(
            {
                "protocol": stored["protocol"],
                "sb3_remaster_version": stored.get("sb3_remaster_version"),
                "done": done,
            }
        )
    if done is not None:
        done_phases = config_phases(done)
        next_phase = config_phases(config)[len(done_phases)]
        model = model_class.load(run_dir.phase_model(done_phases[-1]["index"]), device=device)
        state = CheckpointState(
            phase=int(next_phase["index"]),
            phase_started=False,
            phase_episodes=0,
            csv_rows=int(done["episodes"]),
            num_timesteps=int(model.num_timesteps),
        )
        Checkpoints(run_dir.checkpoint_dir).save(model, state, with_buffer=False, config=config)
    run_dir.write_config({**config, "created": stored.get("created"), "extended_from": extended_from})
    run_dir.remove_done()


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


def _skipped(run_dir: RunDir) -> RunResult:
    done = run_dir.read_done() or {}
    episodes, timesteps = int(done.get("episodes", 0)), int(done.get("timesteps", 0))
    return RunResult("skipped", run_dir.root, episodes, timesteps, 0.0)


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
    model_class: type[ReMASTER] = ReMASTER,
    stop_at_timesteps: int | None = None,
    stop_when: StopCondition | None = None,
    checkpoint_root: str | os.PathLike[str] | None = None,
) -> RunResult:
    """
    Run one agent of ``variant`` through ``protocol`` into ``out/<variant>/seed_<seed>``, resuming
    from its last checkpoint if it has one and skipping it if it is done. A resumed run continues
    the same run: its ``episodes.csv`` is the uninterrupted run's (``wall_time`` aside).

    :param variant: A variant name (``VARIANTS``) or a ``Variant``.
    :param seed: Seed of the model; the phases' envs get seeds derived from it.
    :param out: Root directory of the results.
    :param protocol: The phases (default: the paper's, ``PAPER_PROTOCOL``).
    :param overrides: Arguments over the variant's (see ``resolve_settings``), e.g.
        ``{"buffer_size": 50_000, "policy.level_sizes": (20, 10)}``.
    :param device: Torch device of the model.
    :param checkpoint_minutes: Checkpoint (model, replay buffer and collection state) between two
        rollouts, at the first such point after an episode end this many minutes after the last
        checkpoint; 0 checkpoints after every episode. A checkpoint is also written at every phase end.
    :param progress_bar: Show an episode progress bar per phase.
    :param verbose: 1 also prints SB3's logs.
    :param torch_threads: ``torch.set_num_threads`` for the run (``None`` leaves it).
    :param handle_signals: Stop cleanly on SIGINT / SIGTERM (main thread only): checkpoint at the
        next point between two rollouts (within ``train_freq`` steps, also in the middle of an
        episode) and return ``"interrupted"``. The callbacks of ``callbacks`` still see the one step
        taken after that checkpoint, which is not logged, stored or kept.
    :param phase_callback: Called as ``phase_callback(event, model, phase)`` with event
        ``"phase_start"`` (after the phase's reset and hooks, also on resume) and ``"phase_end"``.
    :param callbacks: ``callbacks(model, phase)`` returns extra SB3 callbacks for a phase's ``learn``.
    :param model_class: The algorithm, ``ReMASTER`` or a subclass (its ``__init__`` takes
        ReMASTER's arguments; overrides may also set its own). Part of the run's identity.
    :param stop_at_timesteps: Stop as on a signal (checkpoint, return ``"interrupted"``) at the first
        point between two rollouts at or after this many env steps of the run; a rerun resumes there
        (``examples/collapse_counterfactual.py`` forks runs this way).
    :param stop_when: Called as ``stop_when(phase, success)`` after every logged episode, with the
        phase's per-episode success (0/1, in order) so far, also across a resume; True stops the run
        as a signal does (checkpoint, resumable) and returns ``"stopped"``. The reliability study
        stops a seed at its first collapse this way.
    :param checkpoint_root: Keep the heavy checkpoint (model, replay buffer, generators) under
        ``<checkpoint_root>/<run path>/checkpoint`` (``RunDir.run_path``: the run directory relative
        to the working directory) instead of in the run directory, e.g. on scratch storage outside a
        checkout; a fresh clone run from its root with the same ``checkpoint_root`` resumes the run
        exactly. ``None``: the environment variable ``SB3_REMASTER_CHECKPOINT_ROOT`` if set, else the
        run directory. A checkpoint there of a run with other settings is refused.
    :return: What happened (``RunResult``).
    """
    variant = get_variant(variant)
    if not (isinstance(model_class, type) and issubclass(model_class, ReMASTER)):
        raise TypeError(f"model_class must be ReMASTER or a subclass of it, got {model_class!r}")
    protocol = PAPER_PROTOCOL if protocol is None else protocol
    if not checkpoint_minutes >= 0:
        raise ValueError(f"checkpoint_minutes must be >= 0, got {checkpoint_minutes}")
    if stop_at_timesteps is not None and not (isinstance(stop_at_timesteps, int) and stop_at_timesteps >= 0):
        raise ValueError(f"stop_at_timesteps must be None or an integer >= 0, got {stop_at_timesteps!r}")
    settings = resolve_settings(variant, overrides, model_class=model_class)
    check_plan(variant, protocol, settings)
    config = make_config(variant, seed, protocol, settings, model_class=model_class)
    if checkpoint_root is None:
        checkpoint_root = os.environ.get(CHECKPOINT_ROOT_ENV) or None
    run_dir = RunDir.of(out, variant.name, seed, checkpoint_root)
    status = run_dir.status(config)
    if status == "done":
        return _skipped(run_dir)
    if status == "extend" and variant.phases is not None:
        raise ValueError(
            f"variant {variant.name!r} runs only phases {variant.phases}; only runs of every phase can be "
            "extended with more phases"
        )
    run_dir.create()
    if torch_threads is not None:
        th.set_num_threads(torch_threads)
    with run_dir.lock():
        status = run_dir.status(config)  # again: another process may have got here first
        if status == "done":
            return _skipped(run_dir)
        if status == "extend":
            _extend_run(run_dir, config, device, model_class)
        if not run_dir.exists():
            run_dir.write_config({**config, "created": time.time()})
        run_dir.clear_error()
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
            model_class=model_class,
            stop_at_timesteps=stop_at_timesteps,
            stop_when=stop_when,
        )
        try:
            with _stop_on_signals(run, handle_signals):
                return run.execute()
        except BaseException as error:
            if not isinstance(error, KeyboardInterrupt):
                run_dir.write_error("".join(traceback.format_exception(error)))
                with contextlib.suppress(Exception):
                    progress = run_dir.read_progress() or {}
                    run_dir.write_progress({**progress, "status": "failed", "error": repr(error)})
            raise
