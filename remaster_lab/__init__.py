"""
The lab of the ReMASTER paper (Han, Doya & Tani): its experiments, analyses, studies and results
pages, on top of the library ``sb3_remaster``, which never imports it.

- :mod:`remaster_lab.experiments`: the consecutive relearning protocol, the paper's variants,
  resumable runs, sweeps, the success-rate plots and the phase-1 studies
  (``python -m remaster_lab.experiments``, ``python -m remaster_lab.experiments.reliability``,
  ``python -m remaster_lab.experiments.replay_study``);
- :mod:`remaster_lab.analysis`: recording a trained agent and the paper's analyses
  (``python -m remaster_lab.analysis``);
- :mod:`remaster_lab.reporting`: the statistics, tables and results pages of the runs.

It needs the ``paper`` extra (matplotlib, TensorBoard, tqdm and rich): ``pip install -e ".[paper]"``.
"""

import importlib.util

#: The packages of the ``paper`` extra, by import name.
PAPER_EXTRA = ("matplotlib", "tensorboard", "tqdm", "rich")

_missing = [name for name in PAPER_EXTRA if importlib.util.find_spec(name) is None]
if _missing:
    raise ImportError(
        f"remaster_lab needs the paper extra ({', '.join(_missing)} missing): pip install -e \".[paper]\" "
        "in a clone, or pip install \"sb3-remaster[paper]\""
    )
