"""The reporting of a results directory (remaster_lab.reporting): final success, the mean ± S.E.M.
text, tables, CSV files, the claims and the page's metrics."""

import csv
import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import mannwhitneyu
from test_experiments import TINY, TINY_PROTOCOL

from remaster_lab.analysis.consistency import format_mean_std
from remaster_lab.experiments.protocol import PAPER_PROTOCOL
from remaster_lab.experiments.run_dir import read_episode_log
from remaster_lab.experiments.runner import run_experiment
from remaster_lab.reporting import statistics
from remaster_lab.reporting.claims import claims_rows, difference_verdict
from remaster_lab.reporting.metrics import (
    DIAGNOSTIC_TAGS,
    diagnostics_rows,
    episodes_to_learn,
    final_table,
    final_table_rows,
    format_table,
    learning_speed_rows,
    run_time_rows,
)
from remaster_lab.reporting.page import clamp_table_rows, current_code_lines
from remaster_lab.reporting.runs import RunData, load_runs, not_paper_settings, phase_step_ranges
from remaster_lab.reporting.statistics import final_success, final_success_by_phase, mean_sem, paired_test, rank_test
from remaster_lab.reporting.tables import format_mean_sem, format_number, markdown_table, write_csv


def make_run(success, phase=1, finished=True, seed=0, variant="remaster"):
    """A RunData of one phase without files."""
    return RunData(
        variant, seed, Path("/nonexistent"), PAPER_PROTOCOL, {phase: np.asarray(success)},
        frozenset({phase}) if finished else frozenset(), {phase: 10 * len(success)},
    )


# ----- the basic pieces --------------------------------------------------------------------------
def test_final_success_is_the_mean_of_the_last_episodes():
    success = np.r_[np.zeros(500, dtype=int), np.ones(1000, dtype=int)]
    assert final_success(success) == 1.0  # the last 1,000 by default
    assert final_success(success, last=1500) == pytest.approx(2 / 3)
    assert final_success([1, 0, 1, 1], last=1000) == 0.75  # fewer episodes: all of them
    assert final_success([0, 1], last=1) == 1.0
    assert math.isnan(final_success([]))
    with pytest.raises(ValueError):
        final_success([1], last=0)


def test_final_success_by_phase_of_an_episode_log():
    log = {"phase": np.array([1, 1, 1, 2, 2, 3]), "success": np.array([0, 1, 1, 0, 0, 1])}
    assert final_success_by_phase(log) == {1: pytest.approx(2 / 3), 2: 0.0, 3: 1.0}
    assert final_success_by_phase(log, last=1) == {1: 1.0, 2: 0.0, 3: 1.0}


def test_mean_sem_over_the_finite_values():
    mean, sem, n = mean_sem([0.5, 0.7, float("nan"), 0.9])
    assert (mean, n) == (pytest.approx(0.7), 3)
    assert sem == pytest.approx(np.std([0.5, 0.7, 0.9], ddof=1) / math.sqrt(3))
    one = mean_sem(iter([0.25]))  # any iterable
    assert one[0] == 0.25 and math.isnan(one[1]) and one[2] == 1
    none = mean_sem([])
    assert math.isnan(none[0]) and none[2] == 0


def test_format_mean_sem():
    fmt = format_mean_sem
    assert fmt(0.91234, 0.0142, 5) == "0.912 ± 0.014 (n=5)"
    assert fmt(0.9, math.nan, 1) == "0.900 (n=1)"  # one seed: no spread
    assert fmt(math.nan, math.nan, 0) == "-" and fmt(0.5, 0.1, 0) == "-"
    assert fmt(2345.6, 120.4, 3, digits=0) == "2346 ± 120 (n=3)"
    # The final-success table's cells, and the consistency table's mean ± std
    assert fmt(0.5, 0.1, 2, count="{n}", missing="") == "0.500 ± 0.100 (2)"
    assert fmt(0.5, 0.1, 0, count="{n}", missing="") == ""
    assert fmt(0.951, 0.02, digits=2, missing="n/a") == "0.95 ± 0.02" == format_mean_std(0.951, 0.02)
    assert format_mean_std(0.9, math.nan) == "0.90" and format_mean_std(math.nan, 0.1) == "n/a"


def test_markdown_table_and_number():
    table = markdown_table(["a", "b"], [[1, "x"], [2.5, format_number(math.nan, 2)]])
    assert table == "| a | b |\n|---|---|\n| 1 | x |\n| 2.5 | - |\n"
    assert format_number(0.12345, 3) == "0.123"


def test_write_csv(tmp_path):
    rows = [{"a": 1, "b": 0.1 + 0.2, "c": math.nan}, {"a": 2, "d": [1, 2]}]
    path = write_csv(tmp_path / "sub" / "plain.csv", rows)
    assert path == tmp_path / "sub" / "plain.csv"
    # Every key, in order of appearance; values as Python writes them
    assert path.read_text().splitlines() == ["a,b,c,d", "1,0.30000000000000004,nan,", "2,,,\"[1, 2]\""]
    compact = write_csv(str(tmp_path / "compact.csv"), rows, digits=6)
    assert open(compact).read().splitlines() == ["a,b,c,d", "1,0.3,,", "2,,,1 2"]
    chosen = write_csv(tmp_path / "chosen.csv", rows, ["d", "a"])
    assert chosen.read_text().splitlines()[0] == "d,a"
    assert write_csv(tmp_path / "empty.csv", []).read_bytes() == b"\r\n"  # an empty header


def test_final_table_and_its_text():
    runs = [make_run(np.ones(1200)), make_run(np.r_[np.ones(200), np.zeros(1000)], seed=1),
            make_run(np.ones(10), finished=False, seed=2), make_run(np.ones(1000), variant="lstm")]
    table = final_table(runs)
    assert [row["variant"] for row in table] == ["remaster", "lstm"]  # the registered order
    mean, sem, n = table[0][1]
    assert (mean, n) == (0.5, 2) and sem == pytest.approx(0.5)  # the unfinished run does not count
    text = format_table(table)
    assert "| ReMASTER | 0.500 ± 0.500 (2) |" in text and "| LSTM | 1.000 (1) |" in text
    assert final_table_rows(table)[1] == {"variant": "lstm", "phase1_mean": 1.0,
                                                 "phase1_sem": table[1][1][1], "phase1_n": 1}



# ----- the claims' tests --------------------------------------------------------------------------
def test_rank_test_is_the_exact_two_sided_mann_whitney():
    # 4 against 4, completely separated: 2 of the C(8, 4) = 70 orderings are as extreme
    assert rank_test([0.9, 0.95, 0.97, 0.99], [0.1, 0.2, 0.3, 0.4]) == pytest.approx(2 / 70)
    assert rank_test([0.9], [0.1, 0.2, 0.3, 0.4]) == pytest.approx(2 / 5)
    assert rank_test([], [0.5]) is None


def test_rank_test_with_ties_is_the_exact_permutation_test(monkeypatch):
    """Tied values (seeds at the same final success): the p-value of U's distribution over every
    arrangement of the values into the two samples, counted here by brute force."""
    a, b = [0.99, 0.99, 0.985, 1.0, 0.99, 0.98], [0.985, 0.99, 0.97, 0.98, 0.99, 0.96]
    values = np.array(a + b)

    def u(first):  # Mann-Whitney's U of the first sample: pairs it wins, ties counted half
        rest = np.delete(values, first)
        return sum((x > y) + 0.5 * (x == y) for x in values[list(first)] for y in rest)

    observed = u(range(6))
    us = np.array([u(first) for first in itertools.combinations(range(12), 6)])
    expected = min(1.0, 2 * min(np.mean(us <= observed + 1e-9), np.mean(us >= observed - 1e-9)))
    assert rank_test(a, b) == pytest.approx(expected)
    assert rank_test(a, b) != pytest.approx(mannwhitneyu(a, b, method="exact").pvalue)  # which ignores ties
    # beyond EXACT_ARRANGEMENTS: seeded random arrangements estimate the same p-value
    monkeypatch.setattr(statistics, "EXACT_ARRANGEMENTS", 10)
    assert rank_test(a, b) == pytest.approx(expected, abs=0.01)


def test_paired_test_is_the_paired_t_test():
    a, b = [0.9, 0.8, 0.85, 0.7], [0.2, 0.3, 0.1, 0.25]
    differences = np.subtract(a, b)
    t = differences.mean() / (differences.std(ddof=1) / 2)
    from scipy.stats import t as student

    assert paired_test(a, b) == pytest.approx(2 * student.sf(t, df=3))
    assert paired_test([0.9], [0.1]) is None  # one pair: nothing to test
    assert paired_test([0.5, 0.6], [0.4, 0.5]) is None  # every difference the same: no spread
    with pytest.raises(ValueError, match="as many values"):
        paired_test([0.5, 0.6], [0.4])


def test_difference_verdict():
    assert difference_verdict(True, 4, [0.029]) == "yes (p = 0.029; n=4)"
    assert difference_verdict(True, 6, [0.01, 0.002]) == "yes (p = 0.01, 0.002)"
    assert difference_verdict(True, 4, [0.029, 0.2]) == "not shown (p = 0.029, 0.2; n=4)"
    assert difference_verdict(True, 1, [None]) == "not shown (n=1)"  # untestable
    assert difference_verdict(True, 1, [0.01, None]) == "not shown (p = 0.01, -; n=1)"
    assert difference_verdict(False, 4, [0.029]) == "no (p = 0.029; n=4)"


def multi_phase_run(variant, seed, finals, early=None):
    """A RunData through the phases of ``finals`` (phase -> final success), each phase 4,000
    episodes: the first 3,000 with the mean ``early[phase]`` (default: the final success), the last
    1,000 with the final success."""
    success = {
        phase: np.r_[np.arange(3000) < round((early or finals)[phase] * 3000), np.arange(1000) < round(final * 1000)]
        for phase, final in finals.items()
    }
    return RunData(variant, seed, Path("/nonexistent"), PAPER_PROTOCOL,
                          {phase: values.astype(int) for phase, values in success.items()}, frozenset(success),
                          {phase: 0 for phase in success})


def test_claims_rows_test_the_claimed_differences(tmp_path):
    runs = [multi_phase_run("remaster", s, {1: 0.99, 2: 0.9 + s / 100, 3: 0.95}, {1: 0.1 + s / 50, 2: 0.6, 3: 0.7})
            for s in range(4)]
    runs += [multi_phase_run("remaster-det", s, {1: 0.9, 2: 0.3 + s / 10, 3: 0.96 + s / 100}) for s in range(4)]
    runs += [multi_phase_run("lstm", 0, {1: 0.999, 2: 0.8, 3: 0.4})]
    claims = claims_rows(runs, learning_speed_rows(runs))

    def verdict_of(start):
        (row,) = [row for row in claims if row[0].startswith(start)]
        return row[3]

    assert verdict_of("Phase 1: ReMASTER's success") == "yes (n=4)"  # the 0.95 threshold: a mean, not tested
    assert verdict_of("Phase 1: ReMASTER's final") == "yes (p = 0.029; n=4)"  # 4 against 4, separated
    # phase 2: above ReMASTER-det. (separated, p = 2/70) and above the one LSTM seed, untestably (p = 2/5)
    assert verdict_of("Phase 2: ReMASTER's final") == "not shown (p = 0.029, 0.4; n=1)"
    assert verdict_of("Phase 3: ReMASTER's final").startswith("no (p = 0.029, ")  # ReMASTER-det. above
    assert verdict_of("The LSTM's success falls") == "not shown (n=1)"
    scratch = [0.1 + s / 50 for s in range(4)]
    assert verdict_of("Phase 2 relearned") == f"yes (p = {paired_test([0.6] * 4, scratch):.2g}; n=4)"


# ----- the page's metrics ------------------------------------------------------------------------
def test_episodes_to_learn():
    success = np.r_[np.zeros(150), np.ones(200)]
    # the 100-episode rate first reaches 0.8 when 80 of the last 100 are successes: episode 230
    assert episodes_to_learn(success) == 230
    assert math.isnan(episodes_to_learn(np.zeros(500)))
    assert math.isnan(episodes_to_learn(np.ones(50)))  # no full window yet


def test_learning_speed_rows():
    rows = learning_speed_rows([make_run(np.r_[np.zeros(150), np.ones(3850)]),
                                       make_run(np.ones(10), finished=False)])
    assert len(rows) == 1  # finished phases only
    assert rows[0]["episodes_to_learned"] == 230
    assert rows[0]["early_success"] == pytest.approx(2850 / 3000)
    assert rows[0]["final_success_last_1000"] == 1.0


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    assert run_experiment("remaster", 0, root, protocol=TINY_PROTOCOL, overrides=TINY).status == "finished"
    return load_runs(root)[0]


def test_runs_and_their_metrics(tiny_run):
    run = tiny_run
    assert run.finished_phases == {1, 2, 3} and not_paper_settings(run) is not None  # a tiny protocol
    log = read_episode_log(run.run_dir / "episodes.csv")
    assert final_success_by_phase(log) == {p: run.final_success(p) for p in (1, 2, 3)}
    times = run_time_rows([run])
    assert [row["phase"] for row in times] == [1, 2, 3]
    assert sum(row["episodes"] for row in times) == len(log["phase"])
    assert sum(row["env_steps"] for row in times) == log["steps"].sum()
    ranges = phase_step_ranges(run)
    assert ranges[1][0] == 0 and ranges[2][0] == ranges[1][1] and ranges[3][1] == log["timesteps"].max()


def test_training_diagnostics_only_of_finished_phases(tiny_run):
    run = dataclasses.replace(tiny_run, finished_phases=frozenset({1}))  # as if phase 2 were running
    steps = np.arange(0, 1000, 4)
    scalars = {tag: (steps, np.ones(len(steps))) for tag in DIAGNOSTIC_TAGS.values()}
    rows = diagnostics_rows([run], {run.run_dir: scalars})
    assert [row["phase"] for row in rows] == [1]
    assert rows[0]["actor_loss"] == 1.0 and rows[0]["n_dumps"] > 0
    assert diagnostics_rows([run], {}) == []  # no TensorBoard logs


def test_clamp_table_rows(tmp_path):
    folder = tmp_path / "clamp_high"
    keys = ["fraction_first_is_target", "fraction_first_R", "fraction_first_G", "fraction_first_B",
            "fraction_first_none", "fraction_dwell_is_target"]
    write_csv(folder / "clamp_summary.csv", [{"condition": "not clamped", "n_episodes": 4}
                                                    | {key: 0.25 for key in keys}])
    assert clamp_table_rows({"high": folder}) == [["high", "not clamped", "4"] + ["0.25"] * 6]
    with open(folder / "clamp_summary.csv", newline="") as file:
        assert next(csv.DictReader(file))["condition"] == "not clamped"


def test_the_check_of_phase_1_on_todays_code(tmp_path):
    """Every seed with its commit, update path, final success and collapses; the seeds that reach the
    target without a collapse counted over the finished ones; the test against the page's runs."""
    runs = []
    for seed, success, finished, fused in (
        (0, np.ones(12000), True, True),
        (1, np.r_[np.ones(4000), np.zeros(200), np.ones(7800)], True, True),  # collapsed at 4,000, recovered
        (2, np.ones(500), False, False),  # still running, on the update in parts
    ):
        run_dir = tmp_path / f"seed_{seed}"
        run_dir.mkdir()
        sessions = [{"git_commit": "8f9a8765332ec4", "git_dirty": seed == 2, "fused_update": fused}]
        (run_dir / "config.json").write_text(json.dumps({"sessions": sessions}))
        runs.append(dataclasses.replace(make_run(success, finished=finished, seed=seed), run_dir=run_dir))
    # seed 2 restarted from its first episode's checkpoint and has logged the cut one again identically
    header, first, second = "episode,success,wall_time\n", "1,1,10.0\n", "2,1,11.0\n"
    (tmp_path / "seed_2" / "episodes.csv").write_text(header + first + "2,1,20.0\n")
    (tmp_path / "seed_2" / "episodes.csv.abandoned-1798182107").write_text(header + first + second)
    reference = [make_run(np.r_[np.zeros(11000), np.full(1000, value)], seed=s) for s, value in ((0, 1), (1, 0))]
    text = "\n".join(current_code_lines(runs, reference, "results/check", "the command"))
    assert "`results/check` (made by `the command`, which resumes them)" in text
    assert "Relearning on today's code" not in text  # not extended
    assert "| 0 | 8f9a876 | True | 12,000 | 1.000 | none |" in text
    assert "| 1 | 8f9a876 | True | 12,000 | 1.000 | at episode 4,075 |" in text
    assert "| 2 | 8f9a876+dirty | False | 500 | running | none |" in text  # a dirty tree stays marked
    assert "The runs above ran on the update in parts." in text
    p = rank_test([1.0, 1.0], [1.0, 0.0])
    assert "1 of 2 finished seeds reach 0.95 with no collapse (1 still running)" in text
    assert f"(exact Mann-Whitney p = {p:.2g})" in text
    assert "| ReMASTER | 2 | 2 logged, the last 1 cut, all logged again identically (a deterministic rerun) |" in text
    assert "| ReMASTER | 0 |" not in text and "| ReMASTER | 1 |" not in text  # seeds 0 and 1 have none
    all_finished = "\n".join(current_code_lines(runs[:2], reference, "results/check", "the command"))
    assert "1 of 2 finished seeds reach 0.95 with no collapse; final success" in all_finished
    assert "No run has an abandoned attempt" in all_finished and "Abandoned attempts:" not in all_finished


def test_the_check_of_relearning_on_todays_code(tmp_path):
    """Extended runs: per seed each later phase's episodes, final success, collapses and early success
    (or running / not started); per phase the finished seeds against the page's finished ReMASTER runs
    and against their own phase 1, seed by seed."""
    ones, zeros = np.ones, np.zeros
    runs = []
    for seed, phases, finished in (
        # phase 2 longer than its first 3,000 episodes: its final success is the last 1,000 (0.0)
        (0, {1: np.r_[zeros(3000), ones(9000)], 2: np.r_[ones(1000), zeros(200), ones(1800), zeros(1000)],
             3: ones(3000)}, {1, 2, 3}),
        (1, {1: np.r_[ones(600), zeros(2400), ones(9000)], 2: np.r_[zeros(1500), ones(1500)],
             3: np.r_[zeros(300), ones(2700)]}, {1, 2, 3}),
        (2, {1: np.r_[zeros(3000), ones(9000)], 2: ones(500)}, {1}),  # in phase 2
    ):
        run_dir = tmp_path / f"seed_{seed}"
        run_dir.mkdir()
        sessions = [{"git_commit": "8f9a876", "fused_update": True}]
        (run_dir / "config.json").write_text(json.dumps({"sessions": sessions}))
        runs.append(RunData("remaster", seed, run_dir, PAPER_PROTOCOL, phases, frozenset(finished), {}))

    def reference_run(variant, seed, value, finished):
        phases = {1: ones(12000), 2: np.full(3000, value), 3: np.full(3000, value)}
        return RunData(variant, seed, Path("/nonexistent"), PAPER_PROTOCOL, phases, frozenset(finished), {})

    reference = [
        reference_run("remaster", 0, 1, {1, 2, 3}),
        reference_run("remaster", 1, 0, {1, 2, 3}),
        reference_run("lstm", 0, 0.5, {1, 2, 3}),  # another variant: not a reference
        reference_run("remaster", 2, 0.5, {1}),  # in phase 2: not a reference
    ]
    text = "\n".join(current_code_lines(runs, reference, "results/check", "phase 1's", relearn_command="extend"))
    assert "(made by `phase 1's`, then extended by the command below)" in text
    assert "\n## Relearning on today's code\n" in text and "extended by `extend` (which also resumes them)" in text
    assert (
        "| 0 | 0.000 | 4,000 | 0.000 | at episode 1,075, at episode 3,075 | 0.933 | 3,000 | 1.000 | none | 1.000 |"
    ) in text
    assert "| 1 | 0.200 | 3,000 | 1.000 | none | 0.500 | 3,000 | 1.000 | none | 0.900 |" in text
    assert "| 2 | 0.000 | 500 | running | none | - | 0 | - | - | - |" in text  # phase 3 not started
    p = rank_test([0.0, 1.0], [1.0, 0.0])
    early = paired_test([14 / 15, 0.5], [0.0, 0.2])  # seed by seed
    assert (
        "Phase 2: final success 0.500 ± 0.500 (n=2), against 0.500 ± 0.500 (n=2) for the page's ReMASTER runs "
        f"(exact Mann-Whitney p = {p:.2g}); success over its first 3,000 episodes 0.717 ± 0.217 (n=2) "
        f"against phase 1's 0.100 ± 0.100 (n=2) (same seeds, paired t-test p = {early:.2g})."
    ) in text
    p, early = rank_test([1.0, 1.0], [1.0, 0.0]), paired_test([1.0, 0.9], [0.0, 0.2])
    assert (
        f"Phase 3: final success 1.000 ± 0.000 (n=2), against 0.500 ± 0.500 (n=2) for the page's ReMASTER runs "
        f"(exact Mann-Whitney p = {p:.2g}); success over its first 3,000 episodes 0.950 ± 0.050 (n=2) "
        f"against phase 1's 0.100 ± 0.100 (n=2) (same seeds, paired t-test p = {early:.2g})."
    ) in text
    no_reference = "\n".join(current_code_lines(runs, reference[2:], "results/check", "p", relearn_command="e"))
    assert "Phase 2: final success 0.500 ± 0.500 (n=2) (none of the page's ReMASTER runs has finished phase 2)" in (
        no_reference
    )
