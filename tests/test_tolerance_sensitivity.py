"""Tolerance sensitivity: the capture hardware of paper §3 against the pose error.

The capture zone is what the contact physics makes of the finger and receptacle
geometry: the vee groove's width sets Y (half of it), the chamfers X, the tip
clearance Z. Every install of the truss twice (204 episodes; the batch shape of
tests/test_paper_claims.py, so the compiled functions are shared), seed 0. The
same episodes (same draws) run at every geometry, so a narrower groove can only
turn captures into misses; the one exception is an operator retry after an
abort, which draws fresh sensor noise, hence the tolerance of one episode (0.5 %)
in the monotonicity checks.
"""

from __future__ import annotations

import numpy as np
import pytest

from asal_batch.episode import EpisodeConfig
from asal_batch.plants import capture_table as T

#: One episode of 204.
MONOTONE_TOL = 1.0 / 204
#: Vee groove widths from the paper's 0.5 in down to the narrowest the 0.2 in blade fits [in].
GROOVES_IN = [0.5, 0.4, 0.3, 0.25, 0.22]


@pytest.fixture(scope="module")
def run(truss_runs):
    """The session-wide cached runs (tests/conftest.py: 204 episodes, seed 0)."""
    return truss_runs


def _zone(**changes) -> np.ndarray:
    """Half-widths (3,) [in] of the physics' zone, the smaller sign on each axis."""
    return T.axis_half_widths(T.boundary_table(EpisodeConfig(**changes).capture_geometry())).min(axis=1)


def test_success_falls_monotonically_as_the_vee_groove_narrows(run):
    """Narrowing the groove toward the blade shrinks the Y zone and lowers success step
    by step; the misses are in Y."""
    rates = [run(vee_groove_width_in=w).success.mean() for w in GROOVES_IN]
    assert rates[0] >= 0.99  # the paper's groove: everything captures (§8)
    for wide, tight in zip(rates, rates[1:]):
        assert tight <= wide + MONOTONE_TOL, rates
    # Seed 0 lost 8 of 204 at 0.22 in (a +/-0.11 in zone against Y errors up to 0.19 in).
    assert rates[-1] <= rates[0] - 0.02, rates
    narrow = run(vee_groove_width_in=GROOVES_IN[-1])
    misses = narrow.failure.str.startswith("capture_miss")
    assert (narrow.failure[misses] == "capture_miss_y").mean() >= 0.9


def test_the_zone_follows_the_hardware_it_is_made_of():
    """Groove width moves Y only, chamfer X only, tip clearance Z only (C engine)."""
    base = _zone()
    for change, axis in (({"vee_groove_width_in": 0.3}, 1), ({"finger_chamfer_in": 0.3}, 0),
                         ({"finger_tip_clearance_in": 1.1}, 2)):
        z = _zone(**change)
        moved = np.abs(z - base) > 0.03
        assert moved[axis] and moved.sum() == 1, (change, base, z)


def _captured_errors(df, axis):
    cols = [f"capture_err_{axis}_{s}_in" for s in "lr"]
    v = np.abs(df[cols].values.ravel())
    return v[np.isfinite(v) & (v > 0)]


def test_y_is_the_binding_axis_at_the_paper_hardware(run):
    """§3: the +/-0.25 in vee groove is the limiting margin. At the paper's hardware the
    Y error uses the largest share of the physics' half-width (99.7th percentile), and
    the X and Z zones still hold every episode at their narrowest hardware here."""
    base = run()
    zone = dict(zip("xyz", _zone()))
    share = {a: np.percentile(_captured_errors(base, a), 99.7) / zone[a] for a in "xyz"}
    assert max(share, key=share.get) == "y", share
    assert share["y"] < 1.0  # and it still fits: the paper's installs all succeed
    assert run(finger_chamfer_in=0.02).success.mean() >= 0.99
    assert run(finger_tip_clearance_in=0.95).success.mean() >= 0.99
