"""
Regenerate ``docs/results.md`` and every figure and table in ``docs/results/`` from the runs kept in
the repository (``results/protocol/<variant>/seed_<s>/``: ``episodes.csv``, ``config.json``,
``done.json``, the TensorBoard logs in ``tb/`` and the ``model_phase<k>.zip`` of every finished
phase)::

    python examples/paper_results.py                 # a few minutes on one core
    python examples/paper_results.py --skip-analyses # the curves and success tables only (seconds)

The runs themselves come from the project's resumable sweep (about 1.5 h per agent and core)::

    python -m sb3_remaster.experiments sweep --variants remaster,remaster-det,lstm --seeds 0-4 --out results/protocol

What is computed (the choices are explained in the generated page):

- success-rate curves per phase and the final success rate (last 1,000 episodes of each phase,
  mean and S.E.M. over seeds): ``sb3_remaster.experiments.plot_results``;
- how fast each phase is learned: episodes until the 100-episode success rate first reaches 0.8,
  and the mean success over the first 3,000 episodes of the phase (the length of phases 2 and 3);
- consistency of sub-goal representation (the paper's Table 1) of the model at the end of every
  finished phase, from ``--consistency-episodes`` recorded evaluation episodes;
- training diagnostics from the runs' TensorBoard logs: actor and critic losses and the importance
  ratios, per phase and over each run;
- clamping the high (and low) level of one ReMASTER agent after phase 3 (the paper's Figure 5).
"""

from __future__ import annotations

import argparse
import csv
import inspect
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_remaster import ReMASTER
from sb3_remaster.analysis import consistency
from sb3_remaster.analysis.__main__ import main as analysis_main
from sb3_remaster.analysis.recording import record_episodes
from sb3_remaster.experiments import plot_results, read_episode_log
from sb3_remaster.experiments.plotting import RunData, load_runs, load_training_scalars, moving_average
from sb3_remaster.experiments.plotting import mean_sem_over_seeds as mean_sem
from sb3_remaster.experiments.protocol import PAPER_PROTOCOL
from sb3_remaster.experiments.runner import LOG_INTERVAL_EPISODES
from sb3_remaster.experiments.variants import VARIANTS

REPO = Path(__file__).resolve().parents[1]
#: The variants of the paper's Figure 4 and Table 1 that this page reports, in this order, and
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
#: The figure's rows: tag -> (axis label, log scale).
DIAGNOSTIC_PLOT_ROWS = {
    "rollout/success_rate": ("success rate (SB3, 100 episodes)", False),
    "train/actor_loss": ("actor loss", True),
    "train/critic_loss": ("critic loss", True),
    "train/rho_mean": ("mean importance ratio", False),
}
#: The diagnostics table averages over this last fraction of each phase's env steps.
DIAGNOSTIC_TAIL = 0.2
#: The importance-ratio truncation of the reported runs (the paper's settings: ReMASTER's default).
RHO_MAX = inspect.signature(ReMASTER).parameters["rho_max"].default


# ----- small helpers -----------------------------------------------------------------------------
def label(variant: str) -> str:
    return VARIANTS[variant].label if variant in VARIANTS else variant


def fmt(mean: float, sem: float, n: int, digits: int = 3) -> str:
    if n == 0 or not np.isfinite(mean):
        return "-"
    spread = f" ± {sem:.{digits}f}" if np.isfinite(sem) else ""
    return f"{mean:.{digits}f}{spread} (n={n})"


def number(value: float, digits: int) -> str:
    """A table cell: the value to ``digits`` decimals, "-" where there is none (NaN)."""
    return f"{value:.{digits}f}" if np.isfinite(value) else "-"


def verdict(met: bool, n: int) -> str:
    return ("yes" if met else "no") + (f" (n={n})" if n < 5 else "")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]) if rows else [])
        writer.writeheader()
        writer.writerows(rows)


def env_kwargs_of(run: RunData) -> dict[str, Any]:
    """The env arguments the run trained with (``--set env.NAME=...``), without the sequence."""
    return dict(json.loads((run.run_dir / "config.json").read_text()).get("env_kwargs") or {})


def not_paper_settings(run: RunData) -> str | None:
    """Why a run is not one of the paper's protocol at the paper's settings (None if it is): the page
    averages runs of the same variant, so they must all be the same experiment."""
    config = json.loads((run.run_dir / "config.json").read_text())
    if config.get("overrides"):
        return f"overrides {config['overrides']}"
    if config.get("env_kwargs"):
        return f"env arguments {config['env_kwargs']}"
    paper = PAPER_PROTOCOL.to_dict()["phases"]
    phases = run.protocol.to_dict()["phases"]
    if phases != paper[: len(phases)]:
        return "not the paper's protocol"
    return None


def relative(path: Path, start: Path) -> str:
    return os.path.relpath(path, start).replace(os.sep, "/")


# ----- success and learning speed ----------------------------------------------------------------
def episodes_to_learn(success: np.ndarray, threshold: float = LEARNED_AT, window: int = 100) -> float:
    """Episodes until the trailing ``window``-episode success rate first reaches ``threshold``
    (full windows only); NaN if it never does."""
    if len(success) < window:
        return math.nan
    rate = moving_average(success, window)[window - 1 :]
    hits = np.flatnonzero(rate >= threshold)
    return float(hits[0] + window) if len(hits) else math.nan


def learning_speed_rows(runs: Sequence[RunData]) -> list[dict[str, Any]]:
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
                    "final_success_last_1000": float(np.mean(success[-1000:])),
                }
            )
    return rows


def run_time_rows(runs: Sequence[RunData]) -> list[dict[str, Any]]:
    """Per run and finished phase: episodes, env steps and wall time (first to last episode end)."""
    rows = []
    for run in runs:
        log = read_episode_log(run.run_dir / "episodes.csv")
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
                    "final_success_last_1000": round(float(np.mean(run.success[phase][-1000:])), 3),
                    "final_success_last_100": round(float(np.mean(run.success[phase][-100:])), 3),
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
            row["final_success_last_1000"] = round(float(np.mean(run.success[phase][-1000:])), 3)
            rows.append(row)
    return rows


def plot_diagnostics(
    runs: Sequence[RunData],
    scalars_by_run: Mapping[Path, Mapping[str, tuple[np.ndarray, np.ndarray]]],
    output: Path,
) -> dict[str, Path] | None:
    """Success rate, actor and critic loss and mean importance ratio against env steps over the
    finished phases, one column per variant and one line per seed, the phase ends dotted. None if
    no run has TensorBoard logs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [
        (run, scalars_by_run[run.run_dir])
        for run in sorted(runs, key=lambda run: run.seed)
        if run.variant in TABLE1_VARIANTS and run.finished_phases and scalars_by_run.get(run.run_dir)
    ]
    if not curves:
        return None
    variants = [v for v in TABLE1_VARIANTS if any(run.variant == v for run, _ in curves)]
    rows = list(DIAGNOSTIC_PLOT_ROWS.items())
    figure, axes = plt.subplots(len(rows), len(variants), figsize=(4.2 * len(variants), 9), sharex="col",
                                squeeze=False)
    for column, variant in enumerate(variants):
        axes[0, column].set_title(label(variant))
        for run, scalars in curves:
            if run.variant != variant:
                continue
            # Finished phases only, as everywhere on the page
            ends = [last for phase, (_, last) in phase_step_ranges(run).items() if run.complete(phase)]
            for row, (tag, _) in enumerate(rows):
                if tag in scalars:
                    steps, values = scalars[tag]
                    shown = steps <= max(ends)
                    axes[row, column].plot(steps[shown], moving_average(values[shown], 10), linewidth=0.8,
                                           label=f"seed {run.seed}")
            for end in ends:
                for row in range(len(rows)):
                    axes[row, column].axvline(end, color="grey", linestyle=":", linewidth=0.6)
        for row, (_, (name, log_scale)) in enumerate(rows):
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
    plt.close(figure)
    return paths


# ----- analyses ----------------------------------------------------------------------------------
def consistency_rows(runs: Sequence[RunData], episodes: int, seed: int) -> list[dict[str, Any]]:
    """Consistency of every level of every finished phase's model, from recorded evaluation episodes."""
    rows = []
    for run in sorted(runs, key=lambda run: (REPORTED_VARIANTS.index(run.variant), run.seed)):  # Table 1's order
        if run.variant not in TABLE1_VARIANTS:
            continue
        for phase in sorted(run.success):
            model_path = run.run_dir / f"model_phase{phase}.zip"
            if not run.complete(phase) or not model_path.exists():
                continue
            sequence = run.protocol.phase(phase).sequence
            model = ReMASTER.load(model_path, device="cpu")
            recording = record_episodes(
                model,
                {**env_kwargs_of(run), "sequence": sequence},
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
            if run.variant == "remaster" and run.complete(phase) and (run.run_dir / f"model_phase{phase}.zip").exists()
        ]
        if candidates:
            return min(candidates, key=lambda run: run.seed), phase
    return None


def run_clamps(run: RunData, phase: int, out: Path, record_episodes_n: int, scenes: int) -> dict[str, Path]:
    model = run.run_dir / f"model_phase{phase}.zip"
    sequence = run.protocol.phase(phase).sequence
    written = {}
    for level in ("high", "low"):
        folder = out / f"clamp_{level}"
        code = analysis_main(
            [
                "clamp",
                str(model),
                "--level",
                level,
                "--sequence",
                sequence,
                "--env-kwargs",
                json.dumps(env_kwargs_of(run)),
                "--record-episodes",
                str(record_episodes_n),
                "--select",
                "successful",
                "--episodes",
                str(scenes),
                "--out-dir",
                str(folder),
            ]
        )
        if code != 0:
            raise RuntimeError(f"clamping the {level} level of {model} failed")
        # The clamped episodes themselves (several MB) are not kept: the figure and summary are.
        for recording in folder.glob("clamp_episodes_*.npz"):
            recording.unlink()
        written[level] = folder
    return written


# ----- the page ----------------------------------------------------------------------------------
def _git_commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def build_page(
    runs: Sequence[RunData],
    out: Path,
    doc: Path,
    plots: Mapping[str, Path],
    speed: Sequence[Mapping[str, Any]],
    times: Sequence[Mapping[str, Any]],
    consistency_table: Sequence[Mapping[str, Any]] | None,
    clamp: tuple[RunData, int, Mapping[str, Path]] | None,
    diagnostics: Sequence[Mapping[str, Any]] = (),
    diagnostics_plot: Mapping[str, Path] | None = None,
) -> str:
    doc_dir = doc.parent
    variants = [v for v in REPORTED_VARIANTS if any(run.variant == v for run in runs)]
    phases = sorted({phase.index for run in runs for phase in run.protocol})

    def finals(variant: str, phase: int) -> list[float]:
        return [
            float(np.mean(run.success[phase][-1000:]))
            for run in runs
            if run.variant == variant and run.complete(phase)
        ]

    def speed_values(variant: str, phase: int, key: str) -> list[float]:
        return [row[key] for row in speed if row["variant"] == variant and row["phase"] == phase]

    by_run = {(row["variant"], row["seed"], row["phase"]): row for row in speed}

    def by_variant_phase(variant: str, phase: int) -> list[Mapping[str, Any]]:
        return [row for row in speed if row["variant"] == variant and row["phase"] == phase]

    lines: list[str] = []
    add = lines.append
    add("# Reproduction of the paper's results\n")
    add(
        "Generated by `python examples/paper_results.py` from the runs in `results/protocol/` "
        f"(commit {_git_commit()} of the generator, {time.strftime('%Y-%m-%d', time.gmtime())}). "
        "Every number and figure below comes from those files; rerun the command on a clean clone to "
        "regenerate them. Each run is one agent at the paper's settings (the `ReMASTER` defaults, "
        "`docs/experiments.md`) through the consecutive relearning protocol: phase 1 RGB 12,000 "
        "episodes, phase 2 GBR 3,000, phase 3 BGR 3,000. An episode is a success when the sequence is "
        "completed within 50 steps (the paper's footnote).\n"
    )
    count_rows = []
    for variant in variants:
        count_rows.append(
            [label(variant)]
            + [sum(1 for run in runs if run.variant == variant and run.complete(p)) for p in phases]
            + [", ".join(str(run.seed) for run in runs if run.variant == variant)]
        )
    add("**Runs**: the number of seeds that finished each phase (the paper had 20 per variant), and the seeds "
        "run so far (finished or not):\n")
    add(markdown_table(["variant"] + [f"phase {p}" for p in phases] + ["seeds"], count_rows))

    # -- targets
    add("## The paper's claims against ours\n")
    target_rows = []
    phase1 = mean_sem(finals("remaster", 1))
    target_rows.append(
        [
            "Phase 1: ReMASTER's success over the last 1,000 episodes at least 0.95",
            "above 95% (Fig. 2b)",
            fmt(*phase1),
            verdict(phase1[2] > 0 and phase1[0] >= 0.95, phase1[2]),
        ]
    )
    rgb = {r["level"]: r for r in consistency_table or [] if r["variant"] == "ReMASTER" and r["phase"] == "RGB"}
    if "high" in rgb and "low" in rgb:
        high, low = rgb["high"], rgb["low"]
        target_rows.append(
            [
                "Phase 1 consistency: high level above low level",
                "0.95 ± 0.02 against 0.81 ± 0.04 (Table 1, ± std)",
                f"{consistency.format_mean_std(high['mean'], high['std'])} against "
                f"{consistency.format_mean_std(low['mean'], low['std'])} (± std, n={high['n_agents']})",
                verdict(high["mean"] > low["mean"], int(high["n_agents"])),
            ]
        )
    for phase in (1, 2, 3):
        # The paper: ReMASTER above ReMASTER-det. in all three phases, and above the LSTM in the
        # relearning phases (it claims nothing against the LSTM in phase 1)
        rivals = ("remaster-det",) if phase == 1 else ("remaster-det", "lstm")
        ours = mean_sem(finals("remaster", phase))
        others = {v: mean_sem(finals(v, phase)) for v in rivals}
        compared = {v: o for v, o in others.items() if o[2] > 0}
        names = " and ".join(f"{label(v)}'s" for v in rivals)
        claim = f"Phase {phase}: ReMASTER's final success (last 1,000 episodes) at or above {names}"
        figure = {1: "Fig. 4b", 2: "Fig. 4c", 3: "Fig. 4d"}[phase]
        if ours[2] == 0 or not compared:
            target_rows.append([claim, figure, "not run yet", "-"])
            continue
        missing = [label(v) for v in others if v not in compared]
        result = "; ".join([f"ReMASTER {fmt(*ours)}"] + [f"{label(v)} {fmt(*o)}" for v, o in compared.items()])
        met = all(ours[0] >= o[0] for o in compared.values())
        note = f" (partial: no {' or '.join(missing)} run yet)" if missing else ""
        n = min([ours[2]] + [o[2] for o in compared.values()])
        target_rows.append([claim, f"ReMASTER above ({figure})", result, verdict(met, n) + note])
    lstm = [mean_sem(finals("lstm", phase)) for phase in (1, 2, 3)]
    if all(value[2] for value in lstm):
        target_rows.append(
            [
                "The LSTM's success falls in the later phases",
                "the alternatives' \"performance and consistency ... decreased significantly in later phases\" (Table 1 text)",
                " → ".join(fmt(*value) for value in lstm),
                verdict(lstm[0][0] > lstm[1][0] > lstm[2][0], min(value[2] for value in lstm)),
            ]
        )
    # Relearning against learning from scratch, per seed on the runs that finished both phases
    for phase in (2, 3):
        pairs = [
            (by_run[(run.variant, run.seed, 1)], by_run[(run.variant, run.seed, phase)])
            for run in runs
            if run.variant == "remaster" and (run.variant, run.seed, 1) in by_run and (run.variant, run.seed, phase) in by_run
        ]
        if not pairs:
            continue
        first = mean_sem([a["early_success"] for a, _ in pairs])
        relearn = mean_sem([b["early_success"] for _, b in pairs])
        target_rows.append(
            [
                f"Phase {phase} relearned faster than phase 1 from scratch: mean success over the first "
                f"{EARLY_EPISODES:,} episodes of each (same seeds)",
                "much better sample efficiency (Fig. 4b-d)",
                f"phase {phase} {fmt(*relearn)} against phase 1 {fmt(*first)}",
                verdict(relearn[0] > first[0], len(pairs)),
            ]
        )
    control = by_variant_phase("control", 3)
    relearned = by_variant_phase("remaster", 3)
    if control and relearned:
        scratch, again = mean_sem([r["early_success"] for r in control]), mean_sem([r["early_success"] for r in relearned])
        target_rows.append(
            [
                "Phase 3 relearned faster than the same task learned from fresh weights with the same "
                f"schedule (`control`): mean success over the phase's {EARLY_EPISODES:,} episodes",
                "relearning better (Fig. A4)",
                f"ReMASTER phase 3 {fmt(*again)} against control {fmt(*scratch)}",
                verdict(again[0] > scratch[0], min(again[2], scratch[2])),
            ]
        )
    add(markdown_table(["claim", "paper", "ours (mean ± S.E.M. over seeds unless noted)", "reproduced"], target_rows))
    add(
        "\n\"yes (n=1)\" and the like: one seed shows it, which is no test of the claim. The relearning "
        "comparison has the confound of the paper's own (its phase 1 anneals the noise over 3,000 "
        "episodes, phases 2 and 3 over 750); the paper's rigorous comparison is the `control` variant "
        "(Fig. A4: phase 3 from fresh weights with the same schedule).\n"
    )

    # -- curves and tables
    add("## Success rate\n")
    add(f"![success-rate curves]({relative(plots['png'], doc_dir)})\n")
    add(
        "Moving 100-episode success rate, mean ± S.E.M. over seeds, one panel per phase (the paper's "
        "Fig. 2b and 4b-d; only phases a run finished are drawn). PDF: "
        f"[{relative(plots['pdf'], doc_dir)}]({relative(plots['pdf'], doc_dir)}).\n"
    )
    add(plots["table_md"].read_text() + "\n")
    add(
        f"How fast each phase is learned: episodes until the 100-episode success rate first reaches "
        f"{LEARNED_AT} (a run that never does is left out and counted), and the mean success over the "
        f"first {EARLY_EPISODES:,} episodes of the phase. Mean ± S.E.M. over seeds.\n"
    )
    speed_rows = []
    for variant in variants:
        for phase in phases:
            to_learn = speed_values(variant, phase, "episodes_to_learned")
            if not to_learn:
                continue
            never = sum(1 for v in to_learn if not np.isfinite(v))
            speed_rows.append(
                [
                    label(variant),
                    phase,
                    fmt(*mean_sem(to_learn), digits=0) + (f", {never} never" if never else ""),
                    fmt(*mean_sem(speed_values(variant, phase, "early_success"))),
                ]
            )
    add(
        markdown_table(
            ["variant", "phase", f"episodes to {LEARNED_AT} success", f"success, first {EARLY_EPISODES:,} episodes"],
            speed_rows,
        )
    )
    add("\nEvery run and phase (wall time: first to last episode end without pauses of over a minute, with two runs sharing the machine's 2 cores):\n")
    add(
        markdown_table(
            ["variant", "seed", "phase", "episodes", "env steps", "minutes", "success last 1,000", "last 100"],
            [
                [label(r["variant"]), r["seed"], r["phase"], r["episodes"], f"{r['env_steps']:,}", r["minutes"],
                 r["final_success_last_1000"], r["final_success_last_100"]]
                for r in times
            ],
        )
    )

    # -- training diagnostics
    add("\n## Training diagnostics\n")
    if not diagnostics:
        add("No TensorBoard logs (`tb/`) in the runs.\n")
    else:
        add(
            "Update statistics from the runs' TensorBoard logs (`tb/` in each run folder), dumped every "
            f"{LOG_INTERVAL_EPISODES} episodes, each dump the statistics of the one update before it: the actor "
            "and critic losses, and the importance ratio rho of the current over the behaviour policy "
            f"(truncated at rho_max = {RHO_MAX:g}), its mean over the batch's trained positions and the "
            "fraction truncated. Untruncated, rho's expectation over the replayed actions is 1, so one minus "
            "the mean is roughly the share of rho's mass that the truncation cuts off, in the few samples where "
            "the current policy is far more likely than the one that acted (the current one being narrower, or "
            f"its mean moved). Each value is the mean over the dumps in the last {DIAGNOSTIC_TAIL:.0%} of the "
            "phase's env steps:\n"
        )
        add(
            markdown_table(
                ["variant", "seed", "phase", "actor loss", "critic loss", "mean rho", "rho truncated", "dumps",
                 "success last 1,000"],
                [
                    [label(r["variant"]), r["seed"], r["phase"], number(r["actor_loss"], 3),
                     number(r["critic_loss"], 3), number(r["rho_mean"], 2), number(r["rho_clipped_fraction"], 4),
                     r["n_dumps"], r["final_success_last_1000"]]
                    for r in diagnostics
                ],
            )
        )
        if diagnostics_plot is not None:
            add(f"\n![training diagnostics]({relative(diagnostics_plot['png'], doc_dir)})\n")
            add(
                "The same over each run's finished phases (moving mean over 10 dumps, about "
                f"{10 * LOG_INTERVAL_EPISODES} episodes; the dotted lines end the phases; SB3's success "
                "rate restarts empty when a run resumes). PDF: "
                f"[{relative(diagnostics_plot['pdf'], doc_dir)}]({relative(diagnostics_plot['pdf'], doc_dir)}).\n"
            )

    # -- consistency
    add("\n## Consistency of sub-goal representation (Table 1)\n")
    if consistency_table is None:
        add("Not computed in this generation (`--skip-analyses`).\n")
    elif not consistency_table:
        add("No finished phase with a model to analyse yet.\n")
    else:
        add(
            "For the model at the end of every finished phase, "
            f"{consistency_table[0]['episodes_recorded']} evaluation episodes are "
            "recorded on that phase's sequence (the model's own end-of-phase action and neuronal noise); "
            "the successful ones are time-normalised to 30 steps (reaches at 10, 20, 30) and the cosine "
            "similarity of each neuron's profile is averaged over episode pairs and neurons "
            "(`docs/analysis.md`). The paper used the last 1,000 training episodes of each phase; on the "
            "agent of `docs/analysis_run` both give the same values (0.96 / 0.82 training, 0.96 / 0.83 "
            "evaluation). Mean ± std over agents [n agents], the paper's Table 1 in brackets:\n"
        )
        add(consistency.table_markdown(consistency_table).split("\n", 2)[2])
        add(
            f"Per agent: [{relative(out / 'consistency_per_agent.csv', doc_dir)}]"
            f"({relative(out / 'consistency_per_agent.csv', doc_dir)}).\n"
        )

    # -- clamping
    add("## Clamping the high-level state (Figure 5)\n")
    if clamp is None:
        add(
            "Not computed in this generation (`--skip-analyses`, no finished ReMASTER phase, or no "
            "successful episode to take the clamp states from).\n"
        )
    else:
        run, phase, folders = clamp
        sequence = run.protocol.phase(phase).sequence
        add(
            f"Agent: {label(run.variant)} seed {run.seed} at the end of phase {phase} ({sequence}). As the "
            "paper, the high level's (c, u) is averaged at the middle step of each sub-goal segment (start to "
            "first target, first to second, second to third) over successful recorded episodes, then held at "
            "that value at every step of new episodes from the same start scenes. Fractions of the episodes: "
            "the first target touched, and the target the robot spent most steps within 1.0 of (robust to "
            "passing through another target on the way):\n"
        )
        clamp_rows = []
        for level, folder in folders.items():
            with open(folder / "clamp_summary.csv", newline="") as file:
                for row in csv.DictReader(file):
                    clamp_rows.append(
                        [
                            level,
                            row["condition"],
                            row["n_episodes"],
                            f"{float(row['fraction_first_is_target']):.2f}",
                            f"{float(row['fraction_first_R']):.2f}",
                            f"{float(row['fraction_first_G']):.2f}",
                            f"{float(row['fraction_first_B']):.2f}",
                            f"{float(row['fraction_first_none']):.2f}",
                            f"{float(row['fraction_dwell_is_target']):.2f}",
                        ]
                    )
        add(
            markdown_table(
                ["clamped level", "condition", "episodes", "first = clamp's sub-goal", "first R", "first G",
                 "first B", "none", "most time near the clamp's sub-goal"],
                clamp_rows,
            )
        )
        add(f"\n![high level clamped]({relative(folders['high'] / 'clamp_trajectories.png', doc_dir)})\n")
        add(
            f"Clamping the low level instead: [{relative(folders['low'] / 'clamp_trajectories.png', doc_dir)}]"
            f"({relative(folders['low'] / 'clamp_trajectories.png', doc_dir)}).\n"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", default=str(REPO / "results" / "protocol"), help="runs directory")
    parser.add_argument("--out", default=str(REPO / "docs" / "results"), help="figures and tables")
    parser.add_argument("--doc", default=str(REPO / "docs" / "results.md"), help="the generated page")
    parser.add_argument("--discussion", default=str(REPO / "docs" / "results_discussion.md"),
                        help="hand-written discussion appended to the page (skipped if missing)")
    parser.add_argument("--consistency-episodes", type=int, default=100, help="episodes recorded per model")
    parser.add_argument("--clamp-episodes", type=int, default=100, help="start scenes per clamp condition")
    parser.add_argument("--seed", type=int, default=0, help="seed of the recorded scenes and noise")
    parser.add_argument("--skip-analyses", action="store_true", help="no consistency or clamping (fast)")
    parser.add_argument(
        "--allow-overrides", action="store_true",
        help="also report runs with --set overrides or another protocol (by default they are left out)",
    )
    args = parser.parse_args(argv)
    results, out, doc = Path(args.results), Path(args.out), Path(args.doc)
    out.mkdir(parents=True, exist_ok=True)

    runs = []
    for run in load_runs(results):
        reason = None if args.allow_overrides else not_paper_settings(run)
        if run.variant in REPORTED_VARIANTS and reason is None:
            runs.append(run)
        elif run.variant in REPORTED_VARIANTS:
            print(f"left out: {run.run_dir} ({reason})", file=sys.stderr)
    if not runs:
        raise SystemExit(f"no runs of {', '.join(REPORTED_VARIANTS)} under {results}")
    plots = plot_results(results, variants=sorted({r.variant for r in runs}), output=out / "success_rate",
                         complete_only=True)
    speed = learning_speed_rows(runs)
    write_csv(out / "learning_speed.csv", speed)
    times = run_time_rows(runs)
    write_csv(out / "runs.csv", times)
    training_scalars = training_scalars_of(runs)
    diagnostics = diagnostics_rows(runs, training_scalars)
    write_csv(out / "training_diagnostics.csv", diagnostics)
    diagnostics_plot = plot_diagnostics(runs, training_scalars, out / "training_diagnostics")

    consistency_table = clamp = None
    if not args.skip_analyses:
        per_agent = consistency_rows(runs, args.consistency_episodes, args.seed)
        write_csv(out / "consistency_per_agent.csv", per_agent)
        consistency_table = consistency.build_table(per_agent)
        for row in consistency_table:
            row["episodes_recorded"] = args.consistency_episodes
        write_csv(out / "consistency_table.csv", consistency_table)
        chosen = clamp_agent(runs)
        if chosen is not None:
            run, phase = chosen
            try:
                clamp = (run, phase, run_clamps(run, phase, out, 200, args.clamp_episodes))
            except SystemExit as error:  # e.g. no successful episode to take the clamp states from
                print(f"no clamping: {error}", file=sys.stderr)

    page = build_page(runs, out, doc, plots, speed, times, consistency_table, clamp, diagnostics, diagnostics_plot)
    discussion = Path(args.discussion)
    if discussion.exists():
        page += "\n" + discussion.read_text()
    doc.write_text(page)
    print(f"wrote {doc} and {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
