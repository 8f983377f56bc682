"""Sweeps: the ``[sweep]`` table of a study file and the study points it expands to.

A sweep varies :class:`~asal_batch.episode.EpisodeConfig` fields over several
*study points*; every point runs the study's installs and episodes::

    [sweep]
    method = "grid"                     # "grid", "random", "lhs", "sobol" or "saltelli"
    # points = 16                       # random / lhs / sobol: points; saltelli: base sample N

    [sweep.factors]
    lighting = ["fixed", "variable"]    # grid: a list of values per factor
    capture_margin_y_in = [0.05, 0.1, 0.25]

    # or, for the sampled methods, a range per factor:
    # [sweep.factors]
    # fixed_intensity = { low = 0.5, high = 1.5 }

A grid runs every combination, the first factor varying slowest (so point indices
read like nested loops in file order). The sampled methods draw ``points`` points
in the box of the ranges: ``random`` uniformly (numpy), ``lhs`` a Latin hypercube
and ``sobol`` a scrambled Sobol sequence (both :mod:`scipy.stats.qmc`), all seeded
with the study seed so a study file always expands to the same points.

``saltelli`` is the design of variance-based (Sobol') sensitivity analysis:
:func:`SALib.sample.sobol.sample` with second-order indices, seeded with the study
seed. ``points`` is its base sample ``N``, and the study runs ``N * (2D + 2)``
points for ``D`` factors, in SALib's order (per base row: ``A``, the ``D`` rows
``AB_i``, the ``D`` rows ``BA_i``, ``B``), which
:func:`asal_batch.study.salib.saltelli_indices` (``SALib.analyze.sobol``)
needs unchanged; ``asal-batch report`` shows the indices. ``N`` should be a power of
two, as for SALib (through :class:`scipy.stats.qmc.Sobol`), which only warns
otherwise: so does :func:`parse_sweep` (:class:`SweepWarning`).

Everything is checked by :func:`parse_sweep` while the study file is loaded, before
anything compiles: unknown factors, empty lists, ranges with ``low >= high``, values
of the wrong type and every point that :class:`EpisodeConfig` rejects.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from typing import Any

import numpy as np

from asal_batch.episode import EpisodeConfig
from asal_batch.study.schema import (
    TYPE_WORDS,
    StudyError,
    config_types,
    key_text,
    show,
    suggest,
    to_float,
    toml_value,
    type_ok,
    unknown_message,
)

#: Sweep methods: ``grid`` takes value lists, the others ``{ low, high }`` ranges.
METHODS = ("grid", "random", "lhs", "sobol", "saltelli")
SAMPLED = ("random", "lhs", "sobol", "saltelli")
#: Keys of the ``[sweep]`` table.
SWEEP_KEYS = ("method", "points", "factors")
#: Most study points one sweep may expand to: a typo such as ``points = 100000``
#: (or a grid of five 20-value factors) should fail here, not after a day of running.
MAX_POINTS = 10000
#: Fewest base samples of a Saltelli design: its bootstrap confidence intervals need
#: two rows to resample (indices worth reading need 16 or more).
MIN_SALTELLI_BASE = 2


class SweepWarning(UserWarning):
    """A ``[sweep]`` table that runs but is not what its method recommends."""


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A validated ``[sweep]`` table.

    Attributes:
        method: One of :data:`METHODS`.
        points: Number of sampled points, for ``saltelli`` the base sample ``N``
            (``None`` for a grid).
        factors: ``(field, values)`` in file order: for a grid ``values`` is the
            tuple of values, for the sampled methods the ``(low, high)`` pair.
    """

    method: str
    points: int | None
    factors: tuple[tuple[str, tuple], ...]

    @property
    def n_points(self) -> int:
        """The number of study points: counted, not expanded (a grid may have 10**8)."""
        if self.method == "grid":
            return math.prod(len(v) for _, v in self.factors)
        if self.method == "saltelli":
            return self.points * (2 * len(self.factors) + 2)
        return self.points

    def salib_problem(self) -> dict:
        """The SALib problem of a sampled sweep: ``num_vars``, ``names`` and ``bounds``.

        Raises:
            ValueError: For a grid, which has value lists, not ranges.
        """
        if self.method == "grid":
            raise ValueError("a grid sweep has value lists, not the ranges of a SALib problem")
        return {"num_vars": len(self.factors), "names": [name for name, _ in self.factors],
                "bounds": [[float(lo), float(hi)] for _, (lo, hi) in self.factors]}

    def to_toml(self) -> list[str]:
        """The lines of the ``[sweep]`` table (see :meth:`Study.to_toml`)."""
        lines = ["[sweep]", f"method = {toml_value(self.method)}"]
        if self.points is not None:
            lines.append(f"points = {self.points}")
        lines += ["", "[sweep.factors]"]
        for name, values in self.factors:
            if self.method == "grid":
                lines.append(f"{name} = [{', '.join(toml_value(v) for v in values)}]")
            else:
                lines.append(f"{name} = {{ low = {toml_value(values[0])}, high = {toml_value(values[1])} }}")
        return lines


def parse_sweep(raw: Any, base: EpisodeConfig, seed: int, where: str) -> Sweep:
    """Validate a ``[sweep]`` table read from a study file.

    Args:
        raw: The table as :mod:`tomllib` read it.
        base: The study's ``[config]``; each point overrides some of its fields.
        seed: The study seed (the sampled methods draw with it).
        where: The study file, for the messages.

    Returns:
        The :class:`Sweep`.

    Raises:
        StudyError: Naming the key, the bad value and what is allowed.
    """
    def fail(msg: str):
        raise StudyError(f"{where}: [sweep] {msg}")

    method, points, factors_raw = _check_table(raw, fail)
    types = config_types()
    factors = []
    for name, spec in factors_raw.items():
        if name not in types:
            fail(unknown_message(f"unknown factor {key_text(name)}: not an EpisodeConfig field",
                                 suggest(name, types), "studies/README.md lists them all"))
        if method == "grid":
            factors.append((name, _grid_values(name, spec, types[name], fail)))
        else:
            factors.append((name, _range_ends(name, spec, types[name], method, fail)))
    sweep = Sweep(method=method, points=points if method != "grid" else None, factors=tuple(factors))
    n = sweep.n_points
    if n > MAX_POINTS:
        if method == "saltelli":
            fail(f"points = {points} with {len(factors)} factors expands to {n} study points "
                 f"(points x (2 x factors + 2)), more than {MAX_POINTS}; reduce points or the factors")
        fail(f"expands to {n} points, more than {MAX_POINTS}; reduce the factor lists")
    if method == "saltelli":
        _check_saltelli(sweep, where)
    _check_points(sweep, base, seed, fail)
    return sweep


def _check_saltelli(sweep: Sweep, where: str) -> None:
    """Warn, as SALib does, when the base sample is not a power of two."""
    n = sweep.points
    if n & (n - 1):
        lo = 1 << (n.bit_length() - 1)
        warnings.warn(f"{where}: [sweep] points = {n} is not a power of two: the Sobol' base sample of "
                      f"method = \"saltelli\" keeps its balance properties only at powers of two "
                      f"(SALib warns likewise); choose {lo} or {2 * lo}", SweepWarning, stacklevel=2)


def _check_table(raw: Any, fail) -> tuple[str, Any, dict]:
    """The ``[sweep]`` keys, method and point count: ``(method, points, factors table)``."""
    if not isinstance(raw, dict):
        fail("must be a table: write [sweep] on its own line above its keys")
    for key in raw:
        if key not in SWEEP_KEYS:
            fail(unknown_message(f"unknown key {key_text(key)}", suggest(key, SWEEP_KEYS),
                                 f"allowed keys: {', '.join(SWEEP_KEYS)}"))
    method = raw.get("method", "grid")
    if method not in METHODS:
        fail(f"method = {show(method)} is not a sweep method; choose one of {', '.join(repr(m) for m in METHODS)}")
    points = raw.get("points")
    if method == "grid":
        if points is not None:
            fail(f"points = {show(points)} is only for the sampled methods ({', '.join(SAMPLED)}); "
                 "a grid runs every combination of the factor lists")
    else:
        if points is None and method == "saltelli":
            fail("points is missing: method = 'saltelli' needs its base sample N, e.g. points = 16 "
                 "(the study runs N x (2 x factors + 2) points)")
        if points is None:
            fail(f"points is missing: method = {method!r} needs the number of points to draw, e.g. points = 16")
        if isinstance(points, bool) or not isinstance(points, int) or not 1 <= points <= MAX_POINTS:
            fail(f"points = {show(points)} must be an integer from 1 to {MAX_POINTS}")
        if method == "saltelli" and points < MIN_SALTELLI_BASE:
            fail(f"points = {points} is the base sample N of method = \"saltelli\" (the study runs "
                 f"N x (2 x factors + 2) points) and must be at least {MIN_SALTELLI_BASE}; "
                 "a power of two such as 16 or 32 is recommended")
    factors_raw = raw.get("factors")
    if not isinstance(factors_raw, dict) or not factors_raw:
        fail("needs a [sweep.factors] table with at least one EpisodeConfig field, "
             'e.g. lighting = ["fixed", "variable"]')
    return method, points, factors_raw


def _grid_values(name: str, spec: Any, want: type, fail) -> tuple:
    """The checked value list of one grid factor (float fields as floats)."""
    label = f"factors.{name} = {show(spec)}"
    if not isinstance(spec, list):
        fail(f"{label} must be a list of values for method = \"grid\", e.g. {name} = [..., ...]")
    if not spec:
        fail(f"{label} is an empty list; give at least one value")
    values = []
    for v in spec:
        if want in TYPE_WORDS and not type_ok(v, want):
            fail(f"{label}: value {show(v)} must be {TYPE_WORDS[want]}")
        if want is float and to_float(v) is None:
            fail(f"{label}: value {show(v)} is too large: it must be a finite number")
        values.append(float(v) if want is float else v)
    if len(set(map(repr, values))) != len(values):
        fail(f"{label} repeats a value; each grid value is one study point")
    return tuple(values)


def _range_ends(name: str, spec: Any, want: type, method: str, fail) -> tuple:
    """The checked ``(low, high)`` of one sampled factor (float fields as floats)."""
    label = f"factors.{name} = {show(spec)}"
    if not isinstance(spec, dict) or set(spec) != {"low", "high"}:
        fail(f"{label} must be a range {{ low = ..., high = ... }} for method = {method!r}")
    if want not in (int, float):
        fail(f"{label}: {name} is not a number ({TYPE_WORDS.get(want, want)}); "
             "only number fields can be sampled: use method = \"grid\" with a list")
    low, high = spec["low"], spec["high"]
    for k, v in (("low", low), ("high", high)):
        if not type_ok(v, float) or to_float(v) is None or not math.isfinite(v):
            fail(f"{label}: {k} = {show(v)} must be a finite number")
    if low >= high:
        fail(f"{label}: low must be less than high")
    return (float(low), float(high)) if want is float else (low, high)


def _check_points(sweep: Sweep, base: EpisodeConfig, seed: int, fail) -> None:
    """Every point (and, for ranges, both ends) must be a configuration EpisodeConfig accepts.

    Checked while the file loads: a bad point found after hours of running costs the
    hours. The ends come first, because a sample may miss them and a bad range is the
    mistake to name, not the sample it spoiled.
    """
    candidates: list = []
    if sweep.method != "grid":
        candidates += [("low end", {f: lh[0] for f, lh in sweep.factors}),
                       ("high end", {f: lh[1] for f, lh in sweep.factors})]
    candidates += list(enumerate(_raw_points(sweep, seed)))
    for index, over in candidates:
        try:
            base.replace(**over)
        except (ValueError, TypeError) as exc:
            what = f"point {index}" if isinstance(index, int) else f"the {index} of the ranges"
            fail(f"{what} ({_describe(over)}) is not a valid configuration: {exc}")


def _describe(over: dict) -> str:
    return ", ".join(f"{k} = {show(v)}" for k, v in over.items())


def _raw_points(sweep: Sweep, seed: int) -> list[dict]:
    names = [name for name, _ in sweep.factors]
    if sweep.method == "grid":
        return [dict(zip(names, combo)) for combo in itertools.product(*(v for _, v in sweep.factors))]
    d, n = len(names), sweep.points
    if sweep.method == "saltelli":
        unit = _saltelli_unit(sweep, seed)
    elif sweep.method == "random":
        unit = np.random.default_rng(seed).random((n, d))
    else:
        from scipy.stats import qmc

        if sweep.method == "lhs":
            engine = qmc.LatinHypercube(d=d, seed=seed)
        else:
            engine = qmc.Sobol(d=d, scramble=True, seed=seed)
        with warnings.catch_warnings():
            # Sobol warns when n is not a power of 2 (its balance properties need one);
            # the points are still a valid low-discrepancy design, and the study says n.
            warnings.simplefilter("ignore", UserWarning)
            unit = engine.random(n)
    types = dict(zip(names, [type(lh[0]) for _, lh in sweep.factors]))
    out = []
    for row in unit:
        point = {}
        for j, (name, (low, high)) in enumerate(sweep.factors):
            v = low + float(row[j]) * (high - low)
            # An integer field (max_attempts) takes the nearest integer in the range.
            point[name] = int(min(max(round(v), low), high)) if types[name] is int else float(v)
        out.append(point)
    return out


def _saltelli_unit(sweep: Sweep, seed: int) -> np.ndarray:
    """SALib's Saltelli design of the sweep, mapped back to the unit cube.

    SALib scales to the bounds itself; the design is mapped back so that every
    method shares the one rounding of integer fields in :func:`_raw_points`.
    """
    # Imported here: SALib is needed only by studies of this method.
    from SALib.sample import sobol as salib_sobol

    problem = sweep.salib_problem()
    with warnings.catch_warnings():
        # A base sample that is not a power of two was warned about once by
        # parse_sweep; scipy would repeat it on every expansion of the study.
        warnings.simplefilter("ignore", UserWarning)
        x = salib_sobol.sample(problem, sweep.points, calc_second_order=True, scramble=True, seed=seed)
    bounds = np.asarray(problem["bounds"], float)
    return np.clip((x - bounds[:, 0]) / (bounds[:, 1] - bounds[:, 0]), 0.0, 1.0)


def expand_points(study) -> list[dict]:
    """The study points of a study: point index -> the EpisodeConfig fields it overrides.

    Args:
        study: A :class:`~asal_batch.study.config.Study`.

    Returns:
        One dict per point, in point order; a study without ``[sweep]`` has one
        point, ``{}`` (the ``[config]`` as written).
    """
    if study.sweep is None:
        return [{}]
    return _raw_points(study.sweep, study.seed)


def point_configs(study) -> list[EpisodeConfig]:
    """The configuration of each study point: ``[config]`` with the point's overrides."""
    return [study.config.replace(**over) for over in expand_points(study)]
