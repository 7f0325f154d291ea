"""
The metrics of the results page, computed from the runs (:mod:`remaster_lab.reporting.runs`): the
final-success table per variant and phase, how fast each phase is learned, each run's wall time,
and the training diagnostics of the runs' TensorBoard logs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from remaster_lab.experiments.run_dir import CSV_FILE, read_episode_log
from remaster_lab.reporting.runs import RunData, load_training_scalars, phase_step_ranges, plotted
from remaster_lab.reporting.statistics import FINAL_EPISODES, mean_sem, moving_average
from remaster_lab.reporting.tables import format_mean_sem, label, variant_order

#: The variants of the paper's Figure 4 and Table 1 that the page reports, in this order, and
#: ``control`` (Fig. A4: phase 3 from fresh weights), the paper's rigorous test of relearning.
REPORTED_VARIANTS = ("remaster", "remaster-det", "lstm", "control")
#: Variants whose phase-end models go into the consistency table (Table 1's networks).
TABLE1_VARIANTS = ("remaster", "remaster-det", "lstm")
#: Success rate (100-episode window) that counts as "learned" for the learning-speed table.
LEARNED_AT = 0.8
#: Episodes of the phase over which the early success rate is averaged (= the budget of phases 2, 3).
EARLY_EPISODES = 3000
#: An episode takes seconds; a longer pause between two episode ends is a stopped (or paused) and
#: resumed run, not run time.
MAX_EPISODE_GAP_S = 60.0
#: TensorBoard scalars of the training diagnostics (column name -> tag); the runner dumps them every
#: LOG_INTERVAL_EPISODES episodes, each dump the statistics of the update before it.
DIAGNOSTIC_TAGS = {
    "actor_loss": "train/actor_loss",
    "critic_loss": "train/critic_loss",
    "rho_mean": "train/rho_mean",
    "rho_clipped_fraction": "train/rho_clipped_fraction",
}
#: The diagnostics figure's rows: tag -> (axis label, log scale).
DIAGNOSTIC_PLOT_ROWS = {
    "rollout/success_rate": ("success rate (SB3, 100 episodes)", False),
    "train/actor_loss": ("actor loss", True),
    "train/critic_loss": ("critic loss", True),
    "train/rho_mean": ("mean importance ratio", False),
}
#: The diagnostics table averages over this last fraction of each phase's env steps.
DIAGNOSTIC_TAIL = 0.2


def final_table(runs: Sequence[RunData], last: int = FINAL_EPISODES) -> list[dict[Any, Any]]:
    """
    Final success rate per variant and phase: the mean success over the last ``last`` episodes of
    the phase, per seed, then mean, S.E.M. and number of seeds. Only runs that finished the phase
    count.
    """
    phases = sorted({phase for run in runs for phase in run.finished_phases if plotted(run, phase)})
    table = []
    for name in variant_order(run.variant for run in runs):
        row: dict[Any, Any] = {"variant": name, "label": label(name)}  # then each phase by its number
        for phase in phases:
            row[phase] = mean_sem(
                run.final_success(phase, last)
                for run in runs
                if run.variant == name and run.complete(phase) and plotted(run, phase)
            )
        table.append(row)
    return table


def table_phases(table: Sequence[Mapping[Any, Any]]) -> list[int]:
    """The phases (int keys) of a :func:`final_table`."""
    return sorted({key for row in table for key in row if isinstance(key, int)})


def format_table(table: Sequence[Mapping[Any, Any]], last: int = FINAL_EPISODES) -> str:
    """The final-success table as Markdown."""
    phases = table_phases(table)
    header = "| variant | " + " | ".join(f"phase {p}" for p in phases) + " |"
    lines = [
        f"Final success rate: mean over the last {last} episodes of each phase, mean ± S.E.M. over seeds (n seeds).",
        "",
        header,
        "|" + "---|" * (len(phases) + 1),
    ]
    for row in table:
        cells = [format_mean_sem(*row[phase], count="{n}", missing="") for phase in phases]
        lines.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def final_table_rows(table: Sequence[Mapping[Any, Any]]) -> list[dict[str, Any]]:
    """The final-success table as CSV rows: ``variant``, then ``phase<p>_mean``, ``_sem``, ``_n``."""
    phases = table_phases(table)
    return [
        {"variant": row["variant"]}
        | {f"phase{p}_{key}": value for p in phases for key, value in zip(("mean", "sem", "n"), row[p])}
        for row in table
    ]


def phase_finals(runs: Sequence[RunData], variant: str, phase: int) -> list[float]:
    """
    The final success of every run of ``variant`` that finished ``phase``.

    :param runs: The runs.
    :param variant: The variant's name.
    :param phase: The phase's 1-based index.
    """
    return [run.final_success(phase) for run in runs if run.variant == variant and run.complete(phase)]


def episodes_to_learn(success: np.ndarray, threshold: float = LEARNED_AT, window: int = 100) -> float:
    """Episodes until the trailing ``window``-episode success rate first reaches ``threshold``
    (full windows only); NaN if it never does."""
    if len(success) < window:
        return math.nan
    rate = moving_average(success, window)[window - 1 :]
    hits = np.flatnonzero(rate >= threshold)
    return float(hits[0] + window) if len(hits) else math.nan


def learning_speed_rows(runs: Sequence[RunData]) -> list[dict[str, Any]]:
    """Per run and finished phase: episodes to ``LEARNED_AT``, the success over the first
    ``EARLY_EPISODES`` episodes and the final success."""
    rows = []
    for run in runs:
        for phase, success in sorted(run.success.items()):
            if not run.complete(phase):
                continue
            rows.append(
                {
                    "variant": run.variant,
                    "seed": run.seed,
                    "phase": phase,
                    "episodes_to_learned": episodes_to_learn(success),
                    "early_success": float(np.mean(success[:EARLY_EPISODES])),
                    "final_success_last_1000": run.final_success(phase),
                }
            )
    return rows


def run_time_rows(runs: Sequence[RunData]) -> list[dict[str, Any]]:
    """Per run and finished phase: episodes, env steps and wall time (first to last episode end)."""
    rows = []
    for run in runs:
        log = read_episode_log(run.run_dir / CSV_FILE)
        for phase in sorted(run.success):
            if not run.complete(phase):
                continue
            rows_of_phase = log["phase"] == phase
            wall = log["wall_time"][rows_of_phase]
            gaps = np.diff(wall)
            seconds = float(np.sum(gaps[gaps < MAX_EPISODE_GAP_S]))  # without a resumed run's downtime
            rows.append(
                {
                    "variant": run.variant,
                    "seed": run.seed,
                    "phase": phase,
                    "episodes": int(np.sum(rows_of_phase)),
                    "env_steps": int(np.sum(log["steps"][rows_of_phase])),
                    "minutes": round(seconds / 60.0, 1),
                    "final_success_last_1000": round(run.final_success(phase), 3),
                    "final_success_last_100": round(run.final_success(phase, 100), 3),
                }
            )
    return rows


def training_scalars_of(runs: Sequence[RunData]) -> dict[Path, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Each run's TensorBoard scalars of the diagnostics (read once: about a second per MB)."""
    tags = sorted(set(DIAGNOSTIC_TAGS.values()) | set(DIAGNOSTIC_PLOT_ROWS))
    return {run.run_dir: load_training_scalars(run.run_dir, tags) for run in runs}


def diagnostics_rows(
    runs: Sequence[RunData], scalars_by_run: Mapping[Path, Mapping[str, tuple[np.ndarray, np.ndarray]]]
) -> list[dict[str, Any]]:
    """Per run and finished phase: the update statistics averaged over the dumps in the last
    ``DIAGNOSTIC_TAIL`` of the phase's env steps (NaN where there is none). Runs without TensorBoard
    logs are left out."""
    rows = []
    for run in runs:
        scalars = scalars_by_run.get(run.run_dir)
        if not scalars:
            continue
        for phase, (first, last) in phase_step_ranges(run).items():
            if not run.complete(phase):
                continue
            tail_start = last - DIAGNOSTIC_TAIL * (last - first)
            row: dict[str, Any] = {"variant": run.variant, "seed": run.seed, "phase": phase}
            for name, tag in DIAGNOSTIC_TAGS.items():
                steps, values = scalars.get(tag, (np.array([]), np.array([])))
                chosen = values[(steps > tail_start) & (steps <= last)]
                row[name] = float(np.mean(chosen)) if chosen.size else float("nan")
            row["n_dumps"] = int(chosen.size)
            row["final_success_last_1000"] = round(run.final_success(phase), 3)
            rows.append(row)
    return rows
