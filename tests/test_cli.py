"""The ``asal-batch`` command line: the ``truss`` subcommand and its error handling."""

from __future__ import annotations

import contextlib
import io
import re
import subprocess
import sys
import types

import pandas as pd
import pytest

from asal_batch import cli


@pytest.fixture(scope="module")
def truss_run(tmp_path_factory):
    """One real ``asal-batch truss --csv`` run shared by the output tests.

    Resolving a plan takes about a second, so the run records the plan the CLI
    resolved (for the tests to compare against) instead of resolving another.
    """
    import asal_batch.truss.script as script

    resolved = []

    def recording_load_plan(*args, **kwargs):
        resolved.append(real_load_plan(*args, **kwargs))
        return resolved[-1]

    real_load_plan = script.load_plan
    out_csv = tmp_path_factory.mktemp("cli") / "plan.csv"
    stdout, stderr = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(stdout), \
            contextlib.redirect_stderr(stderr):
        mp.setattr(script, "load_plan", recording_load_plan)
        code = cli.main(["truss", "--csv", str(out_csv)])
    assert len(resolved) == 1
    return code, stdout.getvalue(), stderr.getvalue(), out_csv, resolved[0]


@pytest.fixture(scope="module")
def plan(truss_run):
    return truss_run[4]


@pytest.fixture
def cached_plan(monkeypatch, plan):
    """Make the CLI reuse the resolved default plan; records the arguments it got."""
    import asal_batch.truss.script as script

    calls = []

    def fake_load_plan(path=None, gravity_scale=1.0):
        calls.append((path, gravity_scale))
        return plan

    monkeypatch.setattr(script, "load_plan", fake_load_plan)
    return calls


def test_truss_prints_every_install(truss_run, plan):
    code, out, err, _, _ = truss_run
    assert code == 0 and err == ""
    lines = out.splitlines()
    for ins in plan.installs:
        # One table row per install: its number, then its strut, then its scenario.
        row = [ln for ln in lines if re.match(rf"\s*{ins.number}\s+{re.escape(ins.name)}\s", ln)]
        assert len(row) == 1, ins.number
        assert ins.scenario.value in row[0].split(), ins.number
    for column in cli.TRUSS_COLUMNS:
        assert column in out
    assert "-0.000" not in out  # float noise on the base struts is not shown as a sign


def test_truss_prints_the_paper_opening(truss_run):
    _, out, _, _, _ = truss_run
    row = {int(ln.split()[0]): ln.split() for ln in out.splitlines() if re.match(r"\s*\d+\s+[TB]\d+-", ln)}
    assert len(row) == 102
    assert [row[n][1] for n in (1, 2, 3, 4, 5, 8)] == ["B0-B1", "B1-B2", "B0-B2", "B0-T0", "B1-T0", "T0-T1"]
    assert "single" in row[4] and "T0" in row[4]
    assert "less" in row[5] and "greater" in row[8]


def test_truss_summary_counts_scenarios(truss_run, plan):
    _, out, _, _, _ = truss_run
    summary = [ln for ln in out.splitlines() if ln.startswith("102 installs:")]
    assert summary == [cli.scenario_summary(plan)]
    counts = dict((name, int(n)) for n, name in re.findall(r"(\d+) (\w+)", summary[0].split(":", 1)[1]))
    assert sum(counts.values()) == 102
    assert set(counts) == {"single", "direct", "greater", "less"}
    assert counts["single"] == 28


def test_truss_csv_has_102_rows(truss_run, plan):
    _, out, _, path, _ = truss_run
    table = pd.read_csv(path)
    assert len(table) == 102
    assert table["install"].tolist() == list(range(1, 103))
    assert table["strut"].tolist() == [ins.name for ins in plan.installs]
    assert table["scenario"].tolist() == [ins.scenario.value for ins in plan.installs]
    assert str(path) in out


def _assert_one_line_error(capsys, code, *fragments):
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("asal-batch: error: ")
    assert "Traceback" not in captured.err
    for fragment in fragments:
        assert fragment in lines[0]
    return lines[0]


def test_bad_script_path_exits_2(capsys, tmp_path):
    missing = tmp_path / "no_such_script.csv"
    code = cli.main(["truss", "--script", str(missing)])
    _assert_one_line_error(capsys, code, "no_such_script.csv", "not found")


def test_broken_script_exits_2_naming_the_install(capsys, tmp_path):
    bad = tmp_path / "dup.csv"
    bad.write_text("install,strut\n1,B0-B1\n2,B1-B0\n")
    code = cli.main(["truss", "--script", str(bad)])
    _assert_one_line_error(capsys, code, "install 2", "B0-B1", "already installed")


def test_bad_gravity_scale_exits_2(capsys):
    code = cli.main(["truss", "--gravity-scale", "-1"])
    _assert_one_line_error(capsys, code, "gravity_scale")


def test_unwritable_csv_exits_2(capsys, tmp_path, cached_plan):
    code = cli.main(["truss", "--csv", str(tmp_path / "no_dir" / "plan.csv")])
    _assert_one_line_error(capsys, code, "no_dir")


def test_render_needs_out(capsys):
    code = cli.main(["truss", "--render", "5"])
    _assert_one_line_error(capsys, code, "--out")
    code = cli.main(["truss", "--out", "x.png"])
    _assert_one_line_error(capsys, code, "--render")


@pytest.mark.parametrize("install", ["0", "103", "-4"])
def test_render_out_of_range(capsys, tmp_path, cached_plan, install):
    code = cli.main(["truss", "--render", install, "--out", str(tmp_path / "v.png")])
    _assert_one_line_error(capsys, code, f"--render {install}", "1..102")


RENDER_MODULE = "asal_batch.vision.render"


def test_render_calls_the_renderer(capsys, tmp_path, monkeypatch, cached_plan):
    # A stand-in renderer checks the call contract without MuJoCo (a real render
    # takes about a minute on a CPU): the scene sags as the plan does.
    calls = []

    def render_vap_view(plan, install_number, out_path, lens="12mm", gravity_scale=1.0):
        calls.append((len(plan), install_number, out_path, lens, gravity_scale))
        return {"path": out_path}

    monkeypatch.setitem(sys.modules, RENDER_MODULE, types.SimpleNamespace(render_vap_view=render_vap_view))
    out = str(tmp_path / "vap5.png")
    script = str(tmp_path / "my_script.csv")
    code = cli.main(["truss", "--script", script, "--gravity-scale", "0.5",
                     "--render", "5", "--out", out, "--lens", "6mm"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert cached_plan == [(script, 0.5)]
    assert calls == [(102, 5, out, "6mm", 0.5)]
    assert captured.out.strip() == out


def test_render_unavailable_exits_1(capsys, tmp_path, monkeypatch, cached_plan):
    monkeypatch.setitem(sys.modules, RENDER_MODULE, types.SimpleNamespace())
    code = cli.main(["truss", "--render", "5", "--out", str(tmp_path / "v.png")])
    captured = capsys.readouterr()
    assert code == 1
    assert captured.err.startswith("asal-batch: error: rendering is not available")
    assert "render_vap_view" in captured.err


def test_argument_errors_exit_2(capsys):
    assert cli.main([]) == 2
    assert cli.main(["truss", "--lens", "9mm"]) == 2
    assert cli.main(["truss", "--render", "five"]) == 2
    assert cli.main(["nonsense"]) == 2
    assert cli.main(["validate", "--workers", "0", "--out", "unused"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    capsys.readouterr()
    assert cli.main(["--help"]) == 0
    assert "truss" in capsys.readouterr().out


def test_subcommand_table():
    assert "truss" in cli.SUBCOMMANDS
    parser = cli.build_parser()
    args = parser.parse_args(["truss"])
    assert args._run is cli.SUBCOMMANDS["truss"].run


def test_module_entry_point_has_no_traceback(tmp_path):
    # The real process: exit status 2 and one error line, as a shell script sees it.
    proc = subprocess.run([sys.executable, "-m", "asal_batch.cli", "truss", "--script",
                           str(tmp_path / "missing.csv")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.startswith("asal-batch: error: ") and "Traceback" not in proc.stderr
