"""The latent layout: every episode-level random draw as one vector of standard normals.

Rare-event methods (:mod:`asal_batch.rare_event`) work in a latent space
``u ~ N(0, I_d)``: they propose, perturb and weight whole episodes through one
fixed-length vector. This module says what each coordinate of that vector is.
:func:`asal_batch.episode.sample_episode_from_latent` maps a ``u`` to the
episode's :class:`~asal_batch.episode.EpisodeParams` and
:func:`asal_batch.episode.latent_from_key` writes today's keyed draws as a ``u``,
so the seeded episodes are the special case ``u ~ N(0, I)``.

The vector is an ordered list of named :class:`Block` s. A block's ``kind`` says
how its coordinates become parameters:

* ``"normal"``: the parameter is ``sigma * u`` (``sigma`` the config field in
  ``config``; for ``ee_roll_stiffness`` the log of the multiplier, so the
  stiffness is log-normal).
* ``"uniform"``: the parameter is ``Phi(u)`` (the standard normal CDF) mapped
  linearly to ``[low, high)``. Discrete decisions (lamp failures, mask
  misalignment, the operator's decisions) are uniforms compared with their
  probability, so a sampler moves them continuously through ``u``.

Not in ``u``: the per-image sensor noise and the per-move robot repeatability
(and the operator's fresh decisions on a retry): they come from the episode key
(``EpisodeParams.key``; the rendered sensor seeds its image noise from (seed,
point, episode, attempt) instead); a sampler that perturbs ``u`` keeps or
redraws the key.

The only block whose size depends on the structure, ``strut_length`` (one
coordinate per strut of the truss), is the *last* one, so every other block sits
at the same offset whatever the truss, and :func:`block` can slice any ``u``
without being told the number of struts (on numpy and JAX arrays alike).

:func:`uniform_from_normal` is the ``Phi`` of the uniform blocks and
:func:`normal_from_uniform` its inverse on the keyed uniforms: the pair
round-trips every float32 uniform ``jax.random.uniform`` can draw *exactly*, so
that a seed's episodes stay bit for bit what they were before the latent layout.

To store latent vectors beside an episode table, :func:`latent_frame` names
their columns ``u_<block>_<i>``; :func:`layout_table` says what each drives.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pandas as pd
from jax.scipy.special import ndtr, ndtri

from asal_batch import constants as C

#: Side labels of the two ends of the end-effector (index 0/1 of every side axis:
#: the left (+Y) and right (-Y) end, as in :class:`asal_batch.episode.InstallTable`).
SIDES = ("left", "right")
XYZ = ("x", "y", "z")
UV = ("u", "v")
#: What each of the 8 operator draws decides (:mod:`asal_batch.guidance.operator`):
#: [0] the confirmation catches a wrong target, [1 + slot] the manual repositioning
#: of request slot 0-4 succeeds; [6] and [7] are drawn but read by nothing.
OPERATOR_DRAWS = ("confirm", "assist_0", "assist_1", "assist_2", "assist_3", "assist_4", "unused_6", "unused_7")
#: JAX's float32 uniforms are the multiples of 2**-23 in [0, 1): Phi(u) is rounded to
#: a grid no coarser, so that each of them maps back to itself exactly.
UNIFORM_GRID = 2.0 ** -23
#: Significant bits Phi(u) keeps below 2**-7 (and 1 - Phi(u) above 1 - 2**-7), where
#: 2**-23 would be coarse: a relative error of at most 2**-17 = 7.6e-6 (float32 ndtr
#: itself is off by up to 3.7e-6 there), so the tails stay continuous for a
#: rare-event method instead of stepping by 1.2e-7.
PHI_BITS = 17
#: Finest grid of Phi(u): below 2**-61 (u < -8.8) Phi(u) is 0, so that a keyed uniform
#: of exactly 0 comes back as 0. choice: a probability floor of 4e-19; the PHI_BITS
#: relative resolution holds down to 2**-43 = 1e-13.
PHI_FLOOR = 2.0 ** -60
#: Keyed uniforms are clipped to [UNIFORM_EPS, 1 - UNIFORM_EPS] before the quantile
#: (0 would be u = -inf): a draw of 0 (one in 2**23) becomes u = -8.9, which Phi
#: maps back to 0 (below PHI_FLOOR / 2).
UNIFORM_EPS = 2.0 ** -62
_INV_SQRT_2PI = 0.3989422804014327
#: Candidates each side of the Newton estimate in :func:`normal_from_uniform`, a
#: quarter grid step apart. choice: 4 (one grid step either way); 2 already find an
#: exact one for every float32 uniform on CPU, the rest is margin for another
#: backend's erf.
_SEARCH_STEPS = 4


class Block(NamedTuple):
    """One named block of the latent vector.

    Attributes:
        name: Block name (column names are ``u_<name>_<i>``).
        shape: Shape of the block's draws in the episode (its size is their product).
        kind: ``"normal"`` (parameter ``sigma * u``) or ``"uniform"`` (``Phi(u)``
            mapped to ``[low, high)``).
        field: The :class:`~asal_batch.episode.EpisodeParams` field(s) it drives.
        config: The :class:`~asal_batch.episode.EpisodeConfig` field(s) that scale
            it (a sigma, or the probability a uniform is compared with).
        drives: Human-readable description of the draw.
        axes: Label of each index along each axis of ``shape`` (for the component names).
        low: Lower end of a uniform's range (``"uniform"`` only).
        high: Upper end of a uniform's range.
    """

    name: str
    shape: tuple
    kind: str
    field: str
    config: str
    drives: str
    axes: tuple
    low: float = 0.0
    high: float = 1.0

    @property
    def size(self) -> int:
        """Number of latent coordinates of the block."""
        return math.prod(self.shape)

    def components(self) -> list[str]:
        """One label per coordinate, in C (row-major) order, e.g. ``"left,x"``."""
        return [",".join(str(a) for a in combo) for combo in itertools.product(*self.axes)]


def _fixed_blocks() -> tuple[Block, ...]:
    """The blocks whose sizes depend on constants only, in latent order."""
    n_dots = len(C.TARGET_DOTS_IN)
    lamps = C.LIGHTS_PER_HOUSING
    feats = C.ROBOT_FIELD_FEATURES
    two_pi = 2.0 * math.pi
    dots = tuple(range(n_dots))
    return (
        Block("receptacle_misalign", (2, 3), "normal", "groove_offset, target_offset", "receptacle_misalign_sigma",
              "receptacle hardware misalignment per end [m]: moves groove and target alike", (SIDES, XYZ)),
        Block("base_position", (3,), "normal", "groove_offset, target_offset", "base_position_sigma",
              "motion-base positioning error [m], the same at both ends", (XYZ,)),
        Block("receptacle_axis", (2, 2), "normal", "axis_tilt", "receptacle_axis_sigma_deg",
              "receptacle clocking about its axis (component 0, against the joint tolerance) and a second "
              "tilt [rad]", (SIDES, ("clock", "tilt"))),
        Block("dot_position", (2, n_dots, 2), "normal", "dot_offsets, fab_bias, fab_shape", "dot_position_sigma_in",
              "each target dot's placement error on the hand-laid tape [m]", (SIDES, dots, UV)),
        Block("lamp", (2, lamps), "uniform", "lamps", "lamp_failure_prob",
              "lamp of a camera housing fails for the episode where Phi(u) < lamp_failure_prob",
              (SIDES, tuple(range(lamps)))),
        # A loose mask moves the whole pattern: fab_bias, never fab_shape (sensing.fabrication_terms).
        Block("mask_hit", (2,), "uniform", "mask_misaligned, mask_shift, fab_bias", "mask_misalign_prob",
              "laminated mask of a present target is knocked loose where Phi(u) < mask_misalign_prob", (SIDES,)),
        Block("mask_size", (2,), "uniform", "mask_shift, fab_bias", "mask_misalign_in",
              "size of a loose mask's shift: (1 + MASK_MISALIGN_SPREAD * s) * mask_misalign_in, s uniform "
              "in [-1, 1)", (SIDES,), -1.0, 1.0),
        Block("mask_direction", (2,), "uniform", "mask_shift, fab_bias", "",
              "direction of a loose mask's shift in the target plane [rad], uniform in [0, 2 pi)", (SIDES,),
              0.0, two_pi),
        Block("robot_bias", (3,), "normal", "robot_bias", "robot_bias_sigma",
              "rigid absolute position error of the arm [m]", (XYZ,)),
        Block("robot_bias_rot", (3,), "normal", "robot_bias", "robot_bias_rot_sigma_deg",
              "rigid absolute orientation error of the arm (rotation vector) [rad]", (XYZ,)),
        Block("vap_arrival", (3,), "normal", "vap_error", "vap_arrival_sigma",
              "position error at the end of the gross motion to the VAP [m]", (XYZ,)),
        Block("vap_arrival_rot", (3,), "normal", "vap_error", "vap_arrival_rot_sigma_deg",
              "orientation error at the VAP (rotation vector) [rad]", (XYZ,)),
        Block("camera_mount", (2, 3), "normal", "cam_mount", "camera_mount_sigma",
              "hand-eye calibration error of each camera, position [m]", (SIDES, XYZ)),
        Block("camera_mount_rot", (2, 3), "normal", "cam_mount", "camera_mount_rot_sigma_deg",
              "hand-eye calibration error of each camera, orientation [rad]", (SIDES, XYZ)),
        Block("ee_roll_stiffness", (), "normal", "ee_roll_stiffness", "ee_roll_stiffness_spread",
              "log of the wrist roll stiffness multiplier: ee_roll_stiffness * exp(spread * u)", ()),
        Block("operator", (8,), "uniform", "operator_u", "operator_confirm_catch, operator_assist_success",
              "operator's decisions on the first attempt: succeeds where Phi(u) < its probability",
              (OPERATOR_DRAWS,)),
        Block("robot_field_freq", (feats, 3), "normal", "robot_field_freq", "robot_field_length",
              "wave vectors of the arm's smooth absolute error field, u / robot_field_length [rad/m]",
              (tuple(range(feats)), XYZ)),
        Block("robot_field_phase", (feats,), "uniform", "robot_field_phase", "",
              "phases of the error field's features [rad], uniform in [0, 2 pi)", (tuple(range(feats)),),
              0.0, two_pi),
        Block("robot_field_amp", (feats, 3), "normal", "robot_field_amp", "robot_field_sigma",
              "amplitudes of the error field's features per axis [m]", (tuple(range(feats)), XYZ)),
    )


def _strut_block(n_struts: int) -> Block:
    """The table-dependent block: one length error per strut of the truss (last in ``u``)."""
    return Block("strut_length", (n_struts,), "normal", "groove_offset, target_offset", "strut_length_sigma",
                 "length error of each strut of the truss [m], through the install's influence matrix",
                 (tuple(range(n_struts)),))


#: The blocks of fixed size, in latent order (``strut_length`` follows them).
FIXED_BLOCKS = _fixed_blocks()
#: Their total size: the offset of ``strut_length``.
FIXED_DIM = sum(b.size for b in FIXED_BLOCKS)
_FIXED_OFFSET = dict(zip((b.name for b in FIXED_BLOCKS),
                         itertools.accumulate((b.size for b in FIXED_BLOCKS), initial=0)))
_FIXED = {b.name: b for b in FIXED_BLOCKS}


@functools.lru_cache(maxsize=8)
def layout(n_struts: int) -> tuple[Block, ...]:
    """The latent layout of a truss of ``n_struts`` struts: every block, in order.

    Args:
        n_struts: Struts of the truss (``table.influence.shape[-1]``).

    Returns:
        The :class:`Block` s; their sizes add up to :func:`latent_dim`.
    """
    if int(n_struts) != n_struts or n_struts < 1:
        raise ValueError(f"n_struts = {n_struts!r} must be a positive integer")
    return FIXED_BLOCKS + (_strut_block(int(n_struts)),)


def latent_dim(n_struts: int) -> int:
    """Length of the latent vector of a truss of ``n_struts`` struts."""
    return FIXED_DIM + int(n_struts)


#: Latent dimension of the packaged 102-strut truss.
LATENT_DIM = latent_dim(C.N_STRUTS)


def block_names() -> tuple[str, ...]:
    """The block names, in latent order."""
    return tuple(b.name for b in FIXED_BLOCKS) + ("strut_length",)


def _span(name: str, dim: int) -> tuple[int, int, tuple]:
    """``(start, stop, shape)`` of a block in a latent vector of length ``dim``."""
    if name in _FIXED:
        start = _FIXED_OFFSET[name]
        return start, start + _FIXED[name].size, _FIXED[name].shape
    if name == "strut_length":
        if dim <= FIXED_DIM:
            raise ValueError(f"a latent vector of {dim} coordinates has no strut_length block "
                             f"(the fixed blocks take {FIXED_DIM})")
        return FIXED_DIM, dim, (dim - FIXED_DIM,)
    raise KeyError(f"no latent block {name!r}; blocks are {list(block_names())}")


def block(u, name: str):
    """The block ``name`` of a latent vector (or a batch of them), in its draw shape.

    Works on numpy and JAX arrays (only slicing and reshaping); the number of
    struts follows from ``u.shape[-1]``.

    Args:
        u: Latent vector(s), ``(..., d)``.
        name: Block name (:func:`block_names`).

    Returns:
        ``(..., *shape)`` coordinates of that block (still standard normals).
    """
    start, stop, shape = _span(name, u.shape[-1])
    return u[..., start:stop].reshape(tuple(u.shape[:-1]) + tuple(shape))


def pack(blocks: dict, n_struts: int, xp=np):
    """Assemble a latent vector from its blocks (the inverse of :func:`block`).

    Args:
        blocks: ``{name: array of the block's shape}`` for every block.
        n_struts: Struts of the truss.
        xp: The array module (``numpy`` or ``jax.numpy``).

    Returns:
        The ``(d,)`` latent vector.
    """
    lay = layout(n_struts)
    missing = {b.name for b in lay} - set(blocks)
    if missing:
        raise KeyError(f"latent blocks missing: {sorted(missing)}")
    return xp.concatenate([xp.reshape(blocks[b.name], (b.size,)) for b in lay])


def latent_names(n_struts: int) -> list[str]:
    """One column name per latent coordinate, ``u_<block>_<i>`` (``i`` flat within the
    block), e.g. for :meth:`asal_batch.rare_event.RareEventResult.drivers`."""
    return [f"u_{b.name}_{i}" for b in layout(n_struts) for i in range(b.size)]


def layout_table(n_struts: int) -> pd.DataFrame:
    """The latent layout as a table, one row per coordinate (so results can name their drivers).

    Args:
        n_struts: Struts of the truss.

    Returns:
        Columns ``index`` (position in ``u``), ``name`` (``u_<block>_<i>``),
        ``block``, ``i`` (flat index within the block), ``component`` (e.g.
        ``"left,x"``), ``kind``, ``field`` (EpisodeParams), ``config``
        (EpisodeConfig sigma or probability), ``low``/``high`` (a uniform's range)
        and ``drives`` (description).
    """
    rows = []
    for b in layout(n_struts):
        for i, comp in enumerate(b.components()):
            uniform = b.kind == "uniform"
            rows.append(dict(index=len(rows), name=f"u_{b.name}_{i}", block=b.name, i=i, component=comp,
                             kind=b.kind, field=b.field, config=b.config,
                             low=b.low if uniform else np.nan, high=b.high if uniform else np.nan,
                             drives=b.drives))
    return pd.DataFrame(rows)


def latent_frame(u, n_struts: int | None = None) -> pd.DataFrame:
    """Latent vectors as a table with one named column per coordinate (``u_<block>_<i>``),
    to store beside the episode table of a rare-event run (row ``k`` is episode row ``k``).

    Args:
        u: ``(n, d)`` (or ``(d,)``) latent vectors.
        n_struts: Struts of the truss; None: from ``d``.

    Returns:
        ``(n, d)`` float DataFrame.
    """
    u = np.atleast_2d(np.asarray(u, dtype=float))
    n_struts = u.shape[-1] - FIXED_DIM if n_struts is None else n_struts
    if u.ndim != 2 or u.shape[1] != latent_dim(n_struts):
        raise ValueError(f"latent vectors of shape {u.shape} do not fit the layout of {n_struts} struts "
                         f"(d = {latent_dim(n_struts)})")
    return pd.DataFrame(u, columns=latent_names(n_struts))


def _phi_grid(c):
    """The grid step Phi(u) is rounded to at a lower-tail probability ``c`` in [0, 0.5]."""
    _, e = jnp.frexp(c)
    return jnp.clip(jnp.ldexp(jnp.float32(1.0), e - PHI_BITS), PHI_FLOOR, UNIFORM_GRID)


def _snap(c):
    """``c`` rounded to :func:`_phi_grid`, ties down: float32 ndtr near Phi = 0.25 (where
    its erf cancels) can only land half a step either side of some uniforms; rounding
    ties one way lets one of the two sides map back exactly."""
    h = _phi_grid(c)
    # abs: ceil(-0.25) is -0.0, and a keyed 0 must come back as +0.0, bit for bit.
    return jnp.abs(jnp.ceil(c / h - 0.5) * h)


def uniform_from_normal(u):
    """``Phi(u)``, the standard normal CDF, as the uniform blocks read it (JAX, float32).

    The smaller tail probability ``ndtr(-|u|)`` is computed (accurate relative to
    itself in both tails) and rounded to :data:`UNIFORM_GRID`, or to
    :data:`PHI_BITS` significant bits where that is finer: every uniform JAX draws
    comes back exactly from :func:`normal_from_uniform`. Against float64 ``Phi``
    the result is off by at most 1.1e-5 relative below 0.5 (the rounding's 7.6e-6
    and float32 ndtr's own error; measured on 4e6 draws down to 1e-12); near 1,
    ``1 - Phi`` resolves only to float32's 6e-8 (the probabilities the episode
    stores are float32), so a decision's rare side is best the low end, as it is
    for the lamps and masks.

    Args:
        u: Latent coordinates (any shape).

    Returns:
        Probabilities in [0, 1], float32, of the shape of ``u``.
    """
    u = jnp.asarray(u, jnp.float32)
    c = _snap(ndtr(-jnp.abs(u)))
    return jnp.where(u < 0, c, 1.0 - c)


def normal_from_uniform(x):
    """The latent coordinate of a uniform draw: ``u`` with ``uniform_from_normal(u) == x``.

    ``ndtri`` of the smaller tail probability, one Newton step (float32 ndtri and
    ndtr alone give 73 % of the uniforms back exactly, off by up to 1.3e-7), then
    a search over nearby ``u`` for one whose rounded
    ``Phi`` is ``x`` exactly (the closest of them), so that the round trip is exact
    for every float32 uniform ``jax.random.uniform`` draws (all 2**23 checked on
    CPU; ``tests/test_latent.py``). ``x`` is clipped to ``[UNIFORM_EPS, 1 -
    UNIFORM_EPS]`` first, so ``u`` is finite.

    Args:
        x: Uniform draws in [0, 1] (any shape).

    Returns:
        Standard normal coordinates, float32, of the shape of ``x``.
    """
    x = jnp.asarray(x, jnp.float32)
    c = jnp.clip(jnp.minimum(x, 1.0 - x), UNIFORM_EPS, 0.5)
    z = ndtri(c)

    def pdf(v):
        return jnp.exp(-0.5 * v * v) * _INV_SQRT_2PI

    z = z + (c - ndtr(z)) / pdf(z)
    steps = jnp.arange(-_SEARCH_STEPS, _SEARCH_STEPS + 1, dtype=jnp.float32)
    cand = jnp.minimum(z[..., None] + steps * (0.25 * _phi_grid(c) / pdf(z))[..., None], 0.0)
    q = ndtr(cand)
    ok = _snap(q) == c[..., None]
    best = jnp.argmin(jnp.where(ok, jnp.abs(q - c[..., None]), jnp.inf), axis=-1)
    z = jnp.where(ok.any(axis=-1), jnp.take_along_axis(cand, best[..., None], axis=-1)[..., 0], jnp.minimum(z, 0.0))
    return jnp.where(x < 0.5, z, -z)

