"""
The consecutive relearning experiment of the ReMASTER paper, one module per job: the protocol
(:mod:`~remaster_lab.experiments.protocol`: RGB, then GBR, then BGR), the paper's variants as named
argument sets (:mod:`~remaster_lab.experiments.variants`) and their overrides
(:mod:`~remaster_lab.experiments.overrides`), resumable single runs
(:mod:`~remaster_lab.experiments.runner`, with :mod:`~remaster_lab.experiments.run_dir` and
:mod:`~remaster_lab.experiments.checkpoint`), multi-seed sweeps (:mod:`~remaster_lab.experiments.sweep`,
a process pool or Ray), the success-rate plots (:mod:`~remaster_lab.experiments.plotting`) and the
phase-1 studies (:mod:`~remaster_lab.experiments.reliability`,
:mod:`~remaster_lab.experiments.replay_study`). Command line:
``python -m remaster_lab.experiments --help``; documentation: ``docs/experiments.md``.
"""
