"""Distributed study runs on a Dask cluster (``asal_batch.study.distributed``, ``--cluster``).

One local cluster of two worker processes serves the whole module: it is started
the way ``--cluster local:2`` starts one, and the runs reach it by its scheduler
address, the path a multi-node cluster takes. Each worker process traces the
batch functions once (the persistent JAX cache of ``conftest.py``, which the
workers inherit through the environment, spares the XLA compile), so the first
run costs about as much as an in-process one and later runs a second or two.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from asal_batch import cli
from asal_batch.study import distributed as D
from asal_batch.study import load_study
from asal_batch.study import store as S

pytest.importorskip("distributed")

#: 4 installs x 2 episodes = 8 episodes = 2 batches of 4 per point; 2 points: 4 parts.
TINY = ('[study]\nname = "dtiny"\ninstalls = "1-4"\nepisodes = 2\nbatch_size = 4\nbackend = "mjx"\nseed = 3\n'
        '[sweep]\nmethod = "grid"\n[sweep.factors]\nfixed_intensity = [0.5, 1.5]\n')


def error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("asal-batch: error:")]


@pytest.fixture(scope="module")
def study_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("study") / "dtiny.toml"
    path.write_text(TINY, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def reference(study_path, tmp_path_factory) -> pd.DataFrame:
    """The table of the study run in this process, without --cluster."""
    out = tmp_path_factory.mktemp("inprocess") / "out"
    assert cli.main(["run", str(study_path), "--out", str(out)]) == 0
    return pd.read_parquet(out / "episodes.parquet")


@pytest.fixture(scope="module")
def cluster():
    """A local cluster of two worker processes, as ``--cluster local:2`` starts it."""
    sc = D.StudyCluster.connect("local:2")
    try:
        assert sc.n_workers == 2
        # The workers inherit the environment, so they use conftest's compile cache.
        for name in ("JAX_COMPILATION_CACHE_DIR", "JAX_PLATFORMS"):
            assert set(sc.client.run(os.environ.get, name).values()) == {os.environ.get(name)}, name
        # ... and ignore Ctrl-C, which the client handles (the local cluster's preload).
        assert all(sc.client.run(lambda: signal.getsignal(signal.SIGINT) == signal.SIG_IGN).values())
        yield sc
    finally:
        sc.close()


@pytest.fixture(scope="module")
def address(cluster) -> str:
    return cluster.cluster.scheduler_address


# -- no cluster needed ------------------------------------------------------------------------

def test_part_inputs_are_the_batches_of_run_episodes():
    """The worker's batches: the installs, episode indices and padding of a local run."""
    from asal_batch.runner import run_episodes

    class Recorder:
        def __init__(self):
            self.calls = []

        def run_batch(self, cfg, installs, episodes, seed, point=0, backend="mjx"):
            self.calls.append((np.array(installs), np.array(episodes)))
            return pd.DataFrame({"episode": episodes})

    installs, per = [3, 1, 7], 5  # 15 episodes: batches of 4, 4, 4 and 3 + 1 padding
    rec = Recorder()
    run_episodes(None, None, installs, per, batch_size=4, runner=rec)
    assert len(rec.calls) == 4
    for index, (want_i, want_e) in enumerate(rec.calls):
        inst, eps, k = D.part_inputs(installs, per, 4, index)
        np.testing.assert_array_equal(inst, want_i)
        np.testing.assert_array_equal(eps, want_e)
        assert inst.dtype == np.int32 and eps.dtype == np.int32
        assert k == (3 if index == 3 else 4)
    with pytest.raises(IndexError):
        D.part_inputs(installs, per, 4, 4)


@pytest.mark.parametrize("text, want", [
    ("local", D.ClusterSpec("local", n_workers=D.local_cores())),
    ("local:3", D.ClusterSpec("local:3", n_workers=3)),
    ("tcp://10.0.0.5:8786", D.ClusterSpec("tcp://10.0.0.5:8786", address="tcp://10.0.0.5:8786")),
    ("head-node:8786", D.ClusterSpec("head-node:8786", address="tcp://head-node:8786")),
    ("tls://[::1]:8786", D.ClusterSpec("tls://[::1]:8786", address="tls://[::1]:8786")),
])
def test_parse_cluster(text, want):
    assert D.parse_cluster(text) == want


@pytest.mark.parametrize("text, match", [
    ("local:0", "from 1 to"), ("local:two", "from 1 to"), ("localhost", "not a cluster address"),
    ("http://host:8786", "not a Dask protocol"), ("tcp://host", "not a cluster address"),
    ("tcp://host:99999", "not a cluster address"), ("", "not a cluster address"),
])
def test_parse_cluster_refuses(text, match):
    with pytest.raises(D.ClusterError, match=match):
        D.parse_cluster(text)


def test_worker_resolves_the_clients_study_hash(tmp_path):
    """The resolved TOML a worker loads has the client's study hash (a sampled sweep too)."""
    path = tmp_path / "sobol.toml"
    path.write_text(TINY.split("[sweep]")[0] + '[config]\nspeed = 0.03\n[sweep]\nmethod = "sobol"\npoints = 3\n'
                    '[sweep.factors]\nfixed_intensity = { low = 0.5, high = 1.5 }\nmax_attempts = { low = 1, high = 3 }\n',
                    encoding="utf-8")
    study = load_study(path, {"seed": 11})
    job = D.PartJob(study.to_toml(), S.study_hash(study, 4), 4, str(tmp_path))
    assert D._load(job).digest == job.study_hash


def test_record_part_checks_the_entry(tmp_path):
    store = S.ResultStore.create(tmp_path, "x", "h", 2, 3, 10)
    df = pd.DataFrame({"point": [1] * 4, "episode": [4, 5, 6, 7]})
    meta = S.write_part_file(tmp_path, 1, 1, df)
    assert meta == {"point": 1, "batch": 1, "file": "p00001-b00001.parquet", "rows": 4, "episodes": [4, 7]}
    with pytest.raises(S.StoreError, match="not of part"):
        store.record_part(1, 2, meta)
    with pytest.raises(S.StoreError, match="outside this run"):
        store.record_part(2, 0, meta)
    assert store.n_parts == 0
    store.record_part(1, 1, meta)
    assert json.loads((tmp_path / S.MANIFEST).read_text())["parts"] == [meta]
    pd.testing.assert_frame_equal(S.load_results(tmp_path, allow_partial=True), df)


@pytest.mark.parametrize("value", ["nonsense", "local:0", "http://host:1", "tcp://127.0.0.1:9"])
def test_bad_address_is_one_error_line_and_makes_nothing(study_path, tmp_path, monkeypatch, capsys, value):
    monkeypatch.setattr(D, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "out"
    code = cli.main(["run", str(study_path), "--out", str(out), "--cluster", value])
    _, err = capsys.readouterr()
    assert code == 2, err
    lines = error_lines(err)
    assert len(lines) == 1 and "--cluster" in lines[0], err
    if value.startswith("tcp"):
        assert "no Dask scheduler answers" in lines[0]
    assert not out.exists()


def test_missing_dask_names_the_install(study_path, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    code = cli.main(["run", str(study_path), "--out", str(tmp_path / "out"), "--cluster", "local:2"])
    _, err = capsys.readouterr()
    assert code == cli.EXIT_FAILURE
    assert 'pip install -e ".[cluster]"' in err and len(error_lines(err)) == 1, err
    assert not (tmp_path / "out").exists()


# -- on the cluster ----------------------------------------------------------------------------

def test_cluster_run_equals_the_in_process_run(reference, study_path, address, tmp_path, capsys):
    out = tmp_path / "out"
    code = cli.main(["run", str(study_path), "--out", str(out), "--cluster", address])
    _, err = capsys.readouterr()
    assert code == 0, err
    assert "running on the Dask cluster at" in err and "(2 workers now)" in err, err
    pd.testing.assert_frame_equal(pd.read_parquet(out / "episodes.parquet"), reference)
    manifest = json.loads((out / S.MANIFEST).read_text())
    assert [(p["point"], p["batch"], p["rows"]) for p in manifest["parts"]] == \
        [(0, 0, 4), (0, 1, 4), (1, 0, 4), (1, 1, 4)]
    assert not [p for p in out.rglob(".*")]  # no temporary file left behind

    # The CLI starts a local cluster itself for local:N; on a finished run it has
    # nothing to submit, and writes the same results again.
    code = cli.main(["run", str(study_path), "--out", str(out), "--resume", "--cluster", "local:1"])
    _, err = capsys.readouterr()
    assert code == 0, err
    assert "running on a local Dask cluster of 1 worker process" in err, err
    pd.testing.assert_frame_equal(pd.read_parquet(out / "episodes.parquet"), reference)


def test_interrupted_cluster_run_resumes_to_the_same_table(reference, study_path, address, tmp_path,
                                                           monkeypatch, capsys):
    real = S.ResultStore.record_part

    def then_interrupt(self, point, batch, meta):
        real(self, point, batch, meta)
        raise KeyboardInterrupt  # Ctrl-C on the client as the first part arrives

    out = tmp_path / "out"
    monkeypatch.setattr(S.ResultStore, "record_part", then_interrupt)
    code = cli.main(["run", str(study_path), "--out", str(out), "--cluster", address])
    _, err = capsys.readouterr()
    assert code == cli.EXIT_INTERRUPTED
    assert "1 of 4 batches are kept" in err and "--resume" in err, err
    assert len(S.load_results(out, allow_partial=True)) == 4
    assert not (out / "episodes.parquet").exists()

    monkeypatch.setattr(S.ResultStore, "record_part", real)
    code = cli.main(["run", str(study_path), "--out", str(out), "--resume", "--cluster", address])
    _, err = capsys.readouterr()
    assert code == 0, err
    assert "resuming; 1 of 4 batches already done" in err, err
    pd.testing.assert_frame_equal(pd.read_parquet(out / "episodes.parquet"), reference)


def test_worker_failure_is_one_error_line(study_path, address, tmp_path, monkeypatch, capsys):
    """A worker that cannot see the results directory (no shared filesystem)."""
    real = D.PartJob

    def elsewhere(**kwargs):
        return real(**{**kwargs, "root": str(tmp_path / "not-shared")})

    monkeypatch.setattr(D, "PartJob", elsewhere)
    out = tmp_path / "out"
    code = cli.main(["run", str(study_path), "--out", str(out), "--cluster", address])
    _, err = capsys.readouterr()
    assert code == 2, err
    lines = error_lines(err)
    assert len(lines) == 1, err
    assert "a worker failed on point" in lines[0] and "cannot read the run's manifest" in lines[0]
    assert "filesystem every worker shares" in lines[0]
    assert not out.exists()  # nothing was kept, so nothing is left


def test_study_hash_mismatch_fails_on_the_worker(study_path, cluster, tmp_path):
    study = load_study(study_path)
    job = D.PartJob(study.to_toml(), "0" * 64, 4, str(tmp_path))
    with pytest.raises(D.ClusterError, match="worker failed on point 0, batch 1: .*resolves the study to hash"):
        cluster.run_parts(job, [(0, 1)], on_part=lambda meta: None)


#: A [rare_event] study of two installs with collision stops failing at once (a few
#: failures in a hundred): tiny levels, every call padded to the 4-episode batch the
#: cluster's workers already compiled for TINY.
RARE = ('[study]\nname = "drare"\ninstalls = "69,73"\nepisodes = 1\nbatch_size = 4\nbackend = "mjx"\nseed = 0\n'
        '[config]\ncollision_recovery = "abort"\n'
        '[rare_event]\nmethod = "subset"\np0 = 0.1\nepisodes_per_level = 20\nmax_levels = 2\n')


def test_rare_event_on_the_cluster_equals_the_in_process_run(cluster, tmp_path):
    """The two installs run as one lockstep group here and as one group per worker on the
    cluster; each install's estimate, failures and levels are the same either way."""
    from asal_batch.study.rare import run_rare_event

    path = tmp_path / "drare.toml"
    path.write_text(RARE, encoding="utf-8")
    study = load_study(path)
    here = run_rare_event(study, tmp_path / "here", resume=False, log=lambda _: None, progress=False,
                          batch_shapes=(4,))
    lines = []
    there = run_rare_event(study, tmp_path / "there", resume=False, log=lines.append, progress=False,
                           batch_shapes=(4,), cluster=cluster)
    assert any("local Dask cluster of 2 worker processes" in line for line in lines), lines
    pd.testing.assert_frame_equal(here["table"], there["table"])
    assert list(there["table"].install) == [69, 73]
    for name in ("rare_levels.csv", "rare_drivers.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "here" / name), pd.read_csv(tmp_path / "there" / name))
    # Both units were saved by the workers: a resume on the cluster runs nothing.
    again = run_rare_event(study, tmp_path / "there", resume=True, log=lines.append, progress=False,
                           batch_shapes=(4,), cluster=cluster)
    assert "2 already done" in lines[-2] and again["episodes"] == there["episodes"], lines[-2:]
