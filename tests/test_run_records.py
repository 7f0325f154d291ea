"""Run records that audit themselves: provenance, no silently dropped episodes, a checkpoint root outside the run."""

import shutil
import subprocess
from pathlib import Path

import pytest

from remaster_lab.experiments.protocol import make_protocol
from remaster_lab.experiments.provenance import provenance
from remaster_lab.experiments.run_dir import CHECKPOINT_ROOT_ENV, RunDir
from remaster_lab.experiments.runner import run_experiment

TINY = {
    "policy.level_sizes": [8, 4],
    "buffer_size": 3000,
    "learning_starts": 24,
    "batch_size": 4,
    "sequence_length": 8,
    "env.max_episode_steps": 24,
}
PROTOCOL = make_protocol([10, 8], sequences=["RGB", "GBR"], decay_episodes=[30, 10])
REPO = Path(__file__).resolve().parents[1]


def _rows(run_dir):
    """episodes.csv without its wall_time column."""
    return [line.rsplit(",", 1)[0] for line in (Path(run_dir) / "episodes.csv").read_text().splitlines()]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    result = run_experiment("remaster", 0, tmp_path_factory.mktemp("A"), protocol=PROTOCOL, overrides=TINY)
    assert result.status == "finished"
    return result


def test_config_and_done_record_the_commit_libraries_cpu_and_backend(uninterrupted):
    run_dir = RunDir(uninterrupted.run_dir)
    config, done = run_dir.read_config(), run_dir.read_done()
    (session,) = config["sessions"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    for record in (session, done["provenance"]):
        if head.returncode == 0:  # a git checkout (CI's clean clone is one)
            assert record["git_commit"] == head.stdout.strip()
            assert isinstance(record["git_dirty"], bool)
        assert set(record["versions"]) == {"sb3_remaster", "torch", "numba", "numpy", "stable_baselines3", "gymnasium"}
        assert record["versions"]["torch"] and record["versions"]["stable_baselines3"]
        assert record["cpu"] and record["backend"] == "cpu-kernels"
        assert record["fused_update"] is True  # the default on the CPU kernels: a seeded run's noise depends on it
    assert session["from_episode"] == 0
    assert provenance("pytorch")["backend"] == "pytorch"


def test_a_restart_from_an_earlier_point_keeps_the_rows_it_cuts(tmp_path, uninterrupted):
    stop = int(uninterrupted.timesteps * 0.3)
    first = run_experiment("remaster", 0, tmp_path, protocol=PROTOCOL, overrides=TINY, stop_at_timesteps=stop)
    assert first.status == "interrupted"
    run_dir = RunDir(first.run_dir)
    # A process killed after its checkpoint had logged two more episodes
    log = run_dir.episodes_path.read_text()
    extra = log.splitlines(keepends=True)[-2:]
    run_dir.episodes_path.write_text(log + "".join(extra))
    with pytest.warns(UserWarning, match="cuts 2 logged episodes"):
        second = run_experiment("remaster", 0, tmp_path, protocol=PROTOCOL, overrides=TINY)
    assert second.status == "finished"
    (abandoned,) = run_dir.abandoned_logs()
    assert abandoned.read_text() == log + "".join(extra)  # the attempt as it was, whole
    assert _rows(second.run_dir) == _rows(uninterrupted.run_dir)  # and the run is the uninterrupted one
    for path in (run_dir.episodes_path, uninterrupted.run_dir / "episodes.csv"):  # one line end, kept rows or new
        assert b"\r" not in path.read_bytes()
    sessions = run_dir.read_config()["sessions"]
    assert [s["from_episode"] for s in sessions] == [0, first.episodes]
    # and the results page lists the attempt with what it cut
    from remaster_lab.reporting.page import _abandoned_lines
    from remaster_lab.reporting.runs import load_runs

    table = _abandoned_lines(load_runs(tmp_path))[1]
    # the two extra rows are not episodes the rerun logs again
    assert f"| ReMASTER | 0 | {first.episodes + 2:,} logged, the last 2 cut |" in table
    assert run_dir.abandoned_attempts() == [(first.episodes + 2, 2, 0, 0)]


def test_an_exact_resume_is_told_from_a_restart_that_changed_the_cut_episodes(tmp_path, uninterrupted):
    """A process killed after its checkpoint had logged two more episodes: the resume logs the same two
    again (wall time aside), and the records say so."""
    stop = int(uninterrupted.timesteps * 0.3)
    first = run_experiment("remaster", 0, tmp_path, protocol=PROTOCOL, overrides=TINY, stop_at_timesteps=stop)
    run_dir = RunDir(first.run_dir)
    log = run_dir.episodes_path.read_text().splitlines(keepends=True)
    after = (uninterrupted.run_dir / "episodes.csv").read_text().splitlines(keepends=True)[len(log) : len(log) + 2]
    run_dir.episodes_path.write_text("".join(log + [row.rsplit(",", 1)[0] + ",1.0\n" for row in after]))
    with pytest.warns(UserWarning, match="cuts 2 logged episodes"):
        assert run_experiment("remaster", 0, tmp_path, protocol=PROTOCOL, overrides=TINY).status == "finished"
    assert run_dir.abandoned_attempts() == [(len(log) + 1, 2, 2, 0)]
    from remaster_lab.reporting.page import _abandoned_lines
    from remaster_lab.reporting.runs import load_runs

    table = _abandoned_lines(load_runs(tmp_path))[1]
    assert f"| {len(log) + 1:,} logged, the last 2 cut, all logged again identically (a deterministic rerun) |" in table
    # a rerun still short of the attempt's end: identical so far, the rest not logged again yet
    run_dir.episodes_path.write_text("".join(log[:-1]))
    assert run_dir.abandoned_attempts() == [(len(log) + 1, 3, 0, 3)]
    run_dir.episodes_path.write_text("".join(log + [after[0]]))
    attempt = run_dir.abandoned_attempts()[0]
    assert attempt == (len(log) + 1, 2, 1, 1) and attempt.deterministic_so_far
    assert "the 1 logged again so far identically, 1 not yet |" in _abandoned_lines(load_runs(tmp_path))[1]


def test_a_checkpoint_root_outside_the_run_resumes_exactly_in_a_fresh_clone(tmp_path, monkeypatch, uninterrupted):
    root, clone_a, clone_b = tmp_path / "scratch", tmp_path / "clone_a", tmp_path / "clone_b"
    clone_a.mkdir()
    monkeypatch.chdir(clone_a)
    stop = int(uninterrupted.timesteps * 0.4)
    first = run_experiment(
        "remaster", 0, "results", protocol=PROTOCOL, overrides=TINY, checkpoint_root=root, stop_at_timesteps=stop
    )
    assert first.status == "interrupted"
    run_dir = clone_a / "results" / "remaster" / "seed_0"
    assert not (run_dir / "checkpoint").exists()
    assert (root / "results" / "remaster" / "seed_0" / "checkpoint" / "state.json").exists()
    # The fresh clone has what git keeps (no tb/, no lock), with a log committed before the checkpoint
    shutil.copytree(run_dir, clone_b / "results" / "remaster" / "seed_0", ignore=shutil.ignore_patterns("tb", ".lock"))
    committed = clone_b / "results" / "remaster" / "seed_0" / "episodes.csv"
    committed.write_text("".join(committed.read_text().splitlines(keepends=True)[:4]))
    monkeypatch.chdir(clone_b)
    monkeypatch.setenv(CHECKPOINT_ROOT_ENV, str(root))  # the environment variable of the study commands
    with pytest.warns(UserWarning, match="brought up"):
        second = run_experiment("remaster", 0, "results", protocol=PROTOCOL, overrides=TINY)
    assert second.status == "finished"
    assert _rows(committed.parent) == _rows(uninterrupted.run_dir)
    assert not (root / "results" / "remaster" / "seed_0" / "checkpoint").exists()  # removed at the end


def test_a_checkpoint_of_a_run_with_other_settings_is_refused(tmp_path, monkeypatch):
    root = tmp_path / "scratch"
    monkeypatch.chdir(tmp_path)
    first = run_experiment(
        "remaster", 0, "results", protocol=PROTOCOL, overrides=TINY, checkpoint_root=root, stop_at_timesteps=60
    )
    assert first.status == "interrupted"
    shutil.rmtree(tmp_path / "results")  # a clone without the run, but the same path and root
    with pytest.raises(ValueError, match="checkpoint .* belongs to a run with other settings .*buffer_size"):
        run_experiment(
            "remaster", 0, "results", protocol=PROTOCOL, overrides={**TINY, "buffer_size": 2000}, checkpoint_root=root
        )


def test_a_log_that_disagrees_with_the_checkpoint_is_never_overwritten(tmp_path, monkeypatch):
    root = tmp_path / "scratch"
    monkeypatch.chdir(tmp_path)
    first = run_experiment(
        "remaster", 0, "results", protocol=PROTOCOL, overrides=TINY, checkpoint_root=root, stop_at_timesteps=150
    )
    log = RunDir(first.run_dir).episodes_path
    lines = log.read_text().splitlines(keepends=True)
    changed = lines[0] + "9" + lines[1]  # its first row no longer the checkpoint's
    log.write_text(changed)
    with pytest.raises(ValueError, match="differ from the checkpoint's copy"):
        run_experiment("remaster", 0, "results", protocol=PROTOCOL, overrides=TINY, checkpoint_root=root)
    assert log.read_text() == changed


def test_a_run_of_the_old_default_replay_is_never_continued_with_the_new(tmp_path):
    import inspect

    from remaster_lab.experiments.run_dir import CURRENT_REPLAY_DEFAULTS, REPLAY_DEFAULTS, config_value
    from sb3_remaster import ReMASTER, SequenceReplayBuffer

    # the current entry is what ReMASTER and its buffer default to
    current = REPLAY_DEFAULTS[CURRENT_REPLAY_DEFAULTS]
    buffer_defaults = inspect.signature(SequenceReplayBuffer).parameters
    buffer_keys = current["replay_buffer_kwargs"]
    assert current["replay_buffer_kwargs"] == {key: buffer_defaults[key].default for key in buffer_keys}
    pass_b = inspect.signature(ReMASTER).parameters["pass_b_from_stored_state"].default
    assert current["pass_b_from_stored_state"] == pass_b
    old = {"model_kwargs": {}}  # a config of before: no replay_defaults, the port's replay implied
    port = {"replay_defaults": "authors", "model_kwargs": dict(REPLAY_DEFAULTS["port"])}
    new = {"replay_defaults": "authors", "model_kwargs": {}}
    assert config_value(old, "model_kwargs") == config_value(port, "model_kwargs")
    assert config_value(old, "model_kwargs") != config_value(new, "model_kwargs")
    run_dir = RunDir(tmp_path)
    run_dir.write_config({"variant": {"name": "remaster"}, "seed": 0, "protocol": {}, "model_kwargs": {}})
    with pytest.raises(ValueError, match="other settings .*model_kwargs"):
        run_dir.status({"variant": {"name": "remaster"}, "seed": 0, "protocol": {}, **new})
    assert run_dir.status({"variant": {"name": "remaster"}, "seed": 0, "protocol": {}, **port}) == "resume"
