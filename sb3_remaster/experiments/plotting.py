"""
Success-rate curves of a results directory, as the paper's Figures 2b and 4b-e: the success rate in
a trailing window of 100 episodes, mean and S.E.M. over seeds, one panel per phase, variants
overlaid; and a table of final success rates (the last 1,000 episodes of each phase).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_remaster.experiments.protocol import Protocol
from sb3_remaster.experiments.runner import (
    CONFIG_FILE,
    CSV_FILE,
    DONE_FILE,
    PROGRESS_FILE,
    TB_DIR,
    read_episode_log,
    read_json,
)
from sb3_remaster.experiments.variants import VARIANTS, Variant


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


def mean_and_sem(curves: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-index mean, S.E.M. (0 with one curve) and count over curves of different lengths."""
    length = max(len(curve) for curve in curves)
    stacked = np.full((len(curves), length), np.nan)
    for row, curve in zip(stacked, curves):
        row[: len(curve)] = curve
    count = np.sum(~np.isnan(stacked), axis=0)
    mean = np.nanmean(stacked, axis=0)
    sem = np.zeros(length)
    several = count > 1
    if np.any(several):
        sem[several] = np.nanstd(stacked[:, several], axis=0, ddof=1) / np.sqrt(count[several])
    return mean, sem, count


def mean_sem_over_seeds(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, S.E.M. (NaN for one value) and count of the finite values, one per seed."""
    finite = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if len(finite) == 0:
        return math.nan, math.nan, 0
    sem = float(np.std(finite, ddof=1) / math.sqrt(len(finite))) if len(finite) > 1 else math.nan
    return float(np.mean(finite)), sem, len(finite)


def _variant(name: str) -> Variant | None:
    return VARIANTS.get(name)


def _order(names: set[str]) -> list[str]:
    known = [name for name in VARIANTS if name in names]
    return known + sorted(names - set(known))


def _label(name: str) -> str:
    variant = _variant(name)
    return variant.label if variant is not None else name


def _plotted(run: RunData, phase: int) -> bool:
    variant = _variant(run.variant)
    return phase in run.success and (variant is None or variant.plots_phase(phase))


def final_table(runs: Sequence[RunData], last: int = 1000) -> list[dict[str, Any]]:
    """
    Final success rate per variant and phase: the mean success over the last ``last`` episodes of
    the phase, per seed, then mean, S.E.M. and number of seeds. Only runs that finished the phase
    count.
    """
    phases = sorted({phase for run in runs for phase in run.finished_phases if _plotted(run, phase)})
    table = []
    for name in _order({run.variant for run in runs}):
        row: dict[str, Any] = {"variant": name, "label": _label(name)}
        for phase in phases:
            row[phase] = mean_sem_over_seeds(
                [
                    float(np.mean(run.success[phase][-last:]))
                    for run in runs
                    if run.variant == name and run.complete(phase) and _plotted(run, phase)
                ]
            )
        table.append(row)
    return table


def _mean_sem_text(mean: float, sem: float, n: int) -> str:
    return f"{mean:.3f} ± {sem:.3f} ({n})" if n > 1 else f"{mean:.3f} ({n})"


def format_table(table: Sequence[dict[str, Any]], last: int = 1000) -> str:
    """The final-success table as Markdown."""
    phases = sorted({key for row in table for key in row if isinstance(key, int)})
    header = "| variant | " + " | ".join(f"phase {p}" for p in phases) + " |"
    lines = [
        f"Final success rate: mean over the last {last} episodes of each phase, mean ± S.E.M. over seeds (n seeds).",
        "",
        header,
        "|" + "---|" * (len(phases) + 1),
    ]
    for row in table:
        cells = []
        for phase in phases:
            mean, sem, n = row[phase]
            cells.append("" if n == 0 else _mean_sem_text(mean, sem, n))
        lines.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_results(
    root: str | os.PathLike[str],
    window: int = 100,
    last: int = 1000,
    variants: Sequence[str] | None = None,
    output: str | os.PathLike[str] | None = None,
    complete_only: bool = False,
) -> dict[str, Path]:
    """
    Draw the success-rate curves and write the final-success table of every run under ``root``.

    :param root: The results directory (``sweep --out`` / ``run --out``).
    :param window: Trailing window of the success rate, in episodes.
    :param last: Episodes at the end of each phase that the final success rate averages.
    :param variants: Only these variants (default: all found).
    :param output: Path prefix of the outputs (default ``root/success_rate``): ``PREFIX.png``,
        ``PREFIX.pdf``, and the table as ``PREFIX_final.md``, ``.csv``, ``.png`` and ``.pdf``.
    :param complete_only: Draw a run's curve in a phase only once it finished the phase (runs still
        going are left out; the table always counts finished phases only).
    :return: The written files by kind (``png``, ``pdf``, ``table_md``, ``table_csv``, ``table_png``,
        ``table_pdf``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = load_runs(root)
    if variants is not None:
        unknown = set(variants) - {run.variant for run in runs}
        if unknown:
            raise ValueError(f"no runs of {sorted(unknown)} under {root}")
        runs = [run for run in runs if run.variant in variants]
    if not runs:
        raise ValueError(f"no runs (episodes.csv with config.json) under {root}")
    prefix = Path(output) if output is not None else Path(root) / "success_rate"
    prefix.parent.mkdir(parents=True, exist_ok=True)

    phases = sorted(
        {
            phase
            for run in runs
            for phase in run.success
            if _plotted(run, phase) and (run.complete(phase) or not complete_only)
        }
    )
    if not phases:
        raise ValueError(f"no finished phase in the runs under {root}")
    names = _order({run.variant for run in runs})
    colours = list(plt.get_cmap("tab10").colors) + list(plt.get_cmap("Dark2").colors)
    registry = list(VARIANTS)
    colour_of = {
        name: colours[(registry.index(name) if name in registry else len(registry) + i) % len(colours)]
        for i, name in enumerate(names)
    }
    fig, axes = plt.subplots(1, len(phases), figsize=(4.6 * len(phases), 3.8), sharey=True, squeeze=False)
    for ax, phase in zip(axes[0], phases):
        sequences = {run.protocol.phase(phase).sequence for run in runs if phase in run.success}
        ax.set_title(f"Phase {phase}" + (f": {sequences.pop()}" if len(sequences) == 1 else ""))
        for name in names:
            curves = [
                moving_average(run.success[phase], window)
                for run in runs
                if run.variant == name and _plotted(run, phase) and (run.complete(phase) or not complete_only)
            ]
            if not curves:
                continue
            mean, sem, _ = mean_and_sem(curves)
            x = np.arange(1, len(mean) + 1)
            ax.plot(x, mean, color=colour_of[name], lw=1.4, label=f"{_label(name)} (n={len(curves)})")
            ax.fill_between(x, mean - sem, mean + sem, color=colour_of[name], alpha=0.25, lw=0)
        ax.set_xlabel("episode in phase")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[0][0].set_ylabel(f"success rate ({window}-episode window)")
    fig.suptitle("Consecutive relearning: success rate, mean ± S.E.M. over seeds", fontsize=10)
    fig.tight_layout()
    written = {"png": prefix.with_suffix(".png"), "pdf": prefix.with_suffix(".pdf")}
    fig.savefig(written["png"], dpi=150)
    fig.savefig(written["pdf"])
    plt.close(fig)

    table = final_table(runs, last)
    stem = prefix.name + "_final"
    written["table_md"] = prefix.with_name(stem + ".md")
    written["table_md"].write_text(format_table(table, last))
    written["table_csv"] = prefix.with_name(stem + ".csv")
    with open(written["table_csv"], "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["variant"] + [f"phase{p}_{k}" for p in phases for k in ("mean", "sem", "n")])
        for row in table:
            writer.writerow([row["variant"]] + [value for p in phases for value in row[p]])
    written["table_png"] = prefix.with_name(stem + ".png")
    written["table_pdf"] = prefix.with_name(stem + ".pdf")
    fig, ax = plt.subplots(figsize=(2.2 + 1.9 * len(phases), 0.6 + 0.32 * len(table)))
    ax.axis("off")
    cells = [
        [row["label"]]
        + ["-" if row[p][2] == 0 else _mean_sem_text(*row[p]) for p in phases]
        for row in table
    ]
    grid = ax.table(
        cellText=cells, colLabels=["variant"] + [f"phase {p}" for p in phases], loc="center", cellLoc="center"
    )
    grid.auto_set_font_size(False)
    grid.set_fontsize(8)
    ax.set_title(
        f"Final success rate (last {last} episodes of each phase; mean ± S.E.M. (n seeds))", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(written["table_png"], dpi=150)
    fig.savefig(written["table_pdf"])
    plt.close(fig)
    return written
