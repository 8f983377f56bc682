"""Study files: read, validate and write back the TOML description of a run.

A study file has two tables, and an optional third::

    [study]
    name = "paper_baseline"
    description = "the laboratory as the paper describes it"
    seed = 0
    episodes = 100            # per install
    installs = "all"          # or "1-8,20"
    backend = "mjx"           # or "mujoco"
    batch_size = 1024
    script = ""               # optional assembly-script CSV, relative to this file

    [config]                  # any EpisodeConfig field
    lighting = "variable"

    [sweep]                   # optional: several study points (see asal_batch.study.sweep)
    method = "grid"
    [sweep.factors]
    fixed_intensity = [0.5, 1.0, 1.5]

Everything is checked by :func:`load_study` before anything is compiled or run, so
that a typo costs a second, not the minute of JAX compilation (or the hour of a
full study) it would cost to discover at the end. Every message names the file,
the key, the bad value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import inspect
import os
import re
import tomllib
from pathlib import Path
from typing import Any, Mapping

import asal_batch.episode as episode_module
from asal_batch.episode import EpisodeConfig
from asal_batch.sensing import NoiseModelParams
from asal_batch.study.schema import (
    TYPE_WORDS,
    StudyError,
    config_defaults,
    config_types,
    key_text,
    show,
    suggest,
    to_float,
    toml_value,
    type_ok,
    unknown_message,
)
from asal_batch.study.rare_spec import parse_rare_event
from asal_batch.study.sweep import expand_points, parse_sweep
from asal_batch.truss.script import load_plan

__all__ = ["BACKENDS", "MAX_BATCH_SIZE", "MAX_EPISODES_PER_POINT", "MAX_FILE_BYTES", "MAX_KEY_DEPTH", "MAX_SEED",
           "NAME_PATTERN", "OVERRIDE_FLAGS", "STUDY_DEFAULTS", "TABLES", "Study", "StudyError", "config_field_docs",
           "load_study", "resolve_plan", "toml_value"]

#: Backends :func:`asal_batch.runner.run_episodes` accepts.
BACKENDS = ("mjx", "mujoco")
#: Largest batch: beyond it one jitted batch of MJX grasp states no longer fits a
#: GPU's memory, and a typo such as 10240000 should fail here, not after compiling.
MAX_BATCH_SIZE = 65536
#: JAX folds the seed into a 32-bit PRNG key; larger seeds would wrap silently.
MAX_SEED = 2**31 - 1
#: The study name becomes a directory (``results/<name>``): no separators or spaces.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")

#: ``[study]`` keys: their TOML types and defaults (``name`` defaults to the file stem).
STUDY_DEFAULTS: dict[str, Any] = {
    "name": None,
    "description": "",
    "seed": 0,
    "episodes": 100,
    "installs": "all",
    "backend": "mjx",
    "batch_size": 1024,
    "script": "",
    "noise_params": "",
}
#: Keys the ``asal-batch run`` options may override, with the option that does it.
OVERRIDE_FLAGS = {
    "episodes": "--episodes",
    "installs": "--installs",
    "backend": "--backend",
    "seed": "--seed",
    "batch_size": "--batch-size",
    "noise_params": "--noise-params",
}
TABLES = ("study", "config", "sweep", "rare_event")
#: Largest study file read: study files are a few kB of text; a bigger file (or a
#: device such as /dev/zero) is a mistake, and reading it whole would fill memory.
MAX_FILE_BYTES = 1 << 20
#: Deepest dotted key or table header accepted (a study needs 2: [sweep.factors]).
#: The TOML reader's memory grows with the square of the depth (a 100,000-level
#: header takes tens of GB), so deeper keys are refused before it reads them.
MAX_KEY_DEPTH = 32
# Possessive quantifiers and the look-behind keep the search linear in the file size.
_DEEP_KEY = re.compile(r"""(?<![A-Za-z0-9_-])(?:(?:[A-Za-z0-9_-]++|"[^"\n]*+"|'[^'\n]*+')[ \t]*+\.[ \t]*+)"""
                       + f"{{{MAX_KEY_DEPTH},}}")
#: Most episodes per study point: episode indices are 32-bit integers (the replay
#: key is (seed, point, episode)).
MAX_EPISODES_PER_POINT = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class Study:
    """A validated study: what to run, fully resolved.

    Attributes:
        name: Study name; also the default results directory ``results/<name>``.
        description: Free text for the reader of the results.
        seed: Study seed; with the episode index it fixes every random draw.
        episodes: Episodes per install.
        installs: The installs spec (``"all"``, ``"1-8,20"``), already checked
            against the plan.
        backend: ``"mjx"`` or ``"mujoco"``.
        batch_size: Episodes per jitted batch.
        script: Absolute path of the assembly script, or ``None`` for the packaged one.
        config: The configuration of the laboratory.
        path: The study file this was read from.
        overrides: ``(key, value)`` pairs that came from the command line rather
            than the file, in :data:`OVERRIDE_FLAGS` order (kept for the record
            written beside the results).
        sweep: The validated ``[sweep]`` table
            (:class:`~asal_batch.study.sweep.Sweep`), or ``None`` for a single point.
        rare_event: The validated ``[rare_event]`` table
            (:class:`~asal_batch.study.rare.RareEvent`), or ``None``: the study
            estimates failure probabilities instead of running plain episodes.
        noise_params: Absolute path of a camera-model parameter file (JSON, as
            ``asal-batch validate`` writes it), or ``None`` for the defaults.
    """

    name: str
    description: str
    seed: int
    episodes: int
    installs: str
    backend: str
    batch_size: int
    script: Path | None
    config: EpisodeConfig
    path: Path
    overrides: tuple[tuple[str, Any], ...] = ()
    sweep: Any = None
    noise_params: Path | None = None
    rare_event: Any = None

    def camera_model(self):
        """The statistical camera model's parameters: the study's file, or the defaults."""
        return NoiseModelParams() if self.noise_params is None else NoiseModelParams.load_json(self.noise_params)

    def points(self) -> list[dict]:
        """Point index -> EpisodeConfig overrides (``[{}]`` without a sweep)."""
        return expand_points(self)

    def plan(self):
        """The resolved assembly plan of this study (cached; see :func:`resolve_plan`)."""
        return resolve_plan(self.script, self.config.gravity_scale)

    def install_numbers(self, plan=None) -> list[int]:
        """The install numbers the study runs, in spec order.

        Args:
            plan: The study's plan, when the caller already holds it.
        """
        plan = plan if plan is not None else self.plan()
        return [ins.number for ins in plan.select(self.installs)]

    def to_toml(self) -> str:
        """The study as a TOML file that loads back to the same study.

        Every ``[config]`` key is written, defaults included, so the file records
        the laboratory the results came from even if a default changes later;
        the script is written as an absolute path because the copy lives elsewhere.
        """
        lines = [
            f"# Resolved study: {self.path}",
            "# with the command-line overrides applied and every [config] key written out.",
            f"# Written by asal-batch on {_dt.datetime.now().astimezone().isoformat(timespec='seconds')}.",
            "",
            "[study]",
        ]
        given = dict(self.overrides)
        values = {"name": self.name, "description": self.description, "seed": self.seed,
                  "episodes": self.episodes, "installs": self.installs, "backend": self.backend,
                  "batch_size": self.batch_size, "script": "" if self.script is None else str(self.script),
                  "noise_params": "" if self.noise_params is None else str(self.noise_params)}
        for key, value in values.items():
            note = f"  # {OVERRIDE_FLAGS[key]} on the command line" if key in given else ""
            lines.append(f"{key} = {toml_value(value)}{note}")
        lines += ["", "[config]"]
        for f in dataclasses.fields(EpisodeConfig):
            lines.append(f"{f.name} = {toml_value(getattr(self.config, f.name))}")
        if self.sweep is not None:
            lines += [""] + self.sweep.to_toml()
        if self.rare_event is not None:
            lines += [""] + self.rare_event.to_toml()
        return "\n".join(lines) + "\n"


@functools.lru_cache(maxsize=4)
def _resolve_plan_cached(script: str | None, mtime_ns: int, gravity_scale: float):
    return load_plan(script, gravity_scale=gravity_scale)


def resolve_plan(script: str | os.PathLike | None, gravity_scale: float = 1.0):
    """The assembly plan of a study, resolved once per (script, gravity) per process.

    Resolving runs the frame model at all 102 install steps (about a second);
    :func:`load_study` needs the plan to check the installs spec and the run needs
    it again, so it is cached. The script's modification time is part of the key,
    so an edited script is resolved afresh.

    Args:
        script: Assembly-script CSV, or ``None`` for the packaged one.
        gravity_scale: Decides the scenario of each install (0 = orbit).
    """
    path = None if script is None else str(script)
    mtime = os.stat(path).st_mtime_ns if path is not None else 0
    return _resolve_plan_cached(path, mtime, float(gravity_scale))


def load_study(path: str | os.PathLike, overrides: Mapping[str, Any] | None = None) -> Study:
    """Read and validate a study file.

    The steps, in the order their messages come: read the file
    (:func:`_read_toml`), check its tables and keys (:func:`_check_keys`), merge the
    overrides into the ``[study]`` values and check them (:func:`_merge_overrides`,
    :func:`_check_study_values`), build the ``[config]`` and the ``[sweep]``, find
    the files it names, and check the installs against the plan.

    Args:
        path: The TOML study file.
        overrides: Values that replace the file's ``[study]`` values (the
            ``asal-batch run`` options): keys of :data:`OVERRIDE_FLAGS`; ``None``
            values are ignored. They are checked like the file's own values, and
            messages about them name the option.

    Returns:
        The validated :class:`Study`.

    Raises:
        StudyError: For a missing or unreadable file, a file over
            :data:`MAX_FILE_BYTES` or nested deeper than :data:`MAX_KEY_DEPTH`, a
            TOML syntax error (with the line), an unknown table or key (with the closest valid key), a bad
            ``[sweep]`` (see :func:`~asal_batch.study.sweep.parse_sweep`), a value of
            the wrong type or out of range, an installs spec the plan does not
            have (or more than :data:`MAX_EPISODES_PER_POINT` episodes a point), a
            bad assembly script, or a configuration that
            :class:`~asal_batch.episode.EpisodeConfig` rejects (its message,
            prefixed ``[config]``).
    """
    path = Path(path)
    where = str(path)
    raw = _read_toml(path)
    study_raw, config_raw = _check_keys(raw, where)
    v = _merge_overrides(study_raw, overrides, path)
    _check_study_values(v)
    config = _build_config(config_raw, where)
    sweep = parse_sweep(raw["sweep"], config, v.values["seed"], where) if "sweep" in raw else None
    rare_event = parse_rare_event(raw["rare_event"], where) if "rare_event" in raw else None
    script = _named_file(v, "script", path)
    noise_params = _named_file(v, "noise_params", path)
    if noise_params is not None:
        try:
            NoiseModelParams.load_json(noise_params)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            v.bad("noise_params", f"is not a camera-model parameter file ({' '.join(str(exc).split())})")
    try:
        plan = resolve_plan(script, config.gravity_scale)
    except ValueError as exc:  # ScriptError: the message names the install and the reason
        raise StudyError(f"{where}: [study] script: {exc}") from None
    except OSError as exc:
        raise StudyError(f"{where}: [study] script: cannot read {script}: {exc.strerror or exc}") from None
    spec = _select_installs(v, plan)
    if rare_event is not None and rare_event.installs is not None:
        try:
            plan.select(rare_event.installs)
        except (ValueError, KeyError) as exc:
            raise StudyError(f"{where}: [rare_event] installs = {rare_event.installs!r}: {exc}") from None
    values = v.values
    return Study(
        name=values["name"], description=values["description"], seed=values["seed"],
        episodes=values["episodes"], installs=spec, backend=values["backend"],
        batch_size=values["batch_size"], script=script, config=config, path=path,
        overrides=tuple((k, v.given[k]) for k in OVERRIDE_FLAGS if k in v.given), sweep=sweep,
        noise_params=noise_params, rare_event=rare_event)


def _read_toml(path: Path) -> dict:
    """The study file as :mod:`tomllib` reads it, after the size and depth limits.

    Raises:
        StudyError: For a missing, unreadable, oversized, too deeply nested or
            non-UTF-8 file, or a TOML syntax error (with its line).
    """
    where = str(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise StudyError(f"study file {where} is larger than {MAX_FILE_BYTES // 1024} kB; "
                             "a study file is a short TOML text (see studies/README.md)")
        text = data.decode("utf-8")
        deep = _DEEP_KEY.search(text)
        if deep:
            line = text.count("\n", 0, deep.start()) + 1
            raise StudyError(f"{where}: line {line}: a dotted key or table header of more than "
                             f"{MAX_KEY_DEPTH} levels; a study file needs at most 2 ([sweep.factors])")
        return tomllib.loads(text)
    except StudyError:
        raise
    except FileNotFoundError:
        raise StudyError(f"study file {where} does not exist") from None
    except IsADirectoryError:
        raise StudyError(f"study file {where} is a directory, not a TOML file") from None
    except OSError as exc:
        raise StudyError(f"cannot read study file {where}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        # The decoder's message ends with "(at line N, column M)".
        raise StudyError(f"{where}: invalid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise StudyError(f"{where}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except RecursionError:
        raise StudyError(f"{where}: invalid TOML: arrays or inline tables nested too deeply") from None
    except ValueError as exc:
        # The reader's own limits, e.g. an integer of more than 4300 digits.
        raise StudyError(f"{where}: invalid TOML: {' '.join(str(exc).split())}") from None


def _check_keys(raw: dict, where: str) -> tuple[dict, dict]:
    """The ``[study]`` and ``[config]`` tables, once every table and key is known.

    Raises:
        StudyError: For an unknown table or key (with the closest valid name), a
            table written as a value, or a key above the first table header.
    """
    def fail(msg: str):
        raise StudyError(f"{where}: {msg}")

    cfg_types = config_types()
    for table, value in raw.items():
        if table in TABLES and isinstance(value, dict):
            continue
        if table in TABLES:
            fail(f"{table} = {show(value)} must be a table: write [{table}] on its own line above its keys")
        # A key written above the first table header lands at the top level.
        if table in STUDY_DEFAULTS:
            fail(f"key {table!r} is outside any table; put it under [study]")
        if table in cfg_types:
            fail(f"key {table!r} is outside any table; put it under [config]")
        fail(unknown_message(f"unknown table [{key_text(table)}]", suggest(table, TABLES),
                             "the tables are [study], [config], [sweep] and [rare_event]"))

    study_raw = dict(raw.get("study", {}))
    config_raw = dict(raw.get("config", {}))
    for key in study_raw:
        if key not in STUDY_DEFAULTS:
            # A misplaced key is more likely than a typo when the name is exact elsewhere.
            hint = (f"{key!r} is an EpisodeConfig field: put it under [config]" if key in cfg_types
                    else suggest(key, STUDY_DEFAULTS))
            fail(unknown_message(f"unknown key [study] {key_text(key)}", hint,
                                 f"allowed keys: {', '.join(STUDY_DEFAULTS)}"))
    for key in config_raw:
        if key not in cfg_types:
            hint = (f"{key!r} belongs under [study]" if key in STUDY_DEFAULTS
                    else suggest(key, cfg_types))
            fail(unknown_message(f"unknown key [config] {key_text(key)}: not an EpisodeConfig field", hint,
                                 "studies/README.md lists them all"))
    return study_raw, config_raw


@dataclasses.dataclass(frozen=True)
class _StudyValues:
    """The ``[study]`` values with the overrides merged, and where each came from.

    Attributes:
        values: Every ``[study]`` key -> its value (file, override or default).
        given: The keys that came from the command line, with their values.
        in_file: The keys the file's ``[study]`` table sets.
        where: The study file, for the messages.
    """

    values: dict[str, Any]
    given: dict[str, Any]
    in_file: frozenset[str]
    where: str

    def bad(self, key: str, why: str):
        """Raise the StudyError for ``key``: the option's name for an override, else the file's key."""
        label = OVERRIDE_FLAGS[key] if key in self.given else f"[study] {key} ="
        msg = f"{label} {show(self.values[key])} {why}"
        # An override's message does not start with the file name: the file is fine.
        raise StudyError(msg if key in self.given else f"{self.where}: {msg}")


def _merge_overrides(study_raw: dict, overrides: Mapping[str, Any] | None, path: Path) -> _StudyValues:
    """Defaults, then the file's ``[study]``, then the non-``None`` overrides.

    Raises:
        StudyError: For an override key that is not in :data:`OVERRIDE_FLAGS`.
    """
    given: dict[str, Any] = {}
    for key, value in (overrides or {}).items():
        if key not in OVERRIDE_FLAGS:
            raise StudyError(f"{key!r} cannot be overridden; overridable: {', '.join(OVERRIDE_FLAGS)}")
        if value is not None:
            given[key] = value
    values = {**STUDY_DEFAULTS, "name": path.stem, **study_raw, **given}
    return _StudyValues(values, given, frozenset(study_raw), str(path))


#: ``[study]`` keys -> the types their values may have.
_STUDY_TYPES = {"name": str, "description": str, "seed": int, "episodes": int, "installs": (str, int, list),
                "backend": str, "batch_size": int, "script": str, "noise_params": str}


def _check_study_values(v: _StudyValues) -> None:
    """The types of the ``[study]`` values, then their ranges (so the range checks compare numbers)."""
    values = v.values
    for key, want in _STUDY_TYPES.items():
        value = values[key]
        if key == "installs":
            if isinstance(value, bool) or not isinstance(value, want) or (
                    isinstance(value, list) and not all(isinstance(n, int) and not isinstance(n, bool)
                                                        for n in value)):
                v.bad(key, 'must be a string such as "all" or "1-8,20" (or a list of install numbers)')
            if isinstance(value, list) and not value:
                v.bad(key, 'is an empty list; write installs = "all" for every install')
            continue
        if not type_ok(value, want):
            v.bad(key, f"must be {TYPE_WORDS[want]}")

    if not NAME_PATTERN.fullmatch(values["name"]):
        # Without a name key the name is the file's stem: say so, or the message is a puzzle.
        origin = "" if "name" in v.in_file else " (taken from the file name; set name = \"...\" in [study])"
        v.bad("name", "must be a non-empty name of letters, digits, '_', '-' or '.' (it names the results "
                      f"directory), starting with a letter or digit{origin}")
    if values["episodes"] < 1:
        v.bad("episodes", "must be at least 1 (episodes per install)")
    if not 1 <= values["batch_size"] <= MAX_BATCH_SIZE:
        v.bad("batch_size", f"must be from 1 to {MAX_BATCH_SIZE}")
    if not 0 <= values["seed"] <= MAX_SEED:
        v.bad("seed", f"must be from 0 to {MAX_SEED} (2**31 - 1)")
    if values["backend"] not in BACKENDS:
        v.bad("backend", f"is not a backend; choose one of {', '.join(repr(b) for b in BACKENDS)}")


def _build_config(config_raw: dict, where: str) -> EpisodeConfig:
    """The ``[config]`` table as an EpisodeConfig.

    The types are checked here (EpisodeConfig's own checks assume numbers are
    numbers and would call relieve_roll = "yes" "not a finite number"), the ranges
    by EpisodeConfig.

    Raises:
        StudyError: For a value of the wrong type, or one EpisodeConfig rejects.
    """
    cfg_types = config_types()
    cfg_values: dict[str, Any] = {}
    for key, value in config_raw.items():
        want = cfg_types[key]
        if want in TYPE_WORDS and not type_ok(value, want):
            default = config_defaults()[key]
            raise StudyError(f"{where}: [config] {key} = {show(value)} must be {TYPE_WORDS[want]} "
                             f"(default: {key} = {toml_value(default)})")
        # TOML "speed = 1" is an integer; keep float fields floats, as their defaults are.
        if want is float and to_float(value) is None:
            raise StudyError(f"{where}: [config] {key} = {show(value)} is too large: it must be a finite number")
        cfg_values[key] = float(value) if want is float else value
    try:
        return EpisodeConfig(**cfg_values)
    except (ValueError, TypeError) as exc:
        raise StudyError(f"{where}: [config] {exc}") from None


def _named_file(v: _StudyValues, key: str, path: Path) -> Path | None:
    """The absolute path of the file a ``[study]`` key names (relative to the study file), or ``None``.

    Raises:
        StudyError: For a name the file system cannot use, or one that is not a file.
    """
    if not v.values[key].strip():
        return None
    try:
        named = (path.parent / v.values[key]).resolve()
        is_file = named.is_file()
    except (OSError, ValueError) as exc:  # a NUL byte, a name too long for the file system
        v.bad(key, f"is not a usable file name ({getattr(exc, 'strerror', None) or exc})")
    if not is_file:
        v.bad(key, f"is not a file (read relative to the study file: {named})")
    return named


def _select_installs(v: _StudyValues, plan) -> str:
    """The installs spec as text, once it names installs of ``plan`` and fits a point's episodes.

    Raises:
        StudyError: For a spec naming no install or one the plan lacks, or more
            than :data:`MAX_EPISODES_PER_POINT` episodes a point.
    """
    spec = v.values["installs"]
    if isinstance(spec, list):
        spec = ",".join(str(n) for n in spec)
    spec = str(spec).strip() or "all"
    try:
        # The plan expands a range into a list: "1-99999999999" must fail before that.
        outside = _install_outside(spec, len(plan))
        if outside is not None:
            raise ValueError(f"install {show(outside)} in {show(spec)} does not exist; "
                             f"installs are 1..{len(plan)}")
        selected = plan.select(spec)
        if not selected:
            raise ValueError("it selects no install")
    except ValueError as exc:
        v.bad("installs", f"does not name installs of the plan: {exc}")
    if len(selected) * v.values["episodes"] > MAX_EPISODES_PER_POINT:
        v.bad("episodes", f"x {len(selected)} installs is more than {MAX_EPISODES_PER_POINT} episodes a study "
                          "point (episode indices are 32-bit)")
    return spec


def _install_outside(spec: str, n: int) -> int | None:
    """The first install number of a spec outside 1..n, or ``None``.

    Only the numbers are looked at (as :meth:`AssemblyPlan.select` reads them);
    malformed parts are left for ``select`` to name.
    """
    if spec.lower() == "all":
        return None
    for part in spec.split(","):
        for token in part.split("-", 1) if "-" in part.strip() else [part]:
            try:
                number = int(token)
            except ValueError:
                continue
            if not 1 <= number <= n:
                return number
    return None


def config_field_docs() -> list[tuple[str, str, str]]:
    """``(name, TOML default, comment)`` of every EpisodeConfig field, from episode.py.

    The comment is the one after the field in the source, where every default
    cites its paper section or says it is a choice; ``studies/README.md`` is kept
    in step with this list (``tests/test_study.py`` checks it).
    """
    src = inspect.getsource(episode_module.EpisodeConfig)
    comments = {}
    for line in src.splitlines():
        m = re.match(r"\s+(\w+): [\w\[\], |]+ = .*?#\s*(.*)$", line)
        if m:
            comments[m.group(1)] = m.group(2).strip()
    return [(f.name, toml_value(f.default), comments.get(f.name, "")) for f in dataclasses.fields(EpisodeConfig)]
