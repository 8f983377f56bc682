"""Receptacle capture by contact physics (paper §3, fig. 9): asal_batch.plants.capture."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from asal_batch import cli
from asal_batch.plants import capture as cp

#: Acceptance tolerance on each half-width against the paper's (issue 17).
PAPER_REL_TOL = 0.15
#: Offsets [in] MJX and the C engine must agree on: centred, inside each axis'
#: zone, a shoulder landing, far outside. choice: clear of the boundaries, where
#: a jam against a slide is decided by 0.025 in.
PARITY_OFFSETS = [(0, 0, 0), (0.4, 0, 0), (-0.4, 0, 0), (0, 0.15, 0), (0, 0.4, 0),
                  (0, 0, 0.6), (0, 0, -0.6), (1.2, 0, 0), (0, 0, 1.3)]


@pytest.fixture(scope="module")
def zone():
    """The C engine's capture zone at the defaults (about a second)."""
    return cp.capture_zone(backend="mujoco")


def test_centred_receptacle_is_captured_and_unloaded():
    r = cp.close_fingers([0.0, 0.0, 0.0])
    assert r.captured[0]
    # Seats closed on the 0.75 in groove, within the contact softness.
    assert r.finger_gap[0] / cp.IN == pytest.approx(cp.C.RECEPTACLE_GROOVE_DIAMETER_IN, abs=cp.GAP_TOL_IN)
    assert np.linalg.norm(r.mount_force[0]) < 1.0


def test_far_outside_is_not_captured():
    r = cp.close_fingers([[1.5, 0, 0], [0, 0, 1.5], [0, 0.8, 0]])
    assert not r.captured.any()


def test_shoulder_landing_blocks_the_fingers():
    # 0.4 in along Y puts the blade's edge on a shoulder: the seats stop at the
    # 1.25 in shoulder instead of the 0.75 in groove.
    r = cp.close_fingers([0.0, 0.4, 0.0])
    assert not r.captured[0]
    assert r.finger_gap[0] / cp.IN == pytest.approx(cp.C.RECEPTACLE_OUTER_DIAMETER_IN, abs=0.05)


def test_chamfer_slide_drags_the_receptacle_and_loads_the_mount():
    # Past the before-contact zone (0.25 in) the tip chamfer pushes the receptacle
    # into the seat: it is captured, dragged along X and the mount carries the load.
    r = cp.close_fingers([0.45, 0.0, 0.0])
    assert r.captured[0]
    assert r.displacement[0, 0] / cp.IN < -0.1
    assert abs(r.mount_force[0, 0]) > 10.0


def test_half_widths_match_the_paper(zone):
    table, _ = zone
    for row in table.itertuples():
        assert row.half_width_in == pytest.approx(row.paper_in, rel=PAPER_REL_TOL), row


def test_mjx_agrees_with_the_c_engine():
    offs = np.array(PARITY_OFFSETS, dtype=float)
    native = cp.close_fingers(offs, backend="mujoco")
    mjx = cp.close_fingers(offs, backend="mjx")
    np.testing.assert_array_equal(mjx.captured, native.captured)
    # Where captured, the groove ends in the same place within 0.02 in.
    both = native.captured
    np.testing.assert_allclose(mjx.groove_offset[both] / cp.IN, native.groove_offset[both] / cp.IN, atol=0.02)


def test_capture_zone_command_reads_the_study_geometry(tmp_path, capsys):
    """The study's [config] geometry keys reach the contact model, validated as `run` does."""
    f = tmp_path / "s.toml"
    f.write_text('[study]\nname = "g"\n[config]\nfinger_friction = 0.3\nfinger_chamfer_in = 0.2\n')
    from asal_batch.study.config import load_study

    g = load_study(f).config.capture_geometry()
    assert (g.finger_friction, g.chamfer_in) == (0.3, 0.2)
    assert g.tip_clearance_in == cp.C.FINGER_TIP_CLEARANCE_IN
    f.write_text('[study]\nname = "g"\n[config]\nfinger_friction = -1\n')
    assert cli.main(["capture-zone", str(f), "--out", str(tmp_path / "o")]) == cli.EXIT_USAGE
    assert "finger_friction" in capsys.readouterr().err


def test_capture_zone_command_writes_csv_and_figure(tmp_path, capsys):
    out = tmp_path / "cz"
    assert cli.main(["capture-zone", "--backend", "mujoco", "--out", str(out)]) == 0
    with open(out / "capture_zone.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["axis"] + r["sign"] for r in rows] == ["X+", "X-", "Y+", "Y-", "Z+", "Z-"]
    assert set(rows[0]) == {"axis", "sign", "half_width_in", "paper_in"}
    assert (out / "capture_zone.png").stat().st_size > 0
    assert "0.550" in capsys.readouterr().out


def test_capture_zone_command_rejects_bad_input(tmp_path, capsys):
    assert cli.main(["capture-zone", "--backend", "bullet", "--out", str(tmp_path)]) == cli.EXIT_USAGE
    assert cli.main(["capture-zone", str(tmp_path / "missing.toml"), "--out", str(tmp_path)]) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("asal-batch: error:") for e in err)
