"""Sweeps: the ``[sweep]`` table of a study file and the study points it expands to.

A sweep varies :class:`~asal_batch.episode.EpisodeConfig` fields over several
*study points*; every point runs the study's installs and episodes::

    [sweep]
    method = "grid"                     # "grid", "random", "lhs" or "sobol"
    # points = 16                       # random / lhs / sobol only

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
METHODS = ("grid", "random", "lhs", "sobol")
SAMPLED = ("random", "lhs", "sobol")
#: Keys of the ``[sweep]`` table.
SWEEP_KEYS = ("method", "points", "factors")
#: Most study points one sweep may expand to: a typo such as ``points = 100000``
#: (or a grid of five 20-value factors) should fail here, not after a day of running.
MAX_POINTS = 10000


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A validated ``[sweep]`` table.

    Attributes:
        method: One of :data:`METHODS`.
        points: Number of sampled points (``None`` for a grid).
        factors: ``(field, values)`` in file order: for a grid ``values`` is the
            tuple of values, for the sampled methods the ``(low, high)`` pair.
    """

    method: str
    points: int | None
    factors: tuple[tuple[str, tuple], ...]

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
    # Counted, not expanded: a grid of eight 10-value factors has 10**8 points.
    n = math.prod(len(v) for _, v in sweep.factors) if method == "grid" else points
    if n > MAX_POINTS:
        fail(f"expands to {n} points, more than {MAX_POINTS}; reduce the factor lists")
    _check_points(sweep, base, seed, fail)
    return sweep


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
        if points is None:
            fail(f"points is missing: method = {method!r} needs the number of points to draw, e.g. points = 16")
        if isinstance(points, bool) or not isinstance(points, int) or not 1 <= points <= MAX_POINTS:
            fail(f"points = {show(points)} must be an integer from 1 to {MAX_POINTS}")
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
    if sweep.method == "random":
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
