"""examples/collapse_counterfactual.py: branches resumed from the fork share every random stream."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from remaster_lab.experiments.run_dir import read_episode_log

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "examples" / "collapse_counterfactual.py"
sys.path.insert(0, str(REPO / "examples"))
from collapse_counterfactual import COLUMNS, load_diagnostics  # noqa: E402

TINY = ["--set", "policy.level_sizes=[8,4]", "--set", "learning_starts=24", "--set", "batch_size=4",
        "--set", "sequence_length=8", "--set", "env.max_episode_steps=24", "--set", "buffer_size=3000"]
FORK_AT, SKIP = 100, (110, 130)
LOG_COLUMNS = ("phase_episode", "timesteps", "steps", "return", "success")


def episodes_after_fork(run_root: Path) -> np.ndarray:
    log = read_episode_log(next(run_root.rglob("episodes.csv")))
    after = log["timesteps"] > FORK_AT
    return np.stack([log[column][after] for column in LOG_COLUMNS], axis=1)


def test_branches_share_random_streams_and_differ_only_by_their_change(tmp_path):
    out = tmp_path / "cf"
    command = [sys.executable, str(SCRIPT), "--seed", "3", "--episodes", "14", "--decay-episodes", "30",
               "--fork-at", str(FORK_AT), "--skip", *map(str, SKIP), "--child-episodes", "5", "--out", str(out),
               "--branches", "replica,skip,clip:max_grad_norm=0.0001", *TINY]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert (out / "summary.md").read_text().startswith(f"# Counterfactual branches forked at {FORK_AT}")

    # The replica is the parent, episode for episode, after the fork (a resumed run is the same run)
    parent = episodes_after_fork(out / "run")
    replica = episodes_after_fork(out / "replica" / "run")
    assert len(replica) >= 5
    np.testing.assert_array_equal(replica, parent[: len(replica)])
    # and so are the updates: the parent's diagnostics after the fork are the replica's
    main_rows, replica_rows = load_diagnostics(out / "main"), load_diagnostics(out / "replica")
    ts = COLUMNS.index("timesteps")
    main_after = main_rows[main_rows[:, ts] >= replica_rows[0, ts]][: len(replica_rows)]
    np.testing.assert_array_equal(main_after, replica_rows)

    # Skip: the same updates as the replica until its window, flagged inside it, different after it
    skipped = COLUMNS.index("skipped")
    rows = {name: load_diagnostics(out / name) for name in ("replica", "skip", "clip")}
    n = min(len(r) for r in rows.values())
    replica_rows, skip_rows = rows["replica"][:n], rows["skip"][:n]
    inside = (skip_rows[:, ts] >= SKIP[0]) & (skip_rows[:, ts] <= SKIP[1])
    assert inside.sum() == (SKIP[1] - SKIP[0]) // 2 + 1  # one update every 2 env steps
    np.testing.assert_array_equal(skip_rows[:, skipped], inside.astype(float))
    before, after = skip_rows[:, ts] < SKIP[0], skip_rows[:, ts] > SKIP[1]
    np.testing.assert_array_equal(skip_rows[before], replica_rows[before])
    loss = COLUMNS.index("critic_loss")
    assert not np.allclose(skip_rows[after, loss], replica_rows[after, loss])

    # A settings branch: each loss's gradient clipped to the given norm from the fork on
    clip_rows = rows["clip"][:n]
    for column in ("critic_grad_norm", "actor_grad_norm"):
        grads = clip_rows[:, COLUMNS.index(column)]
        assert grads.max() <= 1e-4 * (1 + 1e-4)
        assert rows["replica"][:, COLUMNS.index(column)].max() > 1e-3  # so the bound clips something
