"""The assembly script: the order of strut installation, and what each install is.

The paper (§1.3): "A script specifying the order of strut installation defines the
assembly sequence." Here the script is a CSV file a user can edit
(``asal_batch/truss/data/assembly_script.csv`` is the default), one row per
install, naming the strut by its two nodes::

    install,strut,note
    1,B0-B1,base nodes: direct insertion
    ...

Resolving a script against the truss and the deflection model gives, for every
install, the nodes and receptacles it joins, whether it is a single-receptacle
install (the strut arrives with a pre-attached node at its free end, paper §2) or
a two-receptacle one, which receptacle is movable, the scenario (``single``,
``direct``, ``greater``, ``less``), the pre-installed struts around the access
way, and the nominal VAP, pose E and goal poses.
"""

from __future__ import annotations

import csv
import dataclasses
import enum
import io
import math
from importlib import resources
from pathlib import Path

import numpy as np

from asal_batch import constants as C
from asal_batch.truss.deflection import StepDeflection, step_deflection
from asal_batch.truss.geometry import Truss, default_truss

DEFAULT_SCRIPT = "assembly_script.csv"


class Scenario(str, enum.Enum):
    """Installation scenario (paper §2): single receptacle, or the separation case."""

    SINGLE = "single"
    DIRECT = "direct"
    GREATER = "greater"
    LESS = "less"


class ScriptError(ValueError):
    """An assembly script that cannot be built; the message names the install."""


@dataclasses.dataclass(frozen=True)
class Install:
    """One resolved install of the assembly script.

    Attributes:
        number: Install number, 1-based, in script order.
        strut: Strut id.
        name: Strut name (``"B0-T0"``).
        layer: ``"top"``, ``"bottom"`` or ``"core"``.
        left_node, right_node: Node ids at tool +Y (left) and -Y (right).
        receptacle_nodes: Nodes whose receptacles are captured: ``(left, right)``
            for two-receptacle installs, ``(node,)`` for single ones.
        new_node: The node pre-attached at the strut's free end (single installs).
        scenario: The :class:`Scenario` at the resolving gravity scale.
        movable_node: Node of the movable receptacle (two-receptacle installs in
            which one node is compliant), else ``None``.
        fixed_node: Node of the fixed (stiffer) receptacle, else ``None``.
        separation_error: Deflected receptacle separation in the insertion plane
            minus the end-effector length [m] (0 for single installs).
        movable_sag: Downward displacement of the movable receptacle [m].
        preinstalled: Struts already installed at either node (around the access way).
        deflection: The step's :class:`StepDeflection` (at 1 g).
        gravity_scale: Gravity scale the scenario was decided at.
        vap_pose: Nominal vision approach point, pose A (4x4, base frame): 12 in out,
            3.8 in below the insertion plane, cameras 1.5 in from it and aimed.
        pose_e: Nominal pose E (4x4): 5.75 in out, with its accumulated pitch.
        goal_pose: Goal tool frame (4x4): both grooves between the fingers.
    """

    number: int
    strut: int
    name: str
    layer: str
    left_node: int
    right_node: int
    receptacle_nodes: tuple[int, ...]
    new_node: int | None
    scenario: Scenario
    movable_node: int | None
    fixed_node: int | None
    separation_error: float
    movable_sag: float
    preinstalled: tuple[int, ...]
    deflection: StepDeflection
    gravity_scale: float
    vap_pose: np.ndarray
    pose_e: np.ndarray
    goal_pose: np.ndarray

    @property
    def two_receptacle(self) -> bool:
        """True when the install captures two receptacles."""
        return len(self.receptacle_nodes) == 2


@dataclasses.dataclass(frozen=True)
class AssemblyPlan:
    """A resolved assembly script: the truss and its installs in order."""

    truss: Truss
    installs: tuple[Install, ...]
    source: str

    def __len__(self) -> int:
        return len(self.installs)

    def __getitem__(self, number: int) -> Install:
        """Install by its 1-based number."""
        if not 1 <= number <= len(self.installs):
            raise KeyError(f"unknown install {number}; installs are 1..{len(self.installs)}")
        return self.installs[number - 1]

    def select(self, spec: str | None) -> list[Install]:
        """Installs named by a spec such as ``"all"``, ``"1-8"``, ``"5,8,20-25"``.

        Raises:
            ValueError: For a malformed spec or an install out of range.
        """
        if spec is None or str(spec).strip().lower() in ("", "all"):
            return list(self.installs)
        out: list[int] = []
        for part in str(spec).split(","):
            part = part.strip()
            try:
                if "-" in part:
                    lo, hi = (int(p) for p in part.split("-", 1))
                    if lo > hi:
                        raise ValueError
                    out.extend(range(lo, hi + 1))
                else:
                    out.append(int(part))
            except ValueError:
                raise ValueError(f"bad installs spec {spec!r}: {part!r} is not a number or "
                                 f"a range like '5-8'") from None
        for n in out:
            if not 1 <= n <= len(self.installs):
                raise ValueError(f"install {n} in {spec!r} does not exist; installs are 1..{len(self.installs)}")
        return [self.installs[n - 1] for n in dict.fromkeys(out)]

    def table(self):
        """The plan as a pandas DataFrame, one row per install (inches for the paper)."""
        import pandas as pd

        t = self.truss
        rows = []
        for ins in self.installs:
            rows.append({
                "install": ins.number,
                "strut": ins.name,
                "layer": ins.layer,
                "nodes": " ".join(t.node_names[n] for n in ins.receptacle_nodes),
                "new_node": t.node_names[ins.new_node] if ins.new_node is not None else "",
                "scenario": ins.scenario.value,
                "movable": t.node_names[ins.movable_node] if ins.movable_node is not None else "",
                "fixed": t.node_names[ins.fixed_node] if ins.fixed_node is not None else "",
                "separation_minus_ee_in": round(C.inches(ins.separation_error), 3),
                "movable_sag_in": round(C.inches(ins.movable_sag), 3),
                "preinstalled": len(ins.preinstalled),
            })
        return pd.DataFrame(rows)


def read_script(path: str | Path | None = None) -> tuple[list[str], str]:
    """Read an assembly-script CSV.

    Args:
        path: CSV file with columns ``install,strut`` (and optionally ``note``);
            lines starting with ``#`` are comments. ``None`` reads the default.

    Returns:
        The strut references in install order, and a label of the source.

    Raises:
        ScriptError: For a missing file, missing columns, or install numbers that
            do not run 1, 2, 3, ...
    """
    if path is None:
        text = resources.files("asal_batch.truss").joinpath("data", DEFAULT_SCRIPT).read_text()
        source = f"default ({DEFAULT_SCRIPT})"
    else:
        p = Path(path)
        if not p.is_file():
            raise ScriptError(f"assembly script {str(p)!r} not found")
        text = p.read_text()
        source = str(p)
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    reader = csv.DictReader(io.StringIO("\n".join(lines)))
    if reader.fieldnames is None or not {"install", "strut"} <= {f.strip() for f in reader.fieldnames}:
        raise ScriptError(f"{source}: the header must name the columns 'install' and 'strut'")
    refs: list[str] = []
    for k, row in enumerate(reader, start=1):
        row = {(key or "").strip(): (v or "").strip() for key, v in row.items()}
        if row.get("install") != str(k):
            raise ScriptError(f"{source}: row {k} ({row.get('strut') or 'no strut'}) has install number "
                              f"{row.get('install')!r}, expected {k}; install numbers must run "
                              f"1, 2, 3, ... in order")
        if not row.get("strut"):
            raise ScriptError(f"{source}: install {k} names no strut")
        refs.append(row["strut"])
    if not refs:
        raise ScriptError(f"{source}: the script has no installs")
    return refs, source


def _movable(comp: np.ndarray, grav: np.ndarray) -> int | None:
    """Index (0 or 1) of the more compliant receptacle, or None if both are held."""
    stiff = [float(np.linalg.eigvalsh(c).max()) for c in comp]
    if max(stiff) < 1e-12:
        return None
    if abs(stiff[0] - stiff[1]) <= 1e-9 * max(stiff):
        return int(np.argmax(np.linalg.norm(grav, axis=1)))
    return int(np.argmax(stiff))


def _separation_case(truss, sid: int, recs: list, defl: StepDeflection, gravity_scale: float):
    """Scenario, movable and fixed receptacle indices, separation error and sag of a
    two-receptacle install.

    Returns:
        ``(scenario, m, sep_err, sag)``: ``m`` the index of the movable receptacle
        in ``recs`` (None if both are held).
    """
    _, rot, _, _ = truss.insertion_frame(sid)
    p = np.stack([r.groove_centre for r in recs]) + gravity_scale * defl.gravity
    d = p[1] - p[0]
    d_plane = d - np.dot(d, rot[:, 2]) * rot[:, 2]
    sep_err = float(np.linalg.norm(d_plane) - C.END_EFFECTOR_LENGTH)
    m = _movable(defl.compliance, defl.gravity)
    sag = 0.0
    if m is not None:
        sag = float(-gravity_scale * defl.gravity[m, 2])
    tol = C.DIRECT_SEPARATION_TOLERANCE_IN * C.INCH
    if sep_err > tol:
        scenario = Scenario.GREATER
    elif sep_err < -tol:
        scenario = Scenario.LESS
    else:
        scenario = Scenario.DIRECT
    return scenario, m, sep_err, sag


def _check_complete(truss: Truss, seen: dict[int, int], present: list[int], refs: list[str], source: str) -> None:
    """Raise :class:`ScriptError` if the script leaves nodes unconnected or struts out."""
    missing = [truss.struts[k].name for k in range(truss.n_struts) if k not in seen]
    never = [truss.node_names[n] for n in range(truss.n_nodes) if n not in present]
    if never:
        raise ScriptError(f"{source}: node(s) {', '.join(never)} are never connected: the script ends "
                          f"after install {len(refs)} without them")
    if missing:
        raise ScriptError(f"{source}: the script ends after install {len(refs)} without strut(s) "
                          f"{', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}; every strut "
                          f"of the truss is installed exactly once")


def _strut_of(truss: Truss, ref: str, number: int, seen: dict[int, int], present: list[int], source: str) -> int:
    """The strut id of install ``number``, checked: known, not installed yet, and
    joining at least one node already in place."""
    try:
        sid = truss.strut_id(ref)
    except KeyError as exc:
        raise ScriptError(f"{source}: install {number}: {exc.args[0]}") from None
    s = truss.struts[sid]
    if sid in seen:
        raise ScriptError(f"{source}: install {number} ({s.name}): strut already installed at "
                          f"install {seen[sid]}")
    if not (s.node_a in present or s.node_b in present):
        raise ScriptError(
            f"{source}: install {number} ({s.name}): neither node {truss.node_names[s.node_a]} nor "
            f"{truss.node_names[s.node_b]} is on the structure yet; a strut is installed into at "
            f"least one node already in place (a strut before its supports)")
    return sid


def _resolve_install(truss: Truss, number: int, sid: int, installed: list[int], present: list[int],
                     gravity_scale: float, source: str) -> Install:
    """One install of the script, against the structure built before it."""
    s = truss.struts[sid]
    has_a, has_b = s.node_a in present, s.node_b in present
    _, _, left, right = truss.insertion_frame(sid)
    if has_a and has_b:
        rec_nodes = (left, right)
        new_node = None
    else:
        rec_nodes = (s.node_a if has_a else s.node_b,)
        new_node = s.node_b if has_a else s.node_a
    recs = [truss.receptacle(sid, n) for n in rec_nodes]
    defl = step_deflection(truss, number, installed, present, recs)
    pre = tuple(k for k in installed if {truss.struts[k].node_a, truss.struts[k].node_b} & set(rec_nodes))
    movable = fixed = None
    sep_err = 0.0
    sag = 0.0
    if new_node is None:
        scenario, m, sep_err, sag = _separation_case(truss, sid, recs, defl, gravity_scale)
        if m is not None:
            movable, fixed = rec_nodes[m], rec_nodes[1 - m]
        if scenario is not Scenario.DIRECT and movable is None:
            raise ScriptError(f"{source}: install {number} ({s.name}): separation is off by "
                              f"{C.inches(sep_err):+.2f} in but neither receptacle can move")
    else:
        scenario = Scenario.SINGLE
    return Install(
        number=number, strut=sid, name=s.name, layer=s.layer, left_node=left, right_node=right,
        receptacle_nodes=rec_nodes, new_node=new_node, scenario=scenario, movable_node=movable,
        fixed_node=fixed, separation_error=sep_err, movable_sag=sag, preinstalled=pre,
        deflection=defl, gravity_scale=float(gravity_scale), vap_pose=truss.vap_pose(sid),
        pose_e=truss.pose_e(sid), goal_pose=truss.goal_pose(sid))


def resolve(refs: list[str] | None = None, truss: Truss | None = None, gravity_scale: float = 1.0,
            source: str = "script") -> AssemblyPlan:
    """Resolve a script against the truss and the gravity-deflection model.

    Args:
        refs: Strut references in install order; ``None`` loads the default script.
        truss: The truss; defaults to the paper's.
        gravity_scale: 1 for the laboratory, 0 for orbit; decides the scenarios.
        source: Label used in error messages.

    Returns:
        The :class:`AssemblyPlan`.

    Raises:
        ScriptError: Naming the install and the reason, for an unknown strut, a
            strut installed twice, a strut whose nodes are both absent (installed
            before its supports), or a script that leaves struts or nodes out.
    """
    if refs is None:
        refs, source = read_script(None)
    truss = truss or default_truss()
    if not math.isfinite(gravity_scale) or gravity_scale < 0:
        raise ValueError(f"gravity_scale must be a finite number >= 0, got {gravity_scale!r}")
    present = list(truss.base_nodes)
    installed: list[int] = []
    seen: dict[int, int] = {}
    installs = []
    for number, ref in enumerate(refs, start=1):
        sid = _strut_of(truss, ref, number, seen, present, source)
        ins = _resolve_install(truss, number, sid, installed, present, gravity_scale, source)
        installs.append(ins)
        seen[sid] = number
        installed.append(sid)
        if ins.new_node is not None:
            present.append(ins.new_node)
    _check_complete(truss, seen, present, refs, source)
    return AssemblyPlan(truss, tuple(installs), source)


def load_plan(path: str | Path | None = None, gravity_scale: float = 1.0) -> AssemblyPlan:
    """Read and resolve an assembly script (the default one when ``path`` is None)."""
    refs, source = read_script(path)
    return resolve(refs, gravity_scale=gravity_scale, source=source)


def propose_order(truss: Truss | None = None) -> list[tuple[str, str]]:
    """A centre-outward installation order that opens as the paper's §2 does.

    Opening: struts 1-3 join the three base nodes; strut 4 is cantilevered from
    B0 with the top centre node T0 pre-attached; strut 5 (B1-T0) sees T0 sagging
    toward B1 (separation less than the end-effector length); strut 6 closes the
    centre tetrahedron; strut 7 is cantilevered from B0 with a first-ring top node
    pre-attached; strut 8 joins T0 to that node, which the cantilever has swung
    outward (separation greater). After that: close every strut whose two nodes
    are in place (nearest the centre first), else cantilever the strut that
    brings in the node nearest the centre.

    Returns:
        ``(strut_name, note)`` pairs in install order, as written to the CSV.
    """
    t = truss or default_truss()
    b0, b1, b2 = t.base_nodes
    t0 = t.node_id("T0")
    corners = [s for s in t.struts_at(b0) if t.struts[s].layer == "core"]
    ring1 = sorted({t.struts[s].node_b if t.struts[s].node_a == b0 else t.struts[s].node_a
                    for s in corners} - {t0})
    ta = ring1[0]
    nm = t.node_names
    opening = [
        (f"{nm[b0]}-{nm[b1]}", "base nodes: direct insertion"),
        (f"{nm[b1]}-{nm[b2]}", "base nodes: direct insertion"),
        (f"{nm[b0]}-{nm[b2]}", "base nodes: direct insertion"),
        (t.struts[t.strut_id(f"{nm[b0]}-{nm[t0]}")].name, "cantilevered, top centre node pre-attached"),
        (t.struts[t.strut_id(f"{nm[b1]}-{nm[t0]}")].name, "sagging top centre node: separation less"),
        (t.struts[t.strut_id(f"{nm[b2]}-{nm[t0]}")].name, "closes the centre tetrahedron"),
        (t.struts[t.strut_id(f"{nm[b0]}-{nm[ta]}")].name, f"cantilevered, {nm[ta]} pre-attached"),
        (t.struts[t.strut_id(f"{nm[t0]}-{nm[ta]}")].name, f"swung-out {nm[ta]}: separation greater"),
    ]
    done = {t.strut_id(name) for name, _ in opening}
    present = {b0, b1, b2, t0, ta}
    order = list(opening)
    radius = np.linalg.norm(t.node_pos[:, :2], axis=1)
    while len(done) < t.n_struts:
        closing = [s for s in t.struts if s.id not in done and s.node_a in present and s.node_b in present]
        if closing:
            pick = min(closing, key=lambda s: (round(radius[s.node_a] + radius[s.node_b], 6), s.id))
            order.append((pick.name, ""))
        else:
            single = [s for s in t.struts if s.id not in done and ((s.node_a in present) != (s.node_b in present))]
            def key(s):
                new = s.node_b if s.node_a in present else s.node_a
                return (round(radius[new], 6), 0 if s.layer == "core" else 1, s.id)
            pick = min(single, key=key)
            new = pick.node_b if pick.node_a in present else pick.node_a
            order.append((pick.name, f"cantilevered, {nm[new]} pre-attached"))
            present.add(new)
        done.add(pick.id)
    return order


def write_script(order: list[tuple[str, str]], path: str | Path) -> None:
    """Write an order as an assembly-script CSV (see :func:`read_script`)."""
    with open(path, "w", newline="") as fh:
        fh.write("# ASAL assembly script: one row per install, in order (paper §1.3).\n")
        fh.write("# strut: the strut's two nodes (T0..T18 top layer, B0..B11 bottom layer).\n")
        w = csv.writer(fh)
        w.writerow(["install", "strut", "note"])
        for k, (name, note) in enumerate(order, start=1):
            w.writerow([k, name, note])
