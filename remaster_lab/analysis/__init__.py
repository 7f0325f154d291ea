"""
Analyses of the learned hierarchy (paper Section 3 and appendix "Data Analysis"), one module per job:
recording episodes (:mod:`~remaster_lab.analysis.recording`), consistency in representing sub-goals
(Table 1, :mod:`~remaster_lab.analysis.consistency`), clamping the high level (Figure 5,
:mod:`~remaster_lab.analysis.clamping`), the figures (PCA as Figure 3b, activity as Figure 3a:
:mod:`~remaster_lab.analysis.plots`) and the commands that run them and write their files
(:mod:`~remaster_lab.analysis.commands`). Command line: ``python -m remaster_lab.analysis --help``;
documentation: ``docs/analysis.md``.
"""
