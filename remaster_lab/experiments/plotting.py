"""
Success-rate curves of a results directory, as the paper's Figures 2b and 4b-e: the success rate in
a trailing window of 100 episodes, mean and S.E.M. over seeds, one panel per phase, variants
overlaid; a table of final success rates (the last 1,000 episodes of each phase); and the training
diagnostics of the runs' TensorBoard logs. The runs, their metrics and tables are in
:mod:`remaster_lab.reporting`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from remaster_lab.experiments.variants import VARIANTS
from remaster_lab.reporting.metrics import (
    DIAGNOSTIC_PLOT_ROWS,
    TABLE1_VARIANTS,
    final_table,
    final_table_rows,
    format_table,
)
from remaster_lab.reporting.runs import RunData, load_runs, phase_step_ranges, plotted
from remaster_lab.reporting.statistics import FINAL_EPISODES, moving_average
from remaster_lab.reporting.tables import format_mean_sem, label, variant_order, write_csv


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


def plot_results(
    root: str | os.PathLike[str],
    window: int = 100,
    last: int = FINAL_EPISODES,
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
            if plotted(run, phase) and (run.complete(phase) or not complete_only)
        }
    )
    if not phases:
        raise ValueError(f"no finished phase in the runs under {root}")
    names = variant_order(run.variant for run in runs)
    # qualitative maps are ListedColormaps, whose colours the Colormap base type does not declare
    colours = [colour for name in ("tab10", "Dark2") for colour in matplotlib.colormaps[name].colors]  # type: ignore[attr-defined]
    registry = list(VARIANTS)
    colour_of = {
        name: colours[(registry.index(name) if name in registry else len(registry) + i) % len(colours)]
        for i, name in enumerate(names)
    }
    fig = Figure(figsize=(4.6 * len(phases), 3.8))
    axes = fig.subplots(1, len(phases), sharey=True, squeeze=False)
    for ax, phase in zip(axes[0], phases):
        sequences = {run.protocol.phase(phase).sequence for run in runs if phase in run.success}
        ax.set_title(f"Phase {phase}" + (f": {sequences.pop()}" if len(sequences) == 1 else ""))
        for name in names:
            curves = [
                moving_average(run.success[phase], window)
                for run in runs
                if run.variant == name and plotted(run, phase) and (run.complete(phase) or not complete_only)
            ]
            if not curves:
                continue
            mean, sem, _ = mean_and_sem(curves)
            x = np.arange(1, len(mean) + 1)
            ax.plot(x, mean, color=colour_of[name], lw=1.4, label=f"{label(name)} (n={len(curves)})")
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

    table = final_table(runs, last)
    stem = prefix.name + "_final"
    written["table_md"] = prefix.with_name(stem + ".md")
    written["table_md"].write_text(format_table(table, last))
    written["table_csv"] = prefix.with_name(stem + ".csv")
    columns = ["variant"] + [f"phase{p}_{k}" for p in phases for k in ("mean", "sem", "n")]
    write_csv(written["table_csv"], final_table_rows(table), columns)
    written["table_png"] = prefix.with_name(stem + ".png")
    written["table_pdf"] = prefix.with_name(stem + ".pdf")
    fig = Figure(figsize=(2.2 + 1.9 * len(phases), 0.6 + 0.32 * len(table)))
    ax = fig.subplots()
    ax.axis("off")
    cells = [
        [row["label"]]
        + [format_mean_sem(*row[p], count="{n}") for p in phases]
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
    return written


def plot_training_diagnostics(
    runs: Sequence[RunData],
    scalars_by_run: Mapping[Path, Mapping[str, tuple[np.ndarray, np.ndarray]]],
    output: Path,
    variants: Sequence[str] | None = None,
    rows: Mapping[str, tuple[str, bool]] | None = None,
) -> dict[str, Path] | None:
    """
    Success rate, actor and critic loss and mean importance ratio against env steps over the
    finished phases, one column per variant and one line per seed, the phase ends dotted.

    :param scalars_by_run: Each run's TensorBoard scalars (``metrics.training_scalars_of``).
    :param output: Path prefix of ``PREFIX.png`` and ``PREFIX.pdf``.
    :param variants: The columns, in order (default ``metrics.TABLE1_VARIANTS``).
    :param rows: The rows: tag -> (axis label, log scale) (default ``metrics.DIAGNOSTIC_PLOT_ROWS``).
    :return: The files by kind (``png``, ``pdf``); None if no run has TensorBoard logs.
    """
    shown_variants = TABLE1_VARIANTS if variants is None else tuple(variants)
    curves = [
        (run, scalars_by_run[run.run_dir])
        for run in sorted(runs, key=lambda run: run.seed)
        if run.variant in shown_variants and run.finished_phases and scalars_by_run.get(run.run_dir)
    ]
    if not curves:
        return None
    columns = [v for v in shown_variants if any(run.variant == v for run, _ in curves)]
    plot_rows = list((DIAGNOSTIC_PLOT_ROWS if rows is None else rows).items())
    figure = Figure(figsize=(4.2 * len(columns), 9))
    axes = figure.subplots(len(plot_rows), len(columns), sharex="col", squeeze=False)
    for column, variant in enumerate(columns):
        axes[0, column].set_title(label(variant))
        for run, scalars in curves:
            if run.variant != variant:
                continue
            # Finished phases only, as everywhere on the page
            ends = [last for phase, (_, last) in phase_step_ranges(run).items() if run.complete(phase)]
            for row, (tag, _) in enumerate(plot_rows):
                if tag in scalars:
                    steps, values = scalars[tag]
                    shown = steps <= max(ends)
                    axes[row, column].plot(steps[shown], moving_average(values[shown], 10), linewidth=0.8,
                                           label=f"seed {run.seed}")
            for end in ends:
                for row in range(len(plot_rows)):
                    axes[row, column].axvline(end, color="grey", linestyle=":", linewidth=0.6)
        for row, (_, (name, log_scale)) in enumerate(plot_rows):
            if log_scale:
                axes[row, column].set_yscale("log")
            if column == 0:
                axes[row, 0].set_ylabel(name)
        axes[-1, column].set_xlabel("env steps")
        labelled = [axis for axis in axes[:, column] if axis.get_legend_handles_labels()[0]]
        if labelled:
            labelled[0].legend(fontsize=7)
    figure.tight_layout()
    paths = {"png": output.with_suffix(".png"), "pdf": output.with_suffix(".pdf")}
    for path in paths.values():
        figure.savefig(path, dpi=120)
    return paths
