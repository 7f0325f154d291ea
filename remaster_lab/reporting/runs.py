"""
The runs of a results directory as the reports read them: each run's episode log split by phase
(:class:`RunData`, :func:`load_runs`), its TensorBoard scalars (:func:`load_training_scalars`), and
how it departs from the paper's settings (:func:`not_paper_settings`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

from remaster_lab.experiments.protocol import PAPER_PROTOCOL, Protocol
from remaster_lab.experiments.run_dir import (
    CONFIG_FILE,
    CSV_FILE,
    DONE_FILE,
    PROGRESS_FILE,
    TB_DIR,
    config_value,
    read_episode_log,
    read_json,
)
from remaster_lab.experiments.variants import VARIANTS
from remaster_lab.reporting.statistics import FINAL_EPISODES, final_success


@dataclass(frozen=True)


class RunData:
    """One run's episode log, split by phase."""

    variant: str
    seed: int
    run_dir: Path
    protocol: Protocol
    success: dict[int, np.ndarray]  # phase -> success (0/1) per phase episode, in order
    finished_phases: frozenset[int] = frozenset()
    #: phase -> the run's env steps at the end of the phase's last logged episode
    phase_end_timesteps: dict[int, int] = field(default_factory=dict)

    def complete(self, phase: int) -> bool:
        """Whether the run finished the phase: all its episodes logged and past the phase's end (the
        run is done or a later phase started), so that a resume cannot run them again."""
        return phase in self.finished_phases

    def final_success(self, phase: int, last: int = FINAL_EPISODES) -> float:
        """:func:`final_success` of the phase."""
        return final_success(self.success[phase], last)

    def config(self) -> dict[str, Any]:
        """The run's ``config.json``."""
        return json.loads((self.run_dir / CONFIG_FILE).read_text())


def load_runs(root: str | os.PathLike[str]) -> list[RunData]:
    """Every run under ``root`` (any depth): a folder with ``config.json`` and ``episodes.csv``."""
    runs = []
    for csv_path in sorted(Path(root).rglob(CSV_FILE)):
        config = read_json(csv_path.parent / CONFIG_FILE)
        if config is None:
            continue
        log = read_episode_log(csv_path)
        protocol = Protocol.from_dict(config["protocol"])
        success, phase_ends = {}, {}
        for phase in np.unique(log["phase"]).astype(int):
            rows = log["phase"] == phase
            order = np.argsort(log["phase_episode"][rows], kind="stable")
            success[int(phase)] = log["success"][rows][order]
            phase_ends[int(phase)] = int(log["timesteps"][rows].max())
        done = (csv_path.parent / DONE_FILE).exists()
        current_phase = (read_json(csv_path.parent / PROGRESS_FILE) or {}).get("phase") or 0
        finished = frozenset(
            phase
            for phase, values in success.items()
            if len(values) >= protocol.phase(phase).episodes and (done or current_phase > phase)
        )
        runs.append(
            RunData(
                config["variant"]["name"], int(config["seed"]), csv_path.parent, protocol, success, finished, phase_ends
            )
        )
    return runs


def load_training_scalars(
    run_dir: str | os.PathLike[str], tags: Sequence[str]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """
    A run's TensorBoard scalars (``tb/``) as (env steps, values) per tag; tags the logs lack are
    left out. A resumed run has one event file per session, and a resume repeats the steps after
    its checkpoint, so a later session replaces every tag's earlier values from the first step it
    logged anything at. (Dumps the killed session wrote between its checkpoint and that step, up to
    one dump interval, are kept.)
    """
    sessions = []
    for path in sorted((Path(run_dir) / TB_DIR).glob("events.out.tfevents.*")):
        accumulator = EventAccumulator(str(path), size_guidance={SCALARS: 0})
        accumulator.Reload()
        logged = {tag: accumulator.Scalars(tag) for tag in accumulator.Tags()["scalars"]}
        logged = {tag: events for tag, events in logged.items() if events}
        if not logged:
            continue
        start_time = min(events[0].wall_time for events in logged.values())
        first_step = min(events[0].step for events in logged.values())
        scalars = {tag: [(event.step, event.value) for event in logged[tag]] for tag in tags if tag in logged}
        sessions.append((start_time, first_step, scalars))
    merged: dict[str, list[tuple[int, float]]] = {}
    for _, first_step, scalars in sorted(sessions, key=lambda session: session[0]):
        for tag in set(merged) | set(scalars):
            merged[tag] = [point for point in merged.get(tag, []) if point[0] < first_step] + scalars.get(tag, [])
    return {
        tag: (np.array([step for step, _ in merged[tag]]), np.array([value for _, value in merged[tag]]))
        for tag in tags
        if merged.get(tag)
    }


def plotted(run: RunData, phase: int) -> bool:
    """Whether the run's phase is drawn and tabulated (its variant may leave phases out)."""
    variant = VARIANTS.get(run.variant)
    return phase in run.success and (variant is None or variant.plots_phase(phase))


def run_env_kwargs(run: RunData) -> dict[str, Any]:
    """The env arguments the run trained with (``--set env.NAME=...``), without the sequence."""
    return dict(run.config().get("env_kwargs") or {})


#: The arguments that make up the replay
REPLAY_KEYS = ("replay_buffer_kwargs", "pass_b_from_stored_state")
#: ReMASTER's default replay (the authors') as it resolves on the paper's task: one env, 128-step episodes
PAPER_DEFAULT_REPLAY = {
    "replay_buffer_kwargs": {"pad_episodes": True, "unsampled_newest": 128 + 25},
    "pass_b_from_stored_state": True,
}


def paper_replay(config: dict[str, Any]) -> dict[str, Any]:
    """The replay a run of the paper's task ran with: its replay arguments over the defaults of its
    time (``run_dir.config_value``), the buffer's automatic values resolved for one env and 128 steps."""
    model_kwargs = config_value(config, "model_kwargs")
    buffer = dict(model_kwargs["replay_buffer_kwargs"])
    if buffer.get("pad_episodes") is None:
        buffer["pad_episodes"] = True
    if buffer.get("unsampled_newest") is None:
        buffer["unsampled_newest"] = 128 + int(model_kwargs.get("sequence_length", 25))
    return {"replay_buffer_kwargs": buffer, "pass_b_from_stored_state": model_kwargs["pass_b_from_stored_state"]}


def not_paper_settings(run: RunData) -> str | None:
    """Every way a run departs from the paper's protocol at the paper's settings (None if it does not): the page
    averages runs of the same variant, so they must all be the same experiment."""
    config = run.config()
    reasons = []
    overrides = {key: value for key, value in (config.get("overrides") or {}).items() if key not in REPLAY_KEYS}
    if overrides:
        reasons.append(f"overrides {overrides}")
    replay = paper_replay(config)
    if replay != PAPER_DEFAULT_REPLAY:
        reasons.append(f"the replay {replay} (ReMASTER's default is {PAPER_DEFAULT_REPLAY})")
    if config.get("env_kwargs"):
        reasons.append(f"env arguments {config['env_kwargs']}")
    paper = PAPER_PROTOCOL.to_dict()["phases"]
    phases = run.protocol.to_dict()["phases"]
    if phases != paper[: len(phases)]:
        reasons.append("not the paper's protocol (its phases are in its config.json)")
    return "; ".join(reasons) or None


def settings_changes(runs: Sequence[RunData]) -> list[tuple[str, list[RunData]]]:
    """How the runs depart from the paper's settings: each distinct :func:`not_paper_settings` reason
    with the runs that have it, in order of first appearance (empty: every run is at the paper's
    settings)."""
    changes: dict[str, list[RunData]] = {}
    for run in runs:
        reason = not_paper_settings(run)
        if reason is not None:
            changes.setdefault(reason, []).append(run)
    return list(changes.items())


def phase_step_ranges(run: RunData) -> dict[int, tuple[int, int]]:
    """Per phase in the episode log: the run's env steps at its start and at its last episode's end."""
    ranges, previous_end = {}, 0
    for phase, end in sorted(run.phase_end_timesteps.items()):
        ranges[phase], previous_end = (previous_end, end), end
    return ranges
