"""Gravity deflection and strut-length influence (asal_batch.truss.deflection).

The frame model is checked against closed-form beam theory (cantilevers under a
tip load and their own weight, in several orientations), the per-step influence
matrices against an independent re-solve of the whole partly built truss, and the
misfit model against a statically determinate case whose answer needs no solver.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.truss.deflection import FrameModel, build_frame, point_displacement
from asal_batch.truss.script import AssemblyPlan, load_plan, read_script, resolve

#: Seed of the strut-length error draws (stated so a failure can be replayed).
SEED = 20240607
#: Standard deviation of the strut-length errors [m].
LENGTH_SIGMA = 0.5e-3


@pytest.fixture(scope="module")
def plan() -> AssemblyPlan:
    return load_plan()


@pytest.fixture(scope="module")
def half_plan() -> AssemblyPlan:
    return resolve(read_script(None)[0], gravity_scale=0.5)


# -- closed-form cantilevers -----------------------------------------------------------

def _cantilever(direction, n_elements: int, tip_load: float, weight_per_length: float):
    """Tip displacement of a clamped beam of length L along ``direction``, by the model."""
    L = C.STRUT_LENGTH
    a = np.asarray(direction, dtype=float)
    a /= np.linalg.norm(a)
    pos = np.outer(np.linspace(0.0, L, n_elements + 1), a)
    elements = [(k, k + 1) for k in range(n_elements)]
    frame = FrameModel(pos, elements, fixed=[0], section=C.strut_section())
    # The tip load is a point mass at the free end; the beam's weight its own mass.
    masses = np.zeros(n_elements + 1)
    masses[-1] = tip_load / C.G0
    loads = frame.gravity_loads(masses, weight_per_length / C.G0)
    u = frame.solve(loads)
    return u[-1], a


def _closed_form(a: np.ndarray, tip_load: float, weight_per_length: float) -> np.ndarray:
    """Tip displacement of a cantilever from beam theory, split into axial and transverse.

    Transverse: P L^3/(3EI) + w L^4/(8EI); axial: P L/(EA) + w L^2/(2EA), with P and w
    the components of the (downward) tip load and weight per length.
    """
    sec = C.strut_section()
    E, I, A, L = sec["E"], sec["I"], sec["A"], C.STRUT_LENGTH
    down = np.array([0.0, 0.0, -1.0])
    P, w = tip_load * down, weight_per_length * down
    P_ax, w_ax = np.dot(P, a) * a, np.dot(w, a) * a
    P_tr, w_tr = P - P_ax, w - w_ax
    return (P_tr * L**3 / (3 * E * I) + w_tr * L**4 / (8 * E * I)
            + P_ax * L / (E * A) + w_ax * L**2 / (2 * E * A))


P_TIP = 12.0  # N: roughly a node with its receptacles
W_STRUT = C.STRUT_MASS / C.STRUT_LENGTH * C.G0  # N/m: the strut's own weight


@pytest.mark.parametrize("n_elements", [1, 4])
def test_horizontal_cantilever_matches_closed_form(n_elements):
    sec = C.strut_section()
    E, I, L = sec["E"], sec["I"], C.STRUT_LENGTH
    tip, _ = _cantilever([1.0, 0.0, 0.0], n_elements, P_TIP, W_STRUT)
    expect = P_TIP * L**3 / (3 * E * I) + W_STRUT * L**4 / (8 * E * I)
    assert expect > 1e-3  # a real sag (millimetres), not a rounding artefact
    assert -tip[2] == pytest.approx(expect, rel=1e-2)
    # Tip slope P L^2/(2EI) + w L^3/(6EI), a rotation about +y (tip goes down along +x).
    slope = P_TIP * L**2 / (2 * E * I) + W_STRUT * L**3 / (6 * E * I)
    assert tip[4] == pytest.approx(slope, rel=1e-2)
    np.testing.assert_allclose(tip[[0, 1, 3, 5]], 0.0, atol=1e-12)


@pytest.mark.parametrize("n_elements", [1, 4])
@pytest.mark.parametrize("direction", [
    (0.0, 1.0, 0.0),                                     # horizontal along y
    (math.cos(math.radians(35)), 0.0, math.sin(math.radians(35))),   # inclined up
    (1.0, -2.0, -1.5),                                   # inclined down, skew
    (0.1, 0.0, 1.0),                                     # nearly vertical
    (0.0, 0.0, 1.0),                                     # vertical: axial only
])
def test_inclined_cantilever_matches_closed_form(direction, n_elements):
    tip, a = _cantilever(direction, n_elements, P_TIP, W_STRUT)
    expect = _closed_form(a, P_TIP, W_STRUT)
    assert np.linalg.norm(tip[:3] - expect) <= 1e-2 * np.linalg.norm(expect)


def test_bent_cantilever_twists_its_first_member():
    # An L-shaped frame in the horizontal plane, clamped at its corner's far end: the
    # tip load bends both members and twists the first, P a^3/(3EI) + P b^3/(3EI) +
    # P a b^2/(GJ); this checks torsion and the element rotation together.
    sec = C.strut_section()
    E, G, I, J = sec["E"], sec["G"], sec["I"], sec["J"]
    a, b = C.STRUT_LENGTH, 0.5 * C.STRUT_LENGTH
    frame = FrameModel(np.array([[0, 0, 0], [a, 0, 0], [a, b, 0.0]]), [(0, 1), (1, 2)], fixed=[0])
    u = frame.solve(frame.gravity_loads(np.array([0.0, 0.0, P_TIP / C.G0]), 0.0))
    expect = P_TIP * (a**3 / (3 * E * I) + b**3 / (3 * E * I) + a * b**2 / (G * J))
    assert -u[2, 2] == pytest.approx(expect, rel=1e-2)
    # The twist of the first member is the torque P b over its torsional stiffness.
    assert u[1, 3] == pytest.approx(-P_TIP * b * a / (G * J), rel=1e-2)


def test_cantilever_under_zero_gravity_does_not_move():
    L = C.STRUT_LENGTH
    frame = FrameModel(np.array([[0, 0, 0], [L, 0, 0.0]]), [(0, 1)], fixed=[0])
    u = frame.solve(frame.gravity_loads(np.array([0.0, 1.0]), 0.7, gravity=0.0))
    assert np.all(u == 0.0)


def test_unsupported_frame_is_a_mechanism():
    with pytest.raises(ValueError, match="mechanism"):
        FrameModel(np.array([[0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]]), [(0, 1)], fixed=[0])


# -- linearity in gravity -------------------------------------------------------------

def test_sag_scales_linearly_with_gravity(plan, half_plan):
    # (Gravity 0 itself, sag 0 and separation 0, is checked on the orbit plan in
    # test_script.py; resolving a third plan here would cost another second.)
    for full, half in zip(plan.installs, half_plan.installs):
        assert half.movable_sag == pytest.approx(0.5 * full.movable_sag, rel=1e-12, abs=1e-15)
        # The stored 1 g deflection does not depend on the scale it was resolved at.
        np.testing.assert_array_equal(half.deflection.gravity, full.deflection.gravity)
        assert half.movable_node == full.movable_node


def test_separation_error_scales_with_gravity(plan, half_plan):
    # separation_error is |in-plane groove-to-groove vector| - end-effector length, where
    # the grooves move linearly with gravity. Its first-order part (the relative
    # deflection along the strut) scales exactly; the norm adds a second-order term
    # |in-plane transverse relative deflection|^2 / (2 * separation), which is
    # bounded below and is what keeps separation_error from being exactly linear.
    t = plan.truss
    for full, half in zip(plan.installs, half_plan.installs):
        if not full.two_receptacle:
            assert full.separation_error == half.separation_error == 0.0
            continue
        _, rot, _, _ = t.insertion_frame(full.strut)
        g0, g1 = (t.receptacle(full.strut, n).groove_centre for n in full.receptacle_nodes)
        y = (g1 - g0) / np.linalg.norm(g1 - g0)
        rel = full.deflection.gravity[1] - full.deflection.gravity[0]
        rel_plane = rel - np.dot(rel, rot[:, 2]) * rot[:, 2]
        first = float(np.dot(rel_plane, y))
        second = float(np.linalg.norm(rel_plane - first * y) ** 2) / C.END_EFFECTOR_LENGTH
        for ins, s in ((full, 1.0), (half, 0.5)):
            assert abs(ins.separation_error - s * first) <= s**2 * second + 1e-12, ins.number
        # Halving gravity halves the error up to that second-order term.
        assert abs(half.separation_error - 0.5 * full.separation_error) <= second + 1e-12


# -- influence matrices ---------------------------------------------------------------

def _state_before(plan: AssemblyPlan, number: int) -> tuple[list[int], list[int]]:
    """Struts installed and nodes present just before install ``number``, from the plan."""
    before = plan.installs[:number - 1]
    installed = [ins.strut for ins in before]
    present = list(plan.truss.base_nodes) + [ins.new_node for ins in before if ins.new_node is not None]
    return installed, present


def _resolve_again(plan: AssemblyPlan, number: int, errors: np.ndarray) -> np.ndarray:
    """Groove displacements of install ``number`` from a fresh solve with strut errors."""
    t = plan.truss
    installed, present = _state_before(plan, number)
    frame, index = build_frame(t, installed, present)
    loads = np.zeros((len(present), 6))
    for element, strut in enumerate(installed):
        loads += frame.misfit_loads(element, errors[strut])
    u = frame.solve(loads)
    out = []
    for node in plan[number].receptacle_nodes:
        rec = t.receptacle(plan[number].strut, node)
        out.append(point_displacement(u, index[node], rec.groove_centre - t.node_pos[node]))
    return np.array(out)


@pytest.mark.parametrize("number", [5, 8, 26, 60, 102])
def test_influence_matches_full_resolve(plan, number):
    t = plan.truss
    rng = np.random.default_rng(SEED + number)
    ins = plan[number]
    installed, present = _state_before(plan, number)
    assert set(ins.deflection.present) == set(present)
    G = ins.deflection.influence
    assert G.shape == (len(ins.receptacle_nodes), 3, t.n_struts)
    # Struts not yet installed have no influence.
    not_yet = sorted(set(range(t.n_struts)) - set(installed))
    assert np.all(G[..., not_yet] == 0.0)
    for _ in range(3):
        e = rng.normal(0.0, LENGTH_SIGMA, t.n_struts)
        fast = G @ e
        slow = _resolve_again(plan, number, e)
        assert np.max(np.abs(slow)) > 1e-6  # the errors do move the receptacles
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)


@pytest.mark.parametrize("number", [5, 26, 102])
def test_gravity_matches_full_resolve(plan, number):
    t = plan.truss
    installed, present = _state_before(plan, number)
    frame, index = build_frame(t, installed, present)
    masses = np.array([C.NODE_MASS + C.RECEPTACLE_MASS * len(t.struts_at(n)) for n in present])
    u = frame.solve(frame.gravity_loads(masses, C.STRUT_MASS / t.length))
    ins = plan[number]
    for r, node in enumerate(ins.receptacle_nodes):
        rec = t.receptacle(ins.strut, node)
        expect = point_displacement(u, index[node], rec.groove_centre - t.node_pos[node])
        np.testing.assert_allclose(ins.deflection.gravity[r], expect, rtol=0, atol=1e-12)


def test_partly_built_truss_does_not_move_at_zero_gravity(plan):
    t = plan.truss
    installed, present = _state_before(plan, 26)
    frame, _ = build_frame(t, installed, present)
    masses = np.full(len(present), C.NODE_MASS)
    assert np.all(frame.solve(frame.gravity_loads(masses, C.STRUT_MASS / t.length, gravity=0.0)) == 0.0)


def test_cantilevered_strut_error_moves_its_node_rigidly(plan):
    # Install 4 (B0-T0) hangs T0 from the clamped base node B0: a statically
    # determinate strut, so a length error e moves T0 and everything on it by exactly
    # e along the strut, without rotation, whatever the stiffness.
    t = plan.truss
    b0, t0 = t.node_id("B0"), t.node_id("T0")
    sid = t.strut_id("B0-T0")
    a = (t.node_pos[t0] - t.node_pos[b0]) / C.STRUT_LENGTH
    five = plan[5]
    assert t0 in five.receptacle_nodes
    e = 0.7e-3
    errors = np.zeros(t.n_struts)
    errors[sid] = e
    # (1) through the stored influence matrix,
    moved = five.deflection.influence @ errors
    for r, node in enumerate(five.receptacle_nodes):
        expect = e * a if node == t0 else np.zeros(3)
        np.testing.assert_allclose(moved[r], expect, rtol=0, atol=1e-9)
    # (2) and for every receptacle of T0 from an independent solve.
    installed, present = _state_before(plan, 5)
    frame, index = build_frame(t, installed, present)
    u = frame.solve(frame.misfit_loads(installed.index(sid), e))
    for strut in t.struts_at(t0):
        rec = t.receptacle(strut, t0)
        d = point_displacement(u, index[t0], rec.groove_centre - t.node_pos[t0])
        np.testing.assert_allclose(d, e * a, rtol=0, atol=1e-9)
    # The base struts' errors go into the clamped rotary base: no motion at all.
    base = [t.strut_id(n) for n in ("B0-B1", "B1-B2", "B0-B2")]
    assert np.max(np.abs(five.deflection.influence[..., base])) < 1e-12
