"""
The results page (``docs/results.md``, written by ``examples/paper_results.py``): its sections from
the runs, their metrics, the claims and the analyses (:class:`PaperResults`, :func:`build_page`).
"""

from __future__ import annotations

import csv
import inspect
import math
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from remaster_lab.analysis.consistency import table_markdown
from remaster_lab.experiments.reliability import TARGET_SUCCESS, find_collapses
from remaster_lab.experiments.replay_study import run_commits
from remaster_lab.experiments.run_dir import LOG_INTERVAL_EPISODES, AbandonedAttempt, RunDir
from remaster_lab.reporting.analyses import ClampReport
from remaster_lab.reporting.claims import claims_rows
from remaster_lab.reporting.metrics import DIAGNOSTIC_TAIL, EARLY_EPISODES, LEARNED_AT, REPORTED_VARIANTS, phase_finals
from remaster_lab.reporting.runs import RunData, settings_changes
from remaster_lab.reporting.statistics import SIGNIFICANCE, mean_sem, paired_test, rank_test
from remaster_lab.reporting.tables import format_mean_sem, format_number, label, markdown_table, relative
from sb3_remaster import ReMASTER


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
    """
    What the results page reports (:func:`build_page`).

    :param runs: The reported runs.
    :param out: The folder of the page's figures and tables.
    :param doc: The page; its links are relative to its folder.
    :param plots: ``plot_results``' files (``png``, ``pdf``, ``table_md``, ...).
    :param speed: :func:`~remaster_lab.reporting.metrics.learning_speed_rows` of the runs.
    :param times: :func:`~remaster_lab.reporting.metrics.run_time_rows` of the runs.
    :param results: The runs' folder as the page names it (e.g. ``results/protocol``).
    :param diagnostics: :func:`~remaster_lab.reporting.metrics.diagnostics_rows` of the runs.
    :param diagnostics_plot: ``plot_training_diagnostics``' files; None: no figure.
    :param consistency_table: ``consistency.build_table`` rows (with ``episodes_recorded``); None: not computed.
    :param consistency_per_agent: Each agent's consistency per phase and level
        (:func:`~remaster_lab.reporting.analyses.consistency_rows`; the claims' paired test).
    :param clamp: The clamping of one agent; None: not computed.
    """

    runs: Sequence[RunData]
    out: Path
    doc: Path
    plots: Mapping[str, Path]
    speed: Sequence[Mapping[str, Any]]
    times: Sequence[Mapping[str, Any]]
    results: str
    diagnostics: Sequence[Mapping[str, Any]] = ()
    diagnostics_plot: Mapping[str, Path] | None = None
    consistency_table: Sequence[Mapping[str, Any]] | None = None
    consistency_per_agent: Sequence[Mapping[str, Any]] = ()
    clamp: ClampReport | None = None

    @property
    def variants(self) -> list[str]:
        """The reported variants that have runs, in ``REPORTED_VARIANTS``' order."""
        return [v for v in REPORTED_VARIANTS if any(run.variant == v for run in self.runs)]

    @property
    def phases(self) -> list[int]:
        """Every phase of the runs' protocols."""
        return sorted({phase.index for run in self.runs for phase in run.protocol})

    def speed_rows(self, variant: str, phase: int) -> list[Mapping[str, Any]]:
        """The learning-speed rows of ``variant``'s runs in ``phase``."""
        return [row for row in self.speed if row["variant"] == variant and row["phase"] == phase]

    def link(self, path: Path) -> str:
        """``path`` as the page links it (relative to the page's folder)."""
        return relative(path, self.doc.parent)


def _fmt(mean: float, sem: float, n: int, digits: int = 3) -> str:
    return format_mean_sem(mean, sem, n, digits=digits)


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
                       claims_rows(report.runs, report.speed, report.consistency_table, report.consistency_per_agent)),
        "\nA claimed difference is \"yes\" only where it goes the paper's way and its two-sided test gives "
        f"p < {SIGNIFICANCE}: an exact Mann-Whitney U test between variants (independent seeds; with tied "
        "values, the exact permutation test of the rank sum; against each rival, p in the order named), a "
        "paired t-test between phases of the same seeds and between the "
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
    return lines + _abandoned_lines(report.runs)


def _attempt_text(attempt: AbandonedAttempt) -> str:
    text = f"{attempt.logged:,} logged, the last {attempt.cut:,} cut"
    if attempt.deterministic_so_far and not attempt.not_rerun_yet:
        return text + ", all logged again identically (a deterministic rerun)"
    if attempt.deterministic_so_far:
        return text + (
            f", the {attempt.rerun_identically:,} logged again so far identically, {attempt.not_rerun_yet:,} not yet"
        )
    if attempt.rerun_identically:
        return text + f", the first {attempt.rerun_identically:,} logged again identically, then a different one"
    return text


def _abandoned_lines(runs: Sequence[RunData]) -> list[str]:
    """The attempts each run abandoned (a restart from an earlier point), whose logs are kept beside it."""
    found = []
    for run in runs:
        attempts = RunDir(run.run_dir).abandoned_attempts()
        if attempts:
            found.append((run, [_attempt_text(attempt) for attempt in attempts]))
    if not found:
        return ["\nNo run has an abandoned attempt (a restart that cut logged episodes).\n"]
    lines = [
        "\nAbandoned attempts: logged episodes that a restart from an earlier point cut, kept beside the run as "
        "`episodes.csv.abandoned-<time>` (the tables above use the run's `episodes.csv`):\n"
    ]
    lines.append(
        markdown_table(
            ["variant", "seed", "abandoned attempts (episodes)"],
            [[label(run.variant), run.seed, "; ".join(rows)] for run, rows in found],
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
    A results page such as ``docs/results.md`` (without the hand-written discussion).

    :param report: What the page reports.
    :param commit: The generator's commit (:func:`git_commit`).
    :param date: The generation date (default today, UTC).
    :param rho_max: The importance-ratio truncation of the runs (default: ReMASTER's default, the
        paper's setting).
    """
    if date is None:
        date = time.strftime("%Y-%m-%d", time.gmtime())
    if rho_max is None:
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


def current_code_lines(
    runs: Sequence[RunData], reference: Sequence[RunData], results: str, command: str,
    target: float = TARGET_SUCCESS, relearn_command: str | None = None,
) -> list[str]:
    """
    The page's check of today's code: every seed of ``runs`` (ReMASTER at the defaults, made after a
    change that gives seeded runs another noise stream, such as the fused update) with its commits,
    whether its update was fused, its phase-1 final success and collapses, and an exact Mann-Whitney
    test of the finished seeds' final success against ``reference``'s (the page's runs); where the
    runs went on through the relearning phases, the same for those (:func:`_relearning_lines`); then
    their abandoned attempts.

    :param runs: The runs of the check (one variant).
    :param reference: The page's runs; their ReMASTER seeds that finished a phase are the reference.
    :param results: The check's runs folder as the page names it.
    :param command: The command that made the check's phase-1 runs.
    :param target: The final success a seed must reach without a collapse (the paper's 0.95).
    :param relearn_command: The command that extends them through the relearning phases (and
        resumes them); ``None`` where they were not extended.
    """
    def sessions(run: RunData) -> list[dict[str, Any]]:
        return (RunDir(run.run_dir).read_config() or {}).get("sessions", [])

    fused_above = {bool(s.get("fused_update")) for run in reference for s in sessions(run)}
    in_parts = "ran on the update in parts"  # also runs recorded before the fused update existed
    above = {frozenset(): in_parts, frozenset({False}): in_parts, frozenset({True}): "ran on the fused update"}.get(
        frozenset(fused_above), "ran on the update in parts, some on the fused update"
    )
    lines = [
        "\n## Phase 1 on today's code\n",
        f"The runs above {above}. The fused update, the default since 2026-12-23, is "
        "the same update (equal to float32 rounding with the noise given, `tests/test_fused_update.py`), "
        "but draws the neuronal noise from its own generator, so a seeded run on it is another sample, "
        f"not the same run. Phase 1 at today's defaults on it, from `{results}` (made by `{command}`"
        + (", then extended by the command below" if relearn_command is not None else ", which resumes them")
        + "):\n",
    ]
    rows, finals, passed = [], [], 0
    for run in sorted(runs, key=lambda r: r.seed):
        success = run.success.get(1, np.array([]))
        collapses = find_collapses(success)
        fused = sorted({str(s.get("fused_update")) for s in sessions(run)})
        finished = run.complete(1)
        final = run.final_success(1) if finished else math.nan
        if finished:
            finals.append(final)
            passed += final >= target and not collapses
        rows.append(
            [
                run.seed,
                " ".join(run_commits(RunDir(run.run_dir), 7)),
                ", ".join(fused),
                f"{len(success):,}",
                f"{final:.3f}" if finished else "running",
                ", ".join(f"at episode {c.end:,}" for c in collapses) or "none",
            ]
        )
    lines.append(
        markdown_table(
            ["seed", "commit", "fused update", "episodes", "success last 1,000", "collapses"], rows
        )
    )
    reference_finals = phase_finals(reference, "remaster", 1)
    running = f" ({len(rows) - len(finals)} still running)" if len(rows) > len(finals) else ""
    summary = (
        f"\n{passed} of {len(finals)} finished seed{'s' if len(finals) != 1 else ''} reach {target:g} with no "
        f"collapse{running}"
        if finals
        else f"\nNo seed has finished phase 1 yet{running}"
    )
    if finals:
        summary += f"; final success {_fmt(*mean_sem(finals))}"
    p = rank_test(finals, reference_finals)
    if p is not None:
        summary += (
            f", against {_fmt(*mean_sem(reference_finals))} for the phase-1 runs above "
            f"(exact Mann-Whitney p = {p:.2g})"
        )
    lines.append(summary + ".\n")
    if relearn_command is not None:
        lines += _relearning_lines(runs, reference, relearn_command)
    return lines + _abandoned_lines(runs)


def _relearning_lines(runs: Sequence[RunData], reference: Sequence[RunData], command: str) -> list[str]:
    """
    :func:`current_code_lines`' relearning phases: per seed, each later phase's episodes, final
    success, collapses and success over its first ``EARLY_EPISODES`` episodes; per phase, the finished
    seeds' final success against ``reference``'s ReMASTER seeds (exact Mann-Whitney), and their early
    success against their own phase 1's (paired t-test, the page's test of relearning faster).
    """
    phases = sorted({phase.index for run in runs for phase in run.protocol} - {1})
    lines = [
        "\n## Relearning on today's code\n",
        f"The seeds above through the relearning phases, extended by `{command}` (which also resumes them): "
        "each later phase starts from the model of the phase before with an emptied buffer, as in a run of "
        "all phases at once, but its random streams come from fresh seeds, so a seeded run of all phases "
        "made in one go would be another sample. Per phase: its episodes, final success (last 1,000), "
        f"collapses and success over its first {EARLY_EPISODES:,} episodes (phase 1's beside):\n",
    ]
    rows = []
    for run in sorted(runs, key=lambda r: r.seed):
        row: list[Any] = [run.seed, _early_text(run, 1)]
        for phase in phases:
            success = run.success.get(phase, np.array([]))
            finished = run.complete(phase)
            collapses = ", ".join(f"at episode {c.end:,}" for c in find_collapses(success)) or "none"
            row += [
                f"{len(success):,}",
                f"{run.final_success(phase):.3f}" if finished else ("running" if len(success) else "-"),
                collapses if len(success) else "-",
                _early_text(run, phase),
            ]
        rows.append(row)
    header = ["seed", f"phase 1, first {EARLY_EPISODES:,}"]
    for phase in phases:
        header += [f"phase {phase} episodes", "success last 1,000", "collapses", f"first {EARLY_EPISODES:,}"]
    lines.append(markdown_table(header, rows))
    for phase in phases:
        done = [run for run in runs if run.complete(phase)]
        if not done:
            lines.append(f"\nPhase {phase}: no seed has finished it yet.")
            continue
        finals = [run.final_success(phase) for run in done]
        reference_finals = phase_finals(reference, "remaster", phase)
        text = f"\nPhase {phase}: final success {_fmt(*mean_sem(finals))}"
        p = rank_test(finals, reference_finals)
        text += (
            f", against {_fmt(*mean_sem(reference_finals))} for the page's ReMASTER runs "
            f"(exact Mann-Whitney p = {p:.2g})"
            if p is not None
            else f" (none of the page's ReMASTER runs has finished phase {phase})"
        )
        early = [float(np.mean(run.success[phase][:EARLY_EPISODES])) for run in done]
        scratch = [float(np.mean(run.success[1][:EARLY_EPISODES])) for run in done]
        text += (
            f"; success over its first {EARLY_EPISODES:,} episodes {_fmt(*mean_sem(early))} against phase 1's "
            f"{_fmt(*mean_sem(scratch))} (same seeds"
        )
        p = paired_test(early, scratch)
        lines.append(text + (f", paired t-test p = {p:.2g})." if p is not None else ")."))
    return lines + [""]


def _early_text(run: RunData, phase: int) -> str:
    """The success over the phase's first ``EARLY_EPISODES`` episodes, once it has logged them (or all
    of a shorter phase, once finished)."""
    success = run.success.get(phase, np.array([]))
    logged = len(success) >= EARLY_EPISODES or (run.complete(phase) and len(success))
    return f"{np.mean(success[:EARLY_EPISODES]):.3f}" if logged else "-"
