"""The checks shared by the study-file readers: its error type, value types and messages.

:mod:`asal_batch.study.config` (the ``[study]`` and ``[config]`` tables) and
:mod:`asal_batch.study.sweep` (the ``[sweep]`` table) validate values read from
the same file the same way: a value must have the TOML type of the
:class:`~asal_batch.episode.EpisodeConfig` field it sets, an unknown key is named
with the closest valid one, and a message shows a bad value shortened, so a
10,000-item list or a deeply nested table never becomes a 60 kB message.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import re
import reprlib
import typing
from typing import Any, Iterable

from asal_batch.episode import REMOVED_CONFIG_KEYS, EpisodeConfig


class StudyError(ValueError):
    """A study file (or a command-line override) that cannot be run, and why."""


#: What a TOML value of each Python type looks like, for the type-error messages.
TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string in quotes"}

#: Short reprs for messages: a 10,000-item list or a 3,000-level nested table read
#: from a file must not become a 60 kB message (or a RecursionError).
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict = 3, 8, 8, 6
_REPR.maxstring, _REPR.maxother, _REPR.maxlong = 80, 80, 40
#: A key a message shows without quotes.
_PLAIN_KEY = re.compile(r"[A-Za-z0-9_-]{1,80}")


def toml_value(value: Any) -> str:
    """A scalar as a TOML literal (``true``, ``2``, ``0.00025``, ``"12mm"``).

    ``repr`` of a float is the shortest text that reads back to the same float, and
    is valid TOML (``1e-06``, ``inf``, ``nan`` included); JSON string escapes are a
    subset of TOML's basic-string escapes.

    Args:
        value: A bool, int, float or str.

    Returns:
        The literal.

    Raises:
        TypeError: For any other type.
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    raise TypeError(f"no TOML literal for {value!r}")


def show(value: Any) -> str:
    """``repr(value)`` for a message, shortened when the value is long or deeply nested.

    Args:
        value: Anything read from a study file.

    Returns:
        The plain ``repr`` when it is short (a table keeps its keys in file order),
        otherwise :mod:`reprlib`'s shortened one.
    """
    short = _REPR.repr(value)
    return repr(value) if "..." not in short else short


def key_text(key: str) -> str:
    """A key read from the file as a message shows it.

    Args:
        key: The key as :mod:`tomllib` read it.

    Returns:
        The key bare when it is a plain name, quoted otherwise (a quoted TOML key
        may hold a newline or be empty).
    """
    return key if _PLAIN_KEY.fullmatch(key) else show(key)


def to_float(value: Any) -> float | None:
    """``float(value)`` for a number that passed :func:`type_ok`.

    Returns:
        The float, or ``None`` when ``value`` is an integer too large for a float
        (TOML integers have no size limit).
    """
    try:
        return float(value)
    except OverflowError:
        return None


def suggest(key: str, allowed: Iterable[str]) -> str:
    """``"did you mean 'episodes'?"`` for the closest allowed key, or ``""``.

    A removed ``[config]`` key gets what replaced it
    (:data:`asal_batch.episode.REMOVED_CONFIG_KEYS`) instead of a near spelling.
    """
    if key in REMOVED_CONFIG_KEYS:
        return REMOVED_CONFIG_KEYS[key]
    close = difflib.get_close_matches(key, list(allowed), n=1, cutoff=0.6)
    return f"did you mean {close[0]!r}?" if close else ""


def unknown_message(what: str, hint: str, rest: str) -> str:
    """The message for an unknown key or table.

    Args:
        what: ``"unknown key [study] episods"``.
        hint: :func:`suggest`'s answer (or another hint); ``""`` for none.
        rest: What is allowed, e.g. ``"allowed keys: name, seed, ..."``.

    Returns:
        ``"unknown key [study] episods (did you mean 'episodes'?); allowed keys: ..."``.
    """
    return f"{what} ({hint}); {rest}" if hint else f"{what}; {rest}"


def type_ok(value: Any, want: type) -> bool:
    """Whether a value read from TOML has the type a field wants.

    A bool is an int in Python but never a sensible count or length in a study
    file, so it passes only for ``bool``; an integer passes for ``float``.
    """
    if want is bool:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if want is float:
        return isinstance(value, (int, float))
    return isinstance(value, want)


def config_types() -> dict[str, type]:
    """EpisodeConfig field name -> its type (``object`` where the annotation is not a type)."""
    # The annotations are strings (``from __future__ import annotations``); resolve them.
    hints = typing.get_type_hints(EpisodeConfig)
    return {f.name: hints.get(f.name, object) for f in dataclasses.fields(EpisodeConfig)}


def config_defaults() -> dict[str, Any]:
    """EpisodeConfig field name -> its default."""
    return {f.name: f.default for f in dataclasses.fields(EpisodeConfig)}
