"""
The controlled replay study: which part of the authors' replay makes phase 1 reliable.

Every arm is phase 1 at the paper's settings (RGB, 12,000 episodes, noise decay T = 3000) with the
replay spelled out in full (``REPLAY_PORT`` and its three parts), so that an arm means the same
whatever ``ReMASTER``'s defaults are. The arms run on one recorded commit of the code (each run's
``config.json`` names it); a seed stops at its first collapse (the reliability study's definition,
``reliability.find_collapses``), and every arm runs every seed (no arm is stopped early: the
comparison needs its n). Runs go to ``ROOT/<arm>/remaster/seed_<N>/`` (``--root``, by default
``results/replay_study`` in the working directory).

    python -m remaster_lab.experiments.replay_study arms
    python -m remaster_lab.experiments.replay_study run --arm port_replay --seeds 0-5
    python -m remaster_lab.experiments.replay_study summary
    python -m remaster_lab.experiments.replay_study page --out docs/replay_study.md

``run`` keeps the heavy checkpoints under ``--checkpoint-root`` (default: the environment variable
``SB3_REMASTER_CHECKPOINT_ROOT``, else inside the run directory).
"""

from __future__ import annotations

import argparse
import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from remaster_lab.experiments.protocol import Protocol, parse_seeds
from remaster_lab.experiments.reliability import (
    PHASE1,
    TARGET_SUCCESS,
    Arm,
    find_collapses,
    fisher_exact,
    phase1_success,
    stop_at_collapse,
)
from remaster_lab.experiments.run_dir import REPLAY_DEFAULTS, AbandonedAttempt, RunDir, RunLockedError
from remaster_lab.experiments.runner import run_experiment
from remaster_lab.reporting.runs import load_training_scalars
from remaster_lab.reporting.statistics import FINAL_EPISODES, final_success, rank_test

#: The command line's default ``--root``, relative to the working directory (a clone's root); the
#: functions take the study's folder as an argument.
DEFAULT_ROOT = "results/replay_study"
#: The command line's default page (``page --out``), relative to the working directory.
DEFAULT_PAGE = "docs/replay_study.md"
#: The arm the others are tested against
BASELINE = "port_replay"
#: The full authors' replay: a smaller change becomes the default only if it does as well, i.e. ends
#: phase 1 at the target without a collapse on every one of ``STUDY_SEEDS``
AUTHORS_ARM = "original_replay"
#: The seeds every arm runs (the study's command: ``--seeds 0-5``)
STUDY_SEEDS = 6

#: The port's replay: capacity counts real transitions, every row sampleable, pass B's first step
#: recomputed with the current weights
REPLAY_PORT: dict[str, Any] = REPLAY_DEFAULTS["port"]
#: The authors' replay: L - 1 padding rows of capacity per episode, the newest 128 + 25 rows never
#: sampled, pass B from the stored state
REPLAY_AUTHORS: dict[str, Any] = {
    "replay_buffer_kwargs": {"pad_episodes": True, "unsampled_newest": 153},
    "pass_b_from_stored_state": True,
}
#: The padded buffer's real content late in phase 1: 275-294k transitions at the end of the six
#: ``original_replay`` seeds of the reliability study (365-398k when it first fills, 318-345k on
#: average after that; ``padded_content``)
FRESH_BUFFER_SIZE = 290_000


def _port(**changes: Any) -> dict[str, Any]:
    buffer = {**REPLAY_PORT["replay_buffer_kwargs"], **changes.pop("replay_buffer_kwargs", {})}
    return {**REPLAY_PORT, **changes, "replay_buffer_kwargs": buffer}


ARMS: dict[str, Arm] = {
    arm.name: arm
    for arm in (
        Arm(BASELINE, "the port's replay (real-transition capacity, every row sampled, pass B recomputed)", _port()),
        Arm("pad_episodes", "the port's replay with L - 1 padding rows of capacity per episode", _port(
            replay_buffer_kwargs={"pad_episodes": True})),
        Arm("fresh_buffer", f"the port's replay in a buffer of {FRESH_BUFFER_SIZE:,} steps (the padded buffer's "
            "real content, without its rows)", _port(buffer_size=FRESH_BUFFER_SIZE)),
        Arm("original_replay", "the authors' replay (padding, the newest 153 rows held back, pass B stored)",
            dict(REPLAY_AUTHORS)),
        Arm("unsampled_newest", "the port's replay with the newest 153 rows never sampled", _port(
            replay_buffer_kwargs={"unsampled_newest": 153})),
        Arm("pass_b_stored", "the port's replay with pass B from the stored state", _port(
            pass_b_from_stored_state=True)),
        Arm("buffer_250k", "the port's replay in a buffer of 250,000 steps", _port(buffer_size=250_000)),
        Arm("buffer_1m", "the port's replay in a buffer of 1,000,000 steps", _port(buffer_size=1_000_000)),
    )
}

SUMMARY_COLUMNS = (
    "arm",
    "seed",
    "commit",
    "episodes",
    "final_success",
    "collapses",
    "first_collapse_episode",
    "data_age_episodes",
    "stored_transitions_end",
    "abandoned_attempts",
)
#: The buffer's age of data (``ReMASTER.train``'s TensorBoard tags)
AGE_TAG, CONTENT_TAG = "replay/data_age_episodes", "replay/stored_transitions"


def get_arm(name: str) -> Arm:
    if name not in ARMS:
        raise ValueError(f"arm must be one of {sorted(ARMS)}, got {name!r}")
    return ARMS[name]


def padded_content(steps: Sequence[int], buffer_size: int = 500_000, sequence_length: int = 25) -> np.ndarray:
    """
    The real transitions a padded buffer (``pad_episodes=True``) holds after each episode of a run
    with these episode lengths: each episode charges its steps plus ``sequence_length - 1`` rows.
    How ``FRESH_BUFFER_SIZE`` was measured from the ``original_replay`` runs' ``episodes.csv``.
    """
    lengths = np.asarray(steps, dtype=np.int64)
    charged, real = np.cumsum(lengths + sequence_length - 1), np.cumsum(lengths)
    starts = charged - lengths - (sequence_length - 1)  # each episode's first row
    overwritten = charged - buffer_size  # rows before this one are gone
    # the oldest episode with a row left, and how many of its real rows are gone
    oldest = np.searchsorted(charged, overwritten, side="right")
    before = np.where(oldest > 0, real[np.maximum(oldest - 1, 0)], 0)
    cut = np.clip(overwritten - starts[oldest], 0, lengths[oldest])
    return real - before - cut


# ----- summary -------------------------------------------------------------------------------------
def run_commits(run_dir: RunDir, digits: int | None = None) -> list[str]:
    """The commits the run's sessions ran on, in order, without repeats (``+dirty`` where changed), each
    hash cut to its first ``digits`` characters (None: whole)."""
    sessions = (run_dir.read_config() or {}).get("sessions", [])
    commits = [
        f"{(s.get('git_commit') or 'unknown')[:digits]}{'+dirty' if s.get('git_dirty') else ''}" for s in sessions
    ]
    return list(dict.fromkeys(commits)) or ["unrecorded"]


#: Runs of an arm made before the study, on an earlier commit, that count under the study's rule (a
#: seeded rerun on the study's commit gave the same ``episodes.csv``): arm -> (their folder, relative to
#: the study's root, and why they count). Seeds the study ran itself take their own run.
COUNTED_RUNS: dict[str, tuple[str, str]] = {
    "original_replay": (
        "../reliability/original_replay",
        "the reliability study's runs: seed 0 rerun on the study's commit gave the same 12,000 phase-1 rows",
    ),
}


def _attempt_mark(attempt: AbandonedAttempt) -> str:
    """An abandoned attempt in the summary: its episodes, ``=`` where the rerun logged the cut ones again
    identically, ``(N to go)`` for those not logged again yet."""
    to_go = f"({attempt.not_rerun_yet} to go)" if attempt.not_rerun_yet else ""
    return f"{attempt.logged}{'=' if attempt.deterministic_so_far else ''}{to_go}"


def summarize(root: Path, last: int = FINAL_EPISODES) -> list[dict[str, Any]]:
    """
    One row per run of the study (``SUMMARY_COLUMNS``), arms in ``ARMS``' order, seeds ascending,
    with the earlier runs that count (``COUNTED_RUNS``, their commit shown as ``counted``).

    :param root: The study's results (``ROOT/<arm>/remaster/seed_<N>``).
    :param last: Episodes at the end of phase 1 that the final success averages.
    """

    def seed_of(path: Path) -> int:
        return int(path.name.split("_")[1])

    rows = []
    for arm in ARMS:
        seed_dirs = {seed_of(p): p for p in (root / arm / "remaster").glob("seed_*")}
        if arm in COUNTED_RUNS:
            counted = (root / COUNTED_RUNS[arm][0] / "remaster").glob("seed_*")
            seed_dirs = {**{seed_of(p): p for p in counted}, **seed_dirs}
        for seed_dir in (seed_dirs[seed] for seed in sorted(seed_dirs)):
            run_dir = RunDir(seed_dir)
            if not run_dir.episodes_path.exists():
                continue
            own = seed_dir.resolve().is_relative_to((root / arm).resolve())  # not a counted earlier run
            finished = len(phase1_success(seed_dir)) >= PHASE1.phase(1).episodes
            success = phase1_success(seed_dir)
            collapses = find_collapses(success)
            scalars = load_training_scalars(seed_dir, (AGE_TAG, CONTENT_TAG))
            age = scalars.get(AGE_TAG, (None, np.array([])))[1]
            content = scalars.get(CONTENT_TAG, (None, np.array([])))[1]
            rows.append(
                {
                    "arm": arm,
                    "seed": int(seed_dir.name.split("_")[1]),
                    "commit": " ".join(run_commits(run_dir, 12)) if own else "counted",
                    "episodes": len(success),
                    "final_success": f"{final_success(success, last):.4f}" if finished else "",
                    "collapses": len(collapses),
                    "first_collapse_episode": collapses[0].end if collapses else "",
                    "data_age_episodes": f"{np.nanmean(age):.0f}" if age.size else "",
                    "stored_transitions_end": f"{content[-1]:.0f}" if content.size else "",
                    "abandoned_attempts": " ".join(_attempt_mark(a) for a in run_dir.abandoned_attempts()),
                }
            )
    return rows


def write_summary(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, SUMMARY_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def decided(row: Mapping[str, Any]) -> bool:
    """A seed is decided once it finished phase 1 or collapsed (which stops it)."""
    return row["final_success"] != "" or int(row["collapses"]) > 0


def arm_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per arm with decided seeds: collapses and the seeds that end at >= 0.95 without one, each with
    Fisher's exact test against the baseline (the seeds at the target against the authors' replay
    too), final success of the finished seeds (exact Mann-Whitney against the baseline), the mean age
    of data, and whether the arm ends every study seed at the target: ``"no"`` from its first seed
    that does not, ``"yes"`` once all ``STUDY_SEEDS`` do, ``None`` until then."""
    by_arm: dict[str, list[Mapping[str, Any]]] = {}
    for row in rows:
        if decided(row):
            by_arm.setdefault(row["arm"], []).append(row)

    def counts(arm: str) -> tuple[int, int]:
        seeds = by_arm.get(arm, [])
        return sum(int(row["collapses"]) > 0 for row in seeds), len(seeds)

    def finals(arm: str) -> list[float]:
        return [float(row["final_success"]) for row in by_arm.get(arm, []) if row["final_success"] != ""]

    def at_target(arm: str) -> int:  # a counted earlier run may have collapsed without being stopped
        return sum(
            row["final_success"] != "" and float(row["final_success"]) >= TARGET_SUCCESS and int(row["collapses"]) == 0
            for row in by_arm.get(arm, [])
        )

    base_collapsed, base_n = counts(BASELINE)
    base_reached = at_target(BASELINE)
    authors_reached, authors_n = at_target(AUTHORS_ARM), counts(AUTHORS_ARM)[1]
    table = []
    for arm in ARMS:
        if arm not in by_arm:
            continue
        collapsed, n = counts(arm)
        values = finals(arm)
        ages = [float(row["data_age_episodes"]) for row in by_arm[arm] if row["data_age_episodes"] != ""]
        fisher = target_fisher = rank = authors_fisher = None
        reached = at_target(arm)
        if arm != BASELINE and base_n:
            fisher = fisher_exact(collapsed, n - collapsed, base_collapsed, base_n - base_collapsed)
            target_fisher = fisher_exact(reached, n - reached, base_reached, base_n - base_reached)
            rank = rank_test(values, finals(BASELINE))
        if arm != AUTHORS_ARM and authors_n:
            authors_fisher = fisher_exact(reached, n - reached, authors_reached, authors_n - authors_reached)
        every_seed = "no" if reached < n else ("yes" if n >= STUDY_SEEDS else None)
        table.append(
            {
                "arm": arm,
                "collapsed": collapsed,
                "n": n,
                "fisher_p": fisher,
                "finals": values,
                "at_target": reached,
                "at_target_fisher_p": target_fisher,
                "at_target_vs_authors_p": authors_fisher,
                "every_seed_at_target": every_seed,
                "mann_whitney_p": rank,
                "data_age": float(np.mean(ages)) if ages else None,
            }
        )
    return table


def page(root: Path) -> str:
    """
    The study's page (Markdown): the arms, every seed, and the tests against the baseline; writes
    ``root/summary.csv`` too.

    :param root: The study's results.
    """
    rows = summarize(root)
    write_summary(rows, root / "summary.csv")
    lines = [
        "# The replay study: which part of the authors' replay makes phase 1 reliable",
        "",
        "Generated by `python -m remaster_lab.experiments.replay_study page` from "
        f"`{root}/` (summary: `{root / 'summary.csv'}`). Phase 1 at the paper's settings (RGB, 12,000 episodes, "
        "noise decay T = 3000), one change of the replay per arm; a seed stops at its first collapse (the 100-episode "
        "success falls from >= 0.75 to < 0.25 within 150 episodes). Final success: the last 1,000 episodes. Age of "
        f"data: the mean over the run's TensorBoard dumps of `{AGE_TAG}` (episodes finished minus the mean episode "
        "at which the stored transitions were written).",
        "",
        "| arm | what it changes |",
        "|---|---|",
    ]
    lines += [f"| `{arm.name}` | {arm.change} |" for arm in ARMS.values()]
    lines += [
        "",
        "Every seed ('-': unfinished; a collapsed seed is stopped; `commit`: the commits its sessions ran on; "
        "abandoned attempts: the episodes logged by each attempt that a restart from an earlier point cut, "
        "kept beside as `episodes.csv.abandoned-<time>`; `=`: the restart (from a checkpoint or from the "
        "start) logged every cut episode again with the same values, wall time aside; `(N to go)`: N cut episodes "
        "not logged again yet):",
        "",
        "| arm | seed | commit | episodes | final success | collapses | first collapse | age of data (episodes) "
        "| stored transitions at the end | abandoned attempts |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        cells = [row[column] if row[column] != "" else "-" for column in SUMMARY_COLUMNS]
        lines.append("| " + " | ".join(str(cell) for cell in cells) + " |")
    lines += [
        "",
        f"Decided seeds per arm, against `{BASELINE}` (two-sided Fisher's exact test on the collapse counts and on "
        f"the seeds that end phase 1 at >= {TARGET_SUCCESS:g} without a collapse, what defaults that work must do; "
        "exact Mann-Whitney U on the final success of the finished seeds, with tied values the exact permutation "
        f"test of the rank sum). The seeds at the target are tested against `{AUTHORS_ARM}` too, and `every seed` "
        f"says whether the arm ends all {STUDY_SEEDS} seeds at the target without a collapse, as the authors' "
        "replay does: a smaller change than the authors' replay would be the default only if it does ('no' from "
        "its first seed that does not, '-' while seeds are open):",
        "",
        f"| arm | collapsed / seeds | Fisher p | final success per seed | seeds >= {TARGET_SUCCESS:g} | Fisher p "
        f"| Fisher p vs `{AUTHORS_ARM}` | every seed | Mann-Whitney p | age of data |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for entry in arm_rows(rows):
        finals = ", ".join(f"{value:.3f}" for value in entry["finals"]) or "-"

        def p(value: float | None) -> str:
            return "-" if value is None else f"{value:.3g}"

        age = "-" if entry["data_age"] is None else f"{entry['data_age']:.0f}"
        lines.append(
            f"| `{entry['arm']}` | {entry['collapsed']} / {entry['n']} | {p(entry['fisher_p'])} | {finals} | "
            f"{entry['at_target']} / {entry['n']} | {p(entry['at_target_fisher_p'])} | "
            f"{p(entry['at_target_vs_authors_p'])} | {entry['every_seed_at_target'] or '-'} | "
            f"{p(entry['mann_whitney_p'])} | {age} |"
        )
    commits = sorted({commit for row in rows for commit in row["commit"].split()} - {"counted"})
    lines += ["", f"Commits of the runs: {', '.join(f'`{c}`' for c in commits) or '-'}."]
    for arm, (folder, why) in COUNTED_RUNS.items():
        lines += ["", f"`{arm}`'s seeds marked `counted` are `{(root / folder).as_posix()}`: {why}."]
    lines += [
        "",
        "How the runs were made: each arm's seeds by `python -m remaster_lab.experiments.replay_study run --arm ARM "
        "--seeds 0-5`, run in a git worktree of the commit named above so that the code under a run cannot change "
        "(commits from before the lab left the package, 5c61853 among them, name the module "
        "`sb3_remaster.experiments.replay_study`), with `OMP_NUM_THREADS=1`, two arms at a time on two cores, and "
        "`SB3_REMASTER_CHECKPOINT_ROOT` (or `--checkpoint-root`) outside the worktree. The same command resumes "
        "an interrupted seed from its checkpoint, or starts it over (keeping its log as an abandoned attempt) where "
        "the checkpoint is lost, and skips decided seeds and seeds another process runs.",
    ]
    return "\n".join(lines + [""])


# ----- command line --------------------------------------------------------------------------------
def run(
    arm_name: str,
    seeds: Sequence[int],
    root: Path,
    checkpoint_root: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    protocol: Protocol = PHASE1,
    log: Any = print,
) -> list[Any]:
    """
    Run phase 1 of ``arm_name`` for each seed into ``root/<arm>/remaster/seed_<N>``, stopping each at
    its first collapse; a collapsed seed is decided and skipped, a seed another process runs is skipped.

    :param arm_name: An arm of ``ARMS``.
    :param seeds: Seeds, run in this order.
    :param root: The study's results.
    :param checkpoint_root: Where the heavy checkpoints go (``RunDir.checkpoint_root``); None: the
        environment variable ``SB3_REMASTER_CHECKPOINT_ROOT``, else inside the run directory.
    :param overrides: Runner overrides over the arm's (tests shrink the runs with them).
    :param protocol: Phase 1 of the paper (tests shorten it).
    :param log: Where progress lines go.
    :return: The ``RunResult`` of each run started; an interrupted run (a signal) ends the loop.
    """
    arm = get_arm(arm_name)
    results = []
    for seed in seeds:
        run_dir = RunDir.of(root / arm.name, "remaster", seed)
        if run_dir.episodes_path.exists() and find_collapses(phase1_success(run_dir.root)):
            log(f"{arm.name} seed {seed}: decided (collapsed)")
            continue
        try:
            result = run_experiment(
                "remaster",
                seed,
                root / arm.name,
                protocol=protocol,
                overrides={**arm.overrides, **(overrides or {})},
                torch_threads=1,
                handle_signals=True,
                stop_when=stop_at_collapse,
                checkpoint_root=checkpoint_root,
            )
        except RunLockedError:
            log(f"{arm.name} seed {seed}: running in another process, skipped")
            continue
        results.append(result)
        log(f"{arm.name} seed {seed}: {result.status}, {result.episodes} episodes, {result.seconds:.0f} s")
        if result.status == "interrupted":
            break
    return results


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m remaster_lab.experiments.replay_study", description=__doc__.split("\n\n")[1]
    )
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("arms", help="list the arms and their overrides")
    run_parser = commands.add_parser("run", help="run seeds of one arm (resumable; SIGTERM stops after a checkpoint)")
    run_parser.add_argument("--arm", required=True, help=f"one of {', '.join(ARMS)}")
    run_parser.add_argument("--seeds", "--seed", required=True, help="e.g. 4 or 0-5 or 1,3,4")
    run_parser.add_argument("--checkpoint-root", default=None, help="where the heavy checkpoints go (see above)")
    summary = commands.add_parser("summary", help="write ROOT/summary.csv and print it")
    page_parser = commands.add_parser("page", help="write the study's page")
    page_parser.add_argument(
        "--out", default=DEFAULT_PAGE, help="the page (default: %(default)s in the working directory)"
    )
    for sub in (run_parser, summary, page_parser):
        sub.add_argument(
            "--root", default=DEFAULT_ROOT, help="the study's results (default: %(default)s in the working directory)"
        )
    args = parser.parse_args(argv)
    if args.command == "arms":
        for arm in ARMS.values():
            print(f"{arm.name:17s} {arm.change}; overrides {dict(arm.overrides)}")
    elif args.command == "run":
        run(args.arm, parse_seeds(args.seeds), Path(args.root), args.checkpoint_root)
    elif args.command == "summary":
        rows = summarize(Path(args.root))
        write_summary(rows, Path(args.root) / "summary.csv")
        for row in rows:
            print(", ".join(f"{key}={row[key]}" for key in SUMMARY_COLUMNS))
    else:
        Path(args.out).write_text(page(Path(args.root)))
        print(f"wrote {args.out}")


if __name__ == "__main__":  # pragma: no cover
    main()
