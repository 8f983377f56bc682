"""Paper-claim tests (section 8 and the error sources of sections 3 and 7).

Every install of the truss twice (204 episodes, one batch shape shared by all
configurations, so one compile). Seeds are fixed; each tolerance is stated
beside its assertion and was chosen so that the property, not the sampling
noise, decides the outcome.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def run(truss_runs):
    """The session-wide cached runs (tests/conftest.py: 204 episodes, seed 0)."""
    return truss_runs


def test_baseline_captures_and_estimates_as_the_paper_reports(run):
    df = run()
    assert len(df) == 204
    # §8: receptacle capture succeeded in all cases; we allow 1 % (2 of 204).
    capture_failed = df.failure.str.startswith("capture_miss") | (df.failure == "aborted_by_operator")
    assert capture_failed.mean() <= 0.01
    # §3: translation estimates consistently within +/-0.25 in on all three axes: >= 99.7 %.
    for axis in "xyz":
        assert df[f"within_{axis}"].sum() / df.images.sum() >= 0.997
    # §8: every second target not visible from the VAP was found by the search.
    assert (df.search_found == df.needed_search).all()
    # §3: the angles are "almost random": more than 5 deg off most of the time (> 50 %).
    assert df.angle_off_5deg.sum() / df.images.sum() > 0.5


def test_fixed_lighting_fails_identification_close_in(run):
    """§7: one intensity that suits 12 in saturates and bleeds the dots at 5.75 in."""
    fixed = run(lighting="fixed")
    near, far = fixed.id_fail_below_8in.sum(), fixed.id_fail_above_8in.sum()
    assert near + far >= 100  # failures appear (hundreds of images in 204 episodes)
    assert near / (near + far) >= 0.9  # and concentrate below 8 in
    # The operator places the overlay instead: workload and robot time go up.
    assert fixed.interventions_manual_id.sum() > 50
    variable = run()
    # Variable intensity: identification failures vanish (< 0.2 % of in-view images).
    v_fail = variable.id_fail_below_8in.sum() + variable.id_fail_above_8in.sum()
    assert v_fail / variable.in_view.sum() < 0.002
    assert variable.robot_time_s.mean() < fixed.robot_time_s.mean()


def test_narrow_vee_groove_under_a_larger_y_error_lowers_success(run):
    """The physics' Y zone is half the vee groove's width (paper §3): at the narrowest
    groove the blade fits (0.22 in, +/-0.11 in) and a hand-eye calibration three times
    the default's (Y capture errors up to about 0.4 in), captures miss in Y."""
    base = run().success.mean()
    tight = run(vee_groove_width_in=0.22, camera_mount_sigma=3e-3)
    # At least 10 points of success lost (seed 0 gave 48 points), nearly all in Y.
    assert tight.success.mean() <= base - 0.10
    misses = tight.failure.str.startswith("capture_miss")
    assert (tight.failure[misses] == "capture_miss_y").mean() >= 0.9
    # A wider groove cannot do worse than the paper's, nor better than 100 %.
    wide = run(vee_groove_width_in=0.7)
    assert base <= wide.success.mean() <= 1.0


def test_tracking_approach_saves_robot_time(run):
    """§9: processing images while moving shortens the vision-guided segment."""
    incremental, tracking = run(), run(approach="tracking")
    assert tracking.robot_time_s.mean() < incremental.robot_time_s.mean() - 3.0  # s per install
    assert tracking.success.mean() >= 0.95


def test_study_points_share_one_compile(run, runner):
    """Configurations are traced: new study points of an already compiled batch
    shape add no compilation (a static configuration would add one per point)."""
    import numpy as np

    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import RETRY_BATCH, batch_functions

    run()
    # An operator retry runs at its own small shape (runner.RETRY_BATCH): compile it
    # first, so that a point whose episodes happen to be retried adds nothing either.
    eps = np.arange(RETRY_BATCH, dtype=np.int32)
    runner.run_batch(EpisodeConfig(), eps % 102, eps, seed=0)
    fns = batch_functions()
    names = ("sample", "approach", "grasp_mjx")
    before = {n: fns[n]._cache_size() for n in names}
    for changes in ({"vee_groove_width_in": 0.4}, {"gravity_scale": 0.5, "lens": "6mm"},
                    {"search_roll_limit_deg": 2.0, "target_pattern": "keyed"}):
        assert len(run(**changes)) == 204
    assert {n: fns[n]._cache_size() for n in names} == before
