"""
Put a known configuration at the front of a ReMASTER tuning study, so that the
zoo's Optuna (``benchmarks/tune_pomdp.sh``) tries it before it samples its own.

A dozen hyperparameters and the ten or so trials of a task whose trial costs half an hour leave TPE
little better than random search; a warm start from what worked on another task (Optuna's
``Study.enqueue_trial``) is the usual remedy. Trials are given in the sampler's own terms
(``sb3_remaster.zoo.sample_remaster_params``: e.g. ``noise_efold_steps``, ``timescales=2,4``), every
one of its parameters, each checked against its search space::

    python benchmarks/enqueue_trial.py LunarLanderContinuousNoVel-v3 --best-of PendulumNoVel-v1 --set discount_k=0.02
    python benchmarks/enqueue_trial.py LunarLanderContinuousNoVel-v3 --set learning_rate=3e-4 ... --set noise_std=0.2

``--best-of ENV`` starts from the best finished trial of that env's study, ``--set NAME=VALUE``
(repeatable) sets or overrides single parameters. The study is the one ``tune_pomdp.sh`` uses
(``remaster_<ENV>`` in ``$TUNING_DIR/remaster_<ENV>.db``, default ``benchmarks/results/tuning``, relative
to the repository's root),
created if it does not exist yet. Parameters that the study has already queued, run or finished are
not enqueued again (those of a failed trial are).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import optuna
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution, IntDistribution
from optuna.trial import FrozenTrial, TrialState

from sb3_remaster.zoo import sample_remaster_params

REPO = Path(__file__).resolve().parents[1]
TUNING_DIR = Path("benchmarks/results/tuning")  # relative to REPO, as in tune_pomdp.sh


def search_space() -> dict[str, BaseDistribution]:
    """The distributions of ``sample_remaster_params``, by parameter name (from one throwaway trial)."""
    trial = optuna.create_study().ask()
    sample_remaster_params(trial, n_actions=1, n_envs=1, additional_args={})
    return dict(trial.distributions)


def parse_value(name: str, text: str, distribution: BaseDistribution) -> Any:
    """``text`` as a value of the parameter ``name``; a ValueError names the allowed values."""
    if isinstance(distribution, CategoricalDistribution):
        for choice in distribution.choices:  # "16" and "16.0" both mean the choice 16.0
            if str(choice) == text or (not isinstance(choice, str) and _number(text) == choice):
                return choice
        raise ValueError(f"{name} must be one of {list(distribution.choices)}, got {text!r}")
    if isinstance(distribution, (FloatDistribution, IntDistribution)):
        value = _number(text)
        if isinstance(distribution, IntDistribution) and value is not None and value != int(value):
            value = None  # an integer parameter takes no fraction
        if value is None or not distribution.low <= value <= distribution.high:
            kind = "an integer" if isinstance(distribution, IntDistribution) else "a number"
            raise ValueError(f"{name} must be {kind} in [{distribution.low}, {distribution.high}], got {text!r}")
        return int(value) if isinstance(distribution, IntDistribution) else float(value)
    raise TypeError(f"{name}: unsupported distribution {distribution!r}")  # pragma: no cover


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def trial_params(space: dict[str, BaseDistribution], base: dict[str, Any], assignments: list[str]) -> dict[str, Any]:
    """``base`` with the ``NAME=VALUE`` ``assignments`` applied, checked to give every parameter of
    ``space`` a value inside it and nothing else."""
    texts = {name: str(value) for name, value in base.items()}
    for assignment in assignments:
        name, sep, text = assignment.partition("=")
        if not sep:
            raise ValueError(f"--set takes NAME=VALUE, got {assignment!r}")
        if name not in space:
            raise ValueError(f"--set: {name!r} is not a parameter of the sampler; allowed: {sorted(space)}")
        texts[name] = text
    unknown = sorted(set(texts) - set(space))
    missing = sorted(set(space) - set(texts))
    if unknown or missing:
        raise ValueError(f"the trial must set exactly the sampler's parameters: missing {missing}, unknown {unknown}")
    # base values (another study's) are checked too, and every value is the sampler's own (16 -> 16.0)
    return {name: parse_value(name, text, space[name]) for name, text in texts.items()}


def study_of(env_id: str, tuning_dir: Path, create: bool) -> optuna.Study:
    """The study ``tune_pomdp.sh`` uses for ``env_id`` (created, maximising, when ``create``)."""
    name = f"remaster_{env_id}"
    path = tuning_dir / f"{name}.db"
    storage = f"sqlite:///{path}"
    if create:
        return optuna.create_study(storage=storage, study_name=name, direction="maximize", load_if_exists=True)
    if not path.is_file():
        raise FileNotFoundError(f"--best-of: no study of {env_id} at {path}")
    return optuna.load_study(storage=storage, study_name=name)


#: Trials that make a new one with the same parameters redundant. A failed trial (e.g. one stopped with
#: kill -INT) does not: its configuration can be queued again (Optuna's skip_if_exists would refuse it).
LIVE_STATES = (TrialState.WAITING, TrialState.RUNNING, TrialState.COMPLETE, TrialState.PRUNED)


def enqueue(
    env_id: str, best_of: str | None, assignments: list[str], tuning_dir: Path
) -> tuple[dict[str, Any], FrozenTrial | None]:
    """Enqueue one trial in ``env_id``'s study. Returns its parameters and, where the study already
    has a live trial (:data:`LIVE_STATES`) with them, that trial (then nothing is enqueued)."""
    space = search_space()
    base: dict[str, Any] = {}
    if best_of:
        best_study = study_of(best_of, tuning_dir, create=False)
        if not best_study.get_trials(states=[TrialState.COMPLETE]):
            raise ValueError(f"--best-of: the study of {best_of} has no finished trial yet")
        base = best_study.best_trial.params  # the finished trial of the highest value (a maximising study)
    params = trial_params(space, base, assignments)
    tuning_dir.mkdir(parents=True, exist_ok=True)
    study = study_of(env_id, tuning_dir, create=True)
    for trial in study.get_trials(states=LIVE_STATES):
        # a waiting trial keeps its parameters as Optuna's "fixed_params" until it runs
        if (trial.params or trial.system_attrs.get("fixed_params")) == params:
            return params, trial
    study.enqueue_trial(params)
    return params, None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("env_id", help="the study's env, as tune_pomdp.sh's ENV_ID")
    parser.add_argument("--best-of", metavar="ENV", help="start from the best finished trial of ENV's study")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="set one parameter")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # not the throwaway study's creation
    # As in tune_pomdp.sh: unset or empty means the default; an absolute $TUNING_DIR stays as it is
    tuning_dir = REPO / (os.environ.get("TUNING_DIR") or TUNING_DIR)
    try:
        params, existing = enqueue(args.env_id, args.best_of, args.set, tuning_dir)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    if existing is None:
        print(f"enqueued in remaster_{args.env_id}: {params}")
    else:
        print(f"not enqueued: remaster_{args.env_id} has it already (trial {existing.number}, {existing.state.name})")


if __name__ == "__main__":
    main()
