"""Camera calibration, used by both methods: calibration boards and their detection, the
X-junction corner fit, Zhang calibration of one, two or N cameras with bundle adjustment,
diagnostics and the report, SciKit-Surgery's calibration files, and ``opticnav calibrate``
(``workflow.run_calibration``)."""
