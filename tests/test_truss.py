"""Geometry of the 102-strut planar tetrahedral truss (paper §1.2).

Each test checks one property the rest of the simulator relies on: the counts and
lengths the paper and the Langley reports give, the insertion-frame convention
(:mod:`asal_batch.truss.geometry`; tool frame of paper §3), the receptacle hardware offsets, and the target pattern's lack of
symmetry (which is what lets the vision tell a receptacle from its twin on the
opposite side of a node).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.truss.geometry import Truss, default_truss


@pytest.fixture(scope="module")
def truss() -> Truss:
    return default_truss()


def _all_receptacles(truss: Truss):
    for s in truss.struts:
        for n in (s.node_a, s.node_b):
            yield s, truss.receptacle(s.id, n)


# -- counts and dimensions ---------------------------------------------------------

def test_node_and_strut_counts(truss):
    assert truss.n_nodes == C.N_NODES == 31
    assert truss.n_struts == C.N_STRUTS == 102
    layers = [s.layer for s in truss.struts]
    assert layers.count("top") == 42
    assert layers.count("bottom") == 24
    assert layers.count("core") == 36
    assert truss.node_layer.count("top") == 19
    assert truss.node_layer.count("bottom") == 12


def test_struts_join_the_right_layers_and_are_unique(truss):
    pairs = {frozenset((s.node_a, s.node_b)) for s in truss.struts}
    assert len(pairs) == truss.n_struts  # no strut listed twice
    for s in truss.struts:
        la, lb = truss.node_layer[s.node_a], truss.node_layer[s.node_b]
        expected = {"top": {"top"}, "bottom": {"bottom"}, "core": {"top", "bottom"}}[s.layer]
        assert {la, lb} == expected, s.name


def test_every_strut_is_two_metres(truss):
    lengths = np.array([np.linalg.norm(truss.node_pos[s.node_b] - truss.node_pos[s.node_a])
                        for s in truss.struts])
    np.testing.assert_allclose(lengths, C.STRUT_LENGTH, rtol=0, atol=1e-9)
    assert C.STRUT_LENGTH == 2.0


def test_no_two_metre_pair_is_missing_a_strut(truss):
    # Every node pair at strut length is a strut: the truss is fully triangulated.
    pos = truss.node_pos
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    pairs = {(i, j) for i, j in zip(*np.nonzero(np.abs(d - truss.length) < 1e-9)) if i < j}
    struts = {tuple(sorted((s.node_a, s.node_b))) for s in truss.struts}
    assert pairs == struts


def test_span_and_depth(truss):
    assert truss.span() == pytest.approx(8.0, abs=1e-9)
    assert truss.span() == pytest.approx(C.TRUSS_SPAN, abs=1e-9)
    depth = C.STRUT_LENGTH * math.sqrt(2.0 / 3.0)
    assert truss.depth == pytest.approx(depth, abs=1e-12)
    assert C.TRUSS_DEPTH == pytest.approx(depth, abs=1e-12)
    z = truss.node_pos[:, 2]
    top = np.array([lay == "top" for lay in truss.node_layer])
    np.testing.assert_allclose(z[top], depth, atol=1e-12)
    np.testing.assert_allclose(z[~top], 0.0, atol=1e-12)


def test_centre_and_base_nodes(truss):
    # T0 is the top centre node; the three base nodes surround the turntable axis.
    t0 = truss.node_id("T0")
    np.testing.assert_allclose(truss.node_pos[t0, :2], 0.0, atol=1e-12)
    assert [truss.node_names[n] for n in truss.base_nodes] == ["B0", "B1", "B2"]
    for n in truss.base_nodes:
        assert truss.struts[truss.strut_id(f"{truss.node_names[n]}-T0")].layer == "core"
        assert np.linalg.norm(truss.node_pos[n, :2]) == pytest.approx(truss.length / math.sqrt(3))


def test_lookups(truss):
    assert truss.strut_id("B0-T0") == truss.strut_id("t0-b0") == truss.strut_id(truss.strut_id("B0-T0"))
    with pytest.raises(KeyError):
        truss.strut_id("T7-T8")  # both ring-2 edge nodes, 2*sqrt(3) m apart: no strut
    with pytest.raises(KeyError):
        truss.strut_id(102)
    with pytest.raises(KeyError):
        truss.node_id("T19")


# -- insertion frames (paper §3 tool frame) --------------------------------------------

def _approach_elevation_deg(layer: str) -> float:
    # The tilt of the approach out of the horizontal, per strut layer (a choice).
    return C.APPROACH_ELEVATION_DEG[layer]


def test_insertion_frames(truss):
    up = np.array([0.0, 0.0, 1.0])
    for s in truss.struts:
        origin, rot, left, right = truss.insertion_frame(s.id)
        x, y, z = rot[:, 0], rot[:, 1], rot[:, 2]
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12, err_msg=s.name)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12), s.name  # right-handed
        # The approach X is horizontal, tilted about the strut by the layer's
        # approach elevation (a choice in constants; 0 = horizontal, the core struts),
        # and its horizontal part points toward the turntable axis.
        elevation = _approach_elevation_deg(s.layer)
        if s.layer != "core":
            assert abs(truss.node_pos[s.node_a, 2] - truss.node_pos[s.node_b, 2]) < 1e-12
        assert math.degrees(math.asin(abs(x[2]))) == pytest.approx(abs(elevation), abs=1e-9), s.name
        mid = 0.5 * (truss.node_pos[s.node_a] + truss.node_pos[s.node_b])
        inward = -np.array([mid[0], mid[1], 0.0])
        if abs(np.dot(np.cross(y, up), inward)) > 1e-6:
            assert np.dot(x[:2], inward[:2]) > 0, s.name
        else:  # radial strut: counter-clockwise about the axis
            assert np.dot(x, np.cross(up, -inward)) > 0, s.name
        a = truss.node_pos[s.node_b] - truss.node_pos[s.node_a]
        a /= np.linalg.norm(a)
        assert abs(abs(np.dot(y, a)) - 1.0) < 1e-12, s.name  # Y along the strut
        assert abs(np.dot(z, a)) < 1e-12, s.name  # Z normal to the strut
        # Z points from the approach side into the plane: up for top/core, down for bottom.
        assert np.dot(z, up) * (-1 if s.layer == "bottom" else 1) > 0, s.name
        # geometry.py's convention: with X forward and Z up, the "left" node is at +Y.
        assert {left, right} == {s.node_a, s.node_b}, s.name
        assert np.dot(truss.node_pos[left] - truss.node_pos[right], y) == pytest.approx(truss.length)
        # The origin is midway between the grooves.
        g = [truss.receptacle(s.id, n).groove_centre for n in (left, right)]
        np.testing.assert_allclose(origin, 0.5 * (g[0] + g[1]), atol=1e-12)


def test_target_normals_lie_in_the_insertion_plane(truss):
    for s, rec in _all_receptacles(truss):
        _, rot, _, _ = truss.insertion_frame(s.id)
        np.testing.assert_allclose(rec.target_normal, -rot[:, 0], atol=1e-12, err_msg=s.name)
        # In the plane spanned by X and Y: no component along its normal Z.
        assert abs(np.dot(rec.target_normal, rot[:, 2])) < 1e-12, s.name
        # Facing the robot, which approaches along +X.
        assert np.dot(rec.target_normal, rot[:, 0]) == pytest.approx(-1.0)


def test_groove_centres_along_the_strut(truss):
    for s, rec in _all_receptacles(truss):
        other = s.node_b if rec.node == s.node_a else s.node_a
        p, q = truss.node_pos[rec.node], truss.node_pos[other]
        expect = p + C.RECEPTACLE_GROOVE_OFFSET * (q - p) / np.linalg.norm(q - p)
        np.testing.assert_allclose(rec.groove_centre, expect, atol=1e-12, err_msg=s.name)
        assert np.linalg.norm(rec.groove_centre - p) == pytest.approx(C.RECEPTACLE_GROOVE_OFFSET, abs=1e-12)
    # The two grooves of a strut are exactly one end-effector length apart.
    for s in truss.struts:
        g = [truss.receptacle(s.id, n).groove_centre for n in (s.node_a, s.node_b)]
        assert np.linalg.norm(g[1] - g[0]) == pytest.approx(C.END_EFFECTOR_LENGTH, abs=1e-12)


def test_target_frames_follow_the_pattern_convention(truss):
    # (u, v, w): u along the receptacle axis into the strut, v = w x u, w the face normal.
    uv = np.asarray(C.TARGET_DOTS_IN) * C.INCH
    for s, rec in _all_receptacles(truss):
        frame = np.stack([rec.target_u, rec.target_v, rec.target_normal], axis=1)
        np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
        assert np.linalg.det(frame) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(rec.target_u, rec.axis, atol=1e-12)
        rel = rec.target_dots() - rec.target_centre
        np.testing.assert_allclose(rel @ rec.target_u, uv[:, 0], atol=1e-12)
        np.testing.assert_allclose(rel @ rec.target_v, uv[:, 1], atol=1e-12)
        np.testing.assert_allclose(rel @ rec.target_normal, 0.0, atol=1e-12)


# -- target pattern asymmetry (paper §7, §9; constants.TARGET_DOTS_IN) ----------------

def _best_match(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest, over all dot permutations, of the largest dot-to-dot distance."""
    return min(float(np.max(np.linalg.norm(a[list(p)] - b, axis=1)))
               for p in itertools.permutations(range(len(a))))


def _orthogonal_maps():
    """The non-identity rotations and mirrors of the plane that could alias a dot pattern."""
    maps = {}
    for k in (1, 2, 3):
        c, s = math.cos(k * math.pi / 2), math.sin(k * math.pi / 2)
        maps[f"rotate {90 * k} deg"] = np.array([[c, -s], [s, c]])
    maps["mirror u"] = np.diag([-1.0, 1.0])
    maps["mirror v"] = np.diag([1.0, -1.0])
    maps["mirror diagonal"] = np.array([[0.0, 1.0], [1.0, 0.0]])
    maps["mirror antidiagonal"] = np.array([[0.0, -1.0], [-1.0, 0.0]])
    return maps


def test_best_match_detects_a_symmetric_pattern():
    # The checker itself: a plain rectangle (no key dot) is 180-deg symmetric.
    rect = np.asarray(C.TARGET_DOTS_IN[:4])
    assert _best_match(rect @ np.diag([-1.0, -1.0]).T, rect) < 1e-12
    assert _best_match(rect @ np.diag([-1.0, 1.0]).T, rect) < 1e-12


@pytest.mark.parametrize("about", ["target centre", "dot centroid"])
def test_target_pattern_has_no_rotational_or_mirror_symmetry(about):
    dots = np.asarray(C.TARGET_DOTS_IN, dtype=float)
    if about == "dot centroid":
        dots = dots - dots.mean(axis=0)  # symmetry of the shape alone, wherever it sits
    for name, m in _orthogonal_maps().items():
        # Distinct by far more than a dot radius, so fabrication error cannot alias it.
        gap = _best_match(dots @ m.T, dots)
        assert gap > C.TARGET_DOT_DIAMETER_IN, f"{name}: pattern matches itself within {gap:.3f} in"


def test_receptacle_turned_180_deg_is_told_apart():
    # The same part on the opposite side of a node is turned 180 deg about its normal:
    # its dots, expressed in the first part's target axes, are the pattern negated.
    dots = np.asarray(C.TARGET_DOTS_IN, dtype=float)
    turned = -dots
    assert _best_match(turned, dots) > C.TARGET_DOT_DIAMETER_IN
    # The key dot (the one off the rectangle's corners) lands in the opposite corner.
    key = dots[4]
    assert np.sign(turned[4]).tolist() == (-np.sign(key)).tolist()


def test_other_truss_sizes_build():
    # The class is general: a one-ring patch has 7 top nodes and 3 upward triangles.
    small = Truss(rings=1)
    assert small.node_layer.count("top") == 7
    assert small.node_layer.count("bottom") == 3
    assert small.n_struts == 12 + 3 + 9
    assert small.span() == pytest.approx(2 * small.length)
