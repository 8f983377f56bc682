"""Sweeps, the result store and resumable runs (``asal_batch.study.sweep`` / ``.store``).

The runs are tiny (installs 1 and 5, a few episodes, batches of 4, MJX) so that the
whole module stays well under three minutes; the compiled batch functions come from
the persistent JAX cache that ``conftest.py`` sets up, in the subprocesses too.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from asal_batch import cli
from asal_batch.episode import EpisodeConfig
from asal_batch.study import StudyError, load_study
from asal_batch.study import store as S
from asal_batch.study.sweep import expand_points, point_configs

STUDIES = Path(__file__).resolve().parent.parent / "studies"
TINY = '[study]\nname = "tiny"\ninstalls = "1,5"\nepisodes = {episodes}\nbatch_size = 4\nbackend = "mjx"\nseed = 3\n'
#: A 3-point grid: 2 installs x 4 episodes = 8 episodes = 2 batches per point, 6 parts.
SWEEP3 = TINY.format(episodes=4) + '[sweep]\nmethod = "grid"\n[sweep.factors]\nfixed_intensity = [0.5, 1.0, 1.5]\n'


def write(tmp_path: Path, text: str, name: str = "trial.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# -- expansion ------------------------------------------------------------------------------

def test_grid_expands_every_combination_first_factor_slowest(tmp_path):
    study = load_study(write(tmp_path, TINY.format(episodes=2) + '[sweep]\nmethod = "grid"\n[sweep.factors]\n'
                                                                'lighting = ["fixed", "variable"]\n'
                                                                'vee_groove_width_in = [0.3, 0.4, 0.5]\n'))
    points = expand_points(study)
    assert len(points) == 6
    assert points[0] == {"lighting": "fixed", "vee_groove_width_in": 0.3}
    assert points[2] == {"lighting": "fixed", "vee_groove_width_in": 0.5}
    assert points[3] == {"lighting": "variable", "vee_groove_width_in": 0.3}
    cfgs = point_configs(study)
    assert cfgs[4] == EpisodeConfig(lighting="variable", vee_groove_width_in=0.4)


def test_no_sweep_is_one_point(tmp_path):
    study = load_study(write(tmp_path, TINY.format(episodes=2)))
    assert study.sweep is None and expand_points(study) == [{}]


@pytest.mark.parametrize("method", ["random", "lhs", "sobol"])
def test_sampled_methods_count_range_and_seed(tmp_path, method):
    text = (TINY.format(episodes=2) + f'[sweep]\nmethod = "{method}"\npoints = 12\n[sweep.factors]\n'
            'fixed_intensity = { low = 0.5, high = 1.5 }\nmax_attempts = { low = 1, high = 3 }\n')
    study = load_study(write(tmp_path, text))
    points = expand_points(study)
    assert len(points) == 12
    x = np.array([p["fixed_intensity"] for p in points])
    assert ((x >= 0.5) & (x <= 1.5)).all()
    assert all(isinstance(p["max_attempts"], int) and 1 <= p["max_attempts"] <= 3 for p in points)
    assert expand_points(study) == points  # the study seed fixes the points
    if method == "lhs":
        # A Latin hypercube puts exactly one point in each of the 12 equal strata.
        assert sorted(np.floor((x - 0.5) / (1.0 / 12)).astype(int)) == list(range(12))
    other = load_study(write(tmp_path, text.replace("seed = 3", "seed = 4"), "other.toml"))
    assert expand_points(other) != points


def test_resolved_copy_keeps_the_sweep(tmp_path):
    study = load_study(STUDIES / "lighting.toml")
    copy = write(tmp_path, study.to_toml(), "copy.toml")
    again = load_study(copy)
    assert again.sweep == study.sweep and again.points() == study.points()


def test_shipped_lighting_study():
    study = load_study(STUDIES / "lighting.toml")
    assert len(study.points()) == 6
    assert {p["lighting"] for p in study.points()} == {"fixed", "variable"}
    assert {p["fixed_intensity"] for p in study.points()} == {0.5, 1.0, 1.5}
    assert (study.installs, study.episodes) == ("1-8", 20)


# -- validation -----------------------------------------------------------------------------

BAD_SWEEPS = [
    ('[sweep]\nmethod = "grid"\n[sweep.factors]\nlightning = ["fixed"]\n',
     ["[sweep] unknown factor lightning", "did you mean 'lighting'"]),
    ('[sweep]\nmethod = "grid"\n[sweep.factors]\nlighting = []\n', ["factors.lighting = []", "empty list"]),
    ('[sweep]\nmethod = "lhs"\npoints = 4\n[sweep.factors]\nspeed = { low = 2.0, high = 1.0 }\n',
     ["factors.speed", "low must be less than high"]),
    ('[sweep]\nmethod = "lhs"\npoints = 4\n[sweep.factors]\nspeed = { low = 1.0, high = 1.0 }\n',
     ["low must be less than high"]),
    ('[sweep]\nmethod = "grid"\n[sweep.factors]\nlighting = ["fixed", "dim"]\n',
     ["point 1 (lighting = 'dim')", "lighting = 'dim' is not allowed", "'variable'"]),
    ('[sweep]\nmethod = "grid"\n[sweep.factors]\nvee_groove_width_in = [0.3, -0.1]\n',
     ["point 1 (vee_groove_width_in = -0.1)", ">= 0"]),
    ('[sweep]\nmethod = "sobol"\npoints = 4\n[sweep.factors]\noperator_assist_success = { low = 0.5, high = 1.5 }\n',
     ["high end", "operator_assist_success = 1.5", "probability"]),
    ('[sweep]\nmethod = "grid"\n[sweep.factors]\nrelieve_roll = ["yes"]\n', ["value 'yes'", "true or false"]),
    ('[sweep]\nmethod = "lhs"\npoints = 4\n[sweep.factors]\nlighting = { low = 0, high = 1 }\n',
     ["lighting is not a number", "grid"]),
    ('[sweep]\nmethod = "lhs"\npoints = 4\n[sweep.factors]\nspeed = [1.0, 2.0]\n', ["must be a range", "low"]),
    ('[sweep]\nmethod = "lhs"\n[sweep.factors]\nspeed = { low = 1.0, high = 2.0 }\n', ["points is missing"]),
    ('[sweep]\nmethod = "grid"\npoints = 3\n[sweep.factors]\nspeed = [1.0]\n', ["points = 3", "sampled"]),
    ('[sweep]\nmethod = "halton"\n[sweep.factors]\nspeed = [1.0]\n', ["method = 'halton'", "'sobol'"]),
    ('[sweep]\nmethod = "grid"\n', ["[sweep.factors]"]),
    ('[sweep]\nmethod = "grid"\nfactor = 1\n[sweep.factors]\nspeed = [1.0]\n',
     ["unknown key factor", "did you mean 'factors'"]),
]


@pytest.mark.parametrize("text, expected", BAD_SWEEPS, ids=[f"bad{i}" for i in range(len(BAD_SWEEPS))])
def test_bad_sweep_is_named(tmp_path, text, expected):
    path = write(tmp_path, TINY.format(episodes=2) + text)
    with pytest.raises(StudyError) as info:
        load_study(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: [sweep] "), msg
    for part in expected:
        assert part in msg, (part, msg)


def test_bad_sweep_stops_the_cli_before_anything_is_made(tmp_path, capsys):
    path = write(tmp_path, TINY.format(episodes=2) + BAD_SWEEPS[1][0])
    code = cli.main(["run", str(path), "--out", str(tmp_path / "out")])
    _, err = capsys.readouterr()
    assert code == 2 and "empty list" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


# -- store ----------------------------------------------------------------------------------

def test_atomic_write_leaves_the_old_file_when_the_writer_fails(tmp_path):
    target = tmp_path / "f.txt"
    S.atomic_write_text(target, "old")

    def broken(path):
        Path(path).write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        S.atomic_write(target, broken)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]  # no temporary file left


def _frame(point, episodes):
    return pd.DataFrame({"point": point, "episode": np.asarray(episodes, np.int32), "success": True})


def test_store_lists_parts_and_loads_them_in_order(tmp_path):
    st = S.ResultStore.create(tmp_path, "x", "h", n_points=2, n_batches=2, n_rows=6)
    # Completed out of order (as a resumed run may): the loader still orders them.
    st.write_part(1, 1, _frame(1, [4, 5]))
    st.write_part(0, 0, _frame(0, [0, 1, 2, 3]))
    with pytest.raises(S.StoreError, match="incomplete .*2 of 4.*--resume"):
        S.load_results(tmp_path)
    assert len(S.load_results(tmp_path, allow_partial=True)) == 6
    st.write_part(1, 0, _frame(1, [0, 1, 2, 3]))
    st.write_part(0, 1, _frame(0, [4, 5]))
    manifest = json.loads((tmp_path / S.MANIFEST).read_text())
    assert [(p["point"], p["batch"], p["rows"]) for p in manifest["parts"]] == \
        [(0, 0, 4), (0, 1, 2), (1, 0, 4), (1, 1, 2)]
    df = S.load_results(tmp_path)
    assert list(zip(df.point, df.episode)) == [(p, e) for p in (0, 1) for e in range(6)]
    # A part the manifest does not list (killed between the two renames) is ignored.
    _frame(0, [9]).to_parquet(tmp_path / S.PARTS / "p00009-b00000.parquet")
    assert len(S.load_results(tmp_path)) == 12
    # A listed part with the wrong row count is refused, not silently used.
    _frame(0, [4]).to_parquet(tmp_path / S.PARTS / S.part_name(0, 1))
    with pytest.raises(S.StoreError, match="holds 1 rows; the manifest says 2"):
        S.load_results(tmp_path)


def test_store_refuses_another_or_changed_study(tmp_path):
    S.ResultStore.create(tmp_path, "x", "h1", 1, 1, 1)
    with pytest.raises(S.StoreError, match="results of study 'x', not 'y'"):
        S.ResultStore.resume(tmp_path, "y", "h1")
    with pytest.raises(S.StoreError, match="changed since the run"):
        S.ResultStore.resume(tmp_path, "x", "h2")
    with pytest.raises(S.StoreError, match="holds no manifest.json"):
        S.load_results(tmp_path / "nowhere")


def test_study_hash_follows_values_not_comments(tmp_path):
    a = load_study(write(tmp_path, SWEEP3, "a.toml"))
    b = load_study(write(tmp_path, "# a comment\n" + SWEEP3, "b.toml"))
    c = load_study(write(tmp_path, SWEEP3.replace("1.5]", "2.0]"), "c.toml"))
    assert S.study_hash(a, 4) == S.study_hash(b, 4)
    assert S.study_hash(a, 4) != S.study_hash(c, 4)
    assert S.study_hash(a, 4) != S.study_hash(a, 8)


# -- runs -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The 3-point sweep run in one go, in this process, with the compile count around it."""
    from asal_batch import runner

    tmp = tmp_path_factory.mktemp("whole")
    path = write(tmp, SWEEP3, "sweep3.toml")
    fns = runner.batch_functions()
    before = {k: f._cache_size() for k, f in fns.items()}
    code = cli.main(["run", str(path), "--out", str(tmp / "out")])
    after = {k: f._cache_size() for k, f in fns.items()}
    assert code == 0
    return {"path": path, "out": tmp / "out", "before": before, "after": after}


def test_sweep_run_compiles_once_for_all_points(uninterrupted):
    # Three points, six batches: at most one new compile per function (none if an
    # earlier test of this process already compiled the batch shape).
    for name in ("sample", "approach", "grasp_mjx"):
        assert uninterrupted["after"][name] - uninterrupted["before"][name] <= 1, name
        assert uninterrupted["after"][name] >= 1, name


def test_sweep_run_table_and_files(uninterrupted, capsys):
    out = uninterrupted["out"]
    df = pd.read_parquet(out / "episodes.parquet")
    assert len(df) == 3 * 8
    assert sorted(set(df.point)) == [0, 1, 2]
    for p in range(3):
        assert sorted(df.episode[df.point == p]) == list(range(8))
    pd.testing.assert_frame_equal(df, S.load_results(out))
    manifest = json.loads((out / S.MANIFEST).read_text())
    assert len(manifest["parts"]) == 6 and all(p["rows"] == 4 for p in manifest["parts"])
    assert "point 2: fixed_intensity=1.5" in (out / "summary.md").read_text()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    # Different points draw differently (the point index is in the key).
    assert not np.allclose(df.p_groove_offset_0[df.point == 0].values, df.p_groove_offset_0[df.point == 1].values)


def test_plain_run_refuses_a_non_empty_directory(uninterrupted, capsys):
    code = cli.main(["run", str(uninterrupted["path"]), "--out", str(uninterrupted["out"])])
    _, err = capsys.readouterr()
    assert code == 2 and "is not empty" in err and "--resume" in err


def test_resume_refuses_a_changed_study(uninterrupted, tmp_path, capsys):
    changed = write(tmp_path, SWEEP3.replace("1.5]", "2.0]"), "sweep3.toml")
    code = cli.main(["run", str(changed), "--out", str(uninterrupted["out"]), "--resume"])
    _, err = capsys.readouterr()
    assert code == 2 and "changed since the run" in err, err
    other = write(tmp_path, SWEEP3.replace('name = "tiny"', 'name = "other"'), "other.toml")
    code = cli.main(["run", str(other), "--out", str(uninterrupted["out"]), "--resume"])
    _, err = capsys.readouterr()
    assert code == 2 and "holds results of study 'tiny'" in err, err


def test_resume_of_a_complete_run_runs_nothing(uninterrupted, monkeypatch, capsys):
    from asal_batch import runner

    def no(*args, **kwargs):
        raise AssertionError("a completed batch was run again")

    monkeypatch.setattr(runner.Runner, "run_batch", no)
    before = pd.read_parquet(uninterrupted["out"] / "episodes.parquet")
    assert cli.main(["run", str(uninterrupted["path"]), "--out", str(uninterrupted["out"]), "--resume"]) == 0
    pd.testing.assert_frame_equal(pd.read_parquet(uninterrupted["out"] / "episodes.parquet"), before)


def test_killed_run_resumes_to_the_same_table(uninterrupted, tmp_path):
    """SIGKILL after the first part, then --resume: the table equals the one-go run."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "asal_batch.cli", "run", str(uninterrupted["path"]), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=os.environ.copy())
    manifest = out / S.MANIFEST
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if manifest.exists() and json.loads(manifest.read_text())["parts"]:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed: " + proc.stderr.read().decode()
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
        proc.stderr.close()
    done = json.loads(manifest.read_text())["parts"]
    assert 1 <= len(done) < 6
    assert not (out / "episodes.parquet").exists()

    res = subprocess.run(cmd + ["--resume"], check=False, capture_output=True, text=True, env=os.environ.copy(), timeout=180)
    assert res.returncode == 0, res.stderr
    assert re.search(r"resuming; \d of 6 batches already done", res.stderr), res.stderr
    got = pd.read_parquet(out / "episodes.parquet").sort_values(["point", "episode"]).reset_index(drop=True)
    want = pd.read_parquet(uninterrupted["out"] / "episodes.parquet").sort_values(["point", "episode"]) \
        .reset_index(drop=True)
    assert not got.duplicated(["point", "episode"]).any()
    assert len(got) == 24
    pd.testing.assert_frame_equal(got, want)


def test_ctrl_c_after_a_part_keeps_it_and_names_resume(uninterrupted, tmp_path, monkeypatch, capsys):
    real = S.ResultStore.write_part

    def then_interrupt(self, point, batch, df):
        real(self, point, batch, df)
        raise KeyboardInterrupt

    monkeypatch.setattr(S.ResultStore, "write_part", then_interrupt)
    out = tmp_path / "out"
    code = cli.main(["run", str(uninterrupted["path"]), "--out", str(out)])
    _, err = capsys.readouterr()
    assert code == 130
    assert "1 of 6 batches are kept" in err and "--resume" in err, err
    assert len(S.load_results(out, allow_partial=True)) == 4
