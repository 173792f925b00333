"""Studies at scale: grids of episodes (scenes x axes x replicates) run as Dask tasks.

- :mod:`workbench.studies.spec`: the study TOML, its cells, their keys and seeds;
- :mod:`workbench.studies.worker`: one cell in a worker process (:func:`run_cell`);
- :mod:`workbench.studies.runner`: the cluster, the resumable cache, results.csv, study.json;
- :mod:`workbench.studies.summary`: summary.png.

``workbench study SPEC.toml --out DIR`` is the command (``workbench/commands/study.py``);
``docs/studies.md`` the user's guide. (``workbench.study``, without the s, is the paper's
Fig. 3 noise study behind ``workbench sweep``.)
"""

from __future__ import annotations

from .runner import StudyResult, run_study
from .spec import Cell, StudySpec, load_study, study_from_dict

__all__ = ["Cell", "StudyResult", "StudySpec", "load_study", "run_study", "study_from_dict"]
