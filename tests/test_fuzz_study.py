"""Fuzzed study files: every input ends as a valid study or a one-line, named error.

A seeded generator mutates the shipped study files (``studies/*.toml``): values of
the wrong type, unknown keys and tables, out-of-range numbers, NaN and infinity,
empty strings, huge integers, bad installs specs, bad sweeps, truncated TOML,
binary junk, deeply nested tables and arrays, duplicate keys. Each mutant goes
through :func:`load_study`, the validation entry of ``asal-batch run``, which must
return a :class:`Study` or raise a ``ValueError`` (``StudyError``) whose message
is one line naming the file and what is wrong; any other exception is a bug in
the validation. Mutants are not run through ``asal-batch run`` itself, because a
valid one would start a simulation; a handful of mutations that are invalid by
construction do go through :func:`asal_batch.cli.main`, which must exit 2 with one
``asal-batch: error:`` line. The regression cases at the end are the inputs that
produced tracebacks (or hung, or filled memory) before the fixes in
``asal_batch/study/config.py`` and ``sweep.py``.

Runs in a few seconds: no simulation, and the plan is resolved at a few gravity
scales only (``resolve_plan`` caches them).
"""

from __future__ import annotations

import random
import re
import time
from pathlib import Path

import pytest

from asal_batch import cli
from asal_batch.study import StudyError, load_study
from asal_batch.study.config import MAX_KEY_DEPTH, Study

STUDIES = Path(__file__).resolve().parent.parent / "studies"
SHIPPED = sorted(STUDIES.glob("*.toml"))
N_FUZZ = 100
#: Longest message accepted: a value read from the file is shown shortened.
MAX_MESSAGE = 2000
#: Slowest single load accepted [s]: a new gravity scale costs a plan resolve (~1 s).
MAX_LOAD_S = 15.0

#: Replacement values, as TOML text. The valid numbers are few and cheap: a new
#: gravity_scale costs a plan resolve, so the pool keeps to a handful of scales.
VALUES = [
    '"ten"', '""', '"   "', "true", "false", "0", "-1", "1", "2.5", "-0.0", "1e-300", "nan", "-nan",
    "inf", "-inf", "+inf", "1e309", "9" * 40, "-" + "9" * 40, "9" * 400, "2147483648", "65537",
    "[1, 2]", "[]", '["a", 1]', "{ low = 0, high = 1 }", "{}", "1979-05-27", "07:32:00",
    "1979-05-27T07:32:00Z", "0x1F", "0o17", "0b101", '"\\u0000"', '"a\\nb"', "'literal'",
    '"""multi\nline"""', '"' + "x" * 5000 + '"', "[[[[1]]]]", "[" + ", ".join(["1"] * 2000) + "]",
]
#: Installs specs, as TOML text.
INSTALLS = [
    '"0"', '"5-2"', '"1-999"', '"a"', '""', '"1,,2"', '"-3"', '"1-"', '"-"', '"all,1"', '"ALL"',
    '" 5 "', '"1-8,200"', '"1-99999999999999999999"', '"1_000"', '"0x5"', '"1.5"', '"5-5"', "[0]",
    '[1, "a"]', "[[1]]", "[true]", "[]", "5", "-3", "0", "1.5", "true", "[" + "9" * 30 + "]",
    '"' + ",".join(["1"] * 3000) + '"', '"1-102"', '"102"', "[1, 102]",
]
#: Whole [sweep] tables (replacing the file's, or appended when it has none).
SWEEPS = [
    '[sweep]\nmethod = "halton"\n[sweep.factors]\nspeed = [1.0]\n',
    '[sweep]\nmethod = 3\n[sweep.factors]\nspeed = [1.0]\n',
    '[sweep]\nmethod = ["grid"]\n[sweep.factors]\nspeed = [1.0]\n',
    '[sweep]\nmethod = "grid"\npoints = 4\n[sweep.factors]\nspeed = [1.0]\n',
    '[sweep]\nmethod = "lhs"\n[sweep.factors]\nspeed = { low = 1.0, high = 2.0 }\n',
    '[sweep]\nmethod = "lhs"\npoints = 0\n[sweep.factors]\nspeed = { low = 1.0, high = 2.0 }\n',
    '[sweep]\nmethod = "sobol"\npoints = 100001\n[sweep.factors]\nspeed = { low = 1.0, high = 2.0 }\n',
    '[sweep]\nmethod = "random"\npoints = true\n[sweep.factors]\nspeed = { low = 1.0, high = 2.0 }\n',
    '[sweep]\nmethod = "random"\npoints = 4\n[sweep.factors]\nspeed = { low = nan, high = 2.0 }\n',
    '[sweep]\nmethod = "random"\npoints = 4\n[sweep.factors]\nspeed = { low = 1, high = ' + "9" * 400 + " }\n",
    '[sweep]\nmethod = "random"\npoints = 4\n[sweep.factors]\nspeed = { low = 1.0 }\n',
    '[sweep]\nmethod = "random"\npoints = 4\n[sweep.factors]\nlens = { low = 1.0, high = 2.0 }\n',
    '[sweep]\nmethod = "lhs"\npoints = 4\n[sweep.factors]\nmax_attempts = { low = 1, high = 9 }\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors]\n',
    '[sweep]\nmethod = "grid"\nfactors = []\n',
    '[sweep]\nmethod = "grid"\nfactors = "lens"\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors]\nlens = "6mm"\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors]\nlens = ["6mm", "6mm"]\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors]\nlens = ["35mm"]\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors]\nspeed = [nan, 1.0]\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors]\nspeed = [' + "9" * 400 + "]\n",
    '[sweep]\nmethod = "grid"\n[sweep.factors]\nnot_a_field = [1.0]\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors]\n"a\\nb" = [1.0]\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors]\nrelieve_roll = [true, false, "yes"]\n',
    '[sweep]\nmethod = "grid"\n[sweep.factors.lighting]\nfixed = 1\n',
    '[sweep]\nmethod = "grid"\nextra = 1\n[sweep.factors]\nspeed = [1.0]\n',
    "[sweep]\n" + "[sweep.factors]\n" + "".join(f"{k} = [{', '.join(str(1.0 + i / 10) for i in range(10))}]\n"
                                                 for k in ("speed", "turn_rate_deg", "image_time", "finger_time",
                                                           "relieve_time", "operator_time", "vap_return_time",
                                                           "tracking_blur")),
    "sweep = 5\n",
    "[[sweep]]\nmethod = \"grid\"\n",
]
#: Study keys whose values the mutations aim at (besides any key line of the file).
STUDY_KEYS = ["name", "description", "seed", "episodes", "installs", "backend", "batch_size", "script"]
KEY_LINE = re.compile(r"^(\s*)([A-Za-z0-9_\"'.-]+)(\s*=\s*)(.*?)(\s*#.*)?$")


def _key_lines(lines: list[str]) -> list[int]:
    return [i for i, line in enumerate(lines) if KEY_LINE.match(line) and not line.lstrip().startswith("#")]


def _headers(lines: list[str]) -> list[int]:
    return [i for i, line in enumerate(lines) if line.lstrip().startswith("[")]


def replace_value(rng: random.Random, text: str) -> str:
    """A key's value becomes a value of another type, out of range, NaN, huge, ..."""
    lines = text.splitlines()
    keys = _key_lines(lines)
    if not keys:
        return text + "\n[config]\nspeed = " + rng.choice(VALUES) + "\n"
    i = rng.choice(keys)
    m = KEY_LINE.match(lines[i])
    lines[i] = f"{m.group(1)}{m.group(2)}{m.group(3)}{rng.choice(VALUES)}"
    return "\n".join(lines) + "\n"


def empty_string(rng: random.Random, text: str) -> str:
    """A key's value becomes the empty string."""
    lines = text.splitlines()
    keys = _key_lines(lines)
    if keys:
        i = rng.choice(keys)
        m = KEY_LINE.match(lines[i])
        lines[i] = f"{m.group(1)}{m.group(2)}{m.group(3)}\"\""
    return "\n".join(lines) + "\n"


def unknown_key(rng: random.Random, text: str) -> str:
    """A key no table has, or a known key in the wrong table, under a random header."""
    lines = text.splitlines()
    heads = _headers(lines) or [0]
    key = rng.choice(["episods", "lightning", "zzz", "lens", "episodes", "method", '"a b"', '"a\\nb"', '""',
                      '"ключ"', "x" * 300])
    lines.insert(rng.choice(heads) + 1, f"{key} = 1")
    return "\n".join(lines) + "\n"


def unknown_table(rng: random.Random, text: str) -> str:
    """A table that is not [study], [config] or [sweep]; or a key above every table."""
    extra = rng.choice(["[studdy]\nseed = 1\n", "[configs]\nlens = \"6mm\"\n", "[bogus]\n", "[[study]]\n",
                        "[\"a\\nb\"]\nx = 1\n", "[study.extra]\nx = 1\n", "[config.lens]\nx = 1\n",
                        "[sweep.factors.speed]\nlow = 1\n"])
    if rng.random() < 0.3:
        return "episodes = 5\n" + text
    return text + "\n" + extra


def bad_installs(rng: random.Random, text: str) -> str:
    """The installs spec becomes a bad (or merely odd) one."""
    lines = text.splitlines()
    spec = rng.choice(INSTALLS)
    for i, line in enumerate(lines):
        if line.startswith("installs"):
            lines[i] = f"installs = {spec}"
            return "\n".join(lines) + "\n"
    return text.replace("[study]\n", f"[study]\ninstalls = {spec}\n", 1) if "[study]" in text else \
        f"[study]\ninstalls = {spec}\n" + text


def bad_sweep(rng: random.Random, text: str) -> str:
    """The [sweep] table becomes a bad one (methods, points, factors, ranges)."""
    head = text.split("[sweep]", 1)[0]
    return head.rstrip("\n") + "\n\n" + rng.choice(SWEEPS)


def truncate(rng: random.Random, text: str) -> str:
    """The file ends at a random character."""
    return text[:rng.randrange(len(text) + 1)]


def binary_junk(rng: random.Random, text: str) -> bytes:
    """Random bytes, alone or spliced into the text (often not UTF-8)."""
    junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
    if rng.random() < 0.3:
        return junk
    data = text.encode()
    at = rng.randrange(len(data) + 1)
    return data[:at] + junk + data[at:]


def deep_nesting(rng: random.Random, text: str) -> str:
    """Tables, dotted keys, arrays or inline tables nested far deeper than a study needs."""
    depth = rng.choice([3, 10, MAX_KEY_DEPTH + 1, 100, 1000, 5000])
    kind = rng.randrange(4)
    if kind == 0:
        return text + f"\n[{rng.choice(['study', 'config', 'sweep', 'x'])}" + ".a" * depth + "]\nx = 1\n"
    if kind == 1:
        return text + "\n[config]\n" + "a" + ".a" * depth + " = 1\n" if "[config]" not in text else \
            text.replace("[config]\n", "[config]\n" + "a" + ".a" * depth + " = 1\n", 1)
    if kind == 2:
        return text.replace("[study]\n", "[study]\nseed = " + "[" * depth + "]" * depth + "\n", 1)
    return text.replace("[study]\n", "[study]\nseed = " + "{ a = " * depth + "1" + " }" * depth + "\n", 1)


def duplicate(rng: random.Random, text: str) -> str:
    """A key line or a table header appears twice."""
    lines = text.splitlines()
    pick = _key_lines(lines) if rng.random() < 0.6 else _headers(lines)
    if pick:
        i = rng.choice(pick)
        lines.insert(i + 1, lines[i])
    return "\n".join(lines) + "\n"


def drop_line(rng: random.Random, text: str) -> str:
    """A random line disappears (a header, so its keys join the table above)."""
    lines = text.splitlines()
    if lines:
        del lines[rng.randrange(len(lines))]
    return "\n".join(lines) + "\n"


def swap_header(rng: random.Random, text: str) -> str:
    """A table header is renamed to another table's name."""
    lines = text.splitlines()
    heads = _headers(lines)
    if heads:
        lines[rng.choice(heads)] = rng.choice(["[study]", "[config]", "[sweep]", "[sweep.factors]", "[]", "["])
    return "\n".join(lines) + "\n"


MUTATIONS = [replace_value, replace_value, replace_value, empty_string, unknown_key, unknown_table, bad_installs,
             bad_installs, bad_sweep, bad_sweep, truncate, binary_junk, deep_nesting, duplicate, drop_line,
             swap_header]


def mutant(seed: int) -> tuple[str, str | bytes, list[str]]:
    """The fuzz case of a seed: (base study file name, mutated contents, mutation names)."""
    rng = random.Random(seed)
    base = rng.choice(SHIPPED)
    data: str | bytes = base.read_text(encoding="utf-8")
    names = []
    for _ in range(rng.choice([1, 1, 2, 3])):
        fn = rng.choice(MUTATIONS)
        names.append(fn.__name__)
        if isinstance(data, bytes):
            data = data.decode("utf-8", errors="replace")
        data = fn(rng, data)
    return base.name, data, names


def write(tmp_path: Path, data: str | bytes, name: str = "fuzz.toml") -> Path:
    path = tmp_path / name
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        path.write_text(data, encoding="utf-8", errors="surrogatepass")
    return path


def check_outcome(path: Path, what: str) -> Study | None:
    """Load a study file: a valid Study, or a one-line ValueError naming the file."""
    t0 = time.perf_counter()
    try:
        study = load_study(path)
    except ValueError as exc:
        msg = str(exc)
        assert isinstance(exc, StudyError), f"{what}: {type(exc).__name__}, not StudyError: {msg}"
        assert msg.strip(), what
        assert "\n" not in msg and "\r" not in msg, f"{what}: message of several lines: {msg!r}"
        assert msg.startswith(f"{path}: ") and len(msg) > len(str(path)) + 10, f"{what}: {msg!r}"
        assert len(msg) <= MAX_MESSAGE, f"{what}: message of {len(msg)} characters"
        study = None
    assert time.perf_counter() - t0 < MAX_LOAD_S, f"{what}: took {time.perf_counter() - t0:.1f} s"
    return study


@pytest.mark.parametrize("seed", range(N_FUZZ))
def test_fuzzed_study_is_valid_or_named(tmp_path, seed):
    base, data, names = mutant(seed)
    path = write(tmp_path, data)
    what = f"seed {seed}: {base} + {' + '.join(names)}"
    study = check_outcome(path, what)
    if study is not None:
        # A valid mutant must also survive the round trip through its resolved copy.
        assert isinstance(study, Study)
        copy = write(tmp_path, study.to_toml(), "copy.toml")
        again = load_study(copy)
        assert (again.config, again.points(), again.installs) == (study.config, study.points(), study.installs)


def test_fuzz_covers_both_outcomes(tmp_path):
    """The generator makes valid and invalid files, and every kind of mutation."""
    valid = invalid = 0
    kinds = set()
    for seed in range(N_FUZZ):
        _, data, names = mutant(seed)
        kinds.update(names)
        try:
            load_study(write(tmp_path, data))
            valid += 1
        except StudyError:
            invalid += 1
    assert valid >= 3 and invalid >= 50, (valid, invalid)
    assert kinds == {fn.__name__ for fn in MUTATIONS}


# -- through the command line: invalid by construction, never a run -------------------------

#: Mutations that make any shipped study invalid.
SURELY_INVALID = [
    ("unknown table", lambda text: text + "\n[studdy]\nseed = 1\n", "[studdy]"),
    ("episodes 0", lambda text: re.sub(r"(?m)^episodes = .*$", "episodes = 0", text), "episodes = 0"),
    ("installs 5-2", lambda text: re.sub(r"(?m)^installs = .*$", 'installs = "5-2"', text), "'5-2'"),
    ("huge float", lambda text: text.replace("[config]\n", "[config]\nspeed = " + "9" * 400 + "\n", 1),
     "too large"),
    ("deep table", lambda text: text + "\n[config" + ".a" * 100 + "]\n", "more than 32 levels"),
    ("binary", lambda text: b"\xff\xfe" + text.encode(), "not a UTF-8 text file"),
    ("duplicate key", lambda text: re.sub(r"(?m)^(seed = .*)$", r"\1\n\1", text), "invalid TOML"),
    ("newline key", lambda text: text.replace("[study]\n", '[study]\n"a\\nb" = 1\n', 1), "'a\\nb'"),
]


@pytest.mark.parametrize("name, mutate, expected", SURELY_INVALID, ids=[c[0] for c in SURELY_INVALID])
def test_cli_rejects_invalid_mutants_in_one_line(tmp_path, capsys, name, mutate, expected):
    base = SHIPPED[len(name) % len(SHIPPED)]
    path = write(tmp_path, mutate(base.read_text(encoding="utf-8")))
    # Never start a simulation: the mutant must already fail validation.
    with pytest.raises(StudyError):
        load_study(path)
    out_dir = tmp_path / "out"
    code = cli.main(["run", str(path), "--out", str(out_dir)])
    out, err = capsys.readouterr()
    assert code == 2, (name, err)
    assert out == ""
    assert err.startswith("asal-batch: error: ") and err.count("\n") == 1, err
    assert expected in err, (expected, err)
    assert not out_dir.exists()


# -- regressions: inputs that produced tracebacks, hangs or unbounded memory ---------------

REGRESSIONS = [
    # float(10**400) raised OverflowError (a TOML integer has no size limit).
    ("[config]\nspeed = " + "9" * 400 + "\n", ["[config] speed = 9999", "too large", "finite"]),
    ('[sweep]\nmethod = "grid"\n[sweep.factors]\nspeed = [' + "9" * 400 + "]\n", ["factors.speed", "too large"]),
    ('[sweep]\nmethod = "lhs"\npoints = 2\n[sweep.factors]\nspeed = { low = 1, high = ' + "9" * 400 + " }\n",
     ["high = 9999", "finite number"]),
    # tomllib raised RecursionError on deeply nested arrays and inline tables.
    ("[study]\nseed = " + "[" * 3000 + "]" * 3000 + "\n", ["nested too deeply"]),
    ("[study]\nseed = " + "{ a = " * 3000 + "1" + " }" * 3000 + "\n", ["nested too deeply"]),
    # repr of a 3000-level table in the message raised RecursionError.
    ("[config.lens" + ".a" * 3000 + "]\n", ["line 1", "more than 32 levels"]),
    ('[sweep]\nmethod = "grid"\n[sweep.factors.lighting' + ".a" * 3000 + "]\n", ["line 3", "more than 32 levels"]),
    # tomllib's memory grows with the square of a dotted key's depth (100,000 levels: tens of GB).
    ("[config]\na" + ".a" * 100000 + " = 1\n", ["line 2", "more than 32 levels"]),
    # tomllib raised a bare ValueError for an integer of more than 4300 digits.
    ("[study]\nseed = " + "9" * 5000 + "\n", ["invalid TOML", "4300 digits"]),
    # A quoted key holding a newline made a message of two lines.
    ('[study]\n"a\\nb" = 1\n', ["unknown key [study] 'a\\nb'"]),
    ('["a\\nb"]\nx = 1\n', ["unknown table ['a\\nb']"]),
    ('[sweep]\nmethod = "grid"\n[sweep.factors]\n"a\\nb" = [1.0]\n', ["unknown factor 'a\\nb'"]),
    # The plan expanded "1-99999999999999999999" into a list (memory, then OverflowError).
    ('[study]\ninstalls = "1-99999999999999999999"\n', ["install 99999999999999999999", "1..102"]),
    ('[study]\ninstalls = "1-999999999"\n', ["install 999999999", "1..102"]),
    # A NUL byte or a 5000-character script name: ValueError / OSError without the key.
    ('[study]\nscript = "a\\u0000b"\n', ["[study] script = 'a\\x00b'", "not a usable file name"]),
    ('[study]\nscript = "' + "a" * 5000 + '"\n', ["[study] script = 'aaa", "not a usable file name"]),
    # A valid study whose episode indices overflow int32 would fail only after compiling.
    ("[study]\nepisodes = " + "9" * 30 + "\n", ["[study] episodes", "32-bit"]),
    ('[study]\ninstalls = "1-102"\nepisodes = 21053762\n', ["x 102 installs", "2147483647"]),
    # A 10,000-item list made a 60 kB message.
    ("[study]\ninstalls = [" + ", ".join(["true"] * 10000) + "]\n", ["[study] installs = [True, True", "...]"]),
]


@pytest.mark.parametrize("text, expected", REGRESSIONS, ids=[f"regression{i}" for i in range(len(REGRESSIONS))])
def test_regressions_are_named(tmp_path, text, expected):
    path = write(tmp_path, text)
    assert check_outcome(path, text[:60]) is None  # one line, named, in time
    with pytest.raises(StudyError) as info:
        load_study(path)
    msg = str(info.value)
    for part in expected:
        assert part in msg, (part, msg)


def test_a_huge_grid_is_counted_not_expanded(tmp_path):
    """Eight 10-value factors are 10**8 points: refused at once, not after expanding them."""
    grid = "".join(f"{k} = [{', '.join(str(1.0 + i / 10) for i in range(10))}]\n"
                   for k in ("speed", "turn_rate_deg", "image_time", "finger_time", "relieve_time", "operator_time",
                             "vap_return_time", "tracking_blur"))
    path = write(tmp_path, '[sweep]\nmethod = "grid"\n[sweep.factors]\n' + grid)
    t0 = time.perf_counter()
    with pytest.raises(StudyError, match=r"expands to 100000000 points, more than 10000"):
        load_study(path)
    assert time.perf_counter() - t0 < 5.0


def test_a_file_too_large_or_endless_is_refused(tmp_path):
    path = write(tmp_path, "[study]\n" + "# padding\n" * 200_000)
    with pytest.raises(StudyError, match=r"larger than 1024 kB"):
        load_study(path)
    with pytest.raises(StudyError, match=r"larger than 1024 kB"):
        load_study("/dev/zero")  # reading it whole would never end
