"""``asal-batch report RESULTS_DIR``: the tables, figures and paper comparison of a study run.

A run (``asal-batch run STUDY.toml --out DIR``) leaves its outcome table in DIR;
:func:`build_report` turns it into ``DIR/report/`` (or ``--out``)::

    report.md                 # every table below, the figures linked, how to load the data
    tables/<name>.csv, .md    # success per point (95 % Wilson intervals; P(failure) with
                              # Clopper-Pearson intervals; workload with intervals), per point and
                              # scenario, per install, failure causes, interventions, robot
                              # time, capture-margin consumption, whole truss, paper
                              # comparison, sensitivity indices (Sobol' indices of a
                              # saltelli sweep), the drawn inputs that drive the outcome
    figures/<name>.png|svg    # P(failure) on a log axis, interventions and robot time
                              # against each swept factor, heatmaps of two-factor grids
                              # (log colour scale, workload), capture errors against
                              # the capture zones, success per scenario, whole truss,
                              # sensitivity indices, drivers

Rates and intervals come from :mod:`asal_batch.study.summary` (the same numbers
``summary.md`` prints), computed per study point; sweep factors and each point's
configuration from the resolved ``study.toml`` beside the results; sensitivity
indices from :mod:`asal_batch.study.sensitivity` (SALib's for a ``saltelli`` sweep
and for the drawn inputs over the episodes; see ``docs/sensitivity.md``).

The modules, one concern each: ``data`` (the results directory read, the capture
errors), ``tables`` (every table and its Markdown view), ``paper`` (the paper
comparison), ``figures`` and ``build`` (:func:`build_report`, report.md and the
command line).

Capture errors are the receptacle position relative to the finger centre at the
moment each finger pair closed, per tool axis (``capture_err_{x,y,z}_{l,r}_in``).
Their 99.7th percentile is the tail bound compared with the capture zone: for a
normal error it is the 3-sigma bound, the usual allowance of a tolerance stack;
with fewer than about 333 captures in a group it is close to the group's maximum.

Figures are drawn on :class:`matplotlib.figure.Figure` objects, which render
through the Agg canvas without pyplot: the report changes no global matplotlib
state and needs no display.
"""

from asal_batch.study.report.build import FORMATS, add_report_arguments, build_report, run_report
from asal_batch.study.report.data import (
    AXES,
    CAPTURE_PERCENTILE,
    PAPER_MARGIN_IN,
    RunData,
    capture_errors,
    load_run,
    point_label,
)
from asal_batch.study.report.paper import paper_comparison
from asal_batch.study.report.tables import report_tables, table_views

__all__ = ["AXES", "CAPTURE_PERCENTILE", "FORMATS", "PAPER_MARGIN_IN", "RunData", "add_report_arguments",
           "build_report", "capture_errors", "load_run", "paper_comparison", "point_label", "report_tables",
           "run_report", "table_views"]

