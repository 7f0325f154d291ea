"""A stopped and resumed run is the same run; the run directory as one object; committed results still load."""

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from remaster_lab.experiments.checkpoint import COLLECTION_FILE, Checkpoints, CheckpointState
from remaster_lab.experiments.overrides import resolve_settings
from remaster_lab.experiments.protocol import Protocol, make_protocol
from remaster_lab.experiments.run_dir import CSV_COLUMNS, REPLAY_DEFAULTS, RunDir, read_episode_log
from remaster_lab.experiments.runner import make_config, run_experiment
from remaster_lab.experiments.variants import get_variant
from sb3_remaster.remaster import ReMASTER

TINY = {
    "policy.level_sizes": [8, 4],
    "buffer_size": 3000,
    "learning_starts": 24,
    "batch_size": 4,
    "sequence_length": 8,
    "env.max_episode_steps": 24,
}
#: Two short phases; with TINY, about 430 steps.
PROTOCOL = make_protocol([10, 8], sequences=["RGB", "GBR"], decay_episodes=[30, 10])
RESULTS = Path(__file__).resolve().parents[1] / "results" / "protocol"


class _SignalAt(BaseCallback):
    """Sends this process SIGTERM right after the given env steps (a kill from outside)."""

    def __init__(self, steps):
        super().__init__()
        self.steps = set(steps)

    def _on_step(self):
        if self.model.num_timesteps in self.steps:
            os.kill(os.getpid(), signal.SIGTERM)
        return True


def _rows(run_dir):
    """episodes.csv without its wall_time column."""
    lines = (Path(run_dir) / "episodes.csv").read_text().splitlines()
    assert lines[0].split(",")[-1] == "wall_time" == CSV_COLUMNS[-1]
    return [line.rsplit(",", 1)[0] for line in lines]


def _weights(path):
    model = ReMASTER.load(path)
    return {name: p.detach().clone() for name, p in model.policy.state_dict().items()}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    result = run_experiment("remaster", 0, tmp_path_factory.mktemp("A"), protocol=PROTOCOL, overrides=TINY)
    assert result.status == "finished"
    log = read_episode_log(result.run_dir / "episodes.csv")
    return result, log


def _stop_points(log, case):
    """Env steps to stop after: ``timesteps`` of the log is each episode's last step."""
    ends = log["timesteps"].astype(int)
    phase1_end = int(ends[PROTOCOL.phase(1).episodes - 1])
    return {
        "mid-episode in phase 1": [int(ends[3]) + 5],
        "at an episode end in phase 1": [int(ends[5])],
        "mid-episode in phase 2": [phase1_end + 30],
        "at the phase boundary": [phase1_end],
        "twice: phase 1, then phase 2": [int(ends[2]) + 7, phase1_end + 13],
    }[case]


@pytest.mark.parametrize(
    "case",
    [
        "mid-episode in phase 1",
        "at an episode end in phase 1",
        "mid-episode in phase 2",
        "at the phase boundary",
        "twice: phase 1, then phase 2",
    ],
)
def test_a_run_stopped_and_resumed_writes_the_uninterrupted_episode_log(tmp_path, uninterrupted, case):
    reference, log = uninterrupted
    stops = _stop_points(log, case)
    sessions = []
    while True:
        result = run_experiment(
            "remaster",
            0,
            tmp_path,
            protocol=PROTOCOL,
            overrides=TINY,
            handle_signals=True,
            checkpoint_minutes=60,  # only the stops (and the phase end) checkpoint
            callbacks=lambda model, phase: [_SignalAt(stops)],
        )
        sessions.append(result)
        if result.status == "finished":
            break
        assert result.status == "interrupted" and len(sessions) <= len(stops)
        state = Checkpoints(RunDir(result.run_dir).checkpoint_dir).latest()
        assert state is not None and state.collection
        assert state.num_timesteps == result.timesteps
        # the checkpoint comes at the rollout boundary after the signal: at most train_freq steps later
        assert 0 <= state.num_timesteps - stops[len(sessions) - 1] <= 2
        assert state.csv_rows == result.episodes == int(np.sum(log["timesteps"] <= state.num_timesteps))
        if case.startswith("mid-episode"):
            assert state.num_timesteps not in set(log["timesteps"].astype(int))  # inside an episode
    assert len(sessions) == len(stops) + 1
    assert _rows(result.run_dir) == _rows(reference.run_dir)
    assert result.timesteps == reference.timesteps
    ours_dir, theirs_dir = RunDir(result.run_dir), RunDir(reference.run_dir)
    pairs = ((ours_dir.phase_model(1), theirs_dir.phase_model(1)), (ours_dir.final_model, theirs_dir.final_model))
    for ours_path, theirs_path in pairs:
        ours, theirs = _weights(ours_path), _weights(theirs_path)
        assert all(th.equal(ours[key], theirs[key]) for key in theirs), ours_path.name


def test_an_lstm_run_on_the_kernels_stopped_and_resumed_is_the_same_run(tmp_path):
    """The LSTM variant (updates on the CPU kernels, the hand-written backward) resumes exactly too."""
    overrides = {**TINY, "policy.level_sizes": [8]}
    reference = run_experiment("lstm", 0, tmp_path / "A", protocol=PROTOCOL, overrides=overrides)
    assert reference.status == "finished"
    log = read_episode_log(reference.run_dir / "episodes.csv")
    stop = int(log["timesteps"][3]) + 5
    first = run_experiment("lstm", 0, tmp_path / "B", protocol=PROTOCOL, overrides=overrides, handle_signals=True,
                           checkpoint_minutes=60, callbacks=lambda model, phase: [_SignalAt([stop])])
    assert first.status == "interrupted"
    second = run_experiment("lstm", 0, tmp_path / "B", protocol=PROTOCOL, overrides=overrides)
    assert second.status == "finished"
    assert _rows(second.run_dir) == _rows(reference.run_dir)
    ours, theirs = _weights(RunDir(second.run_dir).final_model), _weights(RunDir(reference.run_dir).final_model)
    assert any(key.startswith("core.lstm") for key in theirs)
    assert all(th.equal(ours[key], theirs[key]) for key in theirs)
    model = ReMASTER.load(RunDir(second.run_dir).final_model)
    assert model.policy.hand_backward and model.policy.backend.name == "cpu-kernels"


def test_a_checkpoint_without_collection_state_resumes_as_before(tmp_path, uninterrupted):
    """A checkpoint of an earlier version (no collection.pkl, no recent_success) still resumes: from
    its step, with new seeds, so the episodes after it are a valid continuation, not the same."""
    reference, log = uninterrupted
    stop = int(log["timesteps"][4]) + 3
    first = run_experiment(
        "remaster",
        0,
        tmp_path,
        protocol=PROTOCOL,
        overrides=TINY,
        handle_signals=True,
        checkpoint_minutes=60,
        callbacks=lambda model, phase: [_SignalAt([stop])],
    )
    assert first.status == "interrupted"
    root = RunDir(first.run_dir).checkpoint_dir
    data = json.loads((root / "state.json").read_text())
    (root / data["dir"] / COLLECTION_FILE).unlink()
    old_keys = ("phase", "phase_started", "phase_episodes", "csv_rows", "num_timesteps", "dir", "counter", "buffer")
    old = {key: data[key] for key in (*old_keys, "saved_at", "save_seconds")}
    (root / "state.json").write_text(json.dumps(old))
    state = Checkpoints(root).latest()
    assert state == CheckpointState.from_dict(old) and not state.collection and state.recent_success == ()

    second = run_experiment("remaster", 0, tmp_path, protocol=PROTOCOL, overrides=TINY)
    assert second.status == "finished"
    resumed = read_episode_log(second.run_dir / "episodes.csv")
    assert list(resumed["episode"]) == list(range(18))
    assert list(resumed["phase_episode"]) == list(range(10)) + list(range(8))
    rows, expected = _rows(second.run_dir), _rows(reference.run_dir)
    assert rows[: 1 + state.csv_rows] == expected[: 1 + state.csv_rows]
    assert rows != expected  # new seeds after the checkpoint
    assert not RunDir(second.run_dir).checkpoint_dir.exists() and RunDir(second.run_dir).is_done


class _CountingReMASTER(ReMASTER):
    """A subclass with an argument of its own, run without patching anything."""

    def __init__(self, *args, tag: str = "none", **kwargs):
        self.tag = tag
        super().__init__(*args, **kwargs)


def test_run_experiment_takes_the_model_class(tmp_path):
    protocol = make_protocol([3], sequences=["RGB"], decay_episodes=[30])
    seen = []

    def on_phase(event, model, phase):
        seen.append((type(model), model.tag))

    result = run_experiment(
        "remaster",
        0,
        tmp_path,
        protocol=protocol,
        overrides={**TINY, "tag": "mine"},
        model_class=_CountingReMASTER,
        phase_callback=on_phase,
    )
    assert result.status == "finished" and seen == [(_CountingReMASTER, "mine")] * 2
    run_dir = RunDir(result.run_dir)
    assert json.loads(run_dir.config_path.read_text())["model_class"].endswith("._CountingReMASTER")
    assert _CountingReMASTER.load(run_dir.phase_model(1)).tag == "mine"
    with pytest.raises(ValueError, match="other settings"):  # the model class is part of the run
        run_experiment("remaster", 0, tmp_path, protocol=protocol, overrides=TINY)
    with pytest.raises(ValueError, match="no argument 'tag'"):
        run_experiment("remaster", 0, tmp_path / "other", protocol=protocol, overrides={**TINY, "tag": "x"})
    with pytest.raises(TypeError, match="subclass"):
        run_experiment("remaster", 0, tmp_path, protocol=protocol, model_class=dict)


def test_the_run_directory_names_every_file(tmp_path):
    run_dir = RunDir.of(tmp_path, "remaster", 4)
    assert run_dir.root == tmp_path / "remaster" / "seed_4" and os.fspath(run_dir) == str(run_dir.root)
    assert run_dir.phase_model(2) == run_dir.root / "model_phase2.zip"
    assert run_dir.final_model.name == "model_final.zip" and run_dir.episodes_path.name == "episodes.csv"
    assert run_dir.phase_models() == {} and run_dir.status({}) == "new"
    run_dir.create()
    for k in (3, 1, 12):
        run_dir.phase_model(k).write_text("x")
    (run_dir.root / "model_phase1.zip.tmp").write_text("x")
    assert list(run_dir.phase_models()) == [1, 3, 12]


def _committed_runs():
    return sorted(path for path in RESULTS.glob("*/seed_*") if (path / "config.json").exists())


@pytest.mark.skipif(not _committed_runs(), reason="no committed results")
def test_committed_run_directories_are_recognised_read_only():
    """The run directories under results/protocol (written by earlier versions) are still done (or
    resumable) for the config they were run with, and their phase models load; nothing is written."""

    def listing(path):
        return sorted((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in path.rglob("*"))

    runs = _committed_runs()
    before = {path: listing(path) for path in runs}
    statuses, old_format = {}, []
    for path in runs:
        run_dir = RunDir(path)
        stored = run_dir.read_config()
        old_format.append("model_class" not in stored)  # written before config.json named the class
        variant = get_variant(stored["variant"]["name"])
        protocol = Protocol.from_dict(stored["protocol"])
        # their time's default replay was the port's: the config they ran with says so in full
        overrides = {**REPLAY_DEFAULTS[stored.get("replay_defaults", "port")], **stored["overrides"]}
        settings = resolve_settings(variant, overrides)
        config = make_config(variant, stored["seed"], protocol, settings)
        statuses[path] = status = run_dir.status(config)
        if "replay_defaults" not in stored and not stored["overrides"].get("replay_buffer_kwargs"):
            today = make_config(variant, stored["seed"], protocol, resolve_settings(variant, stored["overrides"]))
            with pytest.raises(ValueError, match="other settings"):  # never continued with today's replay
                run_dir.status(today)
        if run_dir.is_done:
            assert status == "done", path
            done_phases = [phase.index for phase in protocol if variant.runs_phase(phase.index)]
            assert list(run_dir.phase_models()) == done_phases, path
            assert run_dir.final_model.exists()
            out = path.parents[1]
            result = run_experiment(variant, stored["seed"], out, protocol=protocol, overrides=overrides)
            assert result.status == "skipped" and result.episodes == run_dir.read_done()["episodes"]
        else:
            assert status == "resume", path
    assert "done" in statuses.values() and any(old_format)
    first_done = next(path for path, status in statuses.items() if status == "done")
    model = ReMASTER.load(RunDir(first_done).phase_model(min(RunDir(first_done).phase_models())))
    assert model.num_timesteps > 0
    assert {path: listing(path) for path in runs} == before


def test_stop_when_stops_the_run_resumably_and_sees_the_phase_so_far(tmp_path, uninterrupted):
    reference, log = uninterrupted
    seen = []

    def after_four_in_phase_1(phase, success):
        seen.append((phase.index, len(success)))
        return phase.index == 1 and len(success) == 4

    first = run_experiment(
        "remaster", 0, tmp_path, protocol=PROTOCOL, overrides=TINY, stop_when=after_four_in_phase_1
    )
    assert first.status == "stopped"
    assert seen[:4] == [(1, 1), (1, 2), (1, 3), (1, 4)]
    state = Checkpoints(RunDir(first.run_dir).checkpoint_dir).latest()
    assert state is not None and state.collection and state.phase_episodes >= 4
    # Resumed, the condition is shown the whole phase so far, not only the episodes after the resume
    seen.clear()
    second = run_experiment(
        "remaster", 0, tmp_path, protocol=PROTOCOL, overrides=TINY, stop_when=lambda phase, success: seen.append(
            (phase.index, len(success))
        )
    )
    assert second.status == "finished"
    assert seen[0] == (1, state.phase_episodes + 1)
    assert _rows(second.run_dir) == _rows(reference.run_dir)
