"""
The consecutive relearning experiment of the ReMASTER paper: the protocol (RGB, then GBR, then BGR),
the paper's variants as named argument sets, resumable single runs, multi-seed sweeps (process pool
or Ray) and the success-rate plots. Command line: ``python -m sb3_remaster.experiments --help``;
documentation: ``docs/experiments.md``.
"""

from sb3_remaster.experiments.plotting import load_runs, plot_results
from sb3_remaster.experiments.protocol import PAPER_PROTOCOL, Phase, Protocol, make_protocol
from sb3_remaster.experiments.runner import (
    CSV_COLUMNS,
    RunResult,
    begin_phase,
    read_episode_log,
    resolve_settings,
    run_dir_for,
    run_experiment,
)
from sb3_remaster.experiments.sweep import SweepResult, run_sweep
from sb3_remaster.experiments.variants import (
    LOW_LEVEL_FROZEN_PARAMETERS,
    VARIANTS,
    Variant,
    freeze_low_level,
    get_variant,
    register_variant,
)

__all__ = [
    "CSV_COLUMNS",
    "LOW_LEVEL_FROZEN_PARAMETERS",
    "PAPER_PROTOCOL",
    "VARIANTS",
    "Phase",
    "Protocol",
    "RunResult",
    "SweepResult",
    "Variant",
    "begin_phase",
    "freeze_low_level",
    "get_variant",
    "load_runs",
    "make_protocol",
    "plot_results",
    "read_episode_log",
    "register_variant",
    "resolve_settings",
    "run_dir_for",
    "run_experiment",
    "run_sweep",
]
