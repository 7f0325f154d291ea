"""
The paper's claims against our runs: each claimed difference with its test and its verdict, "yes"
only where it goes the paper's way and every test of it gives p < ``SIGNIFICANCE``
(:func:`difference_verdict`), and the results page's table of them (:func:`claims_rows`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from remaster_lab.analysis.consistency import format_mean_std
from remaster_lab.reporting.metrics import EARLY_EPISODES, phase_finals
from remaster_lab.reporting.runs import RunData
from remaster_lab.reporting.statistics import SIGNIFICANCE, mean_sem, paired_test, rank_test
from remaster_lab.reporting.tables import format_mean_sem, label

#: A claim's cell names its count of seeds under this many.
FEW_SEEDS = 5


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


def _fmt(mean: float, sem: float, n: int, digits: int = 3) -> str:
    return format_mean_sem(mean, sem, n, digits=digits)


def claims_rows(
    runs: Sequence[RunData],
    speed: Sequence[Mapping[str, Any]],
    consistency_table: Sequence[Mapping[str, Any]] | None = None,
    consistency_per_agent: Sequence[Mapping[str, Any]] = (),
) -> list[list[str]]:
    """
    The page's table of the paper's claims against ours: claim, paper, ours, reproduced.

    :param runs: The reported runs.
    :param speed: Their :func:`~remaster_lab.reporting.metrics.learning_speed_rows`.
    :param consistency_table: ``consistency.build_table`` rows; None: not computed (no consistency claim).
    :param consistency_per_agent: Each agent's consistency per phase and level (the claim's paired test).
    """

    def finals(variant: str, phase: int) -> list[float]:
        return phase_finals(runs, variant, phase)

    def speed_rows(variant: str, phase: int) -> list[Mapping[str, Any]]:
        return [row for row in speed if row["variant"] == variant and row["phase"] == phase]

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
        r["level"]: r for r in consistency_table or [] if r["variant"] == "ReMASTER" and r["phase"] == "RGB"
    }
    if "high" in rgb and "low" in rgb:
        high, low = rgb["high"], rgb["low"]
        by_agent: dict[str, dict[str, float]] = {}
        for row in consistency_per_agent:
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
    lstm_runs = [run for run in runs if run.variant == "lstm" and all(run.complete(k) for k in (1, 2, 3))]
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
    by_run = {(row["variant"], row["seed"], row["phase"]): row for row in speed}
    for phase in (2, 3):
        pairs = [
            (by_run[(run.variant, run.seed, 1)], by_run[(run.variant, run.seed, phase)])
            for run in runs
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
    control = speed_rows("control", 3)
    relearned = speed_rows("remaster", 3)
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
