"""The reliability study's pieces: collapse detection, the Fisher test, the summary and the arms."""

import math

import numpy as np
import pytest
from test_experiments import TINY

from remaster_lab.experiments.overrides import resolve_settings
from remaster_lab.experiments.reliability import (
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
from remaster_lab.experiments.run_dir import CSV_COLUMNS, REPLAY_DEFAULTS
from remaster_lab.experiments.variants import get_variant
from remaster_lab.reporting.tables import write_csv


def test_rolling_success_is_the_trailing_mean():
    success = np.array([1, 0, 1, 1, 0])
    np.testing.assert_allclose(rolling_success(success, window=2), [0.5, 0.5, 1.0, 0.5])
    assert rolling_success(success, window=10).size == 0


def test_a_fast_fall_is_a_collapse_a_slow_one_is_not():
    good, bad = np.ones(300, dtype=int), np.zeros(300, dtype=int)
    # From 100% to 0% at once: the 100-episode rate is < 0.25 76 episodes after the fall
    (collapse,) = find_collapses(np.concatenate([good, bad]))
    assert collapse.end == 300 + 75 and collapse.start == 300 + 24  # last window of >= 75% success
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
    assert ARMS["baseline"].overrides == REPLAY_DEFAULTS["port"]  # the replay its runs had, spelled out
    assert all(arm.overrides["pass_b_from_stored_state"] in (True, False) for arm in ARMS.values())
    for arm in ARMS.values():
        resolve_settings(get_variant("remaster"), dict(arm.overrides))  # every override is a known argument
    settings = resolve_settings(get_variant("remaster"), dict(ARMS["paper_env"].overrides))
    assert settings.env_kwargs["clip_actions"] is True and settings.env_kwargs["obs_scale"] == 5.0
    assert settings.env_kwargs["rotation_gain"] == pytest.approx(math.pi / 4)
    assert PHASE1.phase(1).episodes == 12_000 and PHASE1.phase(1).sequence == "RGB"
    with pytest.raises(ValueError, match="arm must be one of"):
        get_arm("nope")


def write_run(path, success):
    """A run folder whose episodes.csv holds phase-1 episodes of 10 env steps with these successes."""
    path.mkdir(parents=True)
    rows = [
        dict.fromkeys(CSV_COLUMNS, 0)
        | dict(phase=1, sequence="RGB", phase_episode=i, episode=i, timesteps=10 * (i + 1), steps=10, success=s,
               wall_time=float(i))
        for i, s in enumerate(success)
    ]
    write_csv(path / "episodes.csv", rows, CSV_COLUMNS)


def test_summary_reads_runs_of_both_roots(tmp_path):
    write_run(tmp_path / "protocol/remaster/seed_0", [1] * 12_000)
    write_run(tmp_path / "study/target_network/remaster/seed_3", [1] * 500 + [0] * 500)
    rows = summarize(tmp_path / "study", tmp_path / "protocol")
    assert [(row["arm"], row["seed"]) for row in rows] == [("baseline", 0), ("target_network", 3)]
    assert rows[0]["final_success"] == "1.0000" and rows[0]["collapses"] == 0
    assert rows[1]["final_success"] == "" and rows[1]["collapses"] == 1 and rows[1]["episodes"] == 1000
    write_summary(rows, tmp_path / "study/summary.csv")
    assert (tmp_path / "study/summary.csv").read_text().splitlines()[0] == ",".join(SUMMARY_COLUMNS)


def test_collapse_timeline_bins_the_logged_diagnostics_around_each_collapse(tmp_path):
    from stable_baselines3.common.logger import configure

    from remaster_lab.experiments.reliability import collapse_timeline, plot_collapse_diagnostics

    run_dir = tmp_path / "run"
    # 10 env steps per episode; the saturation diagnostic jumps 100 episodes before the fall
    write_run(run_dir, [1] * 1000 + [0] * 400)
    logger = configure(str(run_dir / "tb"), ["tensorboard"])
    for episode in range(0, 1400, 10):
        logger.record("train/mean_saturation_dim_0", 0.9 if episode >= 900 else 0.1)
        logger.dump(step=10 * (episode + 1))
    logger.close()
    rows = collapse_timeline(run_dir, tags=["train/mean_saturation_dim_0"], bins=((-500, -150), (-150, 0), (0, 150)))
    (collapse,) = {row["start"] for row in rows}
    assert collapse == 1000 + 24
    by_bin = {row["bin"]: row["train/mean_saturation_dim_0"] for row in rows}
    assert by_bin["-500..-150"] == pytest.approx(0.1)  # episodes 524-873: before the jump
    assert 0.1 < by_bin["-150..0"] < 0.9  # 874-1023: the jump is inside
    assert by_bin["0..150"] == pytest.approx(0.9)
    plot_collapse_diagnostics({"run": run_dir}, tmp_path / "fig.png", tags=["train/mean_saturation_dim_0"])
    assert (tmp_path / "fig.png").stat().st_size > 1000


def test_page_section_lists_every_seed_and_tests_each_arm(tmp_path):
    from remaster_lab.experiments.reliability import page_section

    for seed in range(3):  # baseline: every seed collapses
        write_run(tmp_path / "protocol/remaster" / f"seed_{seed}", [1] * 500 + [0] * 11_500)
    for seed in range(3):  # an arm without collapses, and one seed still running (not counted)
        write_run(tmp_path / "results/reliability/target_network/remaster" / f"seed_{seed}", [1] * 12_000)
    # a seed stopped at its collapse (decided, counted) and one still running without one (not counted)
    write_run(tmp_path / "results/reliability/target_network/remaster/seed_3", [1] * 500 + [0] * 400)
    write_run(tmp_path / "results/reliability/target_network/remaster/seed_4", [1] * 900)
    text = "\n".join(page_section(tmp_path / "results/reliability", tmp_path / "protocol"))
    assert "| baseline | 3 / 3 | - | 0.000 (3) | 0 / 3 | - |" in text
    # three finished seeds at 1.0 against three at 0.0: the exact U test's smallest two-sided p, 2 / C(6, 3)
    assert f"| target_network | 1 / 4 | {fisher_exact(1, 3, 3, 0):.3g} | 1.000 (3) | 3 / 3 | {2 / 20:.3g} |" in text
    assert text.count("| target_network | ") == 6  # five seeds and the count
    assert (tmp_path / "results/reliability/summary.csv").exists()


def test_stop_at_collapse_fires_at_the_first_collapse_only_from_the_newest_episodes():
    from remaster_lab.experiments.reliability import stop_at_collapse

    success = np.array([1] * 3000 + [0] * 200)
    fired = [n for n in range(1, len(success) + 1) if stop_at_collapse(None, success[:n])]
    (end,) = find_collapses(success)
    assert fired[0] == end.end + 1  # the episode that ends the first collapsed window
    assert not any(stop_at_collapse(None, np.array([1] * 3000 + [0] * 200)[:n]) for n in range(100, 3001, 50))
    slow = np.array([1] * 1000 + [1, 0] * 500 + [0] * 1000)  # a slow fall is not a collapse
    assert not stop_at_collapse(None, slow)


def test_rank_auc_is_the_probability_that_a_positive_exceeds_a_negative():
    from remaster_lab.experiments.reliability import rank_auc

    assert rank_auc(np.array([3.0, 4.0, 5.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(8.5 / 9)
    assert rank_auc(np.array([1.0]), np.array([1.0])) == 0.5
    assert math.isnan(rank_auc(np.zeros(0), np.ones(3)))


def test_precursor_auc_finds_a_diagnostic_that_rises_before_each_collapse(tmp_path):
    from stable_baselines3.common.logger import configure

    from remaster_lab.experiments.reliability import precursor_auc

    runs = []
    for seed, collapses in enumerate((True, False)):
        run_dir = tmp_path / f"seed_{seed}"
        write_run(run_dir, [1] * 1000 + ([0] * 400 if collapses else [1] * 400))
        logger = configure(str(run_dir / "tb"), ["tensorboard"])
        for episode in range(0, 1400, 10):
            # "warning" rises 100 episodes before seed 0's collapse (its start: episode 1024); "noise" never
            logger.record("train/warning", 1.0 if collapses and 924 <= episode < 1024 else 0.0)
            logger.record("train/noise", float(episode % 3))
            logger.dump(step=10 * (episode + 1))
        logger.close()
        runs.append(run_dir)
    result = precursor_auc(runs, ["train/warning", "train/noise"], lead=150)
    auc, n_before, n_high = result["train/warning"]
    assert n_before == 15 and n_high > 100
    assert auc > 0.8
    assert 0.3 < result["train/noise"][0] < 0.7


def test_an_arm_stops_at_two_collapsed_seeds_or_one_below_the_target():
    from remaster_lab.experiments.reliability import arm_stop_reason

    def row(seed, final="", collapses=0, arm="target_network"):
        return {"arm": arm, "seed": seed, "final_success": final, "collapses": collapses}

    assert arm_stop_reason("target_network", []) is None
    going = [row(4, "0.9990"), row(3, "", 1), row(1), row(0, "0.5", 2, arm="baseline")]
    assert arm_stop_reason("target_network", going) is None  # one collapse, the other arm's rows ignored
    assert "2 of its seeds collapsed" in arm_stop_reason("target_network", [*going, row(1, "", 1)])
    reason = arm_stop_reason("target_network", [row(4, "0.9990"), row(3, "0.9100")])
    assert reason is not None and "seed 3 finished phase 1 at 0.910" in reason
    assert arm_stop_reason("target_network", [row(3, "0.9500")]) is None  # the target itself passes
    assert arm_stop_reason("baseline", [row(1, "0.4", 2, arm="baseline")] * 3) is None  # runs every seed


def test_relearn_extends_the_arms_finished_remaster_runs_and_runs_the_other_variants(tmp_path):
    from remaster_lab.experiments.protocol import make_protocol
    from remaster_lab.experiments.reliability import relearn
    from remaster_lab.experiments.run_dir import RunDir, read_episode_log
    from remaster_lab.experiments.runner import run_experiment

    arm = ARMS["original_replay"]
    phase1 = make_protocol([3], sequences=["RGB"], decay_episodes=[30])
    protocol = make_protocol([3, 2], sequences=["RGB", "GBR"], decay_episodes=[30, 10])
    # the 153 rows held back would be more than these runs store
    tiny = {**TINY, "replay_buffer_kwargs": {"pad_episodes": True, "unsampled_newest": 8}}
    overrides = {**arm.overrides, **tiny}
    root = tmp_path / "reliability"
    finished = run_experiment("remaster", 0, root / arm.name, protocol=phase1, overrides=overrides)
    phase1_rows = (finished.run_dir / "episodes.csv").read_text().splitlines()
    # seed 1's phase 1 is unfinished (stopped after one episode's worth of steps)
    run_experiment("remaster", 1, root / arm.name, protocol=phase1, overrides=overrides, stop_at_timesteps=30)
    lines = []
    results = relearn(
        arm.name, [0, 1], ["remaster", "lstm"], root, tmp_path / "none", protocol, tiny, lines.append
    )
    assert [(r.run_dir.parent.name, r.run_dir.name, r.status) for r in results] == [
        ("remaster", "seed_0", "finished"),
        ("lstm", "seed_0", "finished"),
        ("lstm", "seed_1", "finished"),
    ]
    assert any("remaster seed 1: phase 1 unfinished" in line for line in lines)
    # seed 0's phase 1 is kept as it was, phase 2 added after it; the LSTM ran both phases with the arm's change
    rows = (finished.run_dir / "episodes.csv").read_text().splitlines()
    assert rows[: len(phase1_rows)] == phase1_rows and len(rows) == len(phase1_rows) + 2
    lstm_dir = RunDir(root / arm.name / "lstm" / "seed_0")
    assert list(read_episode_log(lstm_dir.episodes_path)["phase"]) == [1, 1, 1, 2, 2]
    config = lstm_dir.read_config()
    assert config["model_kwargs"]["pass_b_from_stored_state"] is True
    assert config["model_kwargs"]["replay_buffer_kwargs"]["pad_episodes"] is True
    # the study's phase-1 summary still sees only ReMASTER's runs
    assert {(row["arm"], row["seed"]) for row in summarize(root, tmp_path / "none")} == {
        ("original_replay", 0),
        ("original_replay", 1),
    }


def test_relearn_skips_a_run_that_another_process_holds(tmp_path):
    """Two processes may share the seeds: a run held by one is skipped by the other, which goes on."""
    from remaster_lab.experiments.protocol import make_protocol
    from remaster_lab.experiments.reliability import relearn
    from remaster_lab.experiments.run_dir import RunDir

    root = tmp_path / "reliability"
    protocol = make_protocol([2], sequences=["RGB"], decay_episodes=[10])
    tiny = {**TINY, "replay_buffer_kwargs": {"pad_episodes": True, "unsampled_newest": 8}}
    lines = []
    held = RunDir(root / "original_replay" / "lstm" / "seed_0")
    held.root.mkdir(parents=True)
    with held.lock():
        results = relearn("original_replay", [0, 1], ["lstm"], root, tmp_path / "none", protocol, tiny, lines.append)
    assert "original_replay lstm seed 0: running in another process, skipped" in lines
    assert [(r.run_dir.name, r.status) for r in results] == [("seed_1", "finished")]


def test_relearn_refuses_a_stopped_arm_and_unknown_variants(tmp_path):
    from remaster_lab.experiments.reliability import relearn

    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        relearn("original_replay", [0], ["nope"], tmp_path, tmp_path)
    with pytest.raises(ValueError, match="arm must be one of"):
        relearn("nope", [0], ["remaster"], tmp_path, tmp_path)
    write_run(tmp_path / "target_network/remaster/seed_0", [1] * 10_000 + [0] * 2_000)  # finished below 0.95
    with pytest.raises(ValueError, match="arm 'target_network' is stopped"):
        relearn("target_network", [1], ["remaster"], tmp_path, tmp_path / "none")
