"""The ``[rare_event]`` table of a study file: its keys and their validation.

Kept apart from :mod:`asal_batch.study.rare` (which runs the estimates) so that
the study loader reads the table without the runner.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from asal_batch.study.schema import StudyError

#: The methods of ``[rare_event]``.
METHODS = ("subset", "cross_entropy")
#: Keys of ``[rare_event]``.
KEYS = ("method", "installs", "p0", "episodes_per_level", "max_levels", "final_episodes")
#: Largest ``episodes_per_level`` / ``final_episodes``. choice: 10^6, a level of a
#: million episodes is hours on a workstation; a bigger number is a typo.
MAX_EPISODES_PER_LEVEL = 1_000_000
#: Most levels. choice: 30; at p0 = 0.1 that is 1e-30, far below anything physical.
MAX_LEVELS = 30


@dataclasses.dataclass(frozen=True)
class RareEvent:
    """A validated ``[rare_event]`` table (see :mod:`asal_batch.study.rare`)."""

    method: str = "subset"
    installs: str | None = None
    p0: float = 0.1
    episodes_per_level: int = 1000
    max_levels: int = 6
    final_episodes: int = 1000

    def to_toml(self) -> list[str]:
        """The table as TOML lines (every key written out)."""
        lines = ["[rare_event]", f'method = "{self.method}"']
        if self.installs is not None:
            lines.append(f'installs = "{self.installs}"')
        lines += [f"p0 = {self.p0!r}", f"episodes_per_level = {self.episodes_per_level}",
                  f"max_levels = {self.max_levels}", f"final_episodes = {self.final_episodes}"]
        return lines


def parse_rare_event(raw: Any, where: str) -> RareEvent:
    """Validate a study's ``[rare_event]`` table.

    Raises:
        StudyError: For an unknown key, an unknown method, or a value out of range
            (named with the file and the key).
    """
    def fail(msg: str):
        raise StudyError(f"{where}: [rare_event] {msg}")

    if not isinstance(raw, dict):
        fail("must be a table")
    for key in raw:
        if key not in KEYS:
            fail(f"unknown key {key!r}; the keys are {', '.join(KEYS)}")
    method = raw.get("method", "subset")
    if method not in METHODS:
        fail(f"method = {method!r} is not a rare-event method; choose one of {', '.join(repr(m) for m in METHODS)}")
    installs = raw.get("installs")
    if installs is not None and not isinstance(installs, str):
        fail(f"installs = {installs!r} must be a string such as \"all\" or \"69,73,77\"")
    p0 = raw.get("p0", 0.1)
    if isinstance(p0, bool) or not isinstance(p0, (int, float)) or not 0 < p0 <= 0.5:
        fail(f"p0 = {p0!r} must be a number in (0, 0.5]")
    ints = {}
    for key, lo, hi in (("episodes_per_level", 10, MAX_EPISODES_PER_LEVEL), ("max_levels", 1, MAX_LEVELS),
                        ("final_episodes", 10, MAX_EPISODES_PER_LEVEL)):
        v = raw.get(key, getattr(RareEvent, key))
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            fail(f"{key} = {v!r} must be an integer from {lo} to {hi}")
        ints[key] = v
    chains = ints["episodes_per_level"] * p0
    if method == "subset" and (chains < 1 or abs(chains - round(chains)) > 1e-9):
        fail(f"episodes_per_level x p0 = {chains:g} must be a whole number of at least 1 "
             "(the seeds of the next level's Markov chains)")
    return RareEvent(method=method, installs=installs, p0=float(p0), **ints)
