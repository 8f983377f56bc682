"""Study files, the ``asal-batch run`` command and the summary of an outcome table.

Everything here is fast (file parsing, validation, a synthetic outcome table)
except one end-to-end ``asal-batch run`` of 4 episodes, which compiles the batch
functions once (about a minute on two cores).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from asal_batch import cli
from asal_batch.episode import EpisodeConfig
from asal_batch.study import StudyError, load_study, summarize, summary_tables, wilson_interval
from asal_batch.study.config import config_field_docs

STUDIES = Path(__file__).resolve().parent.parent / "studies"


def write(tmp_path: Path, text: str, name: str = "trial.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# -- loading --------------------------------------------------------------------------------

def test_paper_baseline_is_the_default_laboratory():
    study = load_study(STUDIES / "paper_baseline.toml")
    assert study.name == "paper_baseline"
    assert (study.seed, study.episodes, study.installs, study.backend) == (0, 100, "all", "mjx")
    assert study.script is None
    assert study.config == EpisodeConfig()
    assert study.install_numbers() == list(range(1, 103))
    assert len(study.install_numbers()) * study.episodes == 10_200


def test_paper_baseline_comments_every_line():
    """Every key line names its source: a paper section or "choice"."""
    for line in (STUDIES / "paper_baseline.toml").read_text().splitlines():
        if "=" in line and not line.lstrip().startswith("#"):
            comment = line.split("#", 1)[1] if "#" in line else ""
            assert re.search(r"paper §|choice", comment), line


def test_minimal_file_takes_the_defaults(tmp_path):
    study = load_study(write(tmp_path, "[study]\ninstalls = [1, 5]\n[config]\nlens = \"6mm\"\nspeed = 1\n",
                             name="lens6.toml"))
    assert study.name == "lens6"  # the file name, without .toml
    assert (study.seed, study.episodes, study.backend, study.batch_size) == (0, 100, "mjx", 1024)
    assert study.installs == "1,5" and study.install_numbers() == [1, 5]
    assert study.config == EpisodeConfig(lens="6mm", speed=1.0)
    assert isinstance(study.config.speed, float)  # a TOML integer for a float field stays a float


def test_resolved_copy_loads_back_to_the_same_study(tmp_path):
    script = tmp_path / "order.csv"
    script.write_text((Path(cli.__file__).parent / "truss" / "data" / "assembly_script.csv").read_text())
    src = write(tmp_path, '[study]\nname = "x"\nscript = "order.csv"\ninstalls = "3-4"\n'
                          '[config]\nlighting = "fixed"\nrobot_bias_sigma = 0.01\n')
    study = load_study(src, {"episodes": 3, "seed": 9})
    copy = tmp_path / "copy" / "study.toml"
    copy.parent.mkdir()
    copy.write_text(study.to_toml())
    again = load_study(copy)
    fields = [f.name for f in dataclasses.fields(study) if f.name not in ("path", "overrides")]
    assert {k: getattr(again, k) for k in fields} == {k: getattr(study, k) for k in fields}
    assert again.script == script.resolve()
    assert "--episodes on the command line" in copy.read_text()


# -- bad input ------------------------------------------------------------------------------

BAD = [
    # (file text, substrings of the message)
    ("[study]\nepisods = 5\n", ["[study] episods", "did you mean 'episodes'"]),
    ("[config]\nlightning = \"fixed\"\n", ["[config] lightning", "did you mean 'lighting'"]),
    ("[studdy]\nseed = 1\n", ["[studdy]", "did you mean 'study'"]),
    ("episodes = 5\n[study]\n", ["'episodes'", "under [study]"]),
    ("[study]\nlens = \"6mm\"\n", ["[study] lens", "put it under [config]"]),
    ("[study]\nepisodes = \"ten\"\n", ["[study] episodes = 'ten'", "integer"]),
    ("[study]\nepisodes = 2.5\n", ["[study] episodes = 2.5", "integer"]),
    ("[study]\nepisodes = 0\n", ["[study] episodes = 0", "at least 1"]),
    ("[study]\nbatch_size = 0\n", ["[study] batch_size = 0", "1 to 65536"]),
    ("[study]\nbatch_size = 100000\n", ["[study] batch_size = 100000", "1 to 65536"]),
    ("[study]\nseed = -1\n", ["[study] seed = -1", "from 0"]),
    ("[study]\nbackend = \"gpu\"\n", ["[study] backend = 'gpu'", "'mjx'", "'mujoco'"]),
    ("[study]\ninstalls = \"200\"\n", ["[study] installs = '200'", "install 200", "1..102"]),
    ("[study]\ninstalls = \"1-x\"\n", ["[study] installs = '1-x'", "'1-x'"]),
    ("[study]\ninstalls = true\n", ["[study] installs = True", "string"]),
    ("[study]\nname = \"a/b\"\n", ["[study] name = 'a/b'", "results directory"]),
    ("[study]\ninstalls = []\n", ["[study] installs = []", "empty list"]),
    ("[study]\nscript = \"missing.csv\"\n", ["[study] script = 'missing.csv'", "not a file"]),
    ("[config]\nlighting = \"dim\"\n", ["[config] lighting = 'dim' is not allowed", "'variable'", "'fixed'"]),
    ("[config]\nrelieve_roll = \"yes\"\n", ["[config] relieve_roll = 'yes'", "true or false"]),
    ("[config]\nlens = 12\n", ["[config] lens = 12", "string", 'lens = "12mm"']),
    ("[config]\nmax_attempts = 0\n", ["[config] max_attempts = 0", "1 to 5"]),
    ("[config]\nvee_groove_width_in = -0.1\n", ["[config] vee_groove_width_in = -0.1", ">= 0"]),
    ("[config]\ncapture_margin_y_in = 0.25\n", ["capture_margin_y_in was removed", "vee_groove_width_in",
                                              "capture-zone"]),
    ("[study]\nepisodes = \n", ["invalid TOML", "line 2"]),
    ("[study]\nname = \"x\"\nname = \"y\"\n", ["invalid TOML", "line 3"]),
]


@pytest.mark.parametrize("text, expected", BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_bad_study_is_named(tmp_path, text, expected):
    path = write(tmp_path, text)
    with pytest.raises(StudyError) as info:
        load_study(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: "), msg
    for part in expected:
        assert part in msg, (part, msg)
    assert isinstance(info.value, ValueError)


def test_unbuildable_script_is_named(tmp_path):
    (tmp_path / "short.csv").write_text("install,strut\n1,B0-B1\n")
    with pytest.raises(StudyError, match=r"\[study\] script: .*short.csv.*ends after install 1"):
        load_study(write(tmp_path, '[study]\nscript = "short.csv"\n'))


def test_a_bad_file_name_is_explained(tmp_path):
    with pytest.raises(StudyError, match=r"name = 'my study' .*taken from the file name"):
        load_study(write(tmp_path, "[study]\n", name="my study.toml"))


def test_missing_file_is_a_study_error(tmp_path):
    with pytest.raises(StudyError, match="does not exist"):
        load_study(tmp_path / "nope.toml")


def test_overrides_win_and_are_checked(tmp_path):
    path = write(tmp_path, '[study]\nepisodes = 10\ninstalls = "1-8"\nseed = 1\n')
    study = load_study(path, {"episodes": 3, "installs": "5,8", "backend": "mujoco", "seed": 7,
                              "batch_size": 16})
    assert (study.episodes, study.installs, study.backend, study.seed, study.batch_size) == \
        (3, "5,8", "mujoco", 7, 16)
    assert dict(study.overrides) == {"episodes": 3, "installs": "5,8", "backend": "mujoco", "seed": 7,
                                     "batch_size": 16}
    assert load_study(path, {"episodes": None}).episodes == 10  # an option not given changes nothing
    with pytest.raises(StudyError, match=r"^--episodes 0 must be at least 1"):
        load_study(path, {"episodes": 0})
    with pytest.raises(StudyError, match=r"^--installs '0' .*install 0"):
        load_study(path, {"installs": "0"})


# -- command line ---------------------------------------------------------------------------

@pytest.mark.parametrize("argv_tail, expected", [
    ([], "[config] lighting = 'dim'"),
    (["--episodes", "ten"], "--episodes 'ten' must be an integer"),
    (["--backend", "gpu"], "--backend 'gpu' is not a backend"),
])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys, argv_tail, expected):
    text = '[config]\nlighting = "dim"\n' if not argv_tail else "[study]\n"
    code = cli.main(["run", str(write(tmp_path, text)), "--out", str(tmp_path / "out"), *argv_tail])
    out, err = capsys.readouterr()
    assert code == 2
    assert out == ""
    assert err.startswith("asal-batch: error: ") and err.count("\n") == 1, err
    assert expected in err
    assert not (tmp_path / "out").exists()  # nothing is made before the study is valid


def test_cli_ctrl_c_writes_nothing_and_exits_130(tmp_path, capsys, monkeypatch):
    import asal_batch.runner as runner

    def interrupted(*args, progress=None, **kwargs):
        progress(2, 4)
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_episodes", interrupted)
    monkeypatch.setattr(runner, "Runner", lambda plan, **kw: None)  # no install table to build
    out_dir = tmp_path / "out"
    code = cli.main(["run", str(write(tmp_path, '[study]\ninstalls = "1,5"\nepisodes = 2\n')),
                     "--out", str(out_dir)])
    _, err = capsys.readouterr()
    assert code == 130
    assert "interrupted after 2 of 4 episodes; nothing was written" in err
    assert not out_dir.exists()  # the directory this run made is removed again


def test_cli_run_end_to_end(tmp_path, capsys):
    """The one real run: 2 installs x 2 episodes in one MJX batch of 4."""
    path = write(tmp_path, '[study]\nname = "tiny"\ninstalls = "1,5"\nepisodes = 2\nbatch_size = 4\n'
                           'backend = "mjx"\nseed = 0\n')
    out_dir = tmp_path / "results"
    code = cli.main(["run", str(path), "--out", str(out_dir)])
    out, err = capsys.readouterr()
    # Kept for the record of what the command printed (shown with pytest -s / -rP).
    print(out)
    assert code == 0, err
    df = pd.read_parquet(out_dir / "episodes.parquet")
    assert len(df) == 4
    assert sorted(df.install) == [1, 1, 5, 5]
    assert "success" in out
    assert "whole truss" not in out  # only 2 of the 102 installs ran
    assert f"wrote {out_dir / 'episodes.parquet'}" in out
    assert (out_dir / "summary.md").read_text().startswith("# tiny")
    again = load_study(out_dir / "study.toml")
    assert (again.name, again.installs, again.episodes, again.config) == ("tiny", "1,5", 2, EpisodeConfig())
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]  # no temporary files left


# -- summary --------------------------------------------------------------------------------

def test_wilson_interval_matches_a_hand_calculation():
    # 95/100, z = 1.95996 (z^2 = 3.84146): centre (0.95 + 0.0192073) / 1.0384146 = 0.933353,
    # half-width 1.95996 / 1.0384146 * sqrt(0.95 * 0.05 / 100 + 3.84146 / 40000) = 0.045103,
    # so [0.88825, 0.97846]: the [88.8 %, 97.8 %] of the printed summary.
    lo, hi = wilson_interval(95, 100)
    assert lo == pytest.approx(0.88825, abs=1e-5) and hi == pytest.approx(0.97846, abs=1e-5)
    assert wilson_interval(100, 100) == (pytest.approx(0.96301, abs=5e-5), 1.0)
    assert wilson_interval(0, 10)[0] == 0.0


def synthetic(installs=range(1, 103), n=10, fail_every=0) -> pd.DataFrame:
    """An outcome table: ``n`` episodes per install; every ``fail_every``-th install fails once."""
    rows = []
    for i in installs:
        for e in range(n):
            fail = fail_every and i % fail_every == 0 and e == 0
            rows.append({"install": i, "scenario": ("single", "direct", "greater", "less")[i % 4],
                         "success": not fail, "failure": "capture_miss_z" if fail else "none",
                         "interventions_confirm": int(e == 1), "interventions_manual_id": 0,
                         "interventions_assist": int(fail), "interventions_abort": 0,
                         "robot_time_s": 60.0 + e, "approach_steps": 4, "search_steps": e % 2})
    return pd.DataFrame(rows)


def test_summary_tables_synthetic():
    # Five "direct" installs x 20 episodes; 5 episodes of install 1 fail: 95/100.
    df = synthetic(installs=[1, 5, 9, 13, 17], n=20, fail_every=0)
    df.loc[df.index[:5], ["success", "failure"]] = [False, "wrong_target"]
    t = summary_tables(df)
    row = t["outcomes"].loc["direct"]
    assert (row.episodes, row.successes) == (100, 95)
    assert (row.ci_low_pct, row.ci_high_pct) == (pytest.approx(88.83, abs=0.01), pytest.approx(97.85, abs=0.01))
    assert row.confirm_per_episode == pytest.approx(0.05)
    assert row.robot_time_mean_s == pytest.approx(69.5)
    assert row.robot_time_p95_s == pytest.approx(np.percentile(60.0 + np.arange(20), 95))
    assert row.search_steps_mean == pytest.approx(0.5)
    f = t["failures"]
    assert list(f.index) == ["wrong_target"] and f.loc["wrong_target", "all"] == 5
    assert f.loc["wrong_target", "message"] == "guided onto the target on the far side of the node"
    assert "truss" not in t
    text = summarize(df)
    assert "[88.8, 97.8]" in text and "guided onto the target" in text and "whole truss" not in text


def test_whole_truss_block():
    df = synthetic(n=10, fail_every=10)  # installs 10, 20, ..., 100 fail once in 10 episodes
    t = summary_tables(df)
    truss = t["truss"].iloc[0]
    assert truss.p_all == pytest.approx(0.9 ** 10)
    assert (truss.ci_low, truss.ci_high) == pytest.approx(wilson_interval(10 * 0.9 ** 10, 10))
    assert truss.confirm_per_truss == pytest.approx(102 * 0.1)
    assert truss.assist_per_truss == pytest.approx(10 * 0.1)
    assert truss.interventions_per_truss == pytest.approx(10.2 + 1.0)
    text = summarize(df)
    assert "whole truss" in text and "P(all 102 installs succeed)" in text and "Lindstrom-Madden" in text
    assert "expected operator interventions per truss: 11.20" in text
    # All successful: the interval is that of one install with n_min successes of n_min, not [100, 100].
    perfect = summary_tables(synthetic(n=100))["truss"].iloc[0]
    assert perfect.p_all == 1.0
    assert perfect.ci_low == pytest.approx(0.9630, abs=1e-4) and perfect.ci_high == 1.0
    # One install missing: no whole-truss block.
    assert "truss" not in summary_tables(synthetic(installs=range(1, 102)))


def test_summary_rejects_a_table_without_the_columns():
    with pytest.raises(ValueError, match="search_steps"):
        summarize(synthetic(installs=[1]).drop(columns="search_steps"))


# -- documentation --------------------------------------------------------------------------

def test_readme_lists_every_config_key_with_its_default():
    readme = (STUDIES / "README.md").read_text()
    for name, default, _ in config_field_docs():
        rows = [ln for ln in readme.splitlines() if ln.startswith(f"| `{name}` |")]
        assert len(rows) == 1, name
        assert rows[0].split("|")[2].strip() == f"`{default}`", (name, default)


def test_noise_params_file_is_checked_resolved_and_hashed(tmp_path):
    """[study] noise_params: read relative to the study file, validated, written back
    absolute, loaded as the camera model, and part of the study hash."""
    from asal_batch.sensing import NoiseModelParams
    from asal_batch.study.config import StudyError, load_study
    from asal_batch.study.store import study_hash

    params = NoiseModelParams().replace(pixel_sigma_px=0.05)
    params.save_json(tmp_path / "cal.json")
    study_file = tmp_path / "s.toml"
    study_file.write_text('[study]\ninstalls = "1-2"\nnoise_params = "cal.json"\n', encoding="utf-8")
    study = load_study(study_file)
    assert study.noise_params == (tmp_path / "cal.json").resolve()
    assert study.camera_model().pixel_sigma_px == pytest.approx(0.05)
    again = tmp_path / "again.toml"
    again.write_text(study.to_toml(), encoding="utf-8")
    assert load_study(again).noise_params == study.noise_params
    h1 = study_hash(study, 8)
    params.replace(pixel_sigma_px=0.07).save_json(tmp_path / "cal.json")
    assert study_hash(load_study(study_file), 8) != h1
    plain = tmp_path / "plain.toml"
    plain.write_text('[study]\ninstalls = "1-2"\n', encoding="utf-8")
    assert load_study(plain).noise_params is None and load_study(plain).camera_model() == NoiseModelParams()
    (tmp_path / "bad.json").write_text("{not json", encoding="utf-8")
    for value, words in (("missing.json", "is not a file"), ("bad.json", "is not a camera-model parameter file")):
        study_file.write_text(f'[study]\nnoise_params = "{value}"\n', encoding="utf-8")
        with pytest.raises(StudyError, match=words):
            load_study(study_file)
