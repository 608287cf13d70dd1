"""Online estimation: a trained estimator on live, timestamped packets (``docs/online.md``).

* :class:`OnlineEstimator` -- packets in (``receive``), estimates with their age and error
  bar out (``estimate``), for one stream or a batch; from a checkpoint or a reference name.
* :class:`ErrorByAge` -- an estimator's empirical RMSE by age (``error_by_age.json``).
* :func:`export_laa_step`, :func:`load_exported_step` -- the LAA's step as a file that runs
  with torch alone.
"""

from __future__ import annotations

from laa_rl.online.error_table import ERROR_FILE_NAME, ErrorByAge, read_error_file
from laa_rl.online.estimator import OnlineEstimate, OnlineEstimator
from laa_rl.online.stepping import ClockSkewWarning

__all__ = [
    "ERROR_FILE_NAME",
    "ClockSkewWarning",
    "ErrorByAge",
    "OnlineEstimate",
    "OnlineEstimator",
    "read_error_file",
]
