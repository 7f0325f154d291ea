"""The replay study's arms, runs and page; the buffer's age of data that it reports."""

import numpy as np
import pytest
from gymnasium import spaces

from remaster_lab.experiments import replay_study
from remaster_lab.experiments.protocol import make_protocol
from remaster_lab.experiments.run_dir import RunDir
from remaster_lab.reporting.statistics import rank_test
from sb3_remaster.common.buffers import SequenceReplayBuffer

TINY = {
    "policy.level_sizes": [8, 4],
    "learning_starts": 24,
    "batch_size": 4,
    "sequence_length": 8,
    "env.max_episode_steps": 24,
}


def test_every_arm_spells_out_the_whole_replay_so_that_defaults_cannot_change_it():
    for arm in replay_study.ARMS.values():
        assert set(arm.overrides["replay_buffer_kwargs"]) == {"pad_episodes", "unsampled_newest"}, arm.name
        assert isinstance(arm.overrides["pass_b_from_stored_state"], bool), arm.name
    assert replay_study.ARMS["original_replay"].overrides == replay_study.REPLAY_AUTHORS
    assert replay_study.ARMS["port_replay"].overrides == replay_study.REPLAY_PORT
    with pytest.raises(ValueError, match="arm must be one of"):
        replay_study.get_arm("nope")


def test_padded_content_counts_the_real_transitions_of_a_padded_buffer():
    # episodes of 10 steps charge 10 + 4 rows in a buffer of 30 rows at L = 5: two episodes fit
    content = replay_study.padded_content([10] * 5, buffer_size=30, sequence_length=5)
    assert content.tolist() == [10, 20, 20, 20, 20]


def _buffer(size, pad):
    return SequenceReplayBuffer(
        size, spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,)), state_sizes=(3,), sequence_length=4,
        device="cpu", pad_episodes=pad,
    )


@pytest.mark.parametrize("pad", [False, True])
def test_the_buffer_tracks_the_age_of_its_data_as_a_pass_over_it_would(pad):
    rng = np.random.default_rng(0)
    buffer = _buffer(40, pad)
    for _ in range(300):
        done = np.array([rng.random() < 0.15])
        buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), done, [{}],
                   rnn_state=(np.zeros((1, 3)),), episode_start=np.array([False]), behaviour_log_prob=np.zeros(1))
        written = buffer.buffer_size if buffer.full else buffer.pos
        real = ~buffer.padding[:written, 0]
        assert buffer.stored_transitions == int(real.sum())
        assert buffer.mean_stored_episode == pytest.approx(buffer.stored_at_episode[:written, 0][real].mean())
    assert buffer.full and buffer.finished_episodes > 10
    buffer.reset()
    assert buffer.stored_transitions == 0 and np.isnan(buffer.mean_stored_episode)


def test_a_tiny_arm_runs_and_its_page_shows_every_seed_with_its_commit_age_and_abandoned_attempts(tmp_path):
    overrides = {**TINY, "buffer_size": 3000}
    protocol = make_protocol([12], sequences=["RGB"], decay_episodes=[30])
    results = replay_study.run(
        "pad_episodes", [0, 1], root=tmp_path, overrides=overrides, protocol=protocol, log=lambda line: None
    )
    assert [r.status for r in results] == ["finished", "finished"]
    run_dir = RunDir.of(tmp_path / "pad_episodes", "remaster", 0)
    (run_dir.root / "episodes.csv.abandoned-100").write_text("header\nrow\nrow\n")
    # an exact resume: the cut rows logged again, with other wall times only
    log = run_dir.episodes_path.read_text().splitlines(keepends=True)
    resumed = log[:-3] + [row.rsplit(",", 1)[0] + ",1.5\n" for row in log[-3:]]
    (run_dir.root / "episodes.csv.abandoned-200").write_text("".join(resumed))
    rows = replay_study.summarize(tmp_path)
    assert [(row["arm"], row["seed"]) for row in rows] == [("pad_episodes", 0), ("pad_episodes", 1)]
    assert rows[0]["abandoned_attempts"] == f"2 {len(log) - 1}=" and rows[1]["abandoned_attempts"] == ""
    assert rows[0]["commit"] and rows[0]["data_age_episodes"] != "" and float(rows[0]["stored_transitions_end"]) > 0
    text = replay_study.page(tmp_path)
    assert "| pad_episodes | 0 |" in text and "| pad_episodes | 1 |" in text
    assert (tmp_path / "summary.csv").exists()


def test_the_arm_table_tests_collapses_and_the_seeds_at_the_target_against_the_baseline():
    def row(arm, seed, final="", collapses=0):
        return {"arm": arm, "seed": seed, "final_success": final, "collapses": collapses, "data_age_episodes": ""}

    rows = [row("port_replay", s, "0.9000") for s in range(3)] + [row("port_replay", s, collapses=1) for s in (3, 4)]
    rows += [row("port_replay", 5, "0.9600"), row("port_replay", 6)]  # seed 6 undecided: left out
    rows += [row("original_replay", s, "0.9900") for s in range(6)]
    rows += [row("fresh_buffer", 0, "0.9900", collapses=1)]  # a collapse that did not stop the run: not at target
    base, fresh, original = replay_study.arm_rows(rows)
    assert (fresh["collapsed"], fresh["n"], fresh["at_target"]) == (1, 1, 0)
    assert (base["arm"], base["collapsed"], base["n"], base["at_target"]) == ("port_replay", 2, 6, 1)
    assert base["fisher_p"] is None and base["at_target_fisher_p"] is None
    assert (original["collapsed"], original["n"], original["at_target"]) == (0, 6, 6)
    assert original["fisher_p"] == pytest.approx(replay_study.fisher_exact(0, 6, 2, 4))
    assert original["at_target_fisher_p"] == pytest.approx(replay_study.fisher_exact(6, 0, 1, 5))
    assert original["at_target_fisher_p"] < 0.05 < original["fisher_p"]
    assert original["mann_whitney_p"] == pytest.approx(rank_test([0.99] * 6, [0.9, 0.9, 0.9, 0.96]))
    # against the authors' replay: the seeds at the target, and whether every study seed gets there
    assert original["at_target_vs_authors_p"] is None and original["every_seed_at_target"] == "yes"
    assert base["at_target_vs_authors_p"] == pytest.approx(replay_study.fisher_exact(1, 5, 6, 0))
    assert base["every_seed_at_target"] == "no"
    assert fresh["at_target_vs_authors_p"] == pytest.approx(replay_study.fisher_exact(0, 1, 6, 0))
    assert fresh["every_seed_at_target"] == "no"  # decided by its first seed off the target


def test_an_arm_is_open_until_every_study_seed_reached_the_target():
    rows = [
        {"arm": "pass_b_stored", "seed": s, "final_success": "0.9700", "collapses": 0, "data_age_episodes": ""}
        for s in range(replay_study.STUDY_SEEDS - 1)
    ]
    (open_arm,) = replay_study.arm_rows(rows)
    assert open_arm["every_seed_at_target"] is None and open_arm["at_target_vs_authors_p"] is None
    rows.append(dict(rows[0], seed=replay_study.STUDY_SEEDS - 1))
    (closed,) = replay_study.arm_rows(rows)
    assert closed["every_seed_at_target"] == "yes"
