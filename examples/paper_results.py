"""
Regenerate a results page and every figure and table beside it from the runs kept in the
repository (``<results>/<variant>/seed_<s>/``: ``episodes.csv``, ``config.json``, ``done.json``, the
TensorBoard logs in ``tb/`` and the ``model_phase<k>.zip`` of every finished phase). The page of
ReMASTER's defaults, ``docs/results.md``, from the runs at the authors' replay::

    python examples/paper_results.py --skip-reliability     # a few minutes on one core
    python examples/paper_results.py --skip-reliability --skip-analyses  # curves and tables only (seconds)

and the page of the port's replay (the defaults before 2026-12-22), with the reliability study::

    python examples/paper_results.py --results results/protocol --allow-overrides --out docs/results_port_replay \
        --doc docs/results_port_replay.md --discussion docs/results_port_replay_discussion.md --skip-current-code

The runs themselves come from the project's resumable sweep (about 1.5 h per agent and core)::

    python -m remaster_lab.experiments sweep --variants remaster,remaster-det,lstm --seeds 0-4 --out results/protocol

What is computed (the choices are explained in the generated page):

- success-rate curves per phase and the final success rate (last 1,000 episodes of each phase,
  mean and S.E.M. over seeds): ``remaster_lab.experiments.plotting.plot_results``;
- how fast each phase is learned: episodes until the 100-episode success rate first reaches 0.8,
  and the mean success over the first 3,000 episodes of the phase (the length of phases 2 and 3);
- consistency of sub-goal representation (the paper's Table 1) of the model at the end of every
  finished phase, from ``--consistency-episodes`` recorded evaluation episodes;
- training diagnostics from the runs' TensorBoard logs: actor and critic losses and the importance
  ratios, per phase and over each run;
- clamping the high (and low) level of one ReMASTER agent after phase 3 (the paper's Figure 5);
- ReMASTER on today's code (``--current-code``, default ``results/defaults_fused``): each seed at the
  defaults made after the fused update, which changed seeded runs, against the page's runs; phase 1 by::

    python -m remaster_lab.experiments sweep --variants remaster --seeds 0-5 --workers 1 \
        --out results/defaults_fused --episodes 12000 --sequences RGB --decay-episodes 3000

  then extended through the relearning phases (and resumed) by the same without the phase flags.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from remaster_lab.analysis.commands import AnalysisError
from remaster_lab.analysis.consistency import build_table
from remaster_lab.experiments import reliability
from remaster_lab.experiments.plotting import plot_results, plot_training_diagnostics
from remaster_lab.reporting.analyses import clamp_agent, consistency_rows, run_clamps
from remaster_lab.reporting.metrics import (
    REPORTED_VARIANTS,
    diagnostics_rows,
    learning_speed_rows,
    run_time_rows,
    training_scalars_of,
)
from remaster_lab.reporting.page import PaperResults, build_page, current_code_lines, git_commit
from remaster_lab.reporting.runs import load_runs, not_paper_settings
from remaster_lab.reporting.tables import write_csv

REPO = Path(__file__).resolve().parents[1]
#: The command that made the runs on today's code (``--current-code``'s default folder): phase 1.
CURRENT_CODE_COMMAND = (
    "python -m remaster_lab.experiments sweep --variants remaster --seeds 0-5 --workers 1 "
    "--out {out} --episodes 12000 --sequences RGB --decay-episodes 3000"
)
#: The command that extends them through the paper's relearning protocol (the same without the phase flags).
CURRENT_CODE_RELEARN_COMMAND = (
    "python -m remaster_lab.experiments sweep --variants remaster --seeds 0-5 --workers 1 --out {out}"
)


def shown(path: Path) -> str:
    """``path`` as the page names it: relative to the repository where it is inside it."""
    try:
        return path.resolve().relative_to(REPO).as_posix()
    except ValueError:
        return str(path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--results", default=str(REPO / "results" / "reliability" / "original_replay"),
        help="runs directory (default: the runs at ReMASTER's defaults, the authors' replay)",
    )
    parser.add_argument("--out", default=str(REPO / "docs" / "results"), help="figures and tables")
    parser.add_argument("--doc", default=str(REPO / "docs" / "results.md"), help="the generated page")
    parser.add_argument("--discussion", default=str(REPO / "docs" / "results_discussion.md"),
                        help="hand-written discussion appended to the page (skipped if missing)")
    parser.add_argument("--consistency-episodes", type=int, default=100, help="episodes recorded per model")
    parser.add_argument("--clamp-episodes", type=int, default=100, help="start scenes per clamp condition")
    parser.add_argument("--seed", type=int, default=0, help="seed of the recorded scenes and noise")
    parser.add_argument("--skip-analyses", action="store_true", help="no consistency or clamping (fast)")
    parser.add_argument(
        "--reliability", default=str(REPO / "results" / "reliability"),
        help="the reliability study's runs, whose section ends the page (its baseline arm is "
             "--reliability-baseline, not --results)",
    )
    parser.add_argument("--reliability-baseline", default=str(REPO / "results" / "protocol"),
                        help="the runs of the study's baseline arm (the paper's settings)")
    parser.add_argument(
        "--current-code", default=str(REPO / "results" / "defaults_fused"),
        help="ReMASTER runs at the defaults on today's code (the fused update), phase 1 and any relearning "
             "phases they were extended through, checked against --results' "
             "(skipped if missing)",
    )
    parser.add_argument("--skip-current-code", action="store_true",
                        help="no check of today's code (e.g. for a page of runs at other settings than the defaults)")
    parser.add_argument("--skip-reliability", action="store_true",
                        help="no reliability section (e.g. for a page of another folder's runs)")
    parser.add_argument(
        "--allow-overrides", action="store_true",
        help="also report runs with --set overrides or another protocol (by default they are left out)",
    )
    args = parser.parse_args(argv)
    results, out, doc = Path(args.results), Path(args.out), Path(args.doc)
    out.mkdir(parents=True, exist_ok=True)

    # The runs of the reported variants at the paper's settings
    runs = []
    for run in load_runs(results):
        reason = None if args.allow_overrides else not_paper_settings(run)
        if run.variant in REPORTED_VARIANTS and reason is None:
            runs.append(run)
        elif run.variant in REPORTED_VARIANTS:
            print(f"left out: {run.run_dir} ({reason})", file=sys.stderr)
    if not runs:
        raise SystemExit(f"no runs of {', '.join(REPORTED_VARIANTS)} under {results}")

    # Curves, success tables and training diagnostics
    plots = plot_results(results, variants=sorted({r.variant for r in runs}), output=out / "success_rate",
                         complete_only=True)
    speed, times = learning_speed_rows(runs), run_time_rows(runs)
    page = PaperResults(runs, out, doc, plots, speed, times, shown(results))
    write_csv(out / "learning_speed.csv", page.speed)
    write_csv(out / "runs.csv", page.times)
    training_scalars = training_scalars_of(runs)
    page.diagnostics = diagnostics_rows(runs, training_scalars)
    write_csv(out / "training_diagnostics.csv", page.diagnostics)
    page.diagnostics_plot = plot_training_diagnostics(runs, training_scalars, out / "training_diagnostics")

    # The analyses of the phase-end models: consistency (Table 1) and clamping (Figure 5)
    if not args.skip_analyses:
        per_agent = consistency_rows(runs, args.consistency_episodes, args.seed)
        write_csv(out / "consistency_per_agent.csv", per_agent)
        table = build_table(per_agent)
        for row in table:
            row["episodes_recorded"] = args.consistency_episodes
        write_csv(out / "consistency_table.csv", table)
        page.consistency_table = table
        page.consistency_per_agent = per_agent
        chosen = clamp_agent(runs)
        if chosen is not None:
            run, phase = chosen
            try:
                page.clamp = run_clamps(run, phase, out, 200, args.clamp_episodes)
            except AnalysisError as error:  # e.g. no successful episode to take the clamp states from
                print(f"no clamping: {error}", file=sys.stderr)

    text = build_page(page, git_commit(REPO))
    current = Path(args.current_code)
    if current.exists() and not args.skip_current_code:
        checked = [run for run in load_runs(current) if run.variant == "remaster" and not run.config().get("overrides")]
        command = CURRENT_CODE_COMMAND.format(out=shown(current))
        extended = any(len(run.protocol) > 1 for run in checked)
        relearn = CURRENT_CODE_RELEARN_COMMAND.format(out=shown(current)) if extended else None
        text += "\n".join(current_code_lines(checked, runs, shown(current), command, relearn_command=relearn))
    # The reliability study, with the diagnostics of the rerun of seed 4's collapse
    if not args.skip_reliability:
        study = Path(args.reliability)
        rerun = study / "diagnostics_rerun" / "remaster" / "seed_4"
        text += "\n" + "\n".join(
            reliability.page_section(
                study,
                Path(args.reliability_baseline),
                figure=out / "collapse_diagnostics.png",
                figure_link=os.path.relpath(out / "collapse_diagnostics.png", doc.parent),
                diagnosed={"ReMASTER seed 4 (a rerun with the diagnostics, identical to the original run)": rerun}
                if rerun.exists() else None,
            )
        )
    discussion = Path(args.discussion)
    if discussion.exists():
        text += "\n" + discussion.read_text()
    doc.write_text(text)
    print(f"wrote {doc} and {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
