"""The consecutive relearning experiment: protocol, variants, resumable runs, sweeps and plots (tiny settings)."""

import copy
import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from remaster_lab.experiments.cli import main as cli_main
from remaster_lab.experiments.overrides import parse_override, resolve_settings
from remaster_lab.experiments.plotting import plot_results
from remaster_lab.experiments.protocol import PAPER_PROTOCOL, make_protocol, parse_seeds
from remaster_lab.experiments.run_dir import CSV_COLUMNS, RunDir, read_episode_log
from remaster_lab.experiments.runner import run_experiment
from remaster_lab.experiments.sweep import run_sweep
from remaster_lab.experiments.variants import VARIANTS, get_variant
from sb3_remaster.remaster import ReMASTER

# the MTSRNN's: W_yu, W11, b_u1 and the low level's heads
LOW_LEVEL_FROZEN_PARAMETERS = (
    "core.input_weight",
    "core.recurrent_weights.0",
    "core.biases.0",
    "action_head.weight",
    "action_head.bias",
    "value_heads.0.weight",
    "value_heads.0.bias",
)

#: Small networks, buffer and episodes, so that a whole protocol takes a second or two.
TINY = {
    "policy.level_sizes": [8, 4],
    "lstm:policy.level_sizes": [8],
    "buffer_size": 3000,
    "learning_starts": 24,
    "batch_size": 4,
    "sequence_length": 8,
    "env.max_episode_steps": 24,
}
TINY_PROTOCOL = make_protocol([3, 3, 3], decay_episodes=[30, 10, 10])


def amplitude(phase_episode, decay_episodes):
    return 0.75 * math.exp(-phase_episode / decay_episodes) + 0.1


def snapshot(model):
    params = {name: p.detach().clone() for name, p in model.policy.named_parameters()}
    optimisers = [
        copy.deepcopy(opt.state_dict())
        for opt in (model.policy.critic_optimizer, model.policy.actor_optimizer)
    ]
    return params, optimisers


def same_state(a, b):
    if isinstance(a, th.Tensor):
        return isinstance(b, th.Tensor) and th.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    return a == b


# ----- variants, protocol, arguments ---------------------------------------------------------------
def test_variant_registry():
    expected = {
        "remaster",
        "remaster-det",
        "remaster-single-v",
        "lstm",
        "remaster-high-det",
        "remaster-low-det",
        "remaster-lf",
        "control",
        "swap-gamma",
        "swap-tau",
        "medium",
    }
    assert expected <= set(VARIANTS)
    for variant in VARIANTS.values():
        assert variant.paper and variant.description and variant.label
    assert get_variant("remaster-det").policy_kwargs["noise_std"] == 0.0
    assert get_variant("remaster-single-v").model_kwargs["single_value"] is True
    assert get_variant("lstm").policy_kwargs["rnn_type"] == "lstm"
    assert get_variant("remaster-high-det").policy_kwargs["noise_std"] == (0.2, 0.0)
    assert get_variant("remaster-low-det").policy_kwargs["noise_std"] == (0.0, 0.2)
    assert get_variant("swap-gamma").model_kwargs["gamma"] == (0.98, 0.92)
    assert get_variant("swap-tau").policy_kwargs["timescales"] == (8.0, 2.0)
    assert get_variant("swap-tau").model_kwargs["gamma"] == (0.92, 0.98)
    assert get_variant("medium").policy_kwargs["timescales"] == (4.0, 4.0)
    assert get_variant("medium").model_kwargs["gamma"] == (0.96, 0.96)
    assert get_variant("remaster-lf").hooks == ((3, "freeze_low_level"),)
    assert get_variant("control").phases == (3,)
    with pytest.raises(TypeError):
        get_variant("remaster-det").policy_kwargs["noise_std"] = 0.1  # type: ignore[index]
    with pytest.raises(ValueError, match="unknown variant"):
        get_variant("remaster-typo")


def test_paper_protocol_and_parsing():
    assert [(p.sequence, p.episodes, p.decay_episodes) for p in PAPER_PROTOCOL] == [
        ("RGB", 12000, 3000.0),
        ("GBR", 3000, 750.0),
        ("BGR", 3000, 750.0),
    ]
    assert parse_seeds("0-3,7,2") == [0, 1, 2, 3, 7]
    assert parse_override("policy.level_sizes=[20, 10]") == ("policy.level_sizes", [20, 10])
    assert parse_override("rho_max=inf") == ("rho_max", math.inf)
    assert parse_override("env.render_mode=rgb_array") == ("env.render_mode", "rgb_array")
    with pytest.raises(ValueError):
        make_protocol([10, 5], sequences=["RGB"])
    with pytest.raises(ValueError):
        make_protocol([10], sequences=["RGX"])
    with pytest.raises(ValueError):
        parse_seeds("3-1")


def test_overrides_resolve_and_reject():
    settings = resolve_settings(get_variant("lstm"), TINY)
    assert settings.policy_kwargs == {"rnn_type": "lstm", "level_sizes": [8]}  # the scoped key wins
    assert settings.env_kwargs == {"max_episode_steps": 24}
    assert settings.model_kwargs["buffer_size"] == 3000
    assert resolve_settings(get_variant("remaster"), TINY).policy_kwargs == {"level_sizes": [8, 4]}
    for bad in (
        {"action_noise_decay": 0.1},
        {"seed": 3},
        {"no_such_arg": 1},
        {"policy.nope": 1},
        {"env.sequence": "R"},
        {"typo:buffer_size": 1},
    ):
        with pytest.raises(ValueError):
            resolve_settings(get_variant("remaster"), bad)


def test_plans_that_do_not_fit_are_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="phase 3"):
        run_experiment("remaster-lf", 0, tmp_path, protocol=make_protocol([3, 3]), overrides=TINY)
    lstm = {**TINY, "policy.rnn_type": "lstm", "policy.level_sizes": [8]}
    with pytest.raises(ValueError, match="LSTM"):
        run_experiment("remaster-lf", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=lstm)
    with pytest.raises(ValueError, match="runs phases"):
        run_sweep(["control"], [0], tmp_path, protocol=make_protocol([3, 3]), show_progress=False)
    assert not any(tmp_path.iterdir())


# ----- the protocol's phase changes ----------------------------------------------------------------
class _StepRecorder(BaseCallback):
    def __init__(self, log):
        super().__init__()
        self.log = log

    def _on_step(self):
        self.log.append((self.model.num_timesteps - self.model._warmup_start_timestep, self.model._n_updates))
        return True


def test_phase_changes_reset_buffer_and_schedules_keep_weights(tmp_path):
    events, steps = {}, {}

    def on_phase(event, model, phase):
        if event == "phase_end":
            events[("end", phase.index)] = snapshot(model)
            return
        events[("start", phase.index)] = snapshot(model)
        buffer = model.replay_buffer
        assert buffer.pos == 0 and not buffer.full
        assert model.schedule_episode == 0
        assert model.action_noise_amplitude == pytest.approx(0.85)
        assert model.neuronal_noise_multiplier == 1.0
        assert (
            model.action_noise_decay == model.neuronal_noise_decay == pytest.approx(1 / phase.decay_episodes)
        )
        assert model._warmup_start_timestep == model.num_timesteps
        assert model.env.get_attr("sequence")[0] == phase.sequence
        # SB3's rollout/success_rate etc. describe this phase only
        assert not model.ep_success_buffer and not model.ep_info_buffer
        steps[phase.index] = [(0, model._n_updates)]

    result = run_experiment(
        "remaster",
        0,
        tmp_path,
        protocol=TINY_PROTOCOL,
        overrides=TINY,
        phase_callback=on_phase,
        callbacks=lambda model, phase: [_StepRecorder(steps[phase.index])],
    )
    assert result.status == "finished"
    for phase in (2, 3):
        (end_params, end_opts), (start_params, start_opts) = (
            events[("end", phase - 1)],
            events[("start", phase)],
        )
        assert same_state(end_params, start_params)  # weights carried over
        assert same_state(end_opts, start_opts)  # optimiser state (RMSProp statistics) carried over
        assert end_opts[0]["state"]  # ... and it is not empty
    # The warm-up repeats in every phase: no update in its first `learning_starts` steps, updates after
    for _phase, log in steps.items():
        updates_at_start = log[0][1]
        assert all(n == updates_at_start for t, n in log if t <= TINY["learning_starts"])
        assert log[-1][1] > updates_at_start
    log = read_episode_log(result.run_dir / "episodes.csv")
    assert len(log["phase"]) == 9
    assert list(log["phase"]) == [1] * 3 + [2] * 3 + [3] * 3
    assert list(log["phase_episode"]) == [0, 1, 2] * 3
    assert list(log["episode"]) == list(range(9))
    for phase, episode, noise in zip(log["phase"], log["phase_episode"], log["action_noise"]):
        decay = TINY_PROTOCOL.phase(int(phase)).decay_episodes
        assert noise == pytest.approx(amplitude(episode, decay), rel=1e-5)
    assert np.all(log["neuronal_noise_low"][log["phase_episode"] == 0] == 0.2)
    assert (result.run_dir / "done.json").exists() and not (result.run_dir / "checkpoint").exists()
    assert list(RunDir(result.run_dir).phase_models()) == [1, 2, 3]
    assert any((result.run_dir / "tb").iterdir())
    # A finished run is skipped
    assert run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY).status == "skipped"
    # ... and a restart with other settings is refused
    with pytest.raises(ValueError, match="other settings"):
        run_experiment("remaster", 0, tmp_path, protocol=make_protocol([3, 3, 4]), overrides=TINY)


def test_lf_freezes_low_level_bit_identically_through_phase3(tmp_path):
    snaps = {}

    def on_phase(event, model, phase):
        snaps[(event, phase.index)] = snapshot(model)[0]
        snaps[(event, phase.index, "updates")] = model._n_updates
        if event == "phase_start" and phase.index == 3:
            trainable = {name for name, p in model.policy.named_parameters() if p.requires_grad}
            assert trainable.isdisjoint(LOW_LEVEL_FROZEN_PARAMETERS)

    run_experiment(
        "remaster-lf", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY, phase_callback=on_phase
    )
    assert snaps[("phase_end", 3, "updates")] > snaps[("phase_start", 3, "updates")]
    start, end = snaps[("phase_start", 3)], snaps[("phase_end", 3)]
    for name in start:
        if name in LOW_LEVEL_FROZEN_PARAMETERS:
            assert th.equal(start[name], end[name]), name
            assert not th.equal(snaps[("phase_start", 2)][name], snaps[("phase_end", 2)][name]), (
                name
            )  # learns in 2
        else:
            assert not th.equal(start[name], end[name]), name
    # W12 (low -> high) and W21 (high -> low) keep learning, as the spec lists
    assert {"core.bottom_up_weights.0", "core.top_down_weights.0"} <= set(start) - set(
        LOW_LEVEL_FROZEN_PARAMETERS
    )


def test_lf_freeze_survives_a_signal_and_resume(tmp_path):
    class StopInPhase3(BaseCallback):
        def _on_step(self):
            if self.model.schedule_episode == 1 and self.locals["dones"][0]:
                os.kill(os.getpid(), signal.SIGTERM)  # handled: checkpoint at the episode end, then stop
            return True

    protocol = make_protocol([3, 3, 4], decay_episodes=[30, 10, 10])
    first = run_experiment(
        "remaster-lf",
        1,
        tmp_path,
        protocol=protocol,
        overrides=TINY,
        checkpoint_minutes=60,
        handle_signals=True,
        callbacks=lambda model, phase: [StopInPhase3()] if phase.index == 3 else [],
    )
    assert first.status == "interrupted" and first.episodes == 3 + 3 + 2
    state = json.loads((first.run_dir / "checkpoint" / "state.json").read_text())
    assert (state["phase"], state["phase_episodes"], state["buffer"]) == (3, 2, True)
    frozen_seen = []

    def on_phase(event, model, phase):
        if phase.index == 3:
            frozen_seen.append({n: p.detach().clone() for n, p in model.policy.named_parameters()})

    second = run_experiment(
        "remaster-lf", 1, tmp_path, protocol=protocol, overrides=TINY, phase_callback=on_phase
    )
    assert second.status == "finished"
    from sb3_remaster import ReMASTER

    phase2 = dict(ReMASTER.load(RunDir(first.run_dir).phase_model(2)).policy.named_parameters())
    final = dict(ReMASTER.load(RunDir(first.run_dir).final_model).policy.named_parameters())
    for name in LOW_LEVEL_FROZEN_PARAMETERS:
        assert th.equal(phase2[name], final[name]), name
    assert not th.equal(phase2["core.top_down_weights.0"], final["core.top_down_weights.0"])
    log = read_episode_log(first.run_dir / "episodes.csv")
    assert list(log["phase_episode"][log["phase"] == 3]) == [0, 1, 2, 3]


def test_control_runs_phase3_only_from_fresh_weights(tmp_path):
    result = run_experiment("control", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY)
    log = read_episode_log(result.run_dir / "episodes.csv")
    assert set(log["sequence"]) == {"BGR"} and set(log["phase"]) == {3} and len(log["phase"]) == 3
    assert log["action_noise"][1] == pytest.approx(amplitude(1, 10), rel=1e-5)  # the phase-3 decay
    assert list(RunDir(result.run_dir).phase_models()) == [3]


# ----- sweeps and plots ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    result = run_sweep(
        ["remaster", "remaster-det"],
        [0],
        out,
        protocol=TINY_PROTOCOL,
        overrides=TINY,
        workers=2,
        show_progress=False,
    )
    return out, result


def test_sweep_runs_jobs_through_the_process_pool(local_sweep):
    out, result = local_sweep
    assert sorted(result.finished) == ["remaster seed 0", "remaster-det seed 0"] and result.ok
    for variant in ("remaster", "remaster-det"):
        run_dir = out / variant / "seed_0"
        assert (run_dir / "done.json").exists()
        assert len(read_episode_log(run_dir / "episodes.csv")["phase"]) == 9
    again = run_sweep(
        ["remaster", "remaster-det"], [0], out, protocol=TINY_PROTOCOL, overrides=TINY, show_progress=False
    )
    assert sorted(again.skipped) == ["remaster seed 0", "remaster-det seed 0"] and not again.finished


def test_det_has_zero_neuronal_noise(local_sweep):
    out, _ = local_sweep
    det = read_episode_log(out / "remaster-det" / "seed_0" / "episodes.csv")
    assert np.all(det["neuronal_noise_low"] == 0) and np.all(det["neuronal_noise_high"] == 0)
    full = read_episode_log(out / "remaster" / "seed_0" / "episodes.csv")
    assert np.all(full["neuronal_noise_low"] > 0) and np.all(full["neuronal_noise_high"] > 0)
    from sb3_remaster import ReMASTER

    model = ReMASTER.load(RunDir.of(out, "remaster-det", 0).final_model)
    assert model.policy.core.noise_std == (0.0, 0.0)


def test_plot_draws_the_sweep(local_sweep, capsys):
    out, _ = local_sweep
    written = plot_results(out, window=2, last=2)
    for kind in ("png", "pdf", "table_png", "table_pdf", "table_md", "table_csv"):
        assert written[kind].exists() and written[kind].stat().st_size > 0, kind
    table = written["table_md"].read_text()
    assert "ReMASTER" in table and "ReMASTER-det." in table and "(1)" in table
    assert cli_main(["plot", str(out), "--window", "2", "--output", str(out / "cli" / "fig")]) == 0
    assert (out / "cli" / "fig.png").exists() and (out / "cli" / "fig.pdf").exists()
    assert "phase 3" in capsys.readouterr().out


def test_sweep_through_a_local_ray_instance(tmp_path):
    pytest.importorskip("ray")
    result = run_sweep(
        ["remaster", "lstm"],
        [0],
        tmp_path,
        protocol=TINY_PROTOCOL,
        overrides=TINY,
        backend="ray",
        workers=2,
        show_progress=False,
    )
    assert sorted(result.finished) == ["lstm seed 0", "remaster seed 0"] and result.ok
    assert (tmp_path / "lstm" / "seed_0" / "done.json").exists()
    written = plot_results(tmp_path, window=2)
    assert "LSTM" in written["table_md"].read_text()


# ----- resume after a kill ---------------------------------------------------------------------------
def _cli_run(out, extra=()):
    args = [
        sys.executable,
        "-m",
        "remaster_lab.experiments",
        "run",
        "--variant",
        "remaster",
        "--seed",
        "3",
        "--out",
        str(out),
        "--episodes",
        "2,30,2",
        "--decay-episodes",
        "30,10,10",
        "--checkpoint-minutes",
        "0",
        "--no-progress",
        *extra,
    ]
    for key, value in TINY.items():
        args += ["--set", f"{key}={json.dumps(value)}"]
    return args


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_run_killed_mid_phase_resumes_without_repeating(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run_dir = tmp_path / "remaster" / "seed_3"
    process = subprocess.Popen(_cli_run(tmp_path), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    state_path = run_dir / "checkpoint" / "state.json"
    deadline = time.monotonic() + 600  # against a hang only: a loaded machine can take minutes
    try:
        while True:
            assert process.poll() is None, process.stdout.read().decode()  # still running
            assert time.monotonic() < deadline, "no phase-2 checkpoint in time"
            state = json.loads(state_path.read_text()) if state_path.exists() else None
            if state and state["phase"] == 2 and state["phase_started"] and state["phase_episodes"] >= 3:
                break
            time.sleep(0.01)
        process.kill()  # SIGKILL: no chance to clean up
        process.wait()
    finally:
        if process.poll() is None:
            process.kill()
    assert not (run_dir / "done.json").exists()
    before = read_episode_log(run_dir / "episodes.csv")
    phase1_lines = [
        line for line in (run_dir / "episodes.csv").read_text().splitlines() if line.startswith("1,")
    ]
    phase1_model = _sha(RunDir(run_dir).phase_model(1))
    assert 3 <= np.sum(before["phase"] == 2) < 30

    finished = subprocess.run(_cli_run(tmp_path), env=env, capture_output=True, text=True, timeout=600)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    assert "finished" in finished.stdout
    log = read_episode_log(run_dir / "episodes.csv")
    assert list(log["episode"]) == list(range(34))  # nothing repeated, nothing missing
    for phase, budget in ((1, 2), (2, 30), (3, 2)):
        assert list(log["phase_episode"][log["phase"] == phase]) == list(range(budget))
    # The finished part was not run again
    assert [
        line for line in (run_dir / "episodes.csv").read_text().splitlines() if line.startswith("1,")
    ] == phase1_lines
    assert _sha(RunDir(run_dir).phase_model(1)) == phase1_model
    # The schedules and the step count continue from the checkpoint
    for phase, episode, noise in zip(log["phase"], log["phase_episode"], log["action_noise"]):
        assert noise == pytest.approx(amplitude(episode, {1: 30, 2: 10, 3: 10}[int(phase)]), rel=1e-5)
    same_phase = log["phase"][1:] == log["phase"][:-1]
    assert np.all(np.diff(log["timesteps"])[same_phase] == log["steps"][1:][same_phase])
    assert list(CSV_COLUMNS) == (run_dir / "episodes.csv").read_text().splitlines()[0].split(",")

    again = subprocess.run(_cli_run(tmp_path), env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "skipped" in again.stdout
    # ... and it is the same run as one never killed (wall_time aside)
    other = tmp_path / "uninterrupted"
    whole = subprocess.run(_cli_run(other), env=env, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stdout + whole.stderr

    def rows(path):
        return [
            line.rsplit(",", 1)[0]
            for line in (path / "remaster" / "seed_3" / "episodes.csv").read_text().splitlines()
        ]

    assert rows(tmp_path) == rows(other)


def test_a_finished_first_phase_extends_into_the_full_protocol(tmp_path):
    phase1_only = make_protocol([3], sequences=["RGB"], decay_episodes=[30])
    first = run_experiment("remaster", 0, tmp_path, protocol=phase1_only, overrides=TINY)
    assert first.status == "finished"
    run_dir = first.run_dir
    phase1_lines = (run_dir / "episodes.csv").read_text().splitlines()
    phase1_params, phase1_optimisers = snapshot(ReMASTER.load(RunDir(run_dir).phase_model(1)))
    starts = {}

    def on_phase(event, model, phase):
        if event == "phase_start":
            starts[phase.index] = (snapshot(model), model.num_timesteps, model.replay_buffer.size())

    extended = run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY, phase_callback=on_phase)
    assert extended.status == "finished"
    assert list(starts) == [2, 3]  # phase 1 was not run again
    (params, optimisers), timesteps, buffer_size = starts[2]
    assert same_state(params, phase1_params) and same_state(optimisers, phase1_optimisers)
    assert buffer_size == 0 and timesteps == int(read_episode_log(run_dir / "episodes.csv")["timesteps"][2])
    lines = (run_dir / "episodes.csv").read_text().splitlines()
    assert lines[: len(phase1_lines)] == phase1_lines and len(lines) == 1 + 9
    config = json.loads((run_dir / "config.json").read_text())
    assert len(config["protocol"]["phases"]) == 3 and len(config["extended_from"][0]["protocol"]["phases"]) == 1
    assert (run_dir / "done.json").exists() and not (run_dir / "checkpoint").exists()
    assert run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY).status == "skipped"
    # Fewer phases than the run has, or other phases, are still refused
    with pytest.raises(ValueError, match="other settings"):
        run_experiment("remaster", 0, tmp_path, protocol=phase1_only, overrides=TINY)


PHASE1_ONLY = make_protocol([3], sequences=["RGB"], decay_episodes=[30])


def _finished_phase1(tmp_path):
    result = run_experiment("remaster", 0, tmp_path, protocol=PHASE1_ONLY, overrides=TINY)
    assert result.status == "finished"
    return result.run_dir


@pytest.mark.parametrize("killed_before", ["config.json", "done.json removal"])
def test_an_extension_killed_half_way_completes_on_rerun(tmp_path, monkeypatch, killed_before):
    import remaster_lab.experiments.run_dir as run_dir_module

    run_dir = _finished_phase1(tmp_path)

    class Killed(Exception):
        pass

    with monkeypatch.context() as patch:
        if killed_before == "config.json":
            real_write = run_dir_module.write_json_atomic

            def write(path, data):
                if path.name == "config.json":
                    raise Killed
                real_write(path, data)

            patch.setattr(run_dir_module, "write_json_atomic", write)
        else:
            real_unlink = Path.unlink

            def unlink(self, *args, **kwargs):
                if self.name == "done.json":
                    raise Killed
                real_unlink(self, *args, **kwargs)

            patch.setattr(Path, "unlink", unlink)
        with pytest.raises(Killed):
            run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY)
    assert (run_dir / "done.json").exists() and (run_dir / "checkpoint" / "state.json").exists()
    if killed_before == "config.json":  # nothing changed yet for the short protocol
        assert run_experiment("remaster", 0, tmp_path, protocol=PHASE1_ONLY, overrides=TINY).status == "skipped"
    else:  # the run is already the long one
        with pytest.raises(ValueError, match="other settings"):
            run_experiment("remaster", 0, tmp_path, protocol=PHASE1_ONLY, overrides=TINY)
    assert run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY).status == "finished"
    log = read_episode_log(run_dir / "episodes.csv")
    assert list(log["phase"]) == [1] * 3 + [2] * 3 + [3] * 3
    config = json.loads((run_dir / "config.json").read_text())
    assert len(config["extended_from"]) == 1 and config["extended_from"][0]["done"]["episodes"] == 3


def test_a_sweep_extends_finished_runs_and_control_runs_cannot_be_extended(tmp_path):
    run_dir = _finished_phase1(tmp_path)
    result = run_sweep(
        ["remaster"], [0], tmp_path, protocol=TINY_PROTOCOL, overrides=TINY, workers=1, show_progress=False
    )
    assert result.finished == ["remaster seed 0"], result
    assert len(read_episode_log(run_dir / "episodes.csv")["phase"]) == 9
    control = make_protocol([3, 3, 3], decay_episodes=[30, 10, 10])
    assert run_experiment("control", 0, tmp_path, protocol=control, overrides=TINY).status == "finished"
    longer = make_protocol([3, 3, 3, 3], sequences=["RGB", "GBR", "BGR", "RGB"], decay_episodes=[30, 10, 10, 10])
    with pytest.raises(ValueError, match="only runs of every phase can be extended"):
        run_experiment("control", 0, tmp_path, protocol=longer, overrides=TINY)
    assert json.loads((tmp_path / "control" / "seed_0" / "progress.json").read_text())["status"] == "done"


def test_a_checkpoint_folder_left_by_a_kill_does_not_block_the_next(tmp_path):
    from remaster_lab.experiments.checkpoint import Checkpoints, CheckpointState

    run_dir = _finished_phase1(tmp_path)
    model = ReMASTER.load(RunDir(run_dir).phase_model(1))
    root = tmp_path / "ckpts"
    (root / "ckpt-000001").mkdir(parents=True)  # renamed into place, then killed before state.json
    (root / "ckpt-000001" / "model.zip").write_text("partial")
    state = Checkpoints(root).save(model, CheckpointState(1, False, 0, 3, model.num_timesteps), with_buffer=False)
    assert state.dir == "ckpt-000001" and ReMASTER.load(root / "ckpt-000001" / "model.zip") is not None
    assert Checkpoints(root).latest() == state


class _CrashIn(BaseCallback):
    """Raises once the given phase has logged ``after`` episodes (a run dying mid-phase)."""

    def __init__(self, phase, target_phase, after):
        super().__init__()
        self.active = phase.index == target_phase
        self.after = after

    def _on_step(self):
        if self.active and self.model.schedule_episode >= self.after:
            raise RuntimeError("crash")
        return True


@pytest.mark.parametrize("crash_phase", [1, 2])
def test_a_run_without_its_checkpoint_restarts_after_its_last_finished_phase(tmp_path, crash_phase):
    """A clone of a run in progress has no checkpoint/ (not kept in git): the run restarts at the
    phase after its last finished one, keeping that phase's episodes, or (none finished) starts
    over with its log kept aside."""
    import shutil

    def crash(model, phase):
        return [_CrashIn(phase, crash_phase, 2)]

    with pytest.raises(RuntimeError, match="crash"):
        run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY, callbacks=crash)
    run_dir = tmp_path / "remaster" / "seed_0"
    before = read_episode_log(run_dir / "episodes.csv")
    assert np.sum(before["phase"] == crash_phase) == 2
    shutil.rmtree(run_dir / "checkpoint", ignore_errors=True)  # phase 1 crashed before any checkpoint
    if crash_phase == 1:
        with pytest.warns(UserWarning, match="starting over"):
            result = run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY)
        kept = list(run_dir.glob("episodes.csv.abandoned-*"))
        assert len(kept) == 1 and len(read_episode_log(kept[0])["phase"]) == 2
    else:
        phase1_lines = [line for line in (run_dir / "episodes.csv").read_text().splitlines() if line.startswith("1,")]
        result = run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY)
        assert [
            line for line in (run_dir / "episodes.csv").read_text().splitlines() if line.startswith("1,")
        ] == phase1_lines
    assert result.status == "finished"
    log = read_episode_log(run_dir / "episodes.csv")
    assert list(log["phase"]) == [1] * 3 + [2] * 3 + [3] * 3 and list(log["episode"]) == list(range(9))


def test_a_run_whose_episode_log_is_gone_is_refused_not_started_over(tmp_path):
    """A run directory with its progress but not its episodes.csv (and no checkpoint): the logged
    episodes exist elsewhere or are lost, and a start-over would hide that."""
    import shutil

    stopped = run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY, stop_at_timesteps=150)
    assert stopped.status == "interrupted" and stopped.episodes == 6
    run_dir = tmp_path / "remaster" / "seed_0"
    shutil.rmtree(run_dir / "checkpoint")
    (run_dir / "episodes.csv").unlink()
    with pytest.raises(FileNotFoundError, match=r"episodes.csv is missing, but progress.json records 6 logged"):
        run_experiment("remaster", 0, tmp_path, protocol=TINY_PROTOCOL, overrides=TINY)
    assert not (run_dir / "episodes.csv").exists() and not list(run_dir.glob("episodes.csv.abandoned-*"))


def test_training_scalars_of_a_resumed_run(tmp_path):
    """A resume repeats the steps after its checkpoint: the later session's values replace them, for
    every tag from the first step the session logged anything at."""
    from torch.utils.tensorboard import SummaryWriter

    from remaster_lab.reporting.runs import load_training_scalars

    sessions = (
        {"train/actor_loss": (0, 10, 20, 30), "rollout/success_rate": (0, 10, 20, 30), "train/rho_mean": (10, 20, 30)},
        # the resumed session dumps the success rate before its first update, and no rho
        {"train/actor_loss": (30, 40), "rollout/success_rate": (20, 30, 40)},
    )
    for session, tags in enumerate(sessions):
        writer = SummaryWriter(str(tmp_path / "tb"), filename_suffix=f".{session}")
        for tag, steps in tags.items():
            for step in steps:
                writer.add_scalar(tag, float(session), step, walltime=100.0 * (session + 1) + step)
        writer.close()
    scalars = load_training_scalars(tmp_path, ["train/actor_loss", "train/rho_mean", "rollout/success_rate", "train/x"])
    assert sorted(scalars) == ["rollout/success_rate", "train/actor_loss", "train/rho_mean"]
    as_lists = {tag: (steps.tolist(), values.tolist()) for tag, (steps, values) in scalars.items()}
    assert as_lists["train/actor_loss"] == ([0, 10, 30, 40], [0.0, 0.0, 1.0, 1.0])
    assert as_lists["rollout/success_rate"] == ([0, 10, 20, 30, 40], [0.0, 0.0, 1.0, 1.0, 1.0])
    assert as_lists["train/rho_mean"] == ([10], [0.0])
    # asking for one tag alone merges it the same way
    assert load_training_scalars(tmp_path, ["train/actor_loss"])["train/actor_loss"][0].tolist() == [0, 10, 30, 40]
    assert load_training_scalars(tmp_path / "no_run", ["train/actor_loss"]) == {}


# ----- the documented commands under their names -----------------------------------------------------
@pytest.mark.parametrize(
    "command, expected",
    [
        (["remaster_lab.experiments", "variants"], "remaster-det"),
        (["remaster_lab.experiments.reliability", "arms"], "original_replay"),
        (["remaster_lab.experiments.replay_study", "arms"], "port_replay"),
        (["remaster_lab.analysis", "--help"], "consistency"),
    ],
)
def test_the_labs_documented_commands_run_under_their_names(tmp_path, command, expected):
    """``python -m remaster_lab...`` from any folder, as the README and docs/ give them."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)
    result = subprocess.run(
        [sys.executable, "-m", *command], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert expected in result.stdout
