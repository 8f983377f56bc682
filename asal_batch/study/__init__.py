"""Study files and their results: what to run (``config``) and what came of it (``summary``).

A study file is a small TOML file naming a configuration of the laboratory
(:class:`~asal_batch.episode.EpisodeConfig`), the installs to run and how many
episodes of each; ``asal-batch run STUDY.toml`` (or :func:`asal_batch.study.run.run_study`)
runs it. See ``studies/README.md``.

The modules: ``schema`` (the shared value checks and :class:`StudyError`), ``config``
(the study file), ``sweep`` (its study points), ``run`` (the run as a library
function), ``store`` (the results directory), ``distributed`` (runs on a Dask
cluster), ``summary``, ``report`` and ``sensitivity`` (what the results say).
"""

from asal_batch.study.config import Study, StudyError, load_study, resolve_plan
from asal_batch.study.summary import summarize, summary_tables, wilson_interval

__all__ = ["Study", "StudyError", "load_study", "resolve_plan", "summarize", "summary_tables",
           "wilson_interval"]
