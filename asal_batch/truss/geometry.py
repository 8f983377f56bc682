"""Geometry of the 102-strut planar tetrahedral truss (paper §1.2; the layout is a choice).

The top layer is a two-ring hexagonal patch of a triangular lattice (19 nodes,
42 struts). Bottom nodes sit under the centroids of the patch's upward-pointing
triangles (12 nodes, 24 struts), each joined to the three corners of its
triangle by core struts (36). All struts are ``STRUT_LENGTH`` long; the depth is
``L*sqrt(2/3)`` so every cell is a regular tetrahedron.

Frames are expressed in the frame of the rotary motion base: origin on the
turntable axis at the height of the bottom layer, +z up (against gravity).

Insertion frames (a documented convention, the paper gives no rule): for every
strut, tool axes at the goal are

* Y along the strut. With X forward and Z up, a right-handed frame puts +Y at
  the robot's *left* (as seen from behind the robot, fig. 17): the "left"
  receptacle is the one at +Y, the "right" at -Y. This is the reading under which
  the paper's §4 formulas hold (yaw > 0 when x_left < x_right, roll > 0 when
  z_left > z_right, both right-hand rotations about Z and X);
* Z normal to the insertion plane, pointing from the approach side to the plane:
  up for top-layer and core struts (the approach runs below them, inside the
  truss), down for bottom-layer struts (the approach runs above them, inside);
* X = Y x Z, the approach direction: first the horizontal direction normal to the
  strut that points toward the turntable axis (the robot works from outside, the
  rotary base presents the unfinished rim; radial struts, for which "inward" is
  undecided, approach counter-clockwise about the axis), then X and Z are turned
  about the strut by ``constants.APPROACH_ELEVATION_DEG`` of its layer, so that
  the node's other receptacles stay out of the cameras' view of the targets.

The target normals are -X, so the insertion plane (spanned by Y and X) contains
the strut centreline and both target normals, as the paper's §2 defines it.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from asal_batch import constants as C


@dataclasses.dataclass(frozen=True)
class Strut:
    """One strut: id, name, the two nodes it joins and its layer."""

    id: int
    name: str
    node_a: int
    node_b: int
    layer: str  # "top", "bottom" or "core"


@dataclasses.dataclass(frozen=True)
class Receptacle:
    """One strut end: a receptacle on a node, its vee-groove frame and its target.

    Attributes:
        strut: Strut id.
        node: Node id carrying the receptacle.
        axis: Unit vector from the node centre into the strut (receptacle axis,
            normal of the vee groove).
        groove_centre: Centre of the vee groove on the axis [m].
        target_centre: Centre of the target's face [m].
        target_u: Target in-plane axis along ``axis``.
        target_v: Target in-plane axis, ``normal x u``.
        target_normal: Outward face normal (toward the approaching robot).
    """

    strut: int
    node: int
    axis: np.ndarray
    groove_centre: np.ndarray
    target_centre: np.ndarray
    target_u: np.ndarray
    target_v: np.ndarray
    target_normal: np.ndarray

    def target_dots(self) -> np.ndarray:
        """World positions of the target's dot centres, shape (n_dots, 3) [m]."""
        uv = np.asarray(C.TARGET_DOTS_IN) * C.INCH
        return self.target_centre + uv[:, :1] * self.target_u + uv[:, 1:] * self.target_v


def pitch_matrix(pitch: float) -> np.ndarray:
    """Rotation about the tool Y axis; positive pitch raises the camera axis (+X toward +Z)."""
    c, s = math.cos(pitch), math.sin(pitch)
    # A rotation by -pitch about +Y maps X to (cos, 0, +sin).
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def aim_pitch(range_in: float, depth_in: float = C.APPROACH_DEPTH_IN) -> float:
    """Pitch [rad] that points the cameras at the targets' nominal centres.

    The targets are ``depth_in`` above the tool centreline and their faces
    ``range_in`` ahead of the cameras; the cameras sit ``CAMERA_HEIGHT_IN`` above
    the centreline and ``CAMERA_SETBACK_IN`` behind the tool origin, and pitching
    about the tool origin moves them, hence the fixed-point iteration.
    """
    cam = np.array([-C.CAMERA_SETBACK_IN, C.CAMERA_HEIGHT_IN])  # (x, z) in the tool frame [in]
    tgt = np.array([range_in - C.TARGET_FACE_SETBACK_IN, depth_in])
    pitch = 0.0
    for _ in range(20):
        c, s = math.cos(pitch), math.sin(pitch)
        cx, cz = c * cam[0] - s * cam[1], s * cam[0] + c * cam[1]
        new = math.atan2(tgt[1] - cz, tgt[0] - cx)
        if abs(new - pitch) < 1e-12:
            break
        pitch = new
    return pitch


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _ring_angle(xy: np.ndarray) -> tuple[float, float]:
    """Sort key of a lattice point: ring (radius), then angle."""
    rad = round(float(np.hypot(*xy)), 9)
    ang = math.atan2(xy[1], xy[0]) % (2 * math.pi)
    return (rad, round(ang, 9))


def _lattice_nodes(rings: int) -> tuple[list[np.ndarray], list[tuple[np.ndarray, list[int]]]]:
    """Node positions of both layers in units of the strut length (x, y).

    Returns:
        ``(top_xy, bottom)``: the top layer's points, ordered by ring then by angle
        (so T0 is the centre and T1..T6 the first ring), and the bottom nodes as
        ``(xy, corner top-node ids)`` at the centroids of the upward triangles.
    """
    e1 = np.array([1.0, 0.0])
    e2 = np.array([0.5, math.sqrt(3.0) / 2.0])
    # Top layer: axial lattice coordinates inside the hexagon.
    axial = [
        (q, r)
        for q in range(-rings, rings + 1)
        for r in range(-rings, rings + 1)
        if abs(q) <= rings and abs(r) <= rings and abs(q + r) <= rings
    ]
    top_xy = sorted((q * e1 + r * e2 for q, r in axial), key=_ring_angle)
    top_key = {tuple(np.round(p, 9)): i for i, p in enumerate(top_xy)}
    # Bottom layer: centroids of upward triangles p, p+e1, p+e2 in the patch.
    tris = []
    for q, r in axial:
        corners = [(q, r), (q + 1, r), (q, r + 1)]
        if all(c in set(axial) for c in corners):
            tris.append([top_key[tuple(np.round(c[0] * e1 + c[1] * e2, 9))] for c in corners])
    bottom = sorted(
        ((np.mean([top_xy[i] for i in tri], axis=0), tri) for tri in tris),
        key=lambda t: _ring_angle(t[0]),
    )
    return top_xy, bottom


def _strut_pairs(pos: np.ndarray, n_top: int, bottom: list, length: float) -> list[tuple[int, int, str]]:
    """Node pairs and layers of all struts: top-layer and bottom-layer neighbours one
    strut length apart, then each bottom node to the corners of its triangle."""
    pairs: list[tuple[int, int, str]] = []
    for i in range(n_top):
        for j in range(i + 1, n_top):
            if abs(np.linalg.norm(pos[i] - pos[j]) - length) < 1e-9:
                pairs.append((i, j, "top"))
    nb = len(bottom)
    for i in range(nb):
        for j in range(i + 1, nb):
            if abs(np.linalg.norm(pos[n_top + i] - pos[n_top + j]) - length) < 1e-9:
                pairs.append((n_top + i, n_top + j, "bottom"))
    for b, (_, tri) in enumerate(bottom):
        for t in sorted(tri):
            pairs.append((n_top + b, t, "core"))
    return pairs


class Truss:
    """Nodes, struts, receptacles and insertion frames of the truss.

    Use :func:`default_truss` for the paper's truss; the class is immutable in
    practice (arrays are read-only).
    """

    def __init__(self, length: float = C.STRUT_LENGTH, rings: int = C.TOP_RINGS):
        """Build the planar tetrahedral truss.

        Args:
            length: Strut length [m].
            rings: Rings of the hexagonal top layer around its centre node.
        """
        self.length = float(length)
        self.depth = self.length * math.sqrt(2.0 / 3.0)
        top_xy, bottom = _lattice_nodes(rings)
        n_top = len(top_xy)
        xyz = [np.array([p[0], p[1], 1.0]) for p in top_xy]  # z in units of depth
        xyz += [np.array([p[0], p[1], 0.0]) for p, _ in bottom]
        pos = np.array(xyz)
        pos[:, :2] *= self.length
        pos[:, 2] *= self.depth
        self.node_pos = pos
        self.node_pos.setflags(write=False)
        self.node_names = [f"T{i}" for i in range(n_top)] + [f"B{i}" for i in range(len(bottom))]
        self.node_layer = ["top"] * n_top + ["bottom"] * len(bottom)
        pairs = _strut_pairs(pos, n_top, bottom, self.length)
        self.struts = [
            Strut(k, f"{self.node_names[a]}-{self.node_names[b]}", a, b, layer)
            for k, (a, b, layer) in enumerate(pairs)
        ]
        self._by_name = {}
        for s in self.struts:
            self._by_name[s.name] = s.id
            na, nb_ = s.name.split("-")
            self._by_name[f"{nb_}-{na}"] = s.id
        self.base_nodes = tuple(n_top + i for i in range(3))  # B0..B2 around the centre

    # -- lookups -----------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return len(self.node_pos)

    @property
    def n_struts(self) -> int:
        """Number of struts."""
        return len(self.struts)

    def node_id(self, name: str) -> int:
        """Node id from its name (``T0``..``T18``, ``B0``..``B11``)."""
        try:
            return self.node_names.index(name)
        except ValueError:
            raise KeyError(f"unknown node {name!r}; nodes are T0..T{self.node_layer.count('top') - 1}"
                           f" and B0..B{self.node_layer.count('bottom') - 1}") from None

    def strut_id(self, ref: str | int) -> int:
        """Strut id from an id, a numeric string, or a node-pair name like ``B0-T0``."""
        if isinstance(ref, (int, np.integer)) or (isinstance(ref, str) and ref.strip().isdigit()):
            k = int(ref)
            if not 0 <= k < self.n_struts:
                raise KeyError(f"unknown strut id {k}; ids are 0..{self.n_struts - 1}")
            return k
        key = str(ref).strip().upper()
        if key not in self._by_name:
            raise KeyError(f"unknown strut {ref!r}; name a strut by its two nodes, e.g. 'B0-B1'")
        return self._by_name[key]

    def struts_at(self, node: int) -> list[int]:
        """Ids of all struts incident to a node."""
        return [s.id for s in self.struts if node in (s.node_a, s.node_b)]

    def span(self) -> float:
        """Largest horizontal distance between two nodes [m]."""
        xy = self.node_pos[:, :2]
        return float(np.max(np.linalg.norm(xy[:, None] - xy[None], axis=-1)))

    # -- frames ------------------------------------------------------------------
    @functools.lru_cache(maxsize=None)
    def insertion_frame(self, strut: int) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Goal tool frame of a strut in the undeflected truss.

        Args:
            strut: Strut id.

        Returns:
            ``(origin, R, left_node, right_node)``: origin midway between the two
            groove centres [m]; ``R`` a 3x3 rotation whose columns are the tool
            X, Y, Z axes in the base frame; the node ids at +Y (left) and -Y (right).
        """
        s = self.struts[strut]
        pa, pb = self.node_pos[s.node_a], self.node_pos[s.node_b]
        a = _unit(pb - pa)
        up = np.array([0.0, 0.0, 1.0])
        n = _unit(up - a * a[2])
        z_axis = -n if s.layer == "bottom" else n
        mid = 0.5 * (pa + pb)
        inward = -np.array([mid[0], mid[1], 0.0])
        y_axis = a
        x_axis = np.cross(y_axis, z_axis)
        side = float(np.dot(x_axis, inward))
        if abs(side) < 1e-6 * self.length:
            # Radial strut: approach counter-clockwise about the turntable axis.
            ccw = np.cross(up, -inward) if np.linalg.norm(inward) > 1e-9 else np.array([0.0, 1.0, 0.0])
            side = float(np.dot(x_axis, ccw))
        if side < 0:
            y_axis = -y_axis
            x_axis = np.cross(y_axis, z_axis)
        # Tilt the approach about the strut axis toward the plane normal (see
        # constants.APPROACH_ELEVATION_DEG): keeps neighbouring receptacles of the
        # node out of the cameras' line of sight to the targets.
        elev = math.radians(C.APPROACH_ELEVATION_DEG[s.layer])
        x_axis, z_axis = (math.cos(elev) * x_axis + math.sin(elev) * z_axis,
                          -math.sin(elev) * x_axis + math.cos(elev) * z_axis)
        rot = np.stack([x_axis, y_axis, z_axis], axis=1)
        left, right = (s.node_b, s.node_a) if np.dot(pb - pa, y_axis) > 0 else (s.node_a, s.node_b)
        origin = mid.copy()
        for arr in (origin, rot):
            arr.setflags(write=False)
        return origin, rot, left, right

    @functools.lru_cache(maxsize=None)
    def receptacle(self, strut: int, node: int) -> Receptacle:
        """Receptacle of ``strut`` on ``node``, with its vee-groove and target frames."""
        s = self.struts[strut]
        if node not in (s.node_a, s.node_b):
            raise KeyError(f"strut {s.name} has no end at node {self.node_names[node]}")
        other = s.node_b if node == s.node_a else s.node_a
        p = self.node_pos[node]
        u = _unit(self.node_pos[other] - p)
        _, rot, _, _ = self.insertion_frame(strut)
        x_axis = rot[:, 0]
        w = -x_axis
        v = np.cross(w, u)
        return Receptacle(
            strut=strut,
            node=node,
            axis=u,
            groove_centre=p + C.RECEPTACLE_GROOVE_OFFSET * u,
            target_centre=p + C.TARGET_CENTRE_OFFSET * u - C.TARGET_FACE_SETBACK_IN * C.INCH * x_axis,
            target_u=u,
            target_v=v,
            target_normal=w,
        )

    def tool_pose(self, strut: int, range_in: float, depth_in: float = C.APPROACH_DEPTH_IN,
                  aim: bool = False) -> np.ndarray:
        """Tool pose (4x4) a given distance in front of and below a strut's goal.

        Args:
            strut: Strut id.
            range_in: Distance back from the goal along -X [in].
            depth_in: Distance below the insertion plane along -Z [in].
            aim: Pitch the end-effector about its Y axis so that the cameras look at
                the targets' expected centres (paper §5.1: the robot pitches the
                end-effector to keep the targets in view).

        Returns:
            Homogeneous transform of the tool frame in the base frame.
        """
        origin, rot, _, _ = self.insertion_frame(strut)
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = origin - range_in * C.INCH * rot[:, 0] - depth_in * C.INCH * rot[:, 2]
        if aim:
            pose[:3, :3] = rot @ pitch_matrix(aim_pitch(range_in, depth_in))
        return pose

    def local_pose(self, strut: int, pose: np.ndarray) -> np.ndarray:
        """A base-frame pose (4x4) expressed in the strut's install (goal) frame."""
        origin, rot, _, _ = self.insertion_frame(strut)
        out = np.eye(4)
        out[:3, :3] = rot.T @ pose[:3, :3]
        out[:3, 3] = rot.T @ (pose[:3, 3] - origin)
        return out

    def vap_pose(self, strut: int) -> np.ndarray:
        """Nominal vision approach point (pose A): 12 in out, 3.8 in below, aimed."""
        return self.tool_pose(strut, C.VAP_RANGE_IN, aim=True)

    def pose_e(self, strut: int) -> np.ndarray:
        """Nominal pose E: 5.75 in out, 3.8 in below, with the pitch that keeps the
        targets in view (the accumulated pitch the grasp sequence removes)."""
        return self.tool_pose(strut, C.POSE_E_RANGE_IN, aim=True)

    def goal_pose(self, strut: int) -> np.ndarray:
        """Goal tool frame of a strut (4x4): fingers on both grooves, in the plane."""
        return self.tool_pose(strut, 0.0, 0.0)


@functools.lru_cache(maxsize=1)
def default_truss() -> Truss:
    """The paper's truss: 2 m struts, two-ring hexagonal top layer (cached)."""
    return Truss()
