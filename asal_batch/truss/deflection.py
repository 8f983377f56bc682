"""Gravity deflection of the partly built truss: a linear 3-D frame model.

Model (documented choices; the paper only says deflection dominates in 1 g):

* Struts are Euler-Bernoulli beams between node centres (12 DOF elements, axial,
  torsion and bending about both axes), section and mass from
  :mod:`asal_batch.constants`; their weight is a uniform load with its consistent
  nodal forces and moments.
* Joints are rigid (the locking joint clamps the strut to the receptacle); nodes
  with all their receptacles are lumped masses at the node centre; receptacles
  move rigidly with their node (translation plus small rotation x offset).
* The three base nodes are clamped by the rotary motion base.
* Each strut is installed stress-free in the nominal geometry, so the deflection
  at an install step is the linear solution of the structure present at that step
  under its own weight; it is proportional to ``gravity_scale``.
* A strut-length error ``e`` acts as a misfit: equal and opposite axial forces
  ``EA e / L`` at its ends. A statically determinate (cantilevered) strut then
  moves its free node by exactly ``e``; redundant struts share it.

Because everything is linear, the receptacle positions of an install step are

    p = p_nominal + gravity_scale * d_gravity + G @ strut_length_errors

with a precomputed influence matrix ``G`` per step, which is what the batch runs
use (one matrix product in JAX for a whole batch of fabrication draws).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg

from asal_batch import constants as C


def _local_stiffness(length: float, sec: dict[str, float]) -> np.ndarray:
    """12x12 stiffness of a prismatic 3-D beam in its local axes (x along the beam)."""
    E, G, A, I, J = sec["E"], sec["G"], sec["A"], sec["I"], sec["J"]
    L = length
    k = np.zeros((12, 12))
    ea = E * A / L
    gj = G * J / L
    k[np.ix_([0, 6], [0, 6])] = ea * np.array([[1, -1], [-1, 1]])
    k[np.ix_([3, 9], [3, 9])] = gj * np.array([[1, -1], [-1, 1]])
    b = E * I / L**3
    # Bending in the local x-y plane: DOFs v1, thz1, v2, thz2.
    kb = b * np.array([
        [12, 6 * L, -12, 6 * L],
        [6 * L, 4 * L**2, -6 * L, 2 * L**2],
        [-12, -6 * L, 12, -6 * L],
        [6 * L, 2 * L**2, -6 * L, 4 * L**2],
    ])
    k[np.ix_([1, 5, 7, 11], [1, 5, 7, 11])] = kb
    # Bending in the local x-z plane: DOFs w1, thy1, w2, thy2 (opposite sign coupling).
    s = np.diag([1, -1, 1, -1])
    k[np.ix_([2, 4, 8, 10], [2, 4, 8, 10])] = s @ kb @ s
    return k


def _local_axes(axis: np.ndarray) -> np.ndarray:
    """Rotation whose rows are a beam's local x (along ``axis``), y and z."""
    x = axis / np.linalg.norm(axis)
    ref = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = np.cross(ref, x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z])


class FrameModel:
    """A linear elastic 3-D frame: nodes with 6 DOF, beam elements, clamped supports.

    Attributes:
        pos: Node positions (n, 3) [m].
        elements: Element node pairs (m, 2).
        fixed: Indices of clamped nodes.
    """

    def __init__(self, pos: np.ndarray, elements: list[tuple[int, int]], fixed: list[int],
                 section: dict[str, float] | None = None):
        """Assemble the stiffness matrix.

        Args:
            pos: Node positions (n, 3) [m].
            elements: Beam elements as (node_i, node_j) pairs.
            fixed: Clamped nodes (all six DOF held).
            section: Section properties as from :func:`constants.strut_section`.

        Raises:
            ValueError: If the structure is a mechanism (singular stiffness), for
                example a node connected to nothing and not clamped.
        """
        self.pos = np.asarray(pos, dtype=float)
        self.elements = np.asarray(elements, dtype=int).reshape(-1, 2)
        self.fixed = sorted(set(int(f) for f in fixed))
        self.section = section or C.strut_section()
        n = len(self.pos)
        self.n_dof = 6 * n
        K = np.zeros((self.n_dof, self.n_dof))
        self._T = []
        for i, j in self.elements:
            d = self.pos[j] - self.pos[i]
            L = float(np.linalg.norm(d))
            R = _local_axes(d)
            T = np.kron(np.eye(4), R)
            kg = T.T @ _local_stiffness(L, self.section) @ T
            idx = np.r_[6 * i:6 * i + 6, 6 * j:6 * j + 6]
            K[np.ix_(idx, idx)] += kg
            self._T.append(T)
        self.K = K
        fixed_dofs = {6 * f + d for f in self.fixed for d in range(6)}
        self.free = np.array([d for d in range(self.n_dof) if d not in fixed_dofs], dtype=int)
        kff = K[np.ix_(self.free, self.free)]
        try:
            self._chol = scipy.linalg.cho_factor(kff)
        except np.linalg.LinAlgError:
            raise ValueError("the frame is a mechanism: some node is neither clamped nor held by "
                             "enough struts") from None

    def solve(self, loads: np.ndarray) -> np.ndarray:
        """Nodal displacements for nodal loads.

        Args:
            loads: Forces and moments, shape (n, 6) or (n_dof, k) for k load cases.

        Returns:
            Displacements (translations, small rotations) of the same shape.
        """
        f = np.asarray(loads, dtype=float)
        shape = f.shape
        f = f.reshape(self.n_dof, -1)
        u = np.zeros_like(f)
        u[self.free] = scipy.linalg.cho_solve(self._chol, f[self.free])
        return u.reshape(shape)

    def gravity_loads(self, node_mass: np.ndarray, strut_mass_per_length: float,
                      gravity: float = C.G0) -> np.ndarray:
        """Nodal loads (n, 6) of lumped node masses and uniformly heavy beams in -z."""
        f = np.zeros((len(self.pos), 6))
        f[:, 2] -= np.asarray(node_mass) * gravity
        q = np.array([0.0, 0.0, -strut_mass_per_length * gravity])
        for i, j in self.elements:
            d = self.pos[j] - self.pos[i]
            L = float(np.linalg.norm(d))
            a = d / L
            f[i, :3] += q * L / 2
            f[j, :3] += q * L / 2
            m = L**2 / 12.0 * np.cross(a, q)
            f[i, 3:] += m
            f[j, 3:] -= m
        return f

    def misfit_loads(self, element: int, length_error: float) -> np.ndarray:
        """Nodal loads (n, 6) equivalent to element ``element`` being ``length_error`` too long."""
        i, j = self.elements[element]
        d = self.pos[j] - self.pos[i]
        L = float(np.linalg.norm(d))
        a = d / L
        k_ax = self.section["E"] * self.section["A"] / L
        f = np.zeros((len(self.pos), 6))
        f[i, :3] -= k_ax * length_error * a
        f[j, :3] += k_ax * length_error * a
        return f


def point_displacement(u_nodes: np.ndarray, node: int, offset: np.ndarray) -> np.ndarray:
    """Displacement of a point rigidly attached to a node: u + theta x r."""
    u = u_nodes[node]
    return u[:3] + np.cross(u[3:], offset)


@dataclasses.dataclass(frozen=True)
class StepDeflection:
    """Deflection state of the truss just before one install.

    Attributes:
        install: Install number (1-based).
        receptacle_nodes: Node ids of the install's receptacles, (left, right) or
            (the single node,).
        gravity: Receptacle groove-centre displacement in 1 g, (n_rec, 3) [m].
        target_gravity: Target-centre displacement in 1 g, (n_rec, 3) [m].
        influence: d(groove-centre position)/d(strut length error), (n_rec, 3, 102).
        compliance: Translational compliance of each groove centre, (n_rec, 3, 3) [m/N].
        nodes_gravity: Displacement and small rotation of every truss node in 1 g,
            (n_nodes, 6); zero for nodes not yet present.
        present: Ids of the nodes present at this step.
    """

    install: int
    receptacle_nodes: tuple[int, ...]
    gravity: np.ndarray
    target_gravity: np.ndarray
    influence: np.ndarray
    compliance: np.ndarray
    nodes_gravity: np.ndarray
    present: tuple[int, ...]


def node_masses(truss, nodes: list[int]) -> np.ndarray:
    """Lumped mass of each listed node: the node plus all its receptacles [kg]."""
    return np.array([C.NODE_MASS + C.RECEPTACLE_MASS * len(truss.struts_at(n)) for n in nodes])


def build_frame(truss, installed: list[int], present_nodes: list[int]) -> tuple[FrameModel, dict[int, int]]:
    """Frame model of the partly built truss.

    Args:
        truss: A :class:`~asal_batch.truss.geometry.Truss`.
        installed: Ids of the struts already installed.
        present_nodes: Ids of the nodes present (base nodes and attached ones).

    Returns:
        The frame model (its nodes are ``present_nodes`` in order) and the map
        from truss node id to frame node index.
    """
    index = {n: k for k, n in enumerate(present_nodes)}
    elements = [(index[truss.struts[s].node_a], index[truss.struts[s].node_b]) for s in installed]
    fixed = [index[n] for n in truss.base_nodes if n in index]
    return FrameModel(truss.node_pos[present_nodes], elements, fixed), index


def step_deflection(truss, install: int, installed: list[int], present_nodes: list[int],
                    receptacles: list) -> StepDeflection:
    """Gravity displacement, influence matrix and compliance for one install step.

    Args:
        truss: The truss.
        install: Install number (1-based), stored for reference.
        installed: Struts installed before this step.
        present_nodes: Nodes present before this step.
        receptacles: The :class:`Receptacle` objects the install captures.

    Returns:
        The :class:`StepDeflection` of the step.
    """
    frame, index = build_frame(truss, installed, present_nodes)
    w = C.STRUT_MASS / truss.length
    u_g = frame.solve(frame.gravity_loads(node_masses(truss, present_nodes), w))
    n_rec = len(receptacles)
    grav = np.zeros((n_rec, 3))
    tgrav = np.zeros((n_rec, 3))
    infl = np.zeros((n_rec, 3, truss.n_struts))
    comp = np.zeros((n_rec, 3, 3))
    # Unit misfit of every installed strut, solved together (one back-substitution).
    if installed:
        f = np.stack([frame.misfit_loads(e, 1.0).reshape(-1) for e in range(len(installed))], axis=1)
        u_e = frame.solve(f).reshape(len(present_nodes), 6, len(installed))
    for r, rec in enumerate(receptacles):
        k = index[rec.node]
        off = rec.groove_centre - truss.node_pos[rec.node]
        toff = rec.target_centre - truss.node_pos[rec.node]
        grav[r] = point_displacement(u_g, k, off)
        tgrav[r] = point_displacement(u_g, k, toff)
        for e, s in enumerate(installed):
            infl[r, :, s] = point_displacement(u_e[..., e], k, off)
        # Compliance: unit forces at the groove centre (force plus its moment about the node).
        loads = np.zeros((frame.n_dof, 3))
        for d in range(3):
            fvec = np.eye(3)[d]
            loads[6 * k:6 * k + 3, d] = fvec
            loads[6 * k + 3:6 * k + 6, d] = np.cross(off, fvec)
        u_c = frame.solve(loads).reshape(len(present_nodes), 6, 3)
        comp[r] = np.stack([point_displacement(u_c[..., d], k, off) for d in range(3)], axis=1)
    nodes = np.zeros((truss.n_nodes, 6))
    nodes[present_nodes] = u_g
    return StepDeflection(install, tuple(rec.node for rec in receptacles), grav, tgrav, infl, comp,
                          nodes, tuple(present_nodes))


@dataclasses.dataclass(frozen=True)
class PivotCompliance:
    """A receptacle's compliance as a pivot about its most firmly held neighbour.

    Attributes:
        node: The pivot's node (the installed neighbour that sags least).
        pivot: Pivot position, base frame [m].
        axes: Rows: the two hinge axes and the arm direction (pivot to groove).
        stiffness: Hinge stiffness about each hinge axis [N m/rad] and slide
            stiffness along the arm [N/m] from the frame model's compliance at
            the groove; ``inf`` where the model finds no compliance.
    """

    node: int
    pivot: np.ndarray
    axes: np.ndarray
    stiffness: np.ndarray


def pivot_compliance(truss, install, k: int, gravity_scale: float = 0.0) -> PivotCompliance | None:
    """Model receptacle ``k`` of an install as a compliant pivot (a sweeping arc).

    Two hinges at the pivot, normal to the arm (the first also normal to gravity),
    and a slide along the arm carry the frame model's compliance in the arc's two
    tangent directions and along the arm.

    Args:
        truss: The truss.
        install: A resolved :class:`~asal_batch.truss.script.Install`.
        k: Index into ``install.receptacle_nodes``.
        gravity_scale: Puts the pivot at its sagged position at this scale.

    Returns:
        The :class:`PivotCompliance`, or None when the receptacle's node has no
        installed neighbour or no compliance (a base node).
    """
    node = install.receptacle_nodes[k]
    defl = install.deflection
    neigh = []
    for sid in install.preinstalled:
        st = truss.struts[sid]
        if node in (st.node_a, st.node_b):
            other = st.node_b if st.node_a == node else st.node_a
            neigh.append((float(np.linalg.norm(defl.nodes_gravity[other, :3])), other))
    comp = defl.compliance[k]
    if not neigh or np.trace(comp) <= 1e-10:
        return None
    pnode = min(neigh)[1]
    pivot = truss.node_pos[pnode] + gravity_scale * defl.nodes_gravity[pnode, :3]
    arm = truss.receptacle(install.strut, node).groove_centre - pivot
    R = float(np.linalg.norm(arm))
    rhat = arm / R
    e1 = np.cross(rhat, [0.0, 0.0, -1.0])
    if np.linalg.norm(e1) < 1e-6:  # a vertical arm: any horizontal hinge
        e1 = np.cross(rhat, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(e1, rhat)
    stiffness = np.full(3, np.inf)
    for j, (direction, scale) in enumerate(((np.cross(e1, rhat), R), (np.cross(e2, rhat), R), (rhat, 1.0))):
        c = float(direction @ comp @ direction)
        if c > 1e-12:
            stiffness[j] = scale**2 / c
    return PivotCompliance(node=pnode, pivot=pivot, axes=np.stack([e1, e2, rhat]), stiffness=stiffness)
