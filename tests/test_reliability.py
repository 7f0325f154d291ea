"""The reliability study's pieces: collapse detection, the Fisher test, the summary and the arms."""

import math

import numpy as np
import pytest

from sb3_remaster.experiments.reliability import (
    ARMS,
    PHASE1,
    SUMMARY_COLUMNS,
    find_collapses,
    fisher_exact,
    get_arm,
    rolling_success,
    summarize,
    write_summary,
)
from sb3_remaster.experiments.runner import resolve_settings
from sb3_remaster.experiments.variants import get_variant


def test_rolling_success_is_the_trailing_mean():
    success = np.array([1, 0, 1, 1, 0])
    np.testing.assert_allclose(rolling_success(success, window=2), [0.5, 0.5, 1.0, 0.5])
    assert rolling_success(success, window=10).size == 0


def test_a_fast_fall_is_a_collapse_a_slow_one_is_not():
    good, bad = np.ones(300, dtype=int), np.zeros(300, dtype=int)
    # From 100% to 0% at once: the 100-episode rate is < 0.25 76 episodes after the fall
    (collapse,) = find_collapses(np.concatenate([good, bad]))
    assert collapse == 300 + 75
    # A slow decline: the rate takes far more than 150 episodes to go from 0.75 to 0.25
    rng = np.random.default_rng(0)
    slow = (rng.random(3000) < np.linspace(1.0, 0.0, 3000)).astype(int)
    assert find_collapses(slow) == []
    # Two collapses with a recovery in between; a run that never learns has none
    assert len(find_collapses(np.concatenate([good, bad, good, bad]))) == 2
    assert find_collapses(bad) == []


def test_fisher_exact_matches_hand_computed_values():
    # [[0, 6], [3, 3]]: P(0) = P(3) = 84/924, the two-sided p their sum
    assert fisher_exact(0, 6, 3, 3) == pytest.approx(2 * 84 / 924)
    assert fisher_exact(3, 3, 3, 3) == pytest.approx(1.0)
    assert fisher_exact(6, 0, 0, 6) == pytest.approx(2 / 924)
    with pytest.raises(ValueError, match="counts"):
        fisher_exact(-1, 1, 1, 1)


def test_arms_change_one_thing_and_resolve():
    assert ARMS["baseline"].overrides == {}
    for arm in ARMS.values():
        resolve_settings(get_variant("remaster"), dict(arm.overrides))  # every override is a known argument
    settings = resolve_settings(get_variant("remaster"), dict(ARMS["paper_env"].overrides))
    assert settings.env_kwargs["clip_actions"] is True and settings.env_kwargs["obs_scale"] == 5.0
    assert settings.env_kwargs["rotation_gain"] == pytest.approx(math.pi / 4)
    assert PHASE1.phase(1).episodes == 12_000 and PHASE1.phase(1).sequence == "RGB"
    with pytest.raises(ValueError, match="arm must be one of"):
        get_arm("nope")


def test_summary_reads_runs_of_both_roots(tmp_path):
    def write_run(path, success):
        path.mkdir(parents=True)
        lines = ["phase,success"] + [f"1,{s}" for s in success]
        (path / "episodes.csv").write_text("\n".join(lines) + "\n")

    write_run(tmp_path / "protocol/remaster/seed_0", [1] * 12_000)
    write_run(tmp_path / "study/target_network/remaster/seed_3", [1] * 500 + [0] * 500)
    rows = summarize(tmp_path / "study", tmp_path / "protocol")
    assert [(row["arm"], row["seed"]) for row in rows] == [("baseline", 0), ("target_network", 3)]
    assert rows[0]["final_success"] == "1.0000" and rows[0]["collapses"] == 0
    assert rows[1]["final_success"] == "" and rows[1]["collapses"] == 1 and rows[1]["episodes"] == 1000
    write_summary(rows, tmp_path / "study/summary.csv")
    assert (tmp_path / "study/summary.csv").read_text().splitlines()[0] == ",".join(SUMMARY_COLUMNS)
