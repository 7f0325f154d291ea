"""
The phase-1 reliability study: why ReMASTER agents collapse, and which one change stops it.

Each **arm** is phase 1 of the protocol at the paper's settings (RGB, 12,000 episodes, noise decay
T = 3000) with exactly one change, named after it. Runs go through the project's resumable runner
into ``ROOT/<arm>/remaster/seed_<N>/`` (``--root``, by default ``results/reliability`` in the
working directory); the paper's settings are arm ``baseline``, whose first seeds may stay under
``PROTOCOL_ROOT/remaster/`` (``--protocol-root``, by default ``results/protocol``).

A **collapse** (the study's definition): the 100-episode success rate falls from >= 0.75 to < 0.25
within 150 episodes; a seed of an arm other than the baseline is stopped at its first collapse,
which decides it (``stop_at_collapse``); an arm stops once two of its seeds collapsed or one
finished below 0.95 (``arm_stop_reason``). ``summarize`` writes ``summary.csv``
(``SUMMARY_COLUMNS``) and ``fisher_exact`` compares an arm's collapse count with the baseline's.

    python -m remaster_lab.experiments.reliability arms
    python -m remaster_lab.experiments.reliability run --arm target_network --seed 4
    python -m remaster_lab.experiments.reliability summary
    python -m remaster_lab.experiments.reliability relearn --arm original_replay --seeds 0-3

``relearn`` is the study's last step: the full relearning protocol (RGB -> GBR -> BGR) with an
arm's change, for ReMASTER, ReMASTER-det. and the LSTM, into ``ROOT/<arm>/<variant>/``.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from matplotlib.figure import Figure

from remaster_lab.experiments.protocol import PAPER_PROTOCOL, Protocol, make_protocol, parse_names, parse_seeds
from remaster_lab.experiments.run_dir import REPLAY_DEFAULTS, RunDir, RunLockedError, read_episode_log
from remaster_lab.experiments.runner import run_experiment
from remaster_lab.experiments.variants import get_variant
from remaster_lab.reporting.runs import load_training_scalars
from remaster_lab.reporting.statistics import FINAL_EPISODES, final_success, moving_average, rank_test
from remaster_lab.reporting.tables import write_csv

#: The command line's defaults, relative to the working directory (a clone's root): where the
#: study's runs go (``--root``), and where the paper-settings seeds of the reproduction are
#: (``--protocol-root``). The functions take both as arguments.
DEFAULT_ROOT = "results/reliability"
DEFAULT_PROTOCOL_ROOT = "results/protocol"
#: Phase 1 at the paper's settings: the only phase every arm runs.
PHASE1 = make_protocol(episodes=[12_000], sequences=["RGB"], decay_episodes=[3000.0])

#: An arm other than the baseline is stopped once this many of its seeds have collapsed
STOP_AFTER_COLLAPSED_SEEDS = 2
#: The study looks for an arm with every seed at or above this final success and no collapse; one
#: seed finished below it also stops an arm, which can then no longer give 6 of 6
TARGET_SUCCESS = 0.95
#: The episodes a collapse ending at the newest episode can span: the success window plus ``within``
COLLAPSE_SPAN = 100 + 150

SUMMARY_COLUMNS = ("arm", "seed", "episodes", "final_success", "collapses", "first_collapse_episode")


@dataclass(frozen=True)
class Arm:
    """One arm: a name, what it changes, and the runner overrides that change it."""

    name: str
    change: str
    overrides: Mapping[str, Any] = field(default_factory=dict)


#: The paper text's environment: every parameter of the paper-versus-code table (``docs/guide/env.md``)
#: at its paper value (``docs/env-paper-vs-code.md``); the registered 128-step limit and
#: ``success_steps`` are already the paper's.
PAPER_ENV = {
    "env.obs_scale": 5.0,
    "env.target_area": 8.0,
    "env.min_target_distance": 2.0,
    "env.rotation_gain": math.pi / 4,
    "env.speed": math.pi / 4,
    "env.max_turn": math.pi / 2,
    "env.max_displacement": math.inf,
    "env.clip_actions": True,
    "env.reward_obs_index": 5,
}

#: The replay every arm but ``original_replay`` ran with: the port's (ReMASTER's default until
#: 2026-12-22), spelled out so that an arm keeps its meaning under today's defaults
PORT_REPLAY = REPLAY_DEFAULTS["port"]

ARMS: dict[str, Arm] = {
    arm.name: arm
    for arm in (
        Arm("baseline", "none: the paper's settings as the authors' code runs them, the port's replay", PORT_REPLAY),
        Arm("paper_env", "the paper text's environment (every paper-vs-code parameter)", {**PORT_REPLAY, **PAPER_ENV}),
        Arm(
            "actor_target_clip",
            "actor targets clipped to the action range [-1, 1]",
            {**PORT_REPLAY, "actor_target_clip": 1.0},
        ),
        Arm(
            "clip_actions",
            "executed actions clipped to [-1, 1] in the env (the paper's env; the code's turns faster beyond)",
            {**PORT_REPLAY, "env.clip_actions": True},
        ),
        Arm("max_grad_norm_1", "each loss's gradient clipped to norm 1", {**PORT_REPLAY, "max_grad_norm": 1.0}),
        Arm("rho_max_1", "importance ratio truncated at 1 instead of 16", {**PORT_REPLAY, "rho_max": 1.0}),
        Arm(
            "target_network",
            "a Polyak-averaged target network (tau 0.005) for the target passes",
            {**PORT_REPLAY, "target_tau": 0.005},
        ),
        Arm(
            "original_replay",
            "the original's replay: L-1 padding rows of capacity per episode, the newest 153 rows never "
            "sampled, pass B from the stored state",
            {"replay_buffer_kwargs": {"pad_episodes": True, "unsampled_newest": 153}, "pass_b_from_stored_state": True},
        ),
    )
}


def get_arm(name: str) -> Arm:
    if name not in ARMS:
        raise ValueError(f"arm must be one of {sorted(ARMS)}, got {name!r}")
    return ARMS[name]


# ----- collapses -----------------------------------------------------------------------------------
def rolling_success(success: np.ndarray, window: int = 100) -> np.ndarray:
    """Success over the last ``window`` episodes, at each episode from the ``window``-th on (0-based
    entry i covers episodes i .. i + window - 1)."""
    return moving_average(success, window)[window - 1 :]


class Collapse(NamedTuple):
    """One collapse; episodes 0-based within the phase, each the last episode of a window."""

    start: int  # the last window at >= high success before the fall
    end: int  # the first window at < low success


def find_collapses(
    success: np.ndarray, high: float = 0.75, low: float = 0.25, within: int = 150, window: int = 100
) -> list[Collapse]:
    """
    Collapses of a run: the ``window``-episode success falls from ``>= high`` to ``< low`` within
    ``within`` episodes. A further collapse counts only after the rate is back at ``>= high``.

    :param success: Per-episode success (0/1) of one phase, in order.
    :return: The collapses, in order.
    """
    rate = rolling_success(success, window)
    collapses: list[Collapse] = []
    last_high: int | None = None  # most recent window end at >= high, since the last collapse
    for i, value in enumerate(rate):
        if value >= high:
            last_high = i
        elif value < low and last_high is not None and i - last_high <= within:
            collapses.append(Collapse(last_high + window - 1, i + window - 1))
            last_high = None
    return collapses


def stop_at_collapse(phase: Any, success: np.ndarray) -> bool:
    """``run_experiment``'s ``stop_when`` for the arms: stop a seed at its first collapse, which
    decides it (the study asks for seeds at >= 0.95 *without* a collapse). Only the newest
    ``COLLAPSE_SPAN`` episodes are looked at: an earlier collapse would have stopped the run."""
    return bool(find_collapses(success[-(COLLAPSE_SPAN + 1) :]))


# ----- summary -------------------------------------------------------------------------------------
def run_dirs(root: Path, protocol_root: Path) -> list[tuple[str, int, Path]]:
    """
    Every run of the study: (arm, seed, run directory); baseline seeds from the reproduction too.

    :param root: The study's results (``ROOT/<arm>/remaster/seed_<N>``).
    :param protocol_root: The reproduction's results, whose ``remaster`` seeds are baseline seeds.
    """
    found: dict[tuple[str, int], Path] = {}
    for seed_dir in sorted(protocol_root.glob("remaster/seed_*")):
        found[("baseline", int(seed_dir.name.split("_")[1]))] = seed_dir
    for arm in ARMS:
        for seed_dir in sorted((root / arm).glob("remaster/seed_*")):
            found[(arm, int(seed_dir.name.split("_")[1]))] = seed_dir
    return [
        (arm, seed, path)
        for (arm, seed), path in sorted(found.items(), key=lambda item: (list(ARMS).index(item[0][0]), item[0][1]))
    ]


def phase1_log(run_dir: Path) -> dict[str, np.ndarray]:
    """The phase-1 rows of a run's ``episodes.csv``, one array per column (``read_episode_log``)."""
    log = read_episode_log(RunDir(run_dir).episodes_path)
    phase1 = log["phase"] == 1
    return {column: values[phase1] for column, values in log.items()}


def phase1_success(run_dir: Path) -> np.ndarray:
    """Per-episode success (0/1) of phase 1 from a run's ``episodes.csv``."""
    return phase1_log(run_dir)["success"].astype(int)


def summarize(root: Path, protocol_root: Path, last: int = FINAL_EPISODES) -> list[dict[str, Any]]:
    """
    One row per run (``SUMMARY_COLUMNS``); ``final_success`` is over the last ``last`` episodes and
    empty for a run that has not finished phase 1.

    :param root: The study's results.
    :param protocol_root: The reproduction's results (the baseline's first seeds).
    :param last: Episodes at the end of phase 1 that the final success averages.
    """
    rows = []
    for arm, seed, run_dir in run_dirs(root, protocol_root):
        success = phase1_success(run_dir)
        collapses = find_collapses(success)
        finished = len(success) >= PHASE1.phase(1).episodes
        rows.append(
            {
                "arm": arm,
                "seed": seed,
                "episodes": len(success),
                "final_success": f"{final_success(success, last):.4f}" if finished else "",
                "collapses": len(collapses),
                "first_collapse_episode": collapses[0].end if collapses else "",
            }
        )
    return rows


def write_summary(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    write_csv(path, rows, SUMMARY_COLUMNS)


def final_successes(rows: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    """Per arm, the final success of each seed that finished phase 1 (``summarize``'s rows)."""
    finals: dict[str, list[float]] = {}
    for row in rows:
        if row["final_success"] != "":
            finals.setdefault(row["arm"], []).append(float(row["final_success"]))
    return finals


def fisher_exact(a: int, b: int, c: int, d: int) -> float:
    """
    Two-sided Fisher exact test of the 2x2 table [[a, b], [c, d]] (e.g. collapsed / not collapsed
    seeds of an arm against the baseline): the sum of the probabilities, under the hypergeometric
    null with the margins fixed, of every table no more likely than the observed one.
    """
    if min(a, b, c, d) < 0:
        raise ValueError(f"the table's counts must be >= 0, got {[[a, b], [c, d]]}")
    row1, col1, n = a + b, a + c, a + b + c + d

    def probability(x: int) -> float:
        return math.comb(col1, x) * math.comb(n - col1, row1 - x) / math.comb(n, row1)

    observed = probability(a)
    support = range(max(0, row1 + col1 - n), min(row1, col1) + 1)
    return min(1.0, sum(p for p in map(probability, support) if p <= observed * (1 + 1e-9)))


# ----- diagnostics around collapses ---------------------------------------------------------------
#: The update diagnostics the runs log (``docs/guide/tensorboard.md``).
DIAGNOSTIC_TAGS = (
    "train/mean_saturation_dim_0",
    "train/mean_saturation_dim_1",
    "train/actor_target_distance",
    "train/critic_grad_norm",
    "train/actor_grad_norm",
    "rollout/actions_out_of_bounds",
    "train/rho_mean",
    "train/rho_clipped_fraction",
)
#: Episode ranges relative to a collapse's start, [lo, hi)
TIMELINE_BINS = ((-1000, -500), (-500, -150), (-150, 0), (0, 150), (150, 500))


def collapse_timeline(
    run_dir: Path, tags: Sequence[str] = DIAGNOSTIC_TAGS, bins: Sequence[tuple[int, int]] = TIMELINE_BINS
) -> list[dict[str, Any]]:
    """
    Each diagnostic's mean over the dumps in episode ranges around every collapse of a run's phase
    1, to tell whether it moves before, with or after the fall.

    :return: One row per (collapse, bin): ``collapse`` (its index), ``start``, ``bin`` ("lo..hi"
        episodes from the start) and the mean of each tag (NaN where no dump falls in the bin).
    """
    log = phase1_log(run_dir)
    collapses = find_collapses(log["success"].astype(int))
    if not collapses:
        return []
    steps = log["timesteps"]
    scalars = load_training_scalars(run_dir, tags)
    rows = []
    for index, collapse in enumerate(collapses):
        for lo, hi in bins:
            first, last = max(collapse.start + lo, 0), min(collapse.start + hi, len(steps)) - 1
            row: dict[str, Any] = {"collapse": index, "start": collapse.start, "bin": f"{lo}..{hi}"}
            for tag in tags:
                x, y = scalars.get(tag, (np.zeros(0), np.zeros(0)))
                lo_step = steps[first - 1] if first > 0 else 0
                hi_step = steps[last] if last >= first else lo_step
                inside = (x > lo_step) & (x <= hi_step)
                row[tag] = float(np.mean(y[inside])) if inside.any() else math.nan
            rows.append(row)
    return rows


#: Tags every run of the study has logged, the reproduction's baseline seeds included
COMMON_TAGS = (
    "train/rho_mean",
    "train/rho_clipped_fraction",
    "train/actor_loss",
    "train/critic_loss",
    "train/value_loss_level_1",
    "train/value_loss_level_2",
)


def rank_auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """The probability that a positive value exceeds a negative one, ties counting half (the
    Mann-Whitney U over the number of pairs, the ROC curve's area); NaN without both."""
    if len(positive) == 0 or len(negative) == 0:
        return math.nan
    p, n = np.asarray(positive)[:, None], np.asarray(negative)[None, :]
    return float(np.mean((p > n) + 0.5 * (p == n)))


def precursor_auc(
    run_dirs: Sequence[Path], tags: Sequence[str] = COMMON_TAGS, lead: int = 150, high: float = 0.75
) -> dict[str, tuple[float, int, int]]:
    """
    How well each logged diagnostic tells that a collapse is coming: over the TensorBoard dumps of
    phase 1 of every run, those in the ``lead`` episodes before a collapse's start (the last window
    at >= ``high`` success) against those at >= ``high`` 100-episode success that are not within
    ``lead`` episodes of a collapse (in every run, collapsed or not: the agent doing well and staying
    so). AUC 0.5: no signal; near 1 (0): the value is higher (lower) before a collapse.

    :return: Per tag: (AUC, dumps before a collapse, dumps at high success otherwise).
    """
    pooled: dict[str, tuple[list[float], list[float]]] = {tag: ([], []) for tag in tags}
    for run_dir in run_dirs:
        log = phase1_log(run_dir)
        success, steps = log["success"].astype(int), log["timesteps"]
        rate = np.full(len(success), np.nan)
        rate[99:] = rolling_success(success)
        collapses = find_collapses(success)
        scalars = load_training_scalars(run_dir, tags)
        for tag in tags:
            x, y = scalars.get(tag, (np.zeros(0), np.zeros(0)))
            episodes = np.searchsorted(steps, x)  # the episode each dump falls in
            inside = episodes < len(steps)
            for episode, value in zip(episodes[inside], y[inside]):
                before = any(c.start - lead <= episode < c.start for c in collapses)
                near = any(c.start - lead <= episode <= c.end + lead for c in collapses)
                if before:
                    pooled[tag][0].append(value)
                elif not near and rate[episode] >= high:
                    pooled[tag][1].append(value)
    return {
        tag: (rank_auc(np.array(pos), np.array(neg)), len(pos), len(neg)) for tag, (pos, neg) in pooled.items()
    }


def plot_collapse_diagnostics(
    run_dirs: Mapping[str, Path],
    path: Path,
    tags: Sequence[str] = DIAGNOSTIC_TAGS,
    span: tuple[int, int] = (-1500, 600),
) -> None:
    """One panel per tag: its logged values against episodes from each collapse's start, one line per
    (run, collapse), with the run's 100-episode success rate in the top panel."""
    fig = Figure(figsize=(7.5, 1.7 * (len(tags) + 1)))
    axes = fig.subplots(len(tags) + 1, 1, sharex=True)
    for label, run_dir in run_dirs.items():
        log = phase1_log(run_dir)
        success, steps = log["success"].astype(int), log["timesteps"]
        rate = rolling_success(success)
        scalars = load_training_scalars(run_dir, tags)
        for index, collapse in enumerate(find_collapses(success)):
            name = f"{label}, collapse {index + 1} (episode {collapse.start})"
            episodes = np.arange(len(rate)) + 99 - collapse.start
            keep = (episodes >= span[0]) & (episodes <= span[1])
            (line,) = axes[0].plot(episodes[keep], rate[keep], lw=1, label=name)
            for ax, tag in zip(axes[1:], tags):
                x, y = scalars.get(tag, (np.zeros(0), np.zeros(0)))
                # the episode each dump belongs to, then relative to the collapse's start
                relative = np.searchsorted(steps, x) - collapse.start
                keep = (relative >= span[0]) & (relative <= span[1])
                ax.plot(relative[keep], y[keep], lw=0.8, color=line.get_color())
    axes[0].set_ylabel("success\n(100 ep.)")
    axes[0].legend(fontsize=6, loc="lower left")
    for ax, tag in zip(axes[1:], tags):
        ax.set_ylabel(tag.split("/")[1].replace("_", "\n", 1), fontsize=7)
        ax.axvline(0, color="k", lw=0.5, ls=":")
    axes[0].axvline(0, color="k", lw=0.5, ls=":")
    axes[-1].set_xlabel("episodes from the collapse's start (last 100-episode window at >= 0.75 success)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


# ----- the results page --------------------------------------------------------------------------
def arm_counts(rows: Sequence[Mapping[str, Any]], finished_only: bool = True) -> dict[str, tuple[int, int]]:
    """Per arm: (seeds that collapsed, seeds in all), from ``summarize``'s rows; by default of the
    decided seeds only: those that finished phase 1 or were stopped at a collapse."""
    counts: dict[str, tuple[int, int]] = {}
    for row in rows:
        if finished_only and row["final_success"] == "" and int(row["collapses"]) == 0:
            continue
        collapsed, total = counts.get(row["arm"], (0, 0))
        counts[row["arm"]] = (collapsed + int(int(row["collapses"]) > 0), total + 1)
    return counts


def page_section(
    root: Path,
    protocol_root: Path,
    figure: Path | None = None,
    figure_link: str | None = None,
    diagnosed: Mapping[str, Path] | None = None,
) -> list[str]:
    """
    The reliability study's section of a results page (``docs/results_port_replay.md``): every seed
    of every arm, the collapse counts with a Fisher exact test against the baseline, and the update
    diagnostics around the collapses of ``diagnosed`` runs. Writes ``root/summary.csv`` too.

    :param root: The study's results.
    :param protocol_root: The reproduction's results (the baseline's first seeds).
    :param figure: Where the figure of the diagnosed runs' collapses goes (None: no figure).
    :param figure_link: The figure's link in the page (default: ``figure`` as it is).
    :param diagnosed: Runs with the update diagnostics: label -> run directory.
    :return: The section's lines (Markdown).
    """
    rows = summarize(root, protocol_root)
    write_summary(rows, root / "summary.csv")

    def shown_path(path: Path) -> str:  # relative to the repository (root is results/reliability)
        try:
            return str(Path(path).resolve().relative_to(Path(root).resolve().parents[1]))
        except ValueError:
            return str(path)

    lines = ["## Why agents collapse: the reliability study", ""]
    lines += [
        "Phase 1 at the paper's settings with one change per arm (`python -m remaster_lab.experiments.reliability "
        "arms`); a collapse: the 100-episode success falls from >= 0.75 to < 0.25 within 150 episodes. Every seed "
        "(final success over the last 1,000 episodes; '-' for a run that is unfinished or, in an arm other than the "
        "baseline, was stopped at its first collapse, which decides the seed; "
        f"`{shown_path(root / 'summary.csv')}`):",
        "",
        "| arm | seed | episodes | final success | collapses | first collapse (episode) |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        first = row["first_collapse_episode"]
        cells = [row["arm"], row["seed"], row["episodes"], row["final_success"] or "-", row["collapses"]]
        lines.append("| " + " | ".join(str(cell) for cell in cells) + f" | {'-' if first == '' else first} |")
    counts = arm_counts(rows)
    base = counts.get("baseline", (0, 0))
    finals = final_successes(rows)
    lines += [
        "",
        "Of the decided seeds (finished phase 1, or stopped at a collapse): the collapse counts with a Fisher exact "
        f"test, and of the finished seeds the final success, the seeds at >= {TARGET_SUCCESS} and an exact "
        "Mann-Whitney U test of the final success (both two-sided, against the baseline):",
        "",
        "| arm | seeds collapsed / seeds | Fisher p | final success, mean (n) | seeds >= 0.95 | Mann-Whitney p |",
        "|---|---|---|---|---|---|",
    ]
    for arm, (collapsed, total) in counts.items():
        test = fisher_exact(collapsed, total - collapsed, base[0], base[1] - base[0])
        values = finals.get(arm, [])
        mean = f"{np.mean(values):.3f} ({len(values)})" if values else "-"
        reached = f"{sum(v >= TARGET_SUCCESS for v in values)} / {len(values)}" if values else "-"
        ranks = rank_test(values, finals.get("baseline", [])) if arm != "baseline" else None
        cells = [arm, f"{collapsed} / {total}", "-" if arm == "baseline" else f"{test:.3g}", mean, reached]
        lines.append("| " + " | ".join(cells) + f" | {'-' if ranks is None else f'{ranks:.3g}'} |")
    lines += [
        "",
        "Seeds run on different code paths are not paired trajectories: seeds 0-4 of the baseline ran before the "
        "compiled kernels (PyTorch float32), later runs use the kernels (float32, other rounding); the dynamics "
        "are chaotic, so each seed is an independent draw either way.",
    ]
    lines += precursor_lines(root, protocol_root, extra=list((diagnosed or {}).values()))
    for label, run_dir in (diagnosed or {}).items():
        timeline = collapse_timeline(run_dir)
        if not timeline:
            continue
        shown = [tag for tag in DIAGNOSTIC_TAGS if tag != "rollout/actions_out_of_bounds"]
        lines += [
            "",
            f"Update diagnostics around the collapses of {label} (`{shown_path(run_dir)}`; means of the TensorBoard "
            "dumps, one "
            "every 10 episodes, each the last update before it; episodes from the collapse's start, the last "
            "100-episode window at >= 0.75 success):",
            "",
            "| collapse start | episodes | " + " | ".join(tag.split("/")[1] for tag in shown) + " |",
            "|---|---|" + "---|" * len(shown),
        ]
        for row in timeline:
            lines.append(f"| {row['start']} | {row['bin']} | " + " | ".join(f"{row[tag]:.3g}" for tag in shown) + " |")
    if diagnosed and figure is not None:
        plot_collapse_diagnostics(diagnosed, figure)
        lines += ["", f"![diagnostics around a collapse]({figure_link or figure})"]
    return lines + [""]


def precursor_lines(root: Path, protocol_root: Path, extra: Sequence[Path] = ()) -> list[str]:
    """
    The page's table of ``precursor_auc``: the tags every run logged over the baseline's seeds, and
    the update diagnostics over every run of the study and the ``extra`` runs (reruns with the
    diagnostics), any arm: a pooled, rougher measure, whose counts say how many collapses it has.

    :param root: The study's results.
    :param protocol_root: The reproduction's results (the baseline's first seeds).
    :param extra: More run directories (reruns with the diagnostics).
    :return: The table's lines (Markdown).
    """
    runs = run_dirs(root, protocol_root)
    baseline = [path for arm, _, path in runs if arm == "baseline"]
    everything = [path for _, _, path in runs] + list(extra)
    tables = [
        ("the baseline's seeds", baseline, COMMON_TAGS),
        ("every run with the update diagnostics, any arm", everything, DIAGNOSTIC_TAGS),
    ]
    lines = [
        "",
        "Which logged quantity tells that a collapse is coming: the AUC of each TensorBoard diagnostic for the dumps "
        "in the 150 episodes before a collapse's start against those at >= 0.75 success away from any collapse "
        "(`precursor_auc`; 0.5 is no signal, near 1 or 0 a value higher or lower before a collapse):",
        "",
        "| runs | diagnostic | AUC | dumps before a collapse | dumps at high success |",
        "|---|---|---|---|---|",
    ]
    for label, paths, tags in tables:
        for tag, (auc, n_before, n_high) in precursor_auc(paths, tags).items():
            if n_before and n_high:
                lines.append(f"| {label} | {tag} | {auc:.2f} | {n_before} | {n_high} |")
    return lines


def arm_stop_reason(arm: str, rows: Sequence[Mapping[str, Any]]) -> str | None:
    """
    Why the study runs no further seeds of ``arm`` (None: it goes on): two of its seeds collapsed
    (``STOP_AFTER_COLLAPSED_SEEDS``), or one finished phase 1 below ``TARGET_SUCCESS``, so that the
    arm can no longer give every seed at >= 0.95 without a collapse. The baseline runs every seed.

    :param arm: The arm's name.
    :param rows: ``summarize``'s rows (other arms' rows are ignored).
    """
    if arm == "baseline":
        return None
    rows = [row for row in rows if row["arm"] == arm]
    collapsed = arm_counts(rows, finished_only=False).get(arm, (0, 0))[0]
    if collapsed >= STOP_AFTER_COLLAPSED_SEEDS:
        return f"{collapsed} of its seeds collapsed (the study stops an arm at {STOP_AFTER_COLLAPSED_SEEDS})"
    low = [row for row in rows if row["final_success"] != "" and float(row["final_success"]) < TARGET_SUCCESS]
    if low:
        return (
            f"seed {low[0]['seed']} finished phase 1 at {float(low[0]['final_success']):.3f} < {TARGET_SUCCESS}, "
            "so the arm cannot give every seed at >= 0.95"
        )
    return None


# ----- relearning with an arm's change -------------------------------------------------------------
#: The variants whose relearning the study runs with an arm's change (the paper's Figure 4's)
RELEARN_VARIANTS = ("remaster", "remaster-det", "lstm")


def relearn(
    arm_name: str,
    seeds: Sequence[int],
    variants: Sequence[str],
    root: Path,
    protocol_root: Path,
    protocol: Protocol = PAPER_PROTOCOL,
    overrides: Mapping[str, Any] | None = None,
    log: Any = print,
) -> list[Any]:
    """
    Run ``protocol`` (the paper's relearning protocol) with an arm's change for each seed and
    variant, seed by seed, into ``root/<arm>/<variant>/seed_<N>``; every run goes to the end of the
    protocol (no stop at a collapse: the relearning curves are the result).

    ReMASTER's phase-1 runs of the study are in that place already: a finished one is extended in
    place (the runner's extension: phase 2 starts from the phase-1 model with its optimiser state;
    the buffer is emptied and the noise restarts at a phase start anyway), so its phase 1 is not run
    again. A ReMASTER seed whose phase 1 is unfinished, or was stopped at a collapse, is skipped:
    ``run`` decides it first. A seed with no run yet gets the whole protocol, and its phase 1
    counts in the study as any other.

    :param arm_name: An arm of ``ARMS``; one that ``arm_stop_reason`` stopped is refused.
    :param seeds: Seeds, run in this order, each for every variant.
    :param variants: Experiment variants (``remaster_lab.experiments.variants.VARIANTS``; the study's
        are ``RELEARN_VARIANTS``).
    :param root: The study's results.
    :param protocol_root: The baseline seeds of the reproduction (for the arm's stop rule).
    :param protocol: The phases; its phase 1 must be the study's (``PHASE1``) to extend its runs.
    :param overrides: Runner overrides over the arm's (tests shrink the runs with them).
    :param log: Where progress lines go.
    :return: The ``RunResult`` of each run started, in order; an interrupted run ends the loop.
    """
    arm = get_arm(arm_name)
    for variant in variants:
        get_variant(variant)  # an unknown name fails before anything runs
    rows = [row for row in summarize(root, protocol_root) if row["arm"] == arm.name]
    reason = arm_stop_reason(arm.name, rows)
    if reason is not None:
        raise ValueError(f"arm {arm.name!r} is stopped ({reason}); relearning is for an arm still in the running")
    results = []
    for seed in seeds:
        for variant in variants:
            run_dir = RunDir.of(root / arm.name, variant, seed)
            started = run_dir.episodes_path.exists()
            if variant == "remaster" and started and len(phase1_success(run_dir.root)) < protocol.phases[0].episodes:
                log(f"{arm.name} remaster seed {seed}: phase 1 unfinished, stopped or running elsewhere; "
                    "decide it with `run` first")
                continue
            try:
                result = run_experiment(
                    variant,
                    seed,
                    root / arm.name,
                    protocol=protocol,
                    overrides={**arm.overrides, **(overrides or {})},
                    torch_threads=1,
                    handle_signals=True,
                )
            except RunLockedError:  # two processes may share the seeds: each run goes to the first one
                log(f"{arm.name} {variant} seed {seed}: running in another process, skipped")
                continue
            results.append(result)
            done = f"{result.status}, {result.episodes} episodes, {result.seconds:.0f} s"
            log(f"{arm.name} {variant} seed {seed}: {done}")
            if result.status == "interrupted":
                return results
    return results


# ----- command line --------------------------------------------------------------------------------
def _run(args: argparse.Namespace) -> None:
    arm = get_arm(args.arm)
    for seed in parse_seeds(args.seeds):
        rows = [row for row in summarize(Path(args.root), Path(args.protocol_root)) if row["arm"] == arm.name]
        reason = arm_stop_reason(arm.name, rows)
        if reason is not None:
            print(f"{arm.name}: stopped, {reason}")
            break
        seed_row = next((row for row in rows if row["seed"] == seed), None)
        if arm.name != "baseline" and seed_row is not None and int(seed_row["collapses"]) > 0:
            print(f"{arm.name} seed {seed}: decided, collapsed at episode {seed_row['first_collapse_episode']}")
            continue
        try:
            result = run_experiment(
                "remaster",
                seed,
                Path(args.root) / arm.name,
                protocol=PHASE1,
                overrides=dict(arm.overrides),
                torch_threads=1,
                handle_signals=True,
                stop_when=None if arm.name == "baseline" else stop_at_collapse,
            )
        except RunLockedError:  # two processes may share the seeds: each run goes to the first one
            print(f"{arm.name} seed {seed}: running in another process, skipped")
            continue
        print(f"{arm.name} seed {seed}: {result.status}, {result.episodes} episodes, {result.seconds:.0f} s")
        if result.status == "interrupted":
            break


def _summary(args: argparse.Namespace) -> None:
    rows = summarize(Path(args.root), Path(args.protocol_root))
    write_summary(rows, Path(args.root) / "summary.csv")
    for row in rows:
        print(", ".join(f"{key}={row[key]}" for key in SUMMARY_COLUMNS))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m remaster_lab.experiments.reliability", description=__doc__.split("\n\n")[0]
    )
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("arms", help="list the arms and what each changes")
    run = commands.add_parser("run", help="run seeds of one arm (resumable; SIGTERM stops after a checkpoint)")
    run.add_argument("--arm", required=True, help=f"one of {', '.join(ARMS)}")
    run.add_argument("--seeds", "--seed", required=True, help="e.g. 4 or 0-5 or 1,3,4")
    summary = commands.add_parser("summary", help="write ROOT/summary.csv and print it")
    again = commands.add_parser(
        "relearn", help="the full relearning protocol with an arm's change (extends its ReMASTER phase-1 runs)"
    )
    again.add_argument("--arm", required=True, help=f"one of {', '.join(ARMS)}")
    again.add_argument("--seeds", "--seed", required=True, help="e.g. 0-3 (each seed runs every variant)")
    again.add_argument(
        "--variants", default=",".join(RELEARN_VARIANTS), help="comma-separated variants (default %(default)s)"
    )
    for sub in (run, summary, again):
        sub.add_argument(
            "--root", default=DEFAULT_ROOT, help="the study's results (default: %(default)s in the working directory)"
        )
        sub.add_argument(
            "--protocol-root",
            default=DEFAULT_PROTOCOL_ROOT,
            help="the reproduction's results, whose remaster seeds are the baseline's first seeds (default: "
            "%(default)s in the working directory)",
        )
    args = parser.parse_args(argv)
    if args.command == "arms":
        for arm in ARMS.values():
            print(f"{arm.name:18s} {arm.change}; overrides {dict(arm.overrides) or '{}'}")
    elif args.command == "run":
        _run(args)
    elif args.command == "relearn":
        seeds, variants = parse_seeds(args.seeds), parse_names(args.variants)
        relearn(args.arm, seeds, variants, Path(args.root), Path(args.protocol_root))
    else:
        _summary(args)


if __name__ == "__main__":  # pragma: no cover
    main()
