"""
ReMASTER in the RL Baselines3 Zoo (``rl_zoo3``), without a fork of the zoo.

Install the optional extra, ``pip install -e ".[zoo]"``, then use the zoo's own scripts through
this module, which registers ReMASTER first::

    python -m sb3_remaster.zoo train --algo remaster --env PendulumNoVel-v1
    python -m sb3_remaster.zoo train --algo remaster --env PendulumNoVel-v1 -n 20000 --eval-freq 5000 \\
        --eval-episodes 10 -f logs/ --seed 1
    python -m sb3_remaster.zoo train --algo remaster --env PendulumNoVel-v1 -optimize --n-trials 50 \\
        -n 50000 --n-evaluations 5 --sampler tpe --pruner median
    python -m sb3_remaster.zoo enjoy --algo remaster --env PendulumNoVel-v1 -f logs/ --no-render
    python -m sb3_remaster.zoo plot_train --algo remaster --env PendulumNoVel-v1 -f logs/

Every option of the zoo's ``train`` and ``enjoy`` works as documented by the zoo (``-params``,
``--n-timesteps``, ``--eval-freq``, ``--save-freq``, ``-tb``, ``--storage``, ...). For ``--algo
remaster`` without ``--conf-file``, ``train`` reads ``remaster.yml`` of this package
(``DEFAULT_CONF_FILE``, installed with it; the zoo's default path is inside the ``rl_zoo3``
package, where no ``remaster.yml`` exists). The
LSTM core: ``-params policy_kwargs:"dict(rnn_type='lstm')"`` (and another ``-f`` log folder).

Notes on the zoo's conventions for ReMASTER:

- ``learning_rate`` (the critic's) may be ``lin_3e-4`` in the yml (the zoo makes it a schedule);
  ``actor_learning_rate`` and the noise decays must be numbers there (the zoo converts only its own
  keys); ``noise_schedule_unit: step`` makes the decays count env steps.
- With ``normalize`` and an explicit ``gamma`` the zoo hands ``gamma`` to ``VecNormalize``; give
  ReMASTER's per-level discounts through ``discount_k`` (the default) rather than a list ``gamma``.
- ``train`` gives ReMASTER ``total_timesteps`` (``n_timesteps`` or ``-n``); the episode budget of
  ``learn`` (``max_episodes``, the paper's 12,000 episodes when neither is given) is not used.
- Evaluation and ``enjoy`` call ``model.predict(obs, state=..., episode_start=..., deterministic=...)``
  as for RecurrentPPO: deterministic actions are the policy mean with the neuronal noise off.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: The zoo's name of the algorithm (``--algo remaster``).
ALGO_NAME = "remaster"

#: The zoo hyperparameters of ReMASTER (tuned and starting-point entries), installed with the package.
DEFAULT_CONF_FILE = Path(__file__).resolve().parent / f"{ALGO_NAME}.yml"

#: The zoo's scripts that ``python -m sb3_remaster.zoo`` forwards to (as ``python -m rl_zoo3.cli``).
SCRIPTS = ("train", "enjoy", "plot_train", "plot_from_file", "all_plots")


# The sampler's choices of the MTSRNN's two timescales (lower level first); the paper's is "2,8"
TIMESCALE_CHOICES = {"1,4": (1.0, 4.0), "2,4": (2.0, 4.0), "2,8": (2.0, 8.0), "2,16": (2.0, 16.0)}


def _import_rl_zoo3() -> Any:
    try:
        import rl_zoo3.hyperparams_opt
        import rl_zoo3.utils
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise ImportError(
            'sb3_remaster.zoo needs rl_zoo3: pip install -e ".[zoo]" (or pip install "rl_zoo3>=2.9.2,<2.10")'
        ) from error
    return rl_zoo3


def register_remaster() -> None:
    """
    Make ``remaster`` an algorithm of rl_zoo3: ReMASTER in the zoo's ``ALGOS`` and its Optuna
    sampler and parameter converter in ``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER``.

    This is the one patch of the zoo, and it only adds entries to these three module-level dicts.
    rl_zoo3 has no plug-in mechanism for algorithms: its scripts look every algorithm up in
    ``rl_zoo3.utils.ALGOS`` (``train``/``enjoy`` even build ``--algo``'s choices from it when they
    parse their arguments), and ``-optimize`` and ``--trial-id`` look up the sampler and converter
    by algorithm name. The modules that use them import the dicts themselves (``from rl_zoo3.utils
    import ALGOS``), so they are changed in place, never rebound. Idempotent: calling it again
    changes nothing.
    """
    zoo = _import_rl_zoo3()
    import rl_zoo3.import_envs  # noqa: F401  (registers the zoo's NoVel envs, as its scripts do)

    from sb3_remaster import ReMASTER

    zoo.utils.ALGOS[ALGO_NAME] = ReMASTER
    zoo.hyperparams_opt.HYPERPARAMS_SAMPLER[ALGO_NAME] = sample_remaster_params
    zoo.hyperparams_opt.HYPERPARAMS_CONVERTER[ALGO_NAME] = convert_remaster_params


def sample_remaster_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    The zoo's Optuna sampler for ReMASTER (``-optimize``): the two learning rates, the window
    (``sequence_length``) and number of windows per update (``batch_size``), ``rho_max``,
    ``train_freq`` (one gradient step per ``train_freq`` steps of each env), ``discount_k`` (the
    per-level discounts 1 - K / tau), the exploration (the OU amplitude above its floor, the floor,
    and one e-folding time in env steps for both noise decays, ``noise_schedule_unit="step"``, so
    the tuned values carry over to a yml entry as they are), and the MTSRNN core's two parameters
    that the paper's task fixed: the timescales of its two levels and the neuronal noise std.

    The core's parameters come back as ``policy_kwargs``, which replace the yml entry's: this
    sampler tunes the default MTSRNN policy, not the LSTM core. Batches stay at most 32 windows,
    so that no trial costs more than ~8x the paper's update (the zoo runs trials one by one).

    :param trial: The Optuna trial.
    :param n_actions: Action dimensions (unused).
    :param n_envs: Number of envs (unused).
    :param additional_args: The zoo's extra arguments (unused: no HER with ReMASTER).
    :return: ReMASTER's keyword arguments.
    """
    params = {
        "learning_rate": trial.suggest_float("learning_rate", 3e-5, 3e-3, log=True),
        "actor_learning_rate": trial.suggest_float("actor_learning_rate", 1e-5, 1e-3, log=True),
        "sequence_length": trial.suggest_categorical("sequence_length", [10, 25, 50]),
        "batch_size": trial.suggest_categorical("batch_size", [8, 16, 32]),
        "rho_max": trial.suggest_categorical("rho_max", [2.0, 4.0, 16.0, 64.0]),
        "train_freq": trial.suggest_categorical("train_freq", [1, 2, 4, 8]),
        # K 0.002 gives the low level (tau 2) gamma 0.999, the zoo's ppo_lstm gamma for LunarLander;
        # 0.32 is twice the paper's K (gamma 0.84)
        "discount_k": trial.suggest_float("discount_k", 0.002, 0.32, log=True),
        "action_noise_scale": trial.suggest_float("action_noise_scale", 0.2, 1.0),
        "action_noise_floor": trial.suggest_categorical("action_noise_floor", [0.05, 0.1, 0.2]),
        "noise_efold_steps": trial.suggest_float("noise_efold_steps", 2e3, 5e5, log=True),
        # Categorical choices must be plain values for Optuna's storage: "low,high" taus
        "timescales": trial.suggest_categorical("timescales", list(TIMESCALE_CHOICES)),
        "noise_std": trial.suggest_categorical("noise_std", [0.0, 0.05, 0.1, 0.2]),
    }
    return convert_remaster_params(params)


def convert_remaster_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    ReMASTER's keyword arguments from the sampled values (the zoo's ``HYPERPARAMS_CONVERTER``, also
    used to load a trial with ``--storage ... --study-name ... --trial-id``): ``noise_efold_steps``
    becomes both decay rates per env step.

    :param sampled_params: What ``sample_remaster_params`` suggested (``trial.params``).
    :return: The keyword arguments.
    """
    hyperparams = dict(sampled_params)
    efold = hyperparams.pop("noise_efold_steps", None)
    if efold is not None:
        hyperparams["noise_schedule_unit"] = "step"
        hyperparams["action_noise_decay"] = hyperparams["neuronal_noise_decay"] = 1.0 / float(efold)
    core: dict[str, Any] = {}
    if "timescales" in hyperparams:
        timescales = hyperparams.pop("timescales")
        if timescales not in TIMESCALE_CHOICES:
            raise ValueError(f"timescales must be one of {list(TIMESCALE_CHOICES)}, got {timescales!r}")
        core["timescales"] = TIMESCALE_CHOICES[timescales]
    if "noise_std" in hyperparams:
        core["noise_std"] = float(hyperparams.pop("noise_std"))
    if core:
        hyperparams["policy_kwargs"] = core
    return hyperparams


def _with_default_conf_file(argv: list[str]) -> list[str]:
    """``argv`` of ``train``, with ``--conf-file`` of ReMASTER's yml when ``--algo remaster`` has none."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", default=None)
    parser.add_argument("-conf", "--conf-file", default=None)
    known, _ = parser.parse_known_args(argv)
    if known.algo != ALGO_NAME or known.conf_file is not None:
        return argv
    if not DEFAULT_CONF_FILE.is_file():
        raise FileNotFoundError(
            f"ReMASTER's zoo hyperparameters are not at {DEFAULT_CONF_FILE} (an install without the package "
            "data?): pass --conf-file path/to/remaster.yml"
        )
    return [*argv, "--conf-file", str(DEFAULT_CONF_FILE)]


def main(argv: Sequence[str] | None = None) -> None:
    """
    ``python -m sb3_remaster.zoo SCRIPT [zoo arguments]``: register ReMASTER, then run the zoo's
    ``SCRIPT`` (train, enjoy, plot_train, plot_from_file, all_plots) with the arguments.

    :param argv: The arguments after the program name (default ``sys.argv[1:]``).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in SCRIPTS:
        usage = (
            f"usage: python -m sb3_remaster.zoo {{{','.join(SCRIPTS)}}} [rl_zoo3 arguments, see SCRIPT -h]"
        )
        print(usage, file=sys.stderr)
        raise SystemExit(0 if args and args[0] in ("-h", "--help") else 2)
    script, script_args = args[0], args[1:]
    register_remaster()
    if script == "train":
        from rl_zoo3.train import train as run

        script_args = _with_default_conf_file(script_args)
    elif script == "enjoy":
        from rl_zoo3.enjoy import enjoy as run
    else:  # the plots need the zoo's "plots" extra (seaborn, pandas)
        import rl_zoo3.plots

        run = getattr(rl_zoo3.plots, script)
    # The zoo's scripts parse sys.argv themselves
    saved_argv = sys.argv
    sys.argv = [f"sb3_remaster.zoo {script}", *script_args]
    try:
        run()
    finally:
        sys.argv = saved_argv
