"""``opticnav batch``: the skin analysis of a whole study (``STUDY.csv``) on the Dask engine.

* ``study``: the study file (one row per capture: patient, capture, region, gt, further
  columns), read with errors naming the file, line and field;
* ``tasks``: the work of one task, on a worker: one frame of one capture through the skin
  pipeline (``skin.pipeline.process_capture_frame``) or the fiducial locator
  (``skin.fiducials.locate_frame``);
* ``resume``: the fingerprint of a capture's inputs and options, and the record
  (``batch.json``) that lets a re-run skip what is up to date;
* ``runner``: plans the tasks, runs them on ``evaluation.engine``, gathers each capture's
  results into the files ``opticnav skin`` (and ``fiducials`` / ``compare``) write, isolates
  failures (``errors.csv``);
* ``study_tables``: the study's tables across patients (``skin_tables``, pooled per
  patient) and its HTML report (``skin_report``'s figures).
"""
