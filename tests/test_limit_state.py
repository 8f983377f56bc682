"""The per-episode limit state and the capture decided by contact physics.

Every install of the truss twice (204 episodes, seed 0; the session's cached runs of
tests/conftest.py). The checks are exact properties of each episode, not rates:
``limit_state >= 0`` exactly when the episode succeeded, and each failure kind
that has a distance has its term below zero.
"""

from __future__ import annotations

import numpy as np
import pytest

from asal_batch.limit_state import COLUMNS, limit_state_columns
from asal_batch.plants import capture_table as T

#: A configuration with failures of several kinds: the narrowest vee groove (a +/-0.11
#: in Y zone) under a hand-eye calibration three times the default's (Y capture
#: errors to about 0.4 in), a tight joint tolerance, fixed lighting (identification
#: failures close in, the operator's overlay) and collision stops that fail at once.
MIXED = {"vee_groove_width_in": 0.22, "camera_mount_sigma": 3e-3, "joint_tolerance_deg": 0.6,
         "lighting": "fixed", "collision_recovery": "abort"}
#: Failure kind -> the term that must be negative.
TERM_OF = {"capture_miss_x": "ls_capture", "capture_miss_y": "ls_capture", "capture_miss_z": "ls_capture",
           "joint_misalignment": "ls_joint", "collision": "ls_clearance", "collision_approach": "ls_clearance",
           "target_not_found": "ls_procedure", "aborted_by_operator": "ls_procedure", "step_limit": "ls_procedure"}


@pytest.fixture(scope="module")
def mixed(truss_runs):
    return truss_runs(**MIXED)


@pytest.mark.parametrize("case", ["baseline", "mixed"])
def test_limit_state_is_non_negative_exactly_when_the_episode_succeeded(truss_runs, mixed, case):
    df = truss_runs() if case == "baseline" else mixed
    assert set(COLUMNS) <= set(df.columns)
    assert ((df.limit_state >= 0) == df.success).all()
    assert (df.limit_state <= 1.0).all()
    ok = df[df.success]
    for col in ("ls_capture", "ls_joint", "ls_clearance"):
        assert (ok[col].dropna() >= 0).all(), col
    # A successful episode closed its fingers and passed the joint check: both terms are there.
    assert ok[["ls_capture", "ls_joint"]].notna().all().all()


def test_each_failure_has_its_own_term_below_zero(mixed):
    failed = mixed[~mixed.success]
    kinds = set(failed.failure)
    # The mixed configuration reaches at least three different checks.
    assert len(kinds & set(TERM_OF)) >= 3, kinds
    for kind, grp in failed.groupby("failure"):
        if kind == "wrong_target":
            continue  # the root cause is relabelled; its own check's term is negative (next assertion)
        assert (grp[TERM_OF[kind]] < 0).all(), kind
    assert (failed[["ls_capture", "ls_joint", "ls_clearance", "ls_procedure"]].min(axis=1) < 0).all()


def test_limit_state_orders_the_margins_the_hardware_leaves(truss_runs):
    """Same episodes, same draws: a narrower Y zone (a 0.3 in vee groove) leaves every
    episode a smaller or equal capture margin, and the mean falls with it."""
    base, narrow = truss_runs(), truss_runs(vee_groove_width_in=0.3)
    assert narrow.ls_capture.mean() < base.ls_capture.mean() - 0.05
    both = base.success & narrow.success & (base.attempts == 1) & (narrow.attempts == 1)
    assert (narrow.ls_capture[both] <= base.ls_capture[both] + 1e-6).mean() >= 0.99


def test_capture_margin_of_the_table_matches_the_physics_along_the_axes():
    """The table's zero crossing along each tool axis is the half-width the contact
    physics measures there (``asal-batch capture-zone``), within its 0.025 in grid."""
    import jax.numpy as jnp

    from asal_batch.plants import capture as K

    radius = jnp.asarray(T.boundary_table())
    zone, _ = K.capture_zone()
    for row in zone.itertuples():
        a = "XYZ".index(row.axis)
        sign = 1.0 if row.sign == "+" else -1.0
        inside = np.zeros(3)
        inside[a] = sign * (row.half_width_in - 0.03)
        outside = np.zeros(3)
        outside[a] = sign * (row.half_width_in + 0.03)
        m = np.asarray(T.capture_margin(radius, jnp.asarray(np.stack([inside, outside]) * K.IN)))
        assert m[0] > 0 > m[1], (row, m)


def test_limit_state_columns_take_the_smallest_term():
    cols = limit_state_columns(np.array([0, 1, 5]), np.array([[0.5, np.inf], [np.inf, np.inf], [-0.2, 0.9]]),
                               np.array([0.7, np.inf, np.inf]), np.array([0.00254, 1.0, 1.0]))
    np.testing.assert_allclose(cols["limit_state"], [0.4, -1.0, -0.2])
    assert np.isnan(cols["ls_capture"][1]) and np.isnan(cols["ls_joint"][1])
    np.testing.assert_allclose(cols["ls_procedure"], [1.0, -1.0, 1.0])
