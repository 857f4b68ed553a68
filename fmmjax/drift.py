"""``fmmjax.drift``: the drift experiments' run files under a short name (the code lives in
:mod:`fmmjax.lab.drift`; ``fmmjax.drift`` is that module's file and run API re-exported).

``fmmjax.drift.load("drift_out")`` -> a list of :class:`xarray.Dataset`, one per run-group file
(``<tag>.nc``) that ``python -m fmmjax drift`` or :func:`run_group` wrote into the folder,
sorted by file name: dimensions (run, step, xyz), every per-step diagnostic a variable with
its units, per-run coordinates (theta, seed, n, walk, kernel, ...), NaN padding past each
run's ``steps``, the configuration and versions as attributes
(:func:`fmmjax.lab.drift.group_dataset`). ``load_runs`` gives one dict per run instead (the
diagnostics trimmed to their real rows), what ``displacement``, ``net_force`` and
``run_summary``, ``growth_exponents`` and ``drift_series`` take.
"""
from .lab.drift import (FILE_FORMAT, UNITS, RunFileError, RunFileWarning, RunGroup,
                        StaleRunFile, displacement, drift_series, group_dataset, group_runs,
                        growth_exponents, load, load_runs, net_force, read_group, run_group,
                        run_summary, stale_reason, versions, write_group)

__all__ = ["load", "load_runs", "read_group", "group_runs", "run_group", "RunGroup",
           "group_dataset", "write_group", "stale_reason", "versions", "displacement",
           "net_force", "run_summary", "growth_exponents", "drift_series", "StaleRunFile",
           "RunFileError", "RunFileWarning", "UNITS", "FILE_FORMAT"]
