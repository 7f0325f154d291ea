"""
Reporting of the lab's runs, one module per job:

- :mod:`~remaster_lab.reporting.statistics`: the final success rate, mean ± S.E.M. and the tests;
- :mod:`~remaster_lab.reporting.tables`: Markdown tables, CSV files and the text of a mean ± S.E.M.;
- :mod:`~remaster_lab.reporting.runs`: a results directory's runs and their TensorBoard scalars;
- :mod:`~remaster_lab.reporting.metrics`: the results page's metrics (final success, learning
  speed, wall times, training diagnostics);
- :mod:`~remaster_lab.reporting.analyses`: the analyses of the runs' phase-end models (Table 1,
  Figure 5);
- :mod:`~remaster_lab.reporting.claims`: the paper's claims against ours, with their tests;
- :mod:`~remaster_lab.reporting.page`: the results page itself.

Figures are in :mod:`remaster_lab.experiments.plotting`.
"""
