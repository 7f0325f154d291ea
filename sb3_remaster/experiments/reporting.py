"""
Reporting of a results directory: the runs' episode logs and TensorBoard scalars, the metrics
computed from them (final success rate, learning speed, run times, training diagnostics), the
formatting of their tables and the page ``docs/results.md`` (``examples/paper_results.py``).

The basic pieces, used wherever the package reports a number:

- :func:`final_success` (and :func:`final_success_by_phase` for an episode log): the success rate
  over the last 1,000 episodes (``FINAL_EPISODES``) of a phase, the paper's final success;
- :func:`mean_sem` and :func:`format_mean_sem`: mean, S.E.M. and count over seeds, and their text;
- :func:`markdown_table` and :func:`write_csv`: a Markdown table and a CSV file of rows.

Figures are in ``sb3_remaster.experiments.plotting``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_remaster.experiments.protocol import PAPER_PROTOCOL, Protocol
from sb3_remaster.experiments.run_dir import (
    CONFIG_FILE,
    CSV_FILE,
    DONE_FILE,
    LOG_INTERVAL_EPISODES,
    PROGRESS_FILE,
    TB_DIR,
    RunDir,
    read_episode_log,
    read_json,
)
from sb3_remaster.experiments.variants import VARIANTS

#: Episodes at the end of a phase over which its final success rate is taken (the paper's).
FINAL_EPISODES = 1000


# ----- the basic pieces --------------------------------------------------------------------------
def final_success(success: Sequence[float] | np.ndarray, last: int = FINAL_EPISODES) -> float:
    """
    The final success rate: the mean success (0/1) over the last ``last`` episodes (all of them if
    there are fewer); NaN if there is none.

    :param success: Per-episode success of one phase, in order.
    :param last: Episodes at the end that count (the paper: 1,000).
    """
    if last < 1:
        raise ValueError(f"last must be >= 1, got {last}")
    success = np.asarray(success)
    return float(np.mean(success[-last:])) if len(success) else math.nan


def final_success_by_phase(log: Mapping[str, np.ndarray], last: int = FINAL_EPISODES) -> dict[int, float]:
    """:func:`final_success` of every phase of an episode log (``read_episode_log``: its ``phase``
    and ``success`` columns, in episode order)."""
    phases = np.asarray(log["phase"])
    success = np.asarray(log["success"])
    return {int(phase): final_success(success[phases == phase], last) for phase in np.unique(phases)}


def mean_sem(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean, S.E.M. (NaN for one value) and count of the finite values, e.g. one per seed."""
    finite = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if len(finite) == 0:
        return math.nan, math.nan, 0
    sem = float(np.std(finite, ddof=1) / math.sqrt(len(finite))) if len(finite) > 1 else math.nan
    return float(np.mean(finite)), sem, len(finite)


#: A claimed difference counts as shown where its two-sided test gives p below this.
SIGNIFICANCE = 0.05
#: A claim's cell names its count of seeds under this many.
FEW_SEEDS = 5


def rank_test(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Two-sided exact Mann-Whitney U test of two independent samples (e.g. one value per seed of
    two variants; scipy); ``None`` without a value on either side. With 4 seeds a side its p can go
    down to 0.029, with 6 to 0.0022."""
    if not len(a) or not len(b):
        return None
    from scipy.stats import mannwhitneyu

    return float(mannwhitneyu(a, b, alternative="two-sided", method="exact").pvalue)


def paired_test(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Two-sided paired t-test of two measurements of the same seeds, in the same order (scipy);
    ``None`` under two pairs, or where every difference is the same (no spread to test). A paired
    t-test, not Wilcoxon's signed-rank test, because the exact signed-rank test cannot go below
    p = 0.125 with 4 pairs."""
    if len(a) != len(b):
        raise ValueError(f"a paired test needs as many values on each side, got {len(a)} and {len(b)}")
    differences = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if len(differences) < 2 or np.ptp(differences) == 0:
        return None
    from scipy.stats import ttest_rel

    return float(ttest_rel(a, b).pvalue)


def format_mean_sem(
    mean: float,
    sem: float,
    n: int | None = None,
    *,
    digits: int = 3,
    count: str = "n={n}",
    missing: str = "-",
) -> str:
    """
    ``"0.912 ± 0.014 (n=5)"``: a mean, its spread where it is finite (the S.E.M. of :func:`mean_sem`,
    or a std) and the count.

    :param mean: The mean (``missing`` if it is not finite).
    :param sem: The spread, left out where it is not finite (one seed has none).
    :param n: The count (``missing`` if 0); None: no count.
    :param digits: Decimals of the mean and the spread.
    :param count: Format of the count in the brackets (``"{n}"``: just the number).
    :param missing: The text where there is nothing to show.
    """
    if (n is not None and n == 0) or not np.isfinite(mean):
        return missing
    text = f"{mean:.{digits}f}"
    if np.isfinite(sem):
        text += f" ± {sem:.{digits}f}"
    if n is not None:
        text += " (" + count.format(n=n) + ")"
    return text


def format_number(value: float, digits: int) -> str:
    """A table cell: the value to ``digits`` decimals, "-" where there is none (NaN)."""
    return f"{value:.{digits}f}" if np.isfinite(value) else "-"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table (every cell as ``str``), ending in a newline."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_csv(
    path: str | os.PathLike[str],
    rows: Sequence[Mapping[str, Any]],
    fieldnames: Sequence[str] | None = None,
    *,
    digits: int | None = None,
) -> Any:
    """
    Write rows (dicts) as a CSV file, creating its folder; returns ``path``.

    :param fieldnames: The columns (default: every key of the rows, in order of appearance); a row
        without one has an empty cell.
    :param digits: None: values as Python writes them (``str``, full precision, ``nan``). An int:
        floats to that many significant digits with NaN as an empty cell, and lists and arrays
        space-separated (the analyses' files).
    """
    Path(os.path.abspath(path)).parent.mkdir(parents=True, exist_ok=True)
    if fieldnames is None:
        fieldnames = list(dict.fromkeys(key for row in rows for key in row))
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(fieldnames))
        writer.writeheader()
        for row in rows:
            writer.writerow({key: _csv_value(row.get(key, ""), digits) for key in fieldnames})
    return path


def _csv_value(value: Any, digits: int | None) -> Any:
    if digits is None:
        return value
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.{digits}g}"
    if isinstance(value, (list, tuple, np.ndarray)):
        return " ".join(str(v) for v in np.asarray(value).reshape(-1).tolist())
    return value


def verdict(met: bool, n: int) -> str:
    """A claim's cell: "yes" or "no", with the count where it is under five seeds."""
    return ("yes" if met else "no") + (f" (n={n})" if n < FEW_SEEDS else "")


def difference_verdict(met: bool, n: int, p_values: Sequence[float | None]) -> str:
    """
    The cell of a claimed difference: "yes" only where it goes the claimed way and every test of it
    gives p < ``SIGNIFICANCE``; "not shown" where it goes that way untested or with a larger p;
    "no" where it goes the other way. The p-values follow.

    :param met: Whether the means go the way the paper claims.
    :param n: The smallest number of seeds behind the comparison.
    :param p_values: One two-sided p per comparison (None: not testable, e.g. one seed).
    """
    tested = [p for p in p_values if p is not None]
    shown = met and len(tested) == len(p_values) and all(p < SIGNIFICANCE for p in tested)
    text = "yes" if shown else "not shown" if met else "no"
    details = []
    if tested:
        details.append("p = " + ", ".join("-" if p is None else f"{p:.2g}" for p in p_values))
    if n < FEW_SEEDS:
        details.append(f"n={n}")
    return text + (f" ({'; '.join(details)})" if details else "")


def label(variant: str) -> str:
    """The variant's name in figures and tables (its registered label)."""
    return VARIANTS[variant].label if variant in VARIANTS else variant


def relative(path: Path, start: Path) -> str:
    """``path`` relative to ``start`` with forward slashes (a link in a page)."""
    return os.path.relpath(path, start).replace(os.sep, "/")


# ----- runs --------------------------------------------------------------------------------------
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
    from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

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


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start)."""
    values = np.asarray(values, dtype=np.float64)
    cumulative = np.concatenate([[0.0], np.cumsum(values)])
    index = np.arange(1, len(values) + 1)
    start = np.maximum(index - window, 0)
    return (cumulative[index] - cumulative[start]) / (index - start)


# ----- the final-success table -------------------------------------------------------------------
def variant_order(names: Iterable[str]) -> list[str]:
    """Registered variants in their registration order, then the others alphabetically."""
    names = set(names)
    known = [name for name in VARIANTS if name in names]
    return known + sorted(names - set(known))


def plotted(run: RunData, phase: int) -> bool:
    """Whether the run's phase is drawn and tabulated (its variant may leave phases out)."""
    variant = VARIANTS.get(run.variant)
    return phase in run.success and (variant is None or variant.plots_phase(phase))


def final_table(runs: Sequence[RunData], last: int = FINAL_EPISODES) -> list[dict[str, Any]]:
    """
    Final success rate per variant and phase: the mean success over the last ``last`` episodes of
    the phase, per seed, then mean, S.E.M. and number of seeds. Only runs that finished the phase
    count.
    """
    phases = sorted({phase for run in runs for phase in run.finished_phases if plotted(run, phase)})
    table = []
    for name in variant_order(run.variant for run in runs):
        row: dict[str, Any] = {"variant": name, "label": label(name)}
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


# ----- the page's metrics ------------------------------------------------------------------------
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


def run_env_kwargs(run: RunData) -> dict[str, Any]:
    """The env arguments the run trained with (``--set env.NAME=...``), without the sequence."""
    return dict(run.config().get("env_kwargs") or {})


def not_paper_settings(run: RunData) -> str | None:
    """Every way a run departs from the paper's protocol at the paper's settings (None if it does not): the page
    averages runs of the same variant, so they must all be the same experiment."""
    config = run.config()
    reasons = []
    if config.get("overrides"):
        reasons.append(f"overrides {config['overrides']}")
    if config.get("env_kwargs"):
        reasons.append(f"env arguments {config['env_kwargs']}")
    paper = PAPER_PROTOCOL.to_dict()["phases"]
    phases = run.protocol.to_dict()["phases"]
    if phases != paper[: len(phases)]:
        reasons.append("not the paper's protocol (its phases are in its config.json)")
    return "; ".join(reasons) or None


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


def phase_step_ranges(run: RunData) -> dict[int, tuple[int, int]]:
    """Per phase in the episode log: the run's env steps at its start and at its last episode's end."""
    ranges, previous_end = {}, 0
    for phase, end in sorted(run.phase_end_timesteps.items()):
        ranges[phase], previous_end = (previous_end, end), end
    return ranges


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


# ----- the page's analyses -----------------------------------------------------------------------
def consistency_rows(runs: Sequence[RunData], episodes: int, seed: int) -> list[dict[str, Any]]:
    """Consistency of every level of every finished phase's model of Table 1's variants, from
    ``episodes`` recorded evaluation episodes (scenes and noise seeded by ``seed``)."""
    # The analysis imports this module (its formatter): imported here, not at the top
    from sb3_remaster import ReMASTER
    from sb3_remaster.analysis import consistency
    from sb3_remaster.analysis.recording import record_episodes

    rows = []
    for run in sorted(runs, key=lambda run: (REPORTED_VARIANTS.index(run.variant), run.seed)):  # Table 1's order
        if run.variant not in TABLE1_VARIANTS:
            continue
        for phase in sorted(run.success):
            model_path = RunDir(run.run_dir).phase_model(phase)
            if not run.complete(phase) or not model_path.exists():
                continue
            sequence = run.protocol.phase(phase).sequence
            model = ReMASTER.load(model_path, device="cpu")
            recording = record_episodes(
                model,
                {**run_env_kwargs(run), "sequence": sequence},
                episodes,
                seed=seed,
                meta={"phase": sequence, "agent": f"{run.variant}/seed_{run.seed}"},
            )
            result = consistency.recording_consistency(recording, "successful")
            for level, value in result["levels"].items():  # type: ignore[union-attr]
                rows.append(
                    {
                        "variant": recording.meta["variant"],
                        "run": f"{run.variant}/seed_{run.seed}",
                        "phase": sequence,
                        "level": level,
                        "consistency": value,
                        "n_episodes": result["n_episodes"],
                        "selection": result["selection"],
                    }
                )
            print(f"consistency {run.variant}/seed_{run.seed} phase {phase}: {result['levels']}", flush=True)
    return rows


def clamp_agent(runs: Sequence[RunData]) -> tuple[RunData, int] | None:
    """The paper clamps "an agent after finishing the consecutive relearning task": the ReMASTER
    run with the lowest seed that finished phase 3 (else phase 1, for a phase-1-only collection)."""
    for phase in (3, 1):
        candidates = [
            run
            for run in runs
            if run.variant == "remaster" and run.complete(phase) and RunDir(run.run_dir).phase_model(phase).exists()
        ]
        if candidates:
            return min(candidates, key=lambda run: run.seed), phase
    return None


@dataclass(frozen=True)
class ClampReport:
    """The clamping of the page: the agent, its phase and the folder of each clamped level."""

    run: RunData
    phase: int
    folders: Mapping[str, Path]


def run_clamps(run: RunData, phase: int, out: Path, record_episodes_n: int, scenes: int) -> ClampReport:
    """Clamp the high and the low level of the run's model at the end of ``phase`` (the analysis'
    ``clamp``), into ``out/clamp_high`` and ``out/clamp_low``, without the clamped episodes."""
    import torch as th

    from sb3_remaster.analysis.commands import clamp

    th.set_num_threads(1)  # as the analysis' command line
    model = RunDir(run.run_dir).phase_model(phase)
    sequence = run.protocol.phase(phase).sequence
    written = {}
    for level in ("high", "low"):
        folder = out / f"clamp_{level}"
        result = clamp(
            str(model),
            level=level,
            env_kwargs={**run_env_kwargs(run), "sequence": sequence},
            record_episodes=record_episodes_n,
            select="successful",
            episodes=scenes,
            out_dir=str(folder),
            say=lambda text: print(text, flush=True),
        )
        result.report(lambda text: print(text, flush=True))
        # The clamped episodes themselves (several MB) are not kept: the figure and summary are.
        for recording in folder.glob("clamp_episodes_*.npz"):
            recording.unlink()
        written[level] = folder
    return ClampReport(run, phase, written)


# ----- the page ----------------------------------------------------------------------------------
def git_commit(repo: Path) -> str:
    """The short commit of ``repo``'s HEAD ("unknown" without git)."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


@dataclass
class PaperResults:
    """What the page ``docs/results.md`` reports (``build_page``)."""

    runs: Sequence[RunData]
    #: The folder of the figures and tables, and the page (links are relative to its folder).
    out: Path
    doc: Path
    #: ``plot_results``' files (``png``, ``pdf``, ``table_md``, ...).
    plots: Mapping[str, Path]
    speed: Sequence[Mapping[str, Any]]
    times: Sequence[Mapping[str, Any]]
    diagnostics: Sequence[Mapping[str, Any]] = ()
    diagnostics_plot: Mapping[str, Path] | None = None
    #: ``consistency.build_table`` rows (with ``episodes_recorded``); None: not computed.
    consistency_table: Sequence[Mapping[str, Any]] | None = None
    #: ``consistency_rows``: each agent's consistency per phase and level (the claims' paired test).
    consistency_per_agent: Sequence[Mapping[str, Any]] = ()
    clamp: ClampReport | None = None
    #: The runs' folder as the page names it (e.g. ``results/protocol``).
    results: str = "results/protocol"

    @property
    def variants(self) -> list[str]:
        return [v for v in REPORTED_VARIANTS if any(run.variant == v for run in self.runs)]

    @property
    def phases(self) -> list[int]:
        return sorted({phase.index for run in self.runs for phase in run.protocol})

    def finals(self, variant: str, phase: int) -> list[float]:
        """The final success of every run of the variant that finished the phase."""
        return [
            run.final_success(phase) for run in self.runs if run.variant == variant and run.complete(phase)
        ]

    def speed_rows(self, variant: str, phase: int) -> list[Mapping[str, Any]]:
        return [row for row in self.speed if row["variant"] == variant and row["phase"] == phase]

    def link(self, path: Path) -> str:
        return relative(path, self.doc.parent)


def _fmt(mean: float, sem: float, n: int, digits: int = 3) -> str:
    return format_mean_sem(mean, sem, n, digits=digits)


def claims_rows(report: PaperResults) -> list[list[str]]:
    """The page's table of the paper's claims against ours: claim, paper, ours, reproduced."""
    from sb3_remaster.analysis.consistency import format_mean_std

    finals = report.finals
    target_rows = []
    phase1 = mean_sem(finals("remaster", 1))
    target_rows.append(
        [
            "Phase 1: ReMASTER's success over the last 1,000 episodes at least 0.95",
            "above 95% (Fig. 2b)",
            _fmt(*phase1),
            verdict(phase1[2] > 0 and phase1[0] >= 0.95, phase1[2]),
        ]
    )
    rgb = {
        r["level"]: r for r in report.consistency_table or [] if r["variant"] == "ReMASTER" and r["phase"] == "RGB"
    }
    if "high" in rgb and "low" in rgb:
        high, low = rgb["high"], rgb["low"]
        by_agent: dict[str, dict[str, float]] = {}
        for row in report.consistency_per_agent:
            if row["variant"] == "ReMASTER" and row["phase"] == "RGB":
                by_agent.setdefault(row["run"], {})[row["level"]] = float(row["consistency"])
        agents = [levels for levels in by_agent.values() if {"high", "low"} <= levels.keys()]
        test = paired_test([a["high"] for a in agents], [a["low"] for a in agents])
        target_rows.append(
            [
                "Phase 1 consistency: high level above low level",
                "0.95 ± 0.02 against 0.81 ± 0.04 (Table 1, ± std)",
                f"{format_mean_std(high['mean'], high['std'])} against "
                f"{format_mean_std(low['mean'], low['std'])} (± std, n={high['n_agents']})",
                difference_verdict(high["mean"] > low["mean"], int(high["n_agents"]), [test]),
            ]
        )
    for phase in (1, 2, 3):
        # The paper: ReMASTER above ReMASTER-det. in all three phases, and above the LSTM in the
        # relearning phases (it claims nothing against the LSTM in phase 1)
        rivals = ("remaster-det",) if phase == 1 else ("remaster-det", "lstm")
        values = {v: finals(v, phase) for v in ("remaster", *rivals)}
        ours = mean_sem(values["remaster"])
        others = {v: mean_sem(values[v]) for v in rivals}
        compared = {v: o for v, o in others.items() if o[2] > 0}
        names = " and ".join(f"{label(v)}'s" for v in rivals)
        claim = f"Phase {phase}: ReMASTER's final success (last 1,000 episodes) at or above {names}"
        figure = {1: "Fig. 4b", 2: "Fig. 4c", 3: "Fig. 4d"}[phase]
        if ours[2] == 0 or not compared:
            target_rows.append([claim, figure, "not run yet", "-"])
            continue
        missing = [label(v) for v in others if v not in compared]
        result = "; ".join([f"ReMASTER {_fmt(*ours)}"] + [f"{label(v)} {_fmt(*o)}" for v, o in compared.items()])
        met = all(ours[0] >= o[0] for o in compared.values())
        tests = [rank_test(values["remaster"], values[v]) for v in compared]
        note = f" (partial: no {' or '.join(missing)} run yet)" if missing else ""
        n = min([ours[2]] + [o[2] for o in compared.values()])
        target_rows.append([claim, f"ReMASTER above ({figure})", result, difference_verdict(met, n, tests) + note])
    # The LSTM's later phases against its phase 1, on the seeds that finished all three
    lstm_runs = [run for run in report.runs if run.variant == "lstm" and all(run.complete(k) for k in (1, 2, 3))]
    if lstm_runs:
        lstm = {k: [run.final_success(k) for run in lstm_runs] for k in (1, 2, 3)}
        target_rows.append(
            [
                "The LSTM's success falls in the later phases: phases 2 and 3 each below phase 1 (same seeds)",
                (
                    "the alternatives' \"performance and consistency ... decreased significantly in later phases\""
                    " (Table 1 text)"
                ),
                " → ".join(_fmt(*mean_sem(lstm[k])) for k in (1, 2, 3)),
                difference_verdict(
                    all(np.mean(lstm[k]) < np.mean(lstm[1]) for k in (2, 3)),
                    len(lstm_runs),
                    [paired_test(lstm[k], lstm[1]) for k in (2, 3)],
                ),
            ]
        )
    # Relearning against learning from scratch, per seed on the runs that finished both phases
    by_run = {(row["variant"], row["seed"], row["phase"]): row for row in report.speed}
    for phase in (2, 3):
        pairs = [
            (by_run[(run.variant, run.seed, 1)], by_run[(run.variant, run.seed, phase)])
            for run in report.runs
            if run.variant == "remaster"
            and (run.variant, run.seed, 1) in by_run
            and (run.variant, run.seed, phase) in by_run
        ]
        if not pairs:
            continue
        scratch_early = [a["early_success"] for a, _ in pairs]
        relearn_early = [b["early_success"] for _, b in pairs]
        first, relearn = mean_sem(scratch_early), mean_sem(relearn_early)
        target_rows.append(
            [
                f"Phase {phase} relearned faster than phase 1 from scratch: mean success over the first "
                f"{EARLY_EPISODES:,} episodes of each (same seeds)",
                "much better sample efficiency (Fig. 4b-d)",
                f"phase {phase} {_fmt(*relearn)} against phase 1 {_fmt(*first)}",
                difference_verdict(relearn[0] > first[0], len(pairs), [paired_test(relearn_early, scratch_early)]),
            ]
        )
    control = report.speed_rows("control", 3)
    relearned = report.speed_rows("remaster", 3)
    if control and relearned:
        control_early = [r["early_success"] for r in control]
        relearned_early = [r["early_success"] for r in relearned]
        scratch, again = mean_sem(control_early), mean_sem(relearned_early)
        target_rows.append(
            [
                "Phase 3 relearned faster than the same task learned from fresh weights with the same "
                f"schedule (`control`): mean success over the phase's {EARLY_EPISODES:,} episodes",
                "relearning better (Fig. A4)",
                f"ReMASTER phase 3 {_fmt(*again)} against control {_fmt(*scratch)}",
                difference_verdict(
                    again[0] > scratch[0], min(again[2], scratch[2]), [rank_test(relearned_early, control_early)]
                ),
            ]
        )
    return target_rows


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


def _header_section(report: PaperResults, commit: str, date: str) -> list[str]:
    lines = ["# Reproduction of the paper's results\n"]
    changes = settings_changes(report.runs)
    settings = "at the paper's settings (the `ReMASTER` defaults, `docs/experiments.md`)"
    if changes:  # name every change and whose runs have it, so that the page cannot pass for the paper's settings
        def whose(runs: Sequence[RunData]) -> str:
            if len(runs) == len(report.runs):
                return "every run"
            return "; ".join(
                f"{label(variant)} seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}"
                for variant in dict.fromkeys(run.variant for run in runs)
                for seeds in [[run.seed for run in runs if run.variant == variant]]
            )

        settings += " except " + "; ".join(f"`{reason}` ({whose(runs)})" for reason, runs in changes)
    lines.append(
        f"Generated by `python examples/paper_results.py` from the runs in `{report.results}` "
        f"(commit {commit} of the generator, {date}). "
        "Every number and figure below comes from those files; rerun the command on a clean clone to "
        f"regenerate them. Each run is one agent {settings}, through the consecutive relearning protocol "
        "(the paper's, unless named above): phase 1 RGB 12,000 episodes, phase 2 GBR 3,000, phase 3 BGR 3,000. "
        "An episode is a success when the sequence is completed within 50 steps (the paper's footnote).\n"
    )
    runs, phases = report.runs, report.phases
    count_rows = [
        [label(variant)]
        + [sum(1 for run in runs if run.variant == variant and run.complete(p)) for p in phases]
        + [", ".join(str(run.seed) for run in runs if run.variant == variant)]
        for variant in report.variants
    ]
    lines.append("**Runs**: the number of seeds that finished each phase (the paper had 20 per variant), and the seeds "
                 "run so far (finished or not):\n")
    lines.append(markdown_table(["variant"] + [f"phase {p}" for p in phases] + ["seeds"], count_rows))
    return lines


def _claims_section(report: PaperResults) -> list[str]:
    return [
        "## The paper's claims against ours\n",
        markdown_table(["claim", "paper", "ours (mean ± S.E.M. over seeds unless noted)", "reproduced"],
                       claims_rows(report)),
        "\nA claimed difference is \"yes\" only where it goes the paper's way and its two-sided test gives "
        f"p < {SIGNIFICANCE}: an exact Mann-Whitney U test between variants (independent seeds; against each "
        "rival, p in the order named), a paired t-test between phases of the same seeds and between the "
        "levels of the same agents. \"not shown\": it goes the paper's way, but untested (one seed) or "
        "with a larger p. The 0.95 threshold is the "
        "paper's claim of a mean, not a difference, and is not tested. The relearning "
        "comparison has the confound of the paper's own (its phase 1 anneals the noise over 3,000 "
        "episodes, phases 2 and 3 over 750); the paper's rigorous comparison is the `control` variant "
        "(Fig. A4: phase 3 from fresh weights with the same schedule).\n",
    ]


def _success_section(report: PaperResults) -> list[str]:
    plots, link = report.plots, report.link
    lines = ["## Success rate\n", f"![success-rate curves]({link(plots['png'])})\n"]
    lines.append(
        "Moving 100-episode success rate, mean ± S.E.M. over seeds, one panel per phase (the paper's "
        "Fig. 2b and 4b-d; only phases a run finished are drawn). PDF: "
        f"[{link(plots['pdf'])}]({link(plots['pdf'])}).\n"
    )
    lines.append(Path(plots["table_md"]).read_text() + "\n")
    lines.append(
        f"How fast each phase is learned: episodes until the 100-episode success rate first reaches "
        f"{LEARNED_AT} (a run that never does is left out and counted), and the mean success over the "
        f"first {EARLY_EPISODES:,} episodes of the phase. Mean ± S.E.M. over seeds.\n"
    )
    speed_rows = []
    for variant in report.variants:
        for phase in report.phases:
            rows = report.speed_rows(variant, phase)
            to_learn = [row["episodes_to_learned"] for row in rows]
            if not to_learn:
                continue
            never = sum(1 for v in to_learn if not np.isfinite(v))
            speed_rows.append(
                [
                    label(variant),
                    phase,
                    _fmt(*mean_sem(to_learn), digits=0) + (f", {never} never" if never else ""),
                    _fmt(*mean_sem([row["early_success"] for row in rows])),
                ]
            )
    lines.append(
        markdown_table(
            ["variant", "phase", f"episodes to {LEARNED_AT} success", f"success, first {EARLY_EPISODES:,} episodes"],
            speed_rows,
        )
    )
    lines.append("\nEvery run and phase (wall time: first to last episode end without pauses of over a minute, with "
                 "two runs sharing the machine's 2 cores):\n")
    lines.append(
        markdown_table(
            ["variant", "seed", "phase", "episodes", "env steps", "minutes", "success last 1,000", "last 100"],
            [
                [label(r["variant"]), r["seed"], r["phase"], r["episodes"], f"{r['env_steps']:,}", r["minutes"],
                 r["final_success_last_1000"], r["final_success_last_100"]]
                for r in report.times
            ],
        )
    )
    return lines


def _diagnostics_section(report: PaperResults, rho_max: float) -> list[str]:
    lines = ["\n## Training diagnostics\n"]
    if not report.diagnostics:
        lines.append("No TensorBoard logs (`tb/`) in the runs.\n")
        return lines
    lines.append(
        "Update statistics from the runs' TensorBoard logs (`tb/` in each run folder), dumped every "
        f"{LOG_INTERVAL_EPISODES} episodes, each dump the statistics of the one update before it: the actor "
        "and critic losses, and the importance ratio rho of the current over the behaviour policy "
        f"(truncated at rho_max = {rho_max:g}), its mean over the batch's trained positions and the "
        "fraction truncated. Untruncated, rho's expectation over the replayed actions is 1, so one minus "
        "the mean is roughly the share of rho's mass that the truncation cuts off, in the few samples where "
        "the current policy is far more likely than the one that acted (the current one being narrower, or "
        f"its mean moved). Each value is the mean over the dumps in the last {DIAGNOSTIC_TAIL:.0%} of the "
        "phase's env steps:\n"
    )
    lines.append(
        markdown_table(
            ["variant", "seed", "phase", "actor loss", "critic loss", "mean rho", "rho truncated", "dumps",
             "success last 1,000"],
            [
                [label(r["variant"]), r["seed"], r["phase"], format_number(r["actor_loss"], 3),
                 format_number(r["critic_loss"], 3), format_number(r["rho_mean"], 2),
                 format_number(r["rho_clipped_fraction"], 4), r["n_dumps"], r["final_success_last_1000"]]
                for r in report.diagnostics
            ],
        )
    )
    plot = report.diagnostics_plot
    if plot is not None:
        lines.append(f"\n![training diagnostics]({report.link(plot['png'])})\n")
        lines.append(
            "The same over each run's finished phases (moving mean over 10 dumps, about "
            f"{10 * LOG_INTERVAL_EPISODES} episodes; the dotted lines end the phases; SB3's success "
            "rate restarts empty when a run resumes). PDF: "
            f"[{report.link(plot['pdf'])}]({report.link(plot['pdf'])}).\n"
        )
    return lines


def _consistency_section(report: PaperResults) -> list[str]:
    lines = ["\n## Consistency of sub-goal representation (Table 1)\n"]
    table = report.consistency_table
    if table is None:
        lines.append("Not computed in this generation (`--skip-analyses`).\n")
        return lines
    if not table:
        lines.append("No finished phase with a model to analyse yet.\n")
        return lines
    from sb3_remaster.analysis.consistency import table_markdown

    lines.append(
        "For the model at the end of every finished phase, "
        f"{table[0]['episodes_recorded']} evaluation episodes are "
        "recorded on that phase's sequence (the model's own end-of-phase action and neuronal noise); "
        "the successful ones are time-normalised to 30 steps (reaches at 10, 20, 30) and the cosine "
        "similarity of each neuron's profile is averaged over episode pairs and neurons "
        "(`docs/analysis.md`). The paper used the last 1,000 training episodes of each phase; on the "
        "agent of `docs/analysis_run` both give the same values (0.96 / 0.82 training, 0.96 / 0.83 "
        "evaluation). Mean ± std over agents [n agents], the paper's Table 1 in brackets:\n"
    )
    lines.append(table_markdown(table).split("\n", 2)[2])
    per_agent = report.link(report.out / "consistency_per_agent.csv")
    lines.append(f"Per agent: [{per_agent}]({per_agent}).\n")
    return lines


def clamp_table_rows(folders: Mapping[str, Path]) -> list[list[Any]]:
    """The page's clamping table from each clamped level's ``clamp_summary.csv``."""
    rows = []
    for level, folder in folders.items():
        with open(folder / "clamp_summary.csv", newline="") as file:
            for row in csv.DictReader(file):
                rows.append(
                    [level, row["condition"], row["n_episodes"]]
                    + [
                        f"{float(row[key]):.2f}"
                        for key in (
                            "fraction_first_is_target",
                            "fraction_first_R",
                            "fraction_first_G",
                            "fraction_first_B",
                            "fraction_first_none",
                            "fraction_dwell_is_target",
                        )
                    ]
                )
    return rows


def _clamp_section(report: PaperResults) -> list[str]:
    lines = ["## Clamping the high-level state (Figure 5)\n"]
    clamp = report.clamp
    if clamp is None:
        lines.append(
            "Not computed in this generation (`--skip-analyses`, no finished ReMASTER phase, or no "
            "successful episode to take the clamp states from).\n"
        )
        return lines
    run, phase, folders = clamp.run, clamp.phase, clamp.folders
    sequence = run.protocol.phase(phase).sequence
    lines.append(
        f"Agent: {label(run.variant)} seed {run.seed} at the end of phase {phase} ({sequence}). As the "
        "paper, the high level's (c, u) is averaged at the middle step of each sub-goal segment (start to "
        "first target, first to second, second to third) over successful recorded episodes, then held at "
        "that value at every step of new episodes from the same start scenes. Fractions of the episodes: "
        "the first target touched, and the target the robot spent most steps within 1.0 of (robust to "
        "passing through another target on the way):\n"
    )
    lines.append(
        markdown_table(
            ["clamped level", "condition", "episodes", "first = clamp's sub-goal", "first R", "first G",
             "first B", "none", "most time near the clamp's sub-goal"],
            clamp_table_rows(folders),
        )
    )
    high = report.link(folders["high"] / "clamp_trajectories.png")
    low = report.link(folders["low"] / "clamp_trajectories.png")
    lines.append(f"\n![high level clamped]({high})\n")
    lines.append(f"Clamping the low level instead: [{low}]({low}).\n")
    return lines


def build_page(
    report: PaperResults, commit: str, date: str | None = None, rho_max: float | None = None
) -> str:
    """
    The page ``docs/results.md`` (without the hand-written discussion).

    :param commit: The generator's commit (:func:`git_commit`).
    :param date: The generation date (default today, UTC).
    :param rho_max: The importance-ratio truncation of the runs (default: ReMASTER's default, the
        paper's setting).
    """
    if date is None:
        date = time.strftime("%Y-%m-%d", time.gmtime())
    if rho_max is None:
        import inspect

        from sb3_remaster import ReMASTER

        rho_max = inspect.signature(ReMASTER).parameters["rho_max"].default
    lines = (
        _header_section(report, commit, date)
        + _claims_section(report)
        + _success_section(report)
        + _diagnostics_section(report, float(rho_max))  # type: ignore[arg-type]
        + _consistency_section(report)
        + _clamp_section(report)
    )
    return "\n".join(lines)
