"""Evaluation of both methods: descriptive statistics and tests, the skin analysis of a capture
(features.csv, summary.json) with its tables and HTML report, fiducials against ground truth
(Table 4), marker tracking runs and poses against ground truth, and the thesis experiment
(``evaluation.experiment``)."""
