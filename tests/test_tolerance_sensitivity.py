"""Tolerance sensitivity: the capture margins of paper §3 against the pose error.

Every install of the truss twice (204 episodes; the batch shape of
tests/test_paper_claims.py, so the compiled functions are shared), seed 0. The
same episodes (same draws) run at every margin, so a smaller margin can only turn
captures into misses; the one exception is an operator retry after an abort,
which draws fresh sensor noise, hence the tolerance of one episode (0.5 %) in
the monotonicity checks.
"""

from __future__ import annotations

import numpy as np
import pytest

from asal_batch import constants as C

#: One episode of 204.
MONOTONE_TOL = 1.0 / 204
#: Margins per axis, from the paper's value down toward the pose error [in].
MARGINS = {
    "x": [C.CAPTURE_MARGIN_X_IN, 0.3, 0.15, 0.08, 0.04],
    "y": [C.CAPTURE_MARGIN_Y_IN, 0.12, 0.06, 0.03],
    "z": [C.CAPTURE_MARGIN_Z_IN, 0.4, 0.2, 0.1, 0.05, 0.025],
}
DEFAULTS = {"x": C.CAPTURE_MARGIN_X_IN, "y": C.CAPTURE_MARGIN_Y_IN, "z": C.CAPTURE_MARGIN_Z_IN}


@pytest.fixture(scope="module")
def run(truss_runs):
    """The session-wide cached runs (tests/conftest.py: 204 episodes, seed 0)."""
    return truss_runs


@pytest.mark.parametrize("axis", "xyz")
def test_success_falls_monotonically_as_the_margin_shrinks(run, axis):
    """Shrinking one margin toward the pose error lowers success step by step, the
    misses are on that axis, and at the smallest margin most installs fail."""
    rates = []
    for m in MARGINS[axis]:
        df = run(**{f"capture_margin_{axis}_in": m})
        rates.append(df.success.mean())
    assert rates[0] >= 0.99  # the paper's margin: everything captures (§8)
    for wide, tight in zip(rates, rates[1:]):
        assert tight <= wide + MONOTONE_TOL, f"{axis}: {rates}"
    smallest = run(**{f"capture_margin_{axis}_in": MARGINS[axis][-1]})
    assert rates[-1] <= 0.5, f"{axis}: {rates}"
    misses = smallest.failure.str.startswith("capture_miss")
    assert (smallest.failure[misses] == f"capture_miss_{axis}").mean() >= 0.9


def _captured_errors(df, axis):
    cols = [f"capture_err_{axis}_{s}_in" for s in "lr"]
    v = np.abs(df[cols].values.ravel())
    return v[np.isfinite(v) & (v > 0)]


def test_y_is_the_binding_axis_at_the_paper_margins(run):
    """§3: the +/-0.25 in vee groove is the limiting margin. At the paper's margins
    the Y error uses the largest share of its margin (99.7th percentile), and
    shrinking every margin to the same fraction of its value costs Y the most."""
    base = run()
    share = {a: np.percentile(_captured_errors(base, a), 99.7) / DEFAULTS[a] for a in "xyz"}
    assert max(share, key=share.get) == "y", share
    assert share["y"] < 1.0  # and it still fits: the paper's installs all succeed
    fraction = 0.4
    loss = {a: base.success.mean() - run(**{f"capture_margin_{a}_in": fraction * DEFAULTS[a]}).success.mean()
            for a in "xyz"}
    assert loss["y"] > max(loss["x"], loss["z"]) + 0.02, loss
