"""The assembly script (paper §1.3) and the scenario of each install (paper §2).

The default script must open as the paper's laboratory did: three direct base
struts, a cantilever carrying the top centre node, the sagging-node "less" case at
install 5 and the swung-out "greater" case three installs later. Broken scripts must
be refused with a message that says where they break.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pytest

from asal_batch.truss.script import (
    AssemblyPlan,
    Scenario,
    ScriptError,
    load_plan,
    read_script,
    resolve,
)


@pytest.fixture(scope="module")
def plan() -> AssemblyPlan:
    return load_plan()


@pytest.fixture(scope="module")
def refs() -> list[str]:
    return read_script(None)[0]


@pytest.fixture(scope="module")
def orbit_plan(refs) -> AssemblyPlan:
    return resolve(refs, gravity_scale=0.0)


def _write(tmp_path: Path, strut_names: list[str], numbers: list[int] | None = None) -> Path:
    numbers = numbers or list(range(1, len(strut_names) + 1))
    path = tmp_path / "script.csv"
    lines = ["# test script", "install,strut,note"]
    lines += [f"{k},{name}," for k, name in zip(numbers, strut_names)]
    path.write_text("\n".join(lines) + "\n")
    return path


# -- the default script ------------------------------------------------------------------

def test_default_script_installs_every_strut_once(plan):
    t = plan.truss
    assert len(plan) == t.n_struts == 102
    ids = [ins.strut for ins in plan.installs]
    assert sorted(ids) == list(range(t.n_struts))
    assert [ins.number for ins in plan.installs] == list(range(1, 103))
    # Every node is reached: the three base nodes plus one new node per single install.
    new = [ins.new_node for ins in plan.installs if ins.new_node is not None]
    assert len(new) == len(set(new)) == t.n_nodes - 3
    assert set(new) | set(t.base_nodes) == set(range(t.n_nodes))


def test_single_installs_bring_a_new_node(plan):
    for ins in plan.installs:
        if ins.scenario is Scenario.SINGLE:
            assert ins.new_node is not None and len(ins.receptacle_nodes) == 1
            assert ins.separation_error == 0.0 and ins.movable_node is None
        else:
            assert ins.new_node is None and ins.two_receptacle


def test_opening_follows_the_paper(plan):
    t = plan.truss
    name = t.node_names
    for n in (1, 2, 3):
        assert plan[n].scenario is Scenario.DIRECT, n
        assert {name[k] for k in plan[n].receptacle_nodes} <= {"B0", "B1", "B2"}
        assert plan[n].movable_node is None  # both ends clamped by the rotary base
    four = plan[4]
    assert four.scenario is Scenario.SINGLE
    assert four.strut == t.strut_id("B0-T0")
    assert name[four.new_node] == "T0"
    assert [name[k] for k in four.receptacle_nodes] == ["B0"]
    five = plan[5]
    assert five.scenario is Scenario.LESS
    assert name[five.movable_node] == "T0"
    assert five.separation_error < 0 and five.movable_sag > 0
    eight = plan[8]
    assert eight.scenario is Scenario.GREATER
    assert name[eight.movable_node] == "T1"
    assert eight.separation_error > 0 and eight.movable_sag > 0
    assert name[plan[7].new_node] == "T1"  # the cantilever that swings T1 out


def test_every_scenario_occurs(plan):
    counts = collections.Counter(ins.scenario for ins in plan.installs)
    assert set(counts) == set(Scenario)
    assert counts[Scenario.SINGLE] == plan.truss.n_nodes - 3


def test_orbit_two_receptacle_installs_are_direct(orbit_plan):
    # Without gravity nothing sags: the separation is the nominal end-effector length.
    two = [ins for ins in orbit_plan.installs if ins.two_receptacle]
    assert len(two) == 102 - 28
    for ins in two:
        assert ins.scenario is Scenario.DIRECT, ins.number
        assert abs(ins.separation_error) < 1e-12
        assert ins.movable_sag == 0.0
    assert orbit_plan[4].scenario is Scenario.SINGLE


def test_plan_lookup_and_table(plan):
    with pytest.raises(KeyError):
        plan[0]
    with pytest.raises(KeyError):
        plan[103]
    table = plan.table()
    assert len(table) == 102
    assert table["install"].tolist() == list(range(1, 103))
    assert table.loc[4, "scenario"] == "less" and table.loc[4, "movable"] == "T0"
    assert table.loc[3, "new_node"] == "T0"


# -- select ----------------------------------------------------------------------------

def test_select(plan):
    assert [i.number for i in plan.select("1-3,8")] == [1, 2, 3, 8]
    assert [i.number for i in plan.select(" 5 , 2-3 ")] == [5, 2, 3]
    assert [i.number for i in plan.select("8,8,7-8")] == [8, 7]  # duplicates once
    assert len(plan.select("all")) == len(plan.select(None)) == 102


@pytest.mark.parametrize("spec", ["0", "5-2", "abc", "200", "1-200", "3,", "-1"])
def test_select_rejects_bad_specs(plan, spec):
    with pytest.raises(ValueError, match="install|spec"):
        plan.select(spec)


# -- broken scripts -----------------------------------------------------------------------

def test_duplicate_strut(tmp_path, refs):
    bad = refs[:5] + [refs[1]] + refs[5:]
    with pytest.raises(ScriptError, match=r"install 6 \(B1-B2\).*already installed at install 2"):
        load_plan(_write(tmp_path, bad))


def test_duplicate_strut_by_its_reversed_name(tmp_path, refs):
    bad = refs[:3] + ["B1-B0"] + refs[3:]
    with pytest.raises(ScriptError, match=r"install 4 \(B0-B1\).*already installed at install 1"):
        load_plan(_write(tmp_path, bad))


def test_strut_before_its_supports(tmp_path, refs):
    bad = ["T1-T2"] + [r for r in refs if r != "T1-T2"]
    with pytest.raises(ScriptError, match=r"install 1 \(T1-T2\).*before its supports"):
        load_plan(_write(tmp_path, bad))


def test_unknown_strut(tmp_path, refs):
    # T7 and T8 are both ring-2 edge nodes, 2*sqrt(3) m apart: there is no such strut.
    bad = refs[:2] + ["T7-T8"] + refs[2:]
    with pytest.raises(ScriptError, match=r"install 3: unknown strut 'T7-T8'"):
        load_plan(_write(tmp_path, bad))
    with pytest.raises(ScriptError, match=r"install 1: unknown strut 'B0-X9'"):
        load_plan(_write(tmp_path, ["B0-X9"] + refs))


def test_script_leaving_a_strut_out(tmp_path, refs):
    last = refs[-1]  # every node is in place before it: only the strut is missing
    with pytest.raises(ScriptError, match=rf"ends after install 101 without strut\(s\) {last}"):
        load_plan(_write(tmp_path, refs[:-1]))


def test_script_leaving_a_node_out(tmp_path, refs):
    # Stopping after the centre tetrahedron (6 installs) leaves the first ring out.
    with pytest.raises(ScriptError, match=r"node\(s\) T1, T2, .*never connected.*after install 6"):
        load_plan(_write(tmp_path, refs[:6]))


def test_install_numbers_out_of_order(tmp_path, refs):
    numbers = list(range(1, 103))
    numbers[1], numbers[2] = 3, 2
    with pytest.raises(ScriptError, match=r"row 2 \(B1-B2\) has install number '3'"):
        load_plan(_write(tmp_path, refs, numbers))


def test_missing_file(tmp_path):
    missing = tmp_path / "nowhere.csv"
    with pytest.raises(ScriptError, match="nowhere.csv.*not found"):
        load_plan(missing)


def test_missing_columns_and_empty_script(tmp_path):
    p = tmp_path / "cols.csv"
    p.write_text("number,name\n1,B0-B1\n")
    with pytest.raises(ScriptError, match="install.*strut"):
        load_plan(p)
    p.write_text("# nothing\ninstall,strut,note\n")
    with pytest.raises(ScriptError, match="no installs"):
        load_plan(p)


def test_script_round_trip(tmp_path, refs):
    # write_script output reads back as the same order (notes and comments aside).
    from asal_batch.truss.script import write_script

    path = tmp_path / "copy.csv"
    write_script([(r, f"note {k}, with a comma") for k, r in enumerate(refs)], path)
    assert read_script(path) == (refs, str(path))


def test_bad_gravity_scale(refs):
    for g in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="gravity_scale"):
            resolve(refs, gravity_scale=g)


def test_installs_carry_their_nominal_poses(plan):
    """VAP: 12 in back along -X, cameras 1.5 in below the insertion plane (paper §8)."""
    import math

    from asal_batch import constants as C

    for ins in plan.select("1-8,60,102"):
        goal = ins.goal_pose
        vap_local = np.linalg.inv(goal) @ ins.vap_pose
        assert vap_local[0, 3] == pytest.approx(-12 * C.INCH, abs=1e-9)
        assert vap_local[2, 3] == pytest.approx(-3.8 * C.INCH, abs=1e-9)
        # Left camera 2.3 in above the pitched centreline: 1.5 in below the plane at 12 in.
        cam = vap_local @ np.array([-C.CAMERA_SETBACK_IN * C.INCH, C.CAMERA_Y, C.CAMERA_HEIGHT_IN * C.INCH, 1])
        assert abs(cam[2] / C.INCH + 1.5) < 0.35  # pitching about the tool origin shifts it a little
        pitch_vap = math.degrees(math.atan2(vap_local[2, 0], vap_local[0, 0]))
        e_local = np.linalg.inv(goal) @ ins.pose_e
        pitch_e = math.degrees(math.atan2(e_local[2, 0], e_local[0, 0]))
        assert 5 <= pitch_vap <= 10 and 13 <= pitch_e <= 17  # paper §3: ~5 deg rising to ~15 deg
        assert e_local[0, 3] == pytest.approx(-5.75 * C.INCH, abs=1e-9)
