"""
ReMASTER against recurrent baselines on rl-zoo3's partially observed control tasks (GitHub issue 15).

Algorithms (``--algos``):

- ``remaster``: ReMASTER with the MTSRNN, hyperparameters from ``hyperparams/remaster.yml``;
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

``wall_minutes``: training wall-clock time since the run started, evaluations excluded. Resumable:
a finished (env, algo, seed), one with a row at its budget, is skipped; the rows of an unfinished
one (a killed run) are dropped and it runs again. The zoo's logs (monitor files, config, final
model and ``VecNormalize`` statistics) go to ``--log-folder`` (default ``<out dir>/pomdp_logs``).

    python benchmarks/pomdp.py --seeds 0 1 2 3 4                 # everything, 5 seeds
    python benchmarks/pomdp.py --seeds 0 --envs PendulumNoVel-v1 --algos remaster recurrentppo
    python benchmarks/pomdp.py --timesteps-scale 0.01 --seeds 0 --out /tmp/pomdp.csv   # a smoke test
    python benchmarks/pomdp.py --plot [--out CSV] [--png PATH]   # learning curves, mean +- S.E.M.

Costs on one CPU thread (measured on a shared 2-core machine; ReMASTER ~100-150 env steps/s with
an update every 2 steps): about 15 min per ReMASTER seed on Pendulum, 45 min on MountainCar and
2-3 h on LunarLander; RecurrentPPO is several times faster.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time
from dataclasses import dataclass, field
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


def finished_runs(rows: list[dict[str, str]], budgets: dict[str, int]) -> set[tuple[str, str, int]]:
    """The (env, algo, seed) with an evaluation at (or past) their budget."""
    return {
        run_key(row) for row in rows if row["env"] in budgets and int(row["timesteps"]) >= budgets[row["env"]]
    }


def drop_unfinished(path: Path, rows: list[dict[str, str]], finished: set, planned: set) -> None:
    """Rewrite ``path`` without the rows of planned runs that did not finish (they run again)."""
    keep = [row for row in rows if run_key(row) in finished or run_key(row) not in planned]
    if len(keep) != len(rows):
        with path.open("w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(keep)


def zoo_hyperparams(algo: Algo, env_id: str) -> tuple[dict[str, Any] | None, str | None]:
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
            print(f"  {algo.zoo_algo}: no entry for {env_id} in {conf}, using {others[-1]}'s")
            hyperparams = {**entries[others[-1]], **hyperparams}
    return hyperparams or None, conf


def run_one(env_id: str, label: str, seed: int, budget: int, options: argparse.Namespace) -> None:
    """Train one (env, algo, seed) through rl-zoo3's ExperimentManager, appending its evaluations."""
    import torch as th
    from rl_zoo3.exp_manager import ExperimentManager
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import sync_envs_normalization

    algo = ALGOS[label]
    hyperparams, conf = zoo_hyperparams(algo, env_id)
    set_random_seed(seed)  # as the zoo's train
    th.set_num_threads(options.num_threads)
    zoo_args = argparse.Namespace(
        env=env_id, algo=algo.zoo_algo, seed=seed, n_timesteps=budget, benchmark=label
    )
    log_folder = Path(options.log_folder) / label / f"seed_{seed}"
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
    model, _ = manager.setup_experiment()
    eval_env = manager.create_envs(options.n_eval_envs, eval_env=True)
    interval = max(budget // options.n_evals, 1)
    out = Path(options.out)

    class Evaluations(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next_eval = 0
            self.last_eval = -1
            self.eval_seconds = 0.0
            self.start = time.perf_counter()

        def evaluate(self) -> None:
            began = time.perf_counter()
            sync_envs_normalization(self.model.get_env(), eval_env)
            returns, _ = evaluate_policy(
                self.model,
                eval_env,
                n_eval_episodes=options.eval_episodes,
                deterministic=manager.deterministic_eval,
                return_episode_rewards=True,
            )
            self.eval_seconds += time.perf_counter() - began
            wall = (time.perf_counter() - self.start - self.eval_seconds) / 60.0
            row = dict(
                env=env_id,
                algo=label,
                seed=seed,
                timesteps=self.num_timesteps,
                mean_return=f"{np.mean(returns):.4f}",
                std_return=f"{np.std(returns):.4f}",
                wall_minutes=f"{wall:.3f}",
            )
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

        def _on_training_start(self) -> None:
            self.start = time.perf_counter()
            self.evaluate()  # before any training: the curve's first point

        def _on_step(self) -> bool:
            # Up to the budget (an on-policy rollout may run past it)
            if self.num_timesteps >= self.next_eval and self.last_eval < budget:
                self.evaluate()
            return True

        def _on_training_end(self) -> None:
            if self.last_eval < budget <= self.num_timesteps:
                self.evaluate()

    manager.callbacks.insert(0, Evaluations())
    manager.learn(model)
    manager.save_trained_model(model)
    eval_env.close()


def run(options: argparse.Namespace) -> None:
    import sb3_remaster.zoo

    sb3_remaster.zoo.register_remaster()  # also registers the zoo's NoVel envs
    budgets = {env: max(round(BUDGETS[env] * options.timesteps_scale), 1) for env in options.envs}
    out = Path(options.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if options.log_folder is None:
        options.log_folder = str(out.parent / "pomdp_logs")
    planned = [
        (env, label, seed) for env in options.envs for label in options.algos for seed in options.seeds
    ]
    rows = read_rows(out)
    finished = finished_runs(rows, budgets)
    drop_unfinished(out, rows, finished, set(planned))
    for env_id, label, seed in planned:
        if (env_id, label, seed) in finished:
            print(f"{env_id} {label} seed {seed}: done, skipped")
            continue
        print(f"{env_id} {label} seed {seed}: {budgets[env_id]} steps", flush=True)
        run_one(env_id, label, seed, budgets[env_id], options)


# ----- plot ---------------------------------------------------------------------------------------
def plot(csv_path: Path, png_path: Path) -> None:
    """Learning curves from the CSV: mean +- S.E.M. over seeds per algorithm, one panel per env."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    rows = read_rows(csv_path)
    if not rows:
        raise SystemExit(f"no rows in {csv_path}")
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
            ax.plot(steps, mean, color=colours[algo], label=f"{algo} ({len(returns)} seeds)")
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


def main(argv: list[str] | None = None) -> None:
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
        "--log-folder", default=None, help="rl-zoo3's log folder (default: <out dir>/pomdp_logs)"
    )
    parser.add_argument("--plot", action="store_true", help="only draw the learning curves of --out")
    parser.add_argument("--png", default=None, help="the figure (default: --out with .png)")
    options = parser.parse_args(argv)
    if options.plot:
        plot(Path(options.out), Path(options.png) if options.png else Path(options.out).with_suffix(".png"))
        return
    if not (options.timesteps_scale > 0 and options.n_evals >= 1 and options.eval_episodes >= 1):
        parser.error("--timesteps-scale must be > 0, --n-evals and --eval-episodes >= 1")
    run(options)


if __name__ == "__main__":
    main(sys.argv[1:])
