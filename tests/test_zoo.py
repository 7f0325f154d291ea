"""ReMASTER in rl_zoo3 (sb3_remaster.zoo) and the noise schedules in env steps or of the progress."""

import inspect
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_remaster import ReMASTER
from sb3_remaster.zoo import DEFAULT_CONF_FILE

# Small and fast; no updates unless a test asks for them
SMALL = dict(learning_starts=10_000, buffer_size=2000, sequence_length=8, batch_size=4)
TINY_CORE = dict(level_sizes=(8, 4))
REPO = Path(__file__).resolve().parents[1]
# The untuned ReMASTER defaults in the sampler's terms (noise e-folding in env steps)
WARM_START = {
    "action_noise_floor": 0.1, "learning_rate": 3e-4, "actor_learning_rate": 1e-4, "sequence_length": 25,
    "batch_size": 16, "rho_max": 16.0, "train_freq": 2, "discount_k": 0.16, "action_noise_scale": 0.75,
    "noise_efold_steps": 250_000.0, "timescales": "2,8", "noise_std": 0.2,
}  # fmt: skip


def small_model(env="Pendulum-v1", **kwargs):
    params = {**SMALL, **kwargs}
    return ReMASTER("MtsrnnPolicy", env, policy_kwargs=TINY_CORE, seed=0, **params)


class RecordNoise(BaseCallback):
    """Per step: the env steps before its action, and the amplitude and multiplier it was drawn with."""

    def __init__(self):
        super().__init__()
        self.rows = []

    def _on_step(self) -> bool:
        model = self.model
        self.rows.append(
            (model.num_timesteps - model.n_envs, model.policy.action_std, model.policy.core.noise_multiplier)
        )
        return True


# ----- schedules --------------------------------------------------------------------------------
def test_default_schedule_is_per_episode_as_the_paper():
    model = small_model()
    assert model.noise_schedule_unit == "episode"
    model._episode_num, model.num_timesteps = 600, 123_456
    assert model.schedule_count == model.schedule_episode == 600
    assert model.action_noise_amplitude == 0.75 * math.exp(-(1.0 / 3000) * 600) + 0.1
    assert model.neuronal_noise_multiplier == math.exp(-(1.0 / 3000) * 600)
    model.num_timesteps = 999_999  # steps do not count
    assert model.action_noise_amplitude == 0.75 * math.exp(-(1.0 / 3000) * 600) + 0.1
    # In a run: constant within an episode, one decay step per finished episode
    model = small_model(action_noise_decay=0.1, neuronal_noise_decay=0.2)
    recorder = RecordNoise()
    model.learn(total_timesteps=400, callback=recorder)  # two Pendulum episodes of 200 steps
    for step, amplitude, multiplier in recorder.rows:
        episode = step // 200
        assert amplitude == 0.75 * math.exp(-0.1 * episode) + 0.1
        assert multiplier == math.exp(-0.2 * episode)


def test_step_unit_gives_the_amplitude_after_n_steps():
    decay, n = 0.01, 150
    model = small_model(noise_schedule_unit="step", action_noise_decay=decay, neuronal_noise_decay=2 * decay)
    recorder = RecordNoise()
    model.learn(total_timesteps=n, callback=recorder)
    assert model.schedule_step == n
    assert [row[0] for row in recorder.rows] == list(range(n))
    for step, amplitude, multiplier in recorder.rows:  # the noise each action was drawn with
        assert amplitude == pytest.approx(0.75 * math.exp(-decay * step) + 0.1, rel=1e-12)
        assert multiplier == pytest.approx(math.exp(-2 * decay * step), rel=1e-12)
    assert model.action_noise_amplitude == pytest.approx(0.75 * math.exp(-decay * n) + 0.1, rel=1e-12)
    # restart_schedules counts again from its step
    model.restart_schedules()
    assert model.schedule_step == 0 and model.action_noise_amplitude == pytest.approx(0.85)
    model.learn(total_timesteps=20, reset_num_timesteps=False)
    assert model.schedule_step == 20
    assert model.action_noise_amplitude == pytest.approx(0.75 * math.exp(-decay * 20) + 0.1, rel=1e-12)


def test_step_unit_counts_steps_of_all_envs():
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = small_model(env=env, noise_schedule_unit="step", action_noise_decay=0.01)
    model.learn(total_timesteps=100)
    assert model.num_timesteps == model.schedule_step == 100
    assert model.action_noise_amplitude == pytest.approx(0.75 * math.exp(-1.0) + 0.1, rel=1e-12)


def test_schedules_of_the_remaining_progress():
    total = 120
    model = small_model(action_noise_decay=lambda p: p, neuronal_noise_decay=lambda p: p**2)
    assert model.action_noise_amplitude == pytest.approx(0.85) and model.neuronal_noise_multiplier == 1.0

    class Recorder(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rows = []

        def _on_step(self) -> bool:
            # The action of step k was drawn at progress_remaining 1 - k / total
            step = self.model.num_timesteps - 1
            self.rows.append(
                (1.0 - step / total, self.model.policy.action_std, self.model.policy.core.noise_multiplier)
            )
            return True

    recorder = Recorder()
    model.learn(total_timesteps=total, callback=recorder)
    assert len(recorder.rows) == total
    for progress, amplitude, multiplier in recorder.rows:
        assert amplitude == pytest.approx(0.75 * progress + 0.1, rel=1e-9)
        assert multiplier == pytest.approx(progress**2, rel=1e-9)
    assert model.action_noise_amplitude == pytest.approx(0.1)  # progress 0 at the end: the floor
    # The unit does not matter to a schedule of the progress; a mix of both kinds works
    mixed = small_model(
        noise_schedule_unit="step", action_noise_decay=lambda p: 0.5, neuronal_noise_decay=0.01
    )
    mixed.learn(total_timesteps=50)
    assert mixed.action_noise_amplitude == pytest.approx(0.75 * 0.5 + 0.1)
    assert mixed.neuronal_noise_multiplier == pytest.approx(math.exp(-0.5))


def test_schedule_arguments_survive_save_and_load(tmp_path):
    model = small_model(
        noise_schedule_unit="step", action_noise_decay=0.01, neuronal_noise_decay=lambda p: p / 2
    )
    model.learn(total_timesteps=60)
    model.save(tmp_path / "model.zip")
    loaded = ReMASTER.load(tmp_path / "model.zip")
    assert loaded.noise_schedule_unit == "step"
    assert loaded.action_noise_amplitude == model.action_noise_amplitude
    assert loaded.neuronal_noise_multiplier == model.neuronal_noise_multiplier


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(noise_schedule_unit="steps"),
            r"noise_schedule_unit must be one of \('episode', 'step'\), got 'steps'",
        ),
        (dict(noise_schedule_unit=None), "noise_schedule_unit must be one of"),
        (dict(action_noise_decay=-0.1), "action_noise_decay must be a number >= 0 .* or a callable"),
        (dict(neuronal_noise_decay="lin_0.5"), "neuronal_noise_decay must be a number >= 0 .* or a callable"),
        (dict(action_noise_decay=float("nan")), "action_noise_decay must be a number >= 0"),
        (
            dict(action_noise_decay=lambda p: -1.0),
            "action_noise_decay, a schedule of progress_remaining, must",
        ),
        (
            dict(neuronal_noise_decay=lambda p: math.inf),
            "neuronal_noise_decay, a schedule of progress_remaining",
        ),
        (dict(action_noise_scale=True), "action_noise_scale must be a number >= 0"),
        (dict(action_noise_floor=-1.0), "action_noise_floor must be a number >= 0"),
    ],
)
def test_bad_schedule_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        small_model(**kwargs)


def test_bad_schedule_values_later():
    model = small_model(action_noise_decay=lambda p: 1.0 if p > 0.5 else float("nan"))
    with pytest.raises(ValueError, match=r"action_noise_decay, a schedule .* got nan at progress_remaining"):
        model.learn(total_timesteps=100)
    model = small_model()
    with pytest.raises(ValueError, match="noise_schedule_unit must be one of"):
        model.restart_schedules(noise_schedule_unit="episodes")


def test_vec_normalize_and_several_envs_on_a_zoo_env():
    pytest.importorskip("rl_zoo3")
    import rl_zoo3.import_envs  # noqa: F401  (registers the NoVel envs)

    env = VecNormalize(make_vec_env("PendulumNoVel-v1", n_envs=3, seed=0))
    # unsampled_newest=0: the default would hold back 200 + 8 rows per env, past this short run
    model = small_model(env=env, learning_starts=60, noise_schedule_unit="step", action_noise_decay=1e-3,
                        replay_buffer_kwargs=dict(unsampled_newest=0))
    model.learn(total_timesteps=240)
    assert model.num_timesteps == 240 and model._n_updates > 0
    assert model.replay_buffer.pos == 80
    # The buffer keeps the original observations: the masked angular velocity stays exactly 0
    stored = model.replay_buffer.observations[:80]
    assert np.all(stored[..., 2] == 0.0) and np.abs(stored[..., :2]).max() <= 1.0
    actions, state = model.predict(
        env.reset(), state=None, episode_start=np.ones(3, dtype=bool), deterministic=True
    )
    assert actions.shape == (3, 1) and state[0].shape[0] == 3


# ----- rl_zoo3 ------------------------------------------------------------------------------------
def test_register_remaster_is_idempotent():
    pytest.importorskip("rl_zoo3")
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
    from rl_zoo3.utils import ALGOS

    from sb3_remaster.zoo import convert_remaster_params, register_remaster, sample_remaster_params

    register_remaster()
    sizes = (len(ALGOS), len(HYPERPARAMS_SAMPLER), len(HYPERPARAMS_CONVERTER))
    register_remaster()
    assert (len(ALGOS), len(HYPERPARAMS_SAMPLER), len(HYPERPARAMS_CONVERTER)) == sizes
    assert ALGOS["remaster"] is ReMASTER
    assert HYPERPARAMS_SAMPLER["remaster"] is sample_remaster_params
    assert HYPERPARAMS_CONVERTER["remaster"] is convert_remaster_params
    # The modules of the zoo's scripts see the same dicts
    import rl_zoo3.enjoy
    import rl_zoo3.exp_manager

    assert rl_zoo3.exp_manager.ALGOS["remaster"] is ReMASTER and rl_zoo3.enjoy.ALGOS is ALGOS
    assert rl_zoo3.exp_manager.HYPERPARAMS_SAMPLER["remaster"] is sample_remaster_params


def test_sampler_gives_valid_remaster_arguments():
    optuna = pytest.importorskip("optuna")
    from sb3_remaster.zoo import TIMESCALE_CHOICES, convert_remaster_params, sample_remaster_params

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(3):
        trial = study.ask()
        params = sample_remaster_params(trial, n_actions=1, n_envs=1, additional_args={})
        assert params["noise_schedule_unit"] == "step"
        assert (
            params["action_noise_decay"]
            == params["neuronal_noise_decay"]
            == 1.0 / trial.params["noise_efold_steps"]
        )
        assert convert_remaster_params(trial.params) == params  # what --trial-id loads
        core = params.pop("policy_kwargs")
        assert core["timescales"] == TIMESCALE_CHOICES[trial.params["timescales"]]
        model = ReMASTER(
            "MtsrnnPolicy", "Pendulum-v1", policy_kwargs={**TINY_CORE, **core}, buffer_size=1000, **params
        )
        assert model.batch_size == params["batch_size"]
        assert tuple(model.policy.timescales) == core["timescales"]
    with pytest.raises(ValueError, match="timescales must be one of"):
        convert_remaster_params({"timescales": "3,9"})


def hyperparams_entries():
    import yaml  # with rl_zoo3, in the test extra

    return yaml.safe_load(DEFAULT_CONF_FILE.read_text())


# Keys of remaster.yml (sb3_remaster/zoo) that rl_zoo3 takes out before it builds the model
# (ExperimentManager._preprocess_hyperparams); policy and policy_kwargs go to the model
ZOO_ONLY_KEYS = {"n_timesteps", "n_envs", "normalize", "env_wrapper", "vec_env_wrapper", "frame_stack", "callback",
                 "monitor_kwargs", "env_kwargs"}  # fmt: skip


@pytest.mark.parametrize("env_id", list(hyperparams_entries()))
def test_every_hyperparams_entry_builds_a_remaster_model(env_id):
    entry = hyperparams_entries()[env_id]
    assert set(entry) >= {"n_timesteps", "policy", "noise_schedule_unit"}, env_id
    core = eval(entry.get("policy_kwargs", "dict()"))  # the zoo evaluates this string the same way
    arguments = {key: value for key, value in entry.items() if key not in ZOO_ONLY_KEYS | {"policy", "policy_kwargs"}}
    arguments["buffer_size"] = 1000  # above the rows held back (Pendulum: 200 + sequence_length)
    model = ReMASTER(entry["policy"], "Pendulum-v1", policy_kwargs={**TINY_CORE, **core}, **arguments)
    default_train_freq = inspect.signature(ReMASTER).parameters["train_freq"].default
    assert model.train_freq.frequency == arguments.pop("train_freq", default_train_freq)
    for key, value in arguments.items():
        if key != "noise_schedule_unit":
            assert getattr(model, key) == value, key


@pytest.mark.parametrize("env_id", ["PendulumNoVel-v1", "LunarLanderContinuousNoVel-v3"])
def test_tuned_entries_are_their_studys_best_trial(env_id, load_script):
    """The entries that say TUNED hold their committed study's best trial, as --trial-id would load it."""
    optuna = pytest.importorskip("optuna")
    from sb3_remaster.zoo import convert_remaster_params

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    enqueue_trial = load_script("benchmarks/enqueue_trial.py")  # it names the study tune_pomdp.sh writes
    study = enqueue_trial.study_of(env_id, REPO / enqueue_trial.TUNING_DIR, create=False)  # no such file: raises
    tuned = convert_remaster_params(study.best_trial.params)
    entry = hyperparams_entries()[env_id]
    assert eval(entry["policy_kwargs"]) == tuned.pop("policy_kwargs")
    assert {key: entry[key] for key in tuned} == tuned


def test_zoo_train_and_enjoy(tmp_path):
    pytest.importorskip("rl_zoo3")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    zoo = [sys.executable, "-m", "sb3_remaster.zoo"]
    train = [
        *zoo, "train", "--algo", "remaster", "--env", "PendulumNoVel-v1", "-n", "300", "-f", str(tmp_path),
        "--seed", "1", "--eval-freq", "200", "--eval-episodes", "1", "--num-threads", "1",
        "-params", "learning_starts:100", "n_envs:2", "buffer_size:1000",
    ]  # fmt: skip
    result = subprocess.run(
        train, check=False, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"Loading hyperparameters from: {DEFAULT_CONF_FILE}" in result.stdout
    run = tmp_path / "remaster" / "PendulumNoVel-v1_1"
    assert (run / "PendulumNoVel-v1.zip").is_file()  # the zoo's model file
    assert (run / "PendulumNoVel-v1" / "vecnormalize.pkl").is_file() and (run / "best_model.zip").is_file()
    evaluations = np.load(run / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [200]
    model = ReMASTER.load(run / "PendulumNoVel-v1.zip")
    assert model.num_timesteps == 300 and model._n_updates > 0 and model.noise_schedule_unit == "step"
    enjoy = [
        *zoo,
        "enjoy",
        "--algo",
        "remaster",
        "--env",
        "PendulumNoVel-v1",
        "-f",
        str(tmp_path),
        "-n",
        "210",
        "--no-render",
    ]
    result = subprocess.run(
        enjoy, check=False, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Episode Length 200" in result.stdout


def test_tuning_script_runs_the_zoos_optuna_resumably(tmp_path, load_script):
    """benchmarks/tune_pomdp.sh: the zoo's -optimize with ReMASTER's sampler, into an SQLite study
    that a second call goes on with up to the total number of trials."""
    optuna = pytest.importorskip("optuna")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TUNING_DIR": str(tmp_path), "PYTHON": sys.executable}
    command = [
        "bash", str(REPO / "benchmarks" / "tune_pomdp.sh"), "PendulumNoVel-v1", "400", "1",
        "-params", "learning_starts:100", "buffer_size:1000",
    ]  # fmt: skip
    # A warm start (benchmarks/enqueue_trial.py) is the study's first trial
    enqueue_trial = load_script("benchmarks/enqueue_trial.py")
    first = {**WARM_START, "timescales": "2,16"}
    enqueue_trial.enqueue("PendulumNoVel-v1", None, [f"{k}={v}" for k, v in first.items()], tmp_path)
    for total in ("1", "2"):
        command[4] = total
        result = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    study = optuna.load_study(
        study_name="remaster_PendulumNoVel-v1", storage=f"sqlite:///{tmp_path}/remaster_PendulumNoVel-v1.db"
    )
    complete = [trial for trial in study.trials if trial.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) == 2 and all(np.isfinite(trial.value) for trial in complete)
    assert complete[0].params == first and complete[1].params != first
    assert {"timescales", "noise_std", "noise_efold_steps"} <= set(complete[1].params)


def test_enqueue_trial_checks_every_parameter_against_the_search_space(tmp_path, load_script):
    optuna = pytest.importorskip("optuna")
    enqueue_trial = load_script("benchmarks/enqueue_trial.py")
    space = enqueue_trial.search_space()
    assignments = [f"{name}={value}" for name, value in WARM_START.items()]
    params = enqueue_trial.trial_params(space, {}, assignments)
    assert params["rho_max"] == 16.0 and params["sequence_length"] == 25 and params["timescales"] == "2,8"
    # Starting from another trial's values, with one changed
    assert enqueue_trial.trial_params(space, params, ["discount_k=0.04"]) == {**params, "discount_k": 0.04}
    bad = {
        "rho_max=3": r"rho_max must be one of \[2.0, 4.0, 16.0, 64.0\], got '3'",
        "timescales=3,9": "timescales must be one of",
        "discount_k=0.5": r"discount_k must be a number in \[0.002, 0.32\]",
        "discount_k=much": "discount_k must be a number",
        "gamma=0.99": "'gamma' is not a parameter of the sampler",
        "rho_max": "--set takes NAME=VALUE",
    }
    for assignment, match in bad.items():
        with pytest.raises(ValueError, match=match):
            enqueue_trial.trial_params(space, params, [assignment])
    with pytest.raises(ValueError, match=r"missing \['action_noise_floor'"):
        enqueue_trial.trial_params(space, {}, assignments[1:])
    with pytest.raises(FileNotFoundError, match="no study of PendulumNoVel-v1"):
        enqueue_trial.enqueue("X-v0", "PendulumNoVel-v1", [], tmp_path)
    assert enqueue_trial.trial_params(space, {**params, "rho_max": 16}, [])["rho_max"] == 16.0  # the choice's type
    with pytest.raises(ValueError, match="action_noise_floor must be one of"):  # base values are checked too
        enqueue_trial.trial_params(space, {**params, "action_noise_floor": 0.3}, [])
    # Twice the same trial is enqueued once; a maximising study, as the zoo's
    assert enqueue_trial.enqueue("PendulumNoVel-v1", None, assignments, tmp_path) == (params, None)
    again, existing = enqueue_trial.enqueue("PendulumNoVel-v1", None, assignments, tmp_path)
    study = enqueue_trial.study_of("PendulumNoVel-v1", tmp_path, create=False)
    assert study.direction == optuna.study.StudyDirection.MAXIMIZE
    assert len(study.trials) == 1 and existing.number == 0 and existing.system_attrs["fixed_params"] == params
    # Run and finished, it still is not enqueued again; failed (e.g. stopped with kill -INT), it is
    from sb3_remaster.zoo import sample_remaster_params

    def run_next(**outcome):  # the zoo's objective: the sampler takes the queued values, then the result
        trial = study.ask()
        sample_remaster_params(trial, n_actions=1, n_envs=1, additional_args={})
        study.tell(trial, **outcome)

    run_next(values=1.0)
    assert enqueue_trial.enqueue("PendulumNoVel-v1", None, assignments, tmp_path)[1].number == 0
    changed = [*assignments, "discount_k=0.04"]
    enqueue_trial.enqueue("PendulumNoVel-v1", None, changed, tmp_path)
    run_next(state=optuna.trial.TrialState.FAIL)  # trial 1
    assert enqueue_trial.enqueue("PendulumNoVel-v1", None, changed, tmp_path)[1] is None
    run_next(values=5.0)  # trial 2, with trial 1's parameters: the best
    # --best-of: the best finished trial of another study, with a change
    enqueue_trial.study_of("Empty-v0", tmp_path, create=True)
    with pytest.raises(ValueError, match="the study of Empty-v0 has no finished trial"):
        enqueue_trial.enqueue("X-v0", "Empty-v0", [], tmp_path)
    moved, _ = enqueue_trial.enqueue("X-v0", "PendulumNoVel-v1", ["noise_std=0.0"], tmp_path)
    assert moved == {**params, "discount_k": 0.04, "noise_std": 0.0}


def test_enqueue_trial_command(tmp_path):
    pytest.importorskip("optuna")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TUNING_DIR": str(tmp_path)}
    command = [sys.executable, str(REPO / "benchmarks" / "enqueue_trial.py"), "PendulumNoVel-v1"]
    command += [f"--set={name}={value}" for name, value in WARM_START.items()]
    for expected in ("enqueued in remaster_PendulumNoVel-v1", "not enqueued: remaster_PendulumNoVel-v1 has it already"):
        result = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=120)
        assert result.returncode == 0 and result.stdout.startswith(expected), result.stdout + result.stderr
    assert (tmp_path / "remaster_PendulumNoVel-v1.db").is_file()
    result = subprocess.run([*command, "--set", "rho_max=3"], check=False, env=env, capture_output=True, text=True)
    assert result.returncode == 2 and "error: rho_max must be one of [2.0, 4.0, 16.0, 64.0]" in result.stderr
