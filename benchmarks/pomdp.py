"""
ReMASTER against recurrent baselines on rl-zoo3's partially observed control tasks.

Algorithms (``--algos``):

- ``remaster``: ReMASTER with the MTSRNN, hyperparameters from ``sb3_remaster/zoo/remaster.yml``;
- ``remaster-lstm``: the same with its LSTM core (``policy_kwargs=dict(rnn_type="lstm")``);
- ``recurrentppo``: sb3-contrib's RecurrentPPO (the zoo's ``ppo_lstm``) with the zoo's tuned hyperparameters
  (``rl_zoo3/hyperparams/ppo_lstm.yml``).

Tasks (``--envs``), each with the velocities masked by rl-zoo3's ``MaskVelocityWrapper``:

- ``PendulumNoVel-v1``, 100k steps;
- ``MountainCarContinuousNoVel-v0``, 300k steps;
- ``LunarLanderContinuousNoVel-v3``, 1M steps: the harder task, 8 observations (3 masked) and 2
  actions, Box2D (``pip install -e ".[pomdp]"``). The zoo has no NoVel variant of a MuJoCo task,
  and its ppo_lstm.yml tunes this one under the name ``LunarLanderContinuousNoVel-v2`` (the zoo
  registers only v3 with gymnasium 1.x, the same task with Box2D fixes): that entry is used.

Every run is built by rl-zoo3's own ``ExperimentManager`` (its envs, ``n_envs``, ``VecNormalize``,
schedules and policy arguments), as ``python -m sb3_remaster.zoo train`` would, and evaluated as the
zoo's ``EvalCallback`` does: deterministic actions, ``--eval-episodes`` episodes (default 10) on
separate eval envs with the training env's normalisation statistics, before training and then
every ``budget / --n-evals`` steps (default 20 intervals) up to the budget. Each evaluation
appends one row to ``--out`` (default ``benchmarks/results/pomdp.csv``)::

    env, algo, seed, timesteps, mean_return, std_return, wall_minutes

``wall_minutes``: training wall-clock time since the run started, evaluations excluded (summed
over the sessions of a resumed run). The zoo's logs (monitor files, config, final model and
``VecNormalize`` statistics) go to ``--log-folder`` (default ``<out dir>/<out name>_logs``, e.g.
``benchmarks/results/pomdp_logs``), in ``<algo>/seed_<s>/``.

A variant (an ablation, another hyperparameter) is run with ``--params``, in the zoo's ``-params``
syntax, over every entry of the chosen ``--algos``; its rows keep the algorithm's label, so it needs
its own ``--out`` (the default CSV holds the benchmark's three algorithms only)::

    python benchmarks/pomdp.py --envs LunarLanderContinuousNoVel-v3 --algos remaster --seeds 0 1 \
        --params discount_k:0.01 --out benchmarks/results/pomdp_discount_k_0.01.csv

Resumable: a finished (env, algo, seed), one with a row at its budget, is skipped. After every
evaluation, at the next rollout start (after that rollout's training: the buffer holds every step and
no update is half done), an unfinished run writes a checkpoint (``<algo>/seed_<s>/checkpoint_<env>/``:
the model with its optimiser state, the replay buffer of an off-policy algorithm, the ``VecNormalize``
statistics, the evaluation schedule and the run's settings; local, ~100-400 MB with a replay buffer),
so a killed run (``kill -TERM``) goes on from there: its rows up to that evaluation are kept, later
ones dropped. A resume is not the uninterrupted run: the episodes in progress are cut (the envs are
reset; the Box2D and Monitor-wrapped envs cannot be copied), the generators are seeded anew
(``resume_seed``) and the zoo's logs go on in its next ``<env>_<n>`` folder; ``state.json`` counts
the resumes. A checkpoint made with another budget, evaluation interval or hyperparameters, or
whose last evaluation is not in ``--out``, is refused with an error (remove it to start the run
again). The checkpoint is removed when the run finishes. Without a checkpoint an unfinished run's
rows are dropped and it starts again.

Several processes may work on the same ``--out`` and ``--log-folder`` at once (2 cores: two or three
processes): each run is locked while it runs (``<algo>/seed_<s>/.<env>.lock``), a process skips a
run another one holds, and the CSV is locked for every write.

    python benchmarks/pomdp.py --seeds 0 1 2 3 4                 # everything, 5 seeds
    python benchmarks/pomdp.py --seeds 0 --envs PendulumNoVel-v1 --algos remaster recurrentppo
    python benchmarks/pomdp.py --timesteps-scale 0.01 --seeds 0 --out smoke/pomdp.csv  # a smoke test
    python benchmarks/pomdp.py --plot [--out CSV] [--png PATH]   # learning curves, mean +- S.E.M.
    python benchmarks/pomdp.py --table [--out CSV]               # the tables of docs/pomdp.md

Costs on one CPU thread, the ``wall_minutes`` of the committed runs (a shared 2-core machine, two to
four runs at once): ReMASTER with the entries of ``sb3_remaster/zoo/remaster.yml`` 14-21 min per seed on
Pendulum, 38-46 on MountainCar and 102-110 on LunarLander; RecurrentPPO 10-13, 52-68 and 21-41.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

REPO = Path(__file__).resolve().parents[1]
COLUMNS = ("env", "algo", "seed", "timesteps", "mean_return", "std_return", "wall_minutes")
DEFAULT_OUT = REPO / "benchmarks" / "results" / "pomdp.csv"

#: Training budget (env steps) per task.
BUDGETS = {
    "PendulumNoVel-v1": 100_000,
    "MountainCarContinuousNoVel-v0": 300_000,
    "LunarLanderContinuousNoVel-v3": 1_000_000,
}


@dataclass(frozen=True)
class Algo:
    """How one benchmarked algorithm is given to the zoo."""

    zoo_algo: str  # rl_zoo3's --algo
    hyperparams: dict[str, Any] = field(default_factory=dict)  # rl_zoo3's -params
    conf_file: str | None = None  # None: the zoo's own hyperparams/<zoo_algo>.yml


ALGOS = {
    "remaster": Algo("remaster"),
    "remaster-lstm": Algo("remaster", {"policy_kwargs": "dict(rnn_type='lstm')"}),
    "recurrentppo": Algo("ppo_lstm"),
}


# ----- runs ---------------------------------------------------------------------------------------
def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as file:
        return list(csv.DictReader(file))


def run_key(row: dict[str, Any]) -> tuple[str, str, int]:
    return row["env"], row["algo"], int(row["seed"])


def at_budget(row: dict[str, str], budgets: dict[str, int]) -> bool:
    """Whether the row is an evaluation at (or past) its env's budget: the last of a finished run."""
    return row["env"] in budgets and int(row["timesteps"]) >= budgets[row["env"]]


def finished_runs(rows: list[dict[str, str]], budgets: dict[str, int]) -> set[tuple[str, str, int]]:
    """The (env, algo, seed) with an evaluation at (or past) their budget."""
    return {run_key(row) for row in rows if at_budget(row, budgets)}


def seed_folder(log_folder: str | Path, label: str, seed: int) -> Path:
    """Where a seed's zoo logs, checkpoints and run locks go."""
    return Path(log_folder) / label / f"seed_{seed}"


def keep_rows(path: Path, rows: list[dict[str, str]], key: tuple[str, str, int], until: int) -> None:
    """Rewrite ``path`` without the rows of run ``key`` past step ``until`` (-1: every row of the run
    goes, it starts again; a resumed run keeps its rows up to its checkpoint). Under :func:`csv_lock`."""
    keep = [row for row in rows if run_key(row) != key or int(row["timesteps"]) <= until]
    if len(keep) != len(rows):
        partial = path.with_name(path.name + ".partial")
        with partial.open("w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(keep)
        os.replace(partial, path)


@contextlib.contextmanager
def csv_lock(path: Path) -> Iterator[None]:
    """Exclusive use of the CSV (several processes may append to the same one)."""
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@contextlib.contextmanager
def run_lock(log_folder: str | Path, env_id: str, label: str, seed: int) -> Iterator[bool]:
    """Whether this process has the run (False: another one is running it); held until the end."""
    folder = seed_folder(log_folder, label, seed)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f".{env_id}.lock", "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


# ----- checkpoints --------------------------------------------------------------------------------
CHECKPOINT_STATE = "state.json"


def checkpoint_dir(log_folder: str | Path, env_id: str, label: str, seed: int) -> Path:
    return seed_folder(log_folder, label, seed) / f"checkpoint_{env_id}"


def read_checkpoint(folder: Path) -> dict[str, Any] | None:
    """The checkpoint's state (None: no checkpoint there). A kill between ``write_checkpoint``'s two
    renames leaves the previous checkpoint as ``.old``: it is put back."""
    old = folder.with_name(folder.name + ".old")
    if not folder.exists() and (old / CHECKPOINT_STATE).is_file():
        old.rename(folder)
    path = folder / CHECKPOINT_STATE
    if not path.is_file():
        return None
    return json.loads(path.read_text())  # a corrupt state is an error, not a reason to start again


def write_checkpoint(folder: Path, model: Any, state: dict[str, Any]) -> None:
    """Model (with its optimiser state), replay buffer, ``VecNormalize`` statistics and ``state``,
    written beside ``folder`` and then moved into its place: a kill leaves the old one or the new
    one whole (``read_checkpoint`` finds either)."""
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    model.save(partial / "model.zip")
    if hasattr(model, "save_replay_buffer"):
        model.save_replay_buffer(partial / "replay_buffer.pkl")
    normalize = model.get_vec_normalize_env()
    if normalize is not None:
        normalize.save(str(partial / "vecnormalize.pkl"))
    (partial / CHECKPOINT_STATE).write_text(json.dumps(state, indent=1))
    old = folder.with_name(folder.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if folder.exists():
        folder.rename(old)
    partial.rename(folder)
    shutil.rmtree(old, ignore_errors=True)


def remove_checkpoint(folder: Path) -> None:
    for path in (folder, folder.with_name(folder.name + ".partial"), folder.with_name(folder.name + ".old")):
        shutil.rmtree(path, ignore_errors=True)


def resume_seed(seed: int, resumes: int) -> int:
    """The generators' seed after the ``resumes``-th resume: from a seed sequence of both, so that
    it is no other run's seed."""
    return int(np.random.SeedSequence([seed, resumes]).generate_state(1)[0])


def resume_model(model: Any, folder: Path, seed: int) -> Any:
    """The checkpointed model in place of the zoo's new ``model``, on the zoo's envs (with the
    checkpoint's ``VecNormalize`` statistics), seeded with ``seed``; its next ``learn`` resets the
    envs (the episodes in progress at the checkpoint are cut)."""
    from stable_baselines3.common.vec_env import VecNormalize

    normalize, saved = model.get_vec_normalize_env(), folder / "vecnormalize.pkl"
    if (normalize is None) == saved.is_file():
        has = "has" if saved.is_file() else "lacks"
        env = "does not normalise" if normalize is None else "normalises"
        raise RuntimeError(f"{folder}: the checkpoint {has} VecNormalize statistics and the zoo's env {env}")
    if normalize is not None:
        statistics = VecNormalize.load(str(saved), normalize.venv)
        normalize.obs_rms, normalize.ret_rms = statistics.obs_rms, statistics.ret_rms
    resumed = type(model).load(folder / "model.zip", env=model.get_env(), device=model.device, seed=seed)
    if (folder / "replay_buffer.pkl").is_file():
        resumed.load_replay_buffer(folder / "replay_buffer.pkl")
    resumed._last_obs = None  # the next learn resets the envs: the saved observation is of the old ones
    return resumed


def benchmarked_algo(label: str, params: dict[str, Any] | None = None) -> Algo:
    """The algorithm ``label`` of ``ALGOS`` with ``params`` (``--params``) over its -params."""
    algo = ALGOS[label]
    return replace(algo, hyperparams={**algo.hyperparams, **(params or {})})


def run_settings(
    env_id: str, label: str, budget: int, n_evals: int, params: dict[str, Any] | None = None
) -> dict[str, Any]:
    """What a run is made with, which its checkpoint must match to be resumed: the budget, the
    evaluation interval (``budget / n_evals``) and the hyperparameters (the zoo file's entry for
    the env and the -params, ``params`` included)."""
    import yaml

    hyperparams, conf = zoo_hyperparams(benchmarked_algo(label, params), env_id, quiet=True)
    with open(conf) as file:
        entries = yaml.safe_load(file)
    entry = entries.get(env_id, entries.get("default", {}))
    # JSON's view of them, as the checkpoint's state.json holds them
    interval = max(budget // n_evals, 1)
    return json.loads(json.dumps(dict(budget=budget, interval=interval, entry=entry, params=hyperparams or {})))


def zoo_hyperparams(algo: Algo, env_id: str, quiet: bool = False) -> tuple[dict[str, Any] | None, str]:
    """
    The -params and --conf-file of ``algo`` on ``env_id``. Where the zoo's file has no entry for
    ``env_id`` but one for another version of it (``LunarLanderContinuousNoVel-v2`` for ``-v3``),
    that entry is given as -params (over the file's ``default``).
    """
    import yaml

    from sb3_remaster.zoo import DEFAULT_CONF_FILE

    if algo.zoo_algo == "remaster":
        conf = algo.conf_file or str(DEFAULT_CONF_FILE)
    else:
        import rl_zoo3

        conf = algo.conf_file or str(Path(rl_zoo3.__file__).parent / "hyperparams" / f"{algo.zoo_algo}.yml")
    with open(conf) as file:
        entries = yaml.safe_load(file)
    hyperparams = dict(algo.hyperparams)
    if env_id not in entries:
        name = env_id.rsplit("-v", 1)[0]
        others = sorted(key for key in entries if key.rsplit("-v", 1)[0] == name)
        if others:
            if not quiet:
                print(f"  {algo.zoo_algo}: no entry for {env_id} in {conf}, using {others[-1]}'s")
            hyperparams = {**entries[others[-1]], **hyperparams}
    return hyperparams or None, conf


def run_one(
    env_id: str, label: str, seed: int, settings: dict[str, Any], options: argparse.Namespace,
    resume: dict[str, Any] | None = None,
) -> None:
    """Train one (env, algo, seed) with its ``run_settings`` through rl-zoo3's ExperimentManager,
    appending its evaluations; from its checkpoint where ``resume`` (the checkpoint's state) is given."""
    import torch as th
    from rl_zoo3.exp_manager import ExperimentManager
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecEnv, sync_envs_normalization

    algo = benchmarked_algo(label, options.params)
    budget, interval = settings["budget"], settings["interval"]
    hyperparams, conf = zoo_hyperparams(algo, env_id)
    set_random_seed(seed)  # as the zoo's train
    th.set_num_threads(options.num_threads)
    zoo_args = argparse.Namespace(
        env=env_id, algo=algo.zoo_algo, seed=seed, n_timesteps=budget, benchmark=label
    )
    log_folder = seed_folder(options.log_folder, label, seed)
    manager = ExperimentManager(
        zoo_args,
        algo.zoo_algo,
        env_id,
        str(log_folder),
        n_timesteps=budget,
        eval_freq=-1,  # the evaluations below instead of the zoo's EvalCallback (same procedure)
        n_eval_episodes=options.eval_episodes,
        hyperparams=hyperparams,
        seed=seed,
        log_interval=-2,  # no stdout logging
        verbose=0,
        n_eval_envs=options.n_eval_envs,
        device="cpu",
        config=conf,
    )
    setup = manager.setup_experiment()
    assert setup is not None  # None only when the manager optimises hyperparameters, which it does not here
    model, _ = setup
    checkpoint = checkpoint_dir(options.log_folder, env_id, label, seed)
    resumes = 0 if resume is None else resume["resumes"] + 1
    if resume is not None:
        model = resume_model(model, checkpoint, resume_seed(seed, resumes))
        print(f"  resumed at {model.num_timesteps} steps from {checkpoint} (resume {resumes})", flush=True)
    env = model.get_env()
    assert env is not None  # the manager made the model with its env
    train_env: VecEnv = env
    eval_env = manager.create_envs(options.n_eval_envs, eval_env=True)
    out = Path(options.out)

    class Evaluations(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            state = resume or {}
            self.next_eval = state.get("next_eval", 0)
            self.last_eval = state.get("last_eval", -1)
            self.train_seconds_before = state.get("train_seconds", 0.0)  # of the earlier sessions
            self.eval_seconds = 0.0
            self.start = time.perf_counter()

        def train_seconds(self) -> float:
            return self.train_seconds_before + time.perf_counter() - self.start - self.eval_seconds

        def evaluate(self) -> None:
            began = time.perf_counter()
            sync_envs_normalization(train_env, eval_env)
            returns, _ = evaluate_policy(
                self.model,
                eval_env,
                n_eval_episodes=options.eval_episodes,
                deterministic=manager.deterministic_eval,
                return_episode_rewards=True,
            )
            self.eval_seconds += time.perf_counter() - began
            wall = self.train_seconds() / 60.0
            row = dict(
                env=env_id,
                algo=label,
                seed=seed,
                timesteps=self.num_timesteps,
                mean_return=f"{np.mean(returns):.4f}",
                std_return=f"{np.std(returns):.4f}",
                wall_minutes=f"{wall:.3f}",
            )
            with csv_lock(out):
                new = not out.is_file()
                with out.open("a", newline="") as file:
                    writer = csv.DictWriter(file, fieldnames=COLUMNS)
                    if new:
                        writer.writeheader()
                    writer.writerow(row)
            print(f"  {env_id} {label} seed {seed}: {self.num_timesteps:>8} steps  return {row['mean_return']:>10}"
                  f" +- {row['std_return']:<9}  {row['wall_minutes']} min", flush=True)  # fmt: skip
            self.last_eval = self.num_timesteps
            while self.next_eval <= self.num_timesteps:
                self.next_eval += interval
            self.checkpoint_due = self.num_timesteps > 0

        def _on_rollout_start(self) -> None:
            # Between two rollouts, after the last one's training: the buffer holds every step taken
            # and no update is half done (an evaluation comes in the middle of a rollout)
            if self.checkpoint_due:
                began = time.perf_counter()
                write_checkpoint(checkpoint, self.model, dict(
                    timesteps=self.model.num_timesteps, next_eval=self.next_eval, last_eval=self.last_eval,
                    train_seconds=self.train_seconds(), resumes=resumes, settings=settings,
                ))  # fmt: skip
                self.eval_seconds += time.perf_counter() - began
                self.checkpoint_due = False

        def _on_training_start(self) -> None:
            self.start = time.perf_counter()
            self.checkpoint_due = False
            if resume is None:
                self.evaluate()  # before any training: the curve's first point

        def _on_step(self) -> bool:
            # Up to the budget (an on-policy rollout may run past it)
            if self.num_timesteps >= self.next_eval and self.last_eval < budget:
                self.evaluate()
            return True

    # manager.learn's model.learn, going on from a checkpoint's step (the schedules' progress too:
    # it is num_timesteps / budget); log_interval=None logs nothing (SB3 checks for None, though
    # its signature says int)
    evaluations = Evaluations()
    model.learn(budget - model.num_timesteps, callback=[evaluations, *manager.callbacks],
                log_interval=None,  # type: ignore[arg-type]
                reset_num_timesteps=resume is None)  # fmt: skip
    manager.save_trained_model(model)  # before the last row, which marks the run finished
    if evaluations.last_eval < budget <= model.num_timesteps:
        evaluations.num_timesteps = model.num_timesteps
        evaluations.evaluate()
    train_env.close()
    eval_env.close()
    remove_checkpoint(checkpoint)


def check_resumable(
    state: dict[str, Any], folder: Path, rows: list[dict[str, str]], key: tuple[str, str, int],
    expected: dict[str, Any], out: Path,
) -> None:
    """Refuse a checkpoint of other settings than ``expected`` (``run_settings``), or one whose last
    evaluation is not in the CSV ``out`` (a checkpoint of another ``--out``): resuming it would mix
    two experiments in one run's rows."""
    problem = None
    if state.get("settings") != expected:
        problem = f"it was made with other settings ({state.get('settings')} against {expected})"
    elif not any(run_key(row) == key and int(row["timesteps"]) == state["last_eval"] for row in rows):
        problem = f"its last evaluation (step {state['last_eval']}) is not in {out}"
    if problem is not None:
        raise SystemExit(f"{folder}: {problem}; remove the folder to run {' '.join(map(str, key))} from the start")


def run(options: argparse.Namespace, budgets: dict[str, int]) -> None:
    import sb3_remaster.zoo

    sb3_remaster.zoo.register_remaster()  # also registers the zoo's NoVel envs
    out = Path(options.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if options.log_folder is None:
        options.log_folder = str(out.parent / f"{out.stem}_logs")
    planned = [
        (env, label, seed) for env in options.envs for label in options.algos for seed in options.seeds
    ]
    for key in planned:
        env_id, label, seed = key
        with run_lock(options.log_folder, *key) as acquired:
            if not acquired:  # two processes may share a sweep: each run goes to the first one there
                print(f"{env_id} {label} seed {seed}: running in another process, skipped", flush=True)
                continue
            checkpoint = checkpoint_dir(options.log_folder, *key)
            with csv_lock(out):
                rows = read_rows(out)
                if key in finished_runs(rows, budgets):
                    print(f"{env_id} {label} seed {seed}: done, skipped")
                    remove_checkpoint(checkpoint)  # one a kill after the last row left
                    continue
                settings = run_settings(env_id, label, budgets[env_id], options.n_evals, options.params)
                state = read_checkpoint(checkpoint)
                if state is not None:
                    check_resumable(state, checkpoint, rows, key, settings, out)
                keep_rows(out, rows, key, -1 if state is None else state["last_eval"])
            print(f"{env_id} {label} seed {seed}: {budgets[env_id]} steps", flush=True)
            run_one(env_id, label, seed, settings, options, resume=state)


# ----- plot ---------------------------------------------------------------------------------------
def plot(csv_path: Path, png_path: Path, budgets: dict[str, int] = BUDGETS) -> None:
    """Learning curves from the CSV: mean +- S.E.M. over seeds per algorithm, one panel per env, of the
    finished runs (a row at the budget)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    rows = read_rows(csv_path)
    finished = finished_runs(rows, budgets)
    for key in sorted({run_key(row) for row in rows} - finished):
        print(f"left out, unfinished: {' '.join(map(str, key))}")
    rows = [row for row in rows if run_key(row) in finished]
    if not rows:
        raise SystemExit(f"no finished runs in {csv_path}")
    envs = [env for env in BUDGETS if any(row["env"] == env for row in rows)]
    envs += sorted({row["env"] for row in rows} - set(envs))
    algos = [a for a in ALGOS if any(row["algo"] == a for row in rows)]
    algos += sorted({row["algo"] for row in rows} - set(algos))
    colours = {algo: f"C{i}" for i, algo in enumerate(algos)}  # the same colour in every panel
    figure, axes = plt.subplots(1, len(envs), figsize=(5.0 * len(envs), 3.8), squeeze=False)
    for ax, env_id in zip(axes[0], envs):
        for algo in algos:
            curves: dict[int, list[tuple[int, float]]] = {}
            for row in rows:
                if row["env"] == env_id and row["algo"] == algo:
                    curves.setdefault(int(row["seed"]), []).append(
                        (int(row["timesteps"]), float(row["mean_return"]))
                    )
            if not curves:
                continue
            # Seeds are aligned by evaluation index (their steps agree up to a rollout's length)
            curves = {seed: sorted(points) for seed, points in curves.items()}
            length = min(len(points) for points in curves.values())
            steps = np.array([[points[i][0] for i in range(length)] for points in curves.values()]).mean(0)
            returns = np.array([[points[i][1] for i in range(length)] for points in curves.values()])
            mean = returns.mean(0)
            sem = returns.std(0, ddof=1) / math.sqrt(len(returns)) if len(returns) > 1 else np.zeros(length)
            seeds_text = f"{len(returns)} seed" + ("s" if len(returns) > 1 else "")
            ax.plot(steps, mean, color=colours[algo], label=f"{algo} ({seeds_text})")
            ax.fill_between(steps, mean - sem, mean + sem, color=colours[algo], alpha=0.25, linewidth=0)
        ax.legend(fontsize="small")  # per panel: the seed counts differ
        ax.set_title(env_id)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("evaluation return")
    figure.suptitle("Deterministic evaluation return, mean $\\pm$ S.E.M. over seeds", fontsize="medium")
    figure.tight_layout()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(png_path, dpi=120)
    print(f"wrote {png_path}")


# ----- table --------------------------------------------------------------------------------------
#: The RL Zoo's published RecurrentPPO results (``benchmark.md``: ppo_lstm, mean +- std).
ZOO_RECURRENTPPO = {"PendulumNoVel-v1": "-217.9 ± 140.1", "MountainCarContinuousNoVel-v0": "91.5 ± 1.8"}


#: A run's late mean is over its last evaluations, this many (the last quarter of the default 20)
LATE_EVALUATIONS = 5


def final_rows(
    rows: list[dict[str, str]], budgets: dict[str, int] = BUDGETS
) -> dict[tuple[str, str], dict[int, dict[str, float]]]:
    """The finished runs' results.

    :param rows: the benchmark CSV's rows (``read_rows``)
    :param budgets: env steps per env; a run is finished when it has an evaluation at its budget
    :return: (env, algo) -> seed -> ``mean_return`` and ``wall_minutes`` of the run's last
        evaluation, and ``late_return``, the mean of its last ``LATE_EVALUATIONS`` evaluations: a
        steadier read than one evaluation of a few episodes
    """
    finals: dict[tuple[str, str], dict[int, dict[str, float]]] = {}
    evaluations: dict[tuple[str, str, int], list[tuple[int, float]]] = {}
    for row in rows:
        key = run_key(row)
        evaluations.setdefault(key, []).append((int(row["timesteps"]), float(row["mean_return"])))
        if at_budget(row, budgets):
            env_id, algo, seed = key
            finals.setdefault((env_id, algo), {})[seed] = {
                "mean_return": float(row["mean_return"]), "wall_minutes": float(row["wall_minutes"])
            }  # fmt: skip
    for (env_id, algo), runs in finals.items():
        for seed, run in runs.items():
            late = sorted(evaluations[(env_id, algo, seed)])[-LATE_EVALUATIONS:]
            run["late_return"] = float(np.mean([mean_return for _, mean_return in late]))
    return finals


def mean_and_sem(values: list[float]) -> str:
    """``mean ± S.E.M.`` of ``values`` to one decimal (the value alone when there is one)."""
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{np.mean(values):.1f} ± {np.std(values, ddof=1) / math.sqrt(len(values)):.1f}"


def table(csv_path: Path, budgets: dict[str, int] = BUDGETS) -> str:
    """The tables of docs/pomdp.md: per env, each algorithm's final return (mean +- S.E.M. over its finished
    seeds, and every seed), its wall minutes per seed, Welch's t-test of ReMASTER and of its LSTM
    core against RecurrentPPO, the same for the late mean (``final_rows``), and the zoo's published
    RecurrentPPO number.

    :param csv_path: the benchmark CSV
    :param budgets: env steps per env (a run is in the table once it reaches its budget)
    :return: the markdown tables, one per env with a finished run
    """
    from scipy import stats

    def welch(values: list[float], baseline: list[float]) -> str:
        """Welch's t-test p of ``values`` against ``baseline``; "-" without two of each."""
        if len(values) > 1 and len(baseline) > 1:
            return f"{stats.ttest_ind(values, baseline, equal_var=False).pvalue:.2f}"
        return "-"

    finals = final_rows(read_rows(csv_path), budgets)
    lines = []
    for env_id in budgets:
        algos = [algo for algo in ALGOS if (env_id, algo) in finals]
        if not algos:
            continue
        lines += [f"| {env_id}, {budgets[env_id]:,} steps | mean ± S.E.M. | per seed | wall minutes per seed |"
                  " Welch's p against RecurrentPPO | late mean ± S.E.M. (its Welch's p) |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        runs_of = {algo: dict(sorted(finals[(env_id, algo)].items())) for algo in algos}  # seed -> run
        baseline = list(runs_of.get("recurrentppo", {}).values())
        for algo in algos:
            runs = runs_of[algo]
            returns = [run["mean_return"] for run in runs.values()]
            lates = [run["late_return"] for run in runs.values()]
            per_seed = ", ".join(f"{value:.1f} ({seed})" for seed, value in zip(runs, returns))
            walls = ", ".join(f"{run['wall_minutes']:.0f}" for run in runs.values())
            p_final, late = "-", mean_and_sem(lates)
            if algo != "recurrentppo":
                p_final = welch(returns, [run["mean_return"] for run in baseline])
                late += f" ({welch(lates, [run['late_return'] for run in baseline])})"
            lines.append(f"| {algo} | {mean_and_sem(returns)} (n = {len(returns)}) | {per_seed} | {walls} |"
                         f" {p_final} | {late} |")  # fmt: skip
        if env_id in ZOO_RECURRENTPPO:
            lines.append(f"| RecurrentPPO, the RL Zoo's `benchmark.md` | {ZOO_RECURRENTPPO[env_id]} (std) | | | | |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from rl_zoo3.utils import StoreDict  # the zoo's own parser of -params

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--envs", nargs="+", default=list(BUDGETS), choices=list(BUDGETS))
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    parser.add_argument(
        "--timesteps-scale", type=float, default=1.0, help="multiply every budget (smoke tests)"
    )
    parser.add_argument("--n-evals", type=int, default=20, help="evaluation intervals over the budget")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--n-eval-envs", type=int, default=5)
    parser.add_argument("--num-threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="the CSV (appended, resumable)")
    parser.add_argument(
        "--log-folder", default=None, help="rl-zoo3's log folder (default: <out dir>/<out name>_logs)"
    )
    parser.add_argument(
        "--params", nargs="+", default={}, action=StoreDict, metavar="KEY:VALUE",
        help="hyperparameters over every --algos entry, as the zoo's -params (needs its own --out)",
    )
    parser.add_argument("--plot", action="store_true", help="only draw the learning curves of --out")
    parser.add_argument(
        "--table", action="store_true", help="only print the final returns and late means of --out (markdown)"
    )
    parser.add_argument("--png", default=None, help="the figure (default: --out with .png)")
    options = parser.parse_args(argv)
    if not (options.timesteps_scale > 0 and options.n_evals >= 1 and options.eval_episodes >= 1):
        parser.error("--timesteps-scale must be > 0, --n-evals and --eval-episodes >= 1")
    if options.params and Path(options.out).resolve() == DEFAULT_OUT:
        parser.error(f"--params {options.params} makes a variant: give it its own --out (not {DEFAULT_OUT})")
    budgets = {env: max(round(budget * options.timesteps_scale), 1) for env, budget in BUDGETS.items()}
    if options.plot:
        png = Path(options.png) if options.png else Path(options.out).with_suffix(".png")
        plot(Path(options.out), png, budgets)
        return
    if options.table:
        print(table(Path(options.out), budgets))
        return
    run(options, budgets)


if __name__ == "__main__":
    main(sys.argv[1:])
