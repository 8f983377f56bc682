"""Run a study: every episode of every study point, stored as it completes, then the table.

:func:`run_study` is what ``asal-batch run STUDY.toml`` does, callable from Python::

    from asal_batch.study.run import run_study

    result = run_study("studies/lighting.toml", "results/lighting")
    result.table.groupby("point")["success"].mean()

A run writes into its results directory::

    manifest.json      # the study's hash and every completed batch ("part")
    parts/             # one parquet file per completed batch
    episodes.parquet   # the outcome table, one row per episode (when the run completes)
    study.toml         # the study as resolved (overrides applied, every [config] key)
    summary.md         # the summary text with what was run

Each batch is stored as a part as soon as it completes (:mod:`asal_batch.study.store`),
so an interrupted run continues with ``resume=True``: the stored parts are read
back instead of run again, and the table equals the one of an uninterrupted run.
With ``cluster`` the batches run on a Dask cluster
(:mod:`asal_batch.study.distributed`); the parts and the table are the same.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
import tempfile
import time
import uuid
from typing import Any, Callable, Mapping

import pandas as pd
import tqdm

from asal_batch.study import distributed
from asal_batch.study.config import Study, load_study, resolve_plan
from asal_batch.study.rare import run_rare_event
from asal_batch.study.store import MANIFEST, PARTS, ResultStore, is_empty_dir, load_results, study_hash
from asal_batch.study.summary import sweep_summary
from asal_batch.study.sweep import point_configs

#: Results directory of a study run without ``out``, relative to the working directory.
RESULTS_ROOT = "results"


def log_to_stderr(line: str) -> None:
    """The default ``log`` of :func:`run_study`: one status line to stderr."""
    print(line, file=sys.stderr)


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run_study`, with what the run kept.

    A KeyboardInterrupt, so code that does not know it still stops as on any Ctrl-C.

    Attributes:
        out: The results directory, or ``None`` when the run had not chosen it yet.
        done: Episodes completed (stored parts included).
        total: Episodes of the whole run, or ``None`` when the run had not started.
        kept: Batches stored; a run with ``resume=True`` continues from them. When
            it is 0 the run left nothing behind (a directory it made is removed).
        batches: Batches of the whole run (0 before the store was opened).
    """

    def __init__(self, out: str | None, done: int, total: int | None, kept: int, batches: int):
        super().__init__(f"run interrupted; {kept} of {batches} batches kept in {out}")
        self.out, self.done, self.total, self.kept, self.batches = out, done, total, kept, batches


class ClusterRunError(distributed.ClusterError):
    """A cluster run that failed after some batches were stored; ``resume=True`` continues it.

    Attributes:
        kept: Batches stored.
        batches: Batches of the whole run.
        out: The results directory.
    """

    def __init__(self, message: str, kept: int, batches: int, out: str):
        super().__init__(message)
        self.kept, self.batches, self.out = kept, batches, out


@dataclasses.dataclass(frozen=True)
class StudyRun:
    """What :func:`run_study` ran and wrote.

    Attributes:
        study: The study that ran.
        out: The results directory.
        table: The outcome table, one row per episode (as ``episodes.parquet`` holds it).
        summary: The summary text (what ``asal-batch run`` prints, and ``summary.md`` holds).
        paths: The files written: ``episodes.parquet``, ``study.toml``, ``summary.md``.
        n_episodes: Episodes of the run, all points together.
        wall_s: Seconds this call spent running batches (a resumed run: this call only).
        resumed: True when the call continued a run that had stored parts.
    """

    study: Study
    out: str
    table: pd.DataFrame
    summary: str
    paths: list[str]
    n_episodes: int
    wall_s: float
    resumed: bool


@dataclasses.dataclass
class _RunState:
    """What an interrupted or failed run must know to say what it kept, and to tidy up."""

    out: str | None = None
    created: bool = False
    done: int = 0
    total: int | None = None
    store: ResultStore | None = None
    new_store: bool = False

    @property
    def kept(self) -> int:
        return self.store.n_parts if self.store is not None else 0

    @property
    def batches(self) -> int:
        if self.store is None:
            return 0
        return self.store.manifest["points"] * self.store.manifest["batches_per_point"]

    def tidy(self) -> None:
        """Leave no trace of a run that kept nothing, so that a plain rerun is not refused."""
        if self.kept:
            return
        if self.store is not None and self.new_store:
            manifest = os.path.join(self.out, MANIFEST)
            if os.path.exists(manifest):
                os.remove(manifest)
            with contextlib.suppress(OSError):
                os.rmdir(os.path.join(self.out, PARTS))
        if self.created:
            with contextlib.suppress(OSError):
                os.rmdir(self.out)


def run_study(study: Study | str | os.PathLike, out: str | os.PathLike | None = None, *,
              resume: bool = False, cluster: str | distributed.StudyCluster | None = None,
              overrides: Mapping[str, Any] | None = None, log: Callable[[str], None] = log_to_stderr,
              progress: bool | None = None) -> StudyRun:
    """Run a study and write its results directory.

    Everything is checked (the study, the results directory, the cluster address)
    before JAX compiles anything. Results are never overwritten: a plain run needs
    an empty or new ``out``; ``resume=True`` continues the run stored there.

    Args:
        study: A :class:`~asal_batch.study.config.Study`, or the path of a study
            file (read with :func:`~asal_batch.study.config.load_study`).
        out: Results directory; default ``results/<study name>``.
        resume: Continue the interrupted run in ``out``: stored batches are kept
            and not run again. Refused when ``out`` holds another study or this
            study changed since the run there started. On an empty or new ``out``
            the run simply starts.
        cluster: Run the batches on a Dask cluster: a ``--cluster`` address
            (``local``, ``local:N``, ``tcp://HOST:PORT``, see
            :func:`~asal_batch.study.distributed.parse_cluster`), connected and
            closed here, or a connected
            :class:`~asal_batch.study.distributed.StudyCluster`, which stays open.
            ``out`` must then be on a filesystem the workers share.
        overrides: ``[study]`` values replacing the file's (the ``asal-batch run``
            options, :data:`~asal_batch.study.config.OVERRIDE_FLAGS`); only with a
            study file path.
        log: Called with each status line (what runs, resuming, the cluster, the
            wall time); the default prints to stderr.
        progress: Show a progress bar on stderr: ``None`` on a terminal only,
            ``True`` always, ``False`` never.

    Returns:
        The :class:`StudyRun`: the outcome table, the summary text and the files written.

    Raises:
        TypeError: For a ``study``, ``out``, ``resume`` or ``cluster`` of the wrong type,
            or ``overrides`` given with a loaded Study.
        StudyError: For a study file that cannot be run (see ``load_study``).
        ValueError: When ``out`` is a file, or not empty without ``resume``.
        StoreError: With ``resume``, when ``out`` holds another study or this study
            changed since the run there started.
        ClusterError: For a bad or unreachable cluster address, or a failed batch
            on the cluster (:class:`ClusterRunError` when batches were stored).
        ImportError: With ``cluster``, when Dask distributed is not installed
            (:class:`~asal_batch.study.distributed.ClusterUnavailableError`).
        RunInterrupted: On Ctrl-C, saying how many batches were stored.
        OSError: When ``out`` cannot be written.
    """
    _check_arguments(study, out, resume, cluster, overrides)
    state = _RunState()
    try:
        if not isinstance(study, Study):
            study = load_study(study, overrides)
        connected = _connect(cluster)
        try:
            return _run(study, out, resume, connected, state, log, progress)
        finally:
            if connected is not None and connected is not cluster:
                connected.close()
    except BaseException as exc:
        state.tidy()
        if isinstance(exc, KeyboardInterrupt) and not isinstance(exc, RunInterrupted):
            raise RunInterrupted(state.out, state.done, state.total, state.kept, state.batches) from None
        raise


def _check_arguments(study, out, resume, cluster, overrides) -> None:
    """Type errors in the arguments of :func:`run_study`, named before anything is read."""
    if not isinstance(study, (Study, str, os.PathLike)):
        raise TypeError(f"study must be a Study or the path of a study file, not {type(study).__name__}")
    if overrides and isinstance(study, Study):
        raise TypeError("overrides apply to a study file path; for a loaded Study, load the file again "
                        "with load_study(path, overrides)")
    if out is not None and not isinstance(out, (str, os.PathLike)):
        raise TypeError(f"out must be a directory path or None, not {type(out).__name__}")
    if not isinstance(resume, bool):
        raise TypeError(f"resume must be True or False, not {resume!r}")
    if cluster is not None and not isinstance(cluster, (str, distributed.StudyCluster)):
        raise TypeError("cluster must be a cluster address (local, local:N, tcp://HOST:PORT), a StudyCluster "
                        f"or None, not {type(cluster).__name__}")


def _connect(cluster) -> distributed.StudyCluster | None:
    """The cluster to run on, connected: checked and reached before ``out`` is made."""
    if cluster is None or isinstance(cluster, distributed.StudyCluster):
        return cluster
    return distributed.StudyCluster.connect(distributed.parse_cluster(cluster))


def _run(study: Study, out, resume: bool, cluster, state: _RunState, log, progress) -> StudyRun:
    if study.rare_event is not None:
        return _run_rare(study, out, resume, cluster, log, progress)
    plan = study.plan()
    installs = study.install_numbers(plan)
    points = study.points()
    n_point = len(installs) * study.episodes
    n_total = n_point * len(points)
    out = os.fspath(out) if out is not None else os.path.join(RESULTS_ROOT, study.name)
    state.out = out

    # A batch larger than a point would only simulate padding (a 4-episode trial of a
    # study with batch_size 1024 would run 1024); episode draws do not depend on it.
    # Every point has the same episode count, so every batch of the run has one
    # shape, and (configuration being traced) the run compiles once.
    batch = min(study.batch_size, n_point)
    n_batches = math.ceil(n_point / batch)
    store = _open_store(out, study, batch, len(points), n_batches, n_point, resume, state)
    state.store = store
    resumed = store.n_parts > 0

    used = f" ({batch} used)" if batch < study.batch_size else ""
    pts = f" x {len(points)} points" if len(points) > 1 else ""
    log(f"{study.name}: {n_total} episodes ({len(installs)} installs x {study.episodes}{pts}), "
        f"backend {study.backend}, batch {study.batch_size}{used}, seed {study.seed} -> {out}")
    if resumed:
        log(f"{study.name}: resuming; {store.n_parts} of {len(points) * n_batches} batches already done")
    if cluster is not None:
        log(f"{study.name}: running on {cluster.describe()}")
    state.total = n_total
    bar = tqdm.tqdm(total=n_total, desc=study.name, unit="ep", file=sys.stderr,
                    disable=None if progress is None else not progress, dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        if cluster is not None:
            _run_on_cluster(cluster, study, store, batch, bar, state)
        else:
            _run_here(study, plan, installs, store, batch, n_point, bar, state)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    # The table is read back from the parts whether the run went in one go or was
    # resumed, so both give the same table, value for value and dtype for dtype.
    df = load_results(out)
    text = sweep_summary(df, points)
    paths = write_results(out, {
        "episodes.parquet": lambda p: df.to_parquet(p, index=False),
        "study.toml": lambda p: _write_text(p, study.to_toml()),
        "summary.md": lambda p: _write_text(
            p, summary_markdown(study, n_total, wall, text, len(points), resumed)),
    })
    log(f"{study.name}: {n_total} episodes in {wall:.1f} s ({n_total / max(wall, 1e-9):.1f} episodes/s)")
    return StudyRun(study=study, out=out, table=df, summary=text, paths=paths, n_episodes=n_total,
                    wall_s=wall, resumed=resumed)


def _run_rare(study: Study, out, resume: bool, cluster, log, progress) -> StudyRun:
    """A ``[rare_event]`` study: failure probabilities per install (:mod:`asal_batch.study.rare`)."""
    out = os.fspath(out) if out is not None else os.path.join(RESULTS_ROOT, study.name)
    t0 = time.perf_counter()
    res = run_rare_event(study, out, resume, log, progress, cluster=cluster)
    table = res["table"]
    text = "failure probability per install (asal_batch.study.rare):\n" + table.to_string(index=False)
    _write_text(os.path.join(out, "study.toml"), study.to_toml())
    _write_text(os.path.join(out, "summary.md"), f"# {study.name}\n\n```\n{text}\n```\n")
    return StudyRun(study=study, out=out, table=table, summary=text,
                    paths=res["paths"] + [os.path.join(out, "study.toml"), os.path.join(out, "summary.md")],
                    n_episodes=res["episodes"], wall_s=time.perf_counter() - t0, resumed=resume)


class _PartRunner:
    """Stands between :func:`run_episodes` and a :class:`Runner`: stores each batch as a
    part when it completes, and hands back the stored part instead of running a batch
    that a previous (interrupted) run completed.

    ``run_episodes`` numbers the episodes of a point 0..n-1 and pads the last batch
    by repeating its last episode, so a batch's index is its first episode index
    divided by the batch size, and its real rows are the first ``min(batch, n - start)``.
    """

    def __init__(self, runner, store: ResultStore, batch: int, n_point: int):
        self.runner, self.store, self.batch, self.n_point = runner, store, batch, n_point
        self.ran = 0

    def run_batch(self, cfg, installs, episodes, seed, point=0, backend="mjx"):
        start = int(episodes[0])
        index, k = start // self.batch, min(self.batch, self.n_point - start)
        if self.store.has(point, index):
            return self.store.read_part(point, index)
        df = self.runner.run_batch(cfg, installs, episodes, seed, point, backend)
        self.store.write_part(point, index, df.iloc[:k].reset_index(drop=True))
        self.ran += 1
        return df


def _run_here(study: Study, plan, installs: list[int], store: ResultStore, batch: int, n_point: int,
              bar, state: _RunState) -> None:
    """Run the study's points in this process, one Runner per plan."""
    # Imported here: the runner loads MJX, which a cluster client never needs, and MJX
    # prints "Failed to import warp" to stdout when it is imported without the optional
    # warp package; stdout is for the summary (``run x.toml > summary.txt``).
    with contextlib.redirect_stdout(sys.stderr):
        from asal_batch import runner as runner_module

    # One Runner per plan: a gravity_scale factor resolves the plan (the scenarios)
    # afresh, but the install table keeps its shape, so the compile is still shared.
    runners: dict[float, Any] = {}
    for i, cfg in enumerate(point_configs(study)):
        point_plan = plan if cfg.gravity_scale == study.config.gravity_scale else \
            resolve_plan(study.script, cfg.gravity_scale)
        if cfg.gravity_scale not in runners:
            runners[cfg.gravity_scale] = runner_module.Runner(point_plan, noise_params=study.camera_model())
        parts = _PartRunner(runners[cfg.gravity_scale], store, batch, n_point)

        def progress(done: int, total: int, base: int = i * n_point) -> None:
            state.done = base + done
            bar.update(state.done - bar.n)

        runner_module.run_episodes(point_plan, cfg, installs, study.episodes, seed=study.seed, point=i,
                                   backend=study.backend, batch_size=batch, progress=progress, runner=parts)


def _run_on_cluster(cluster, study: Study, store: ResultStore, batch: int, bar, state: _RunState) -> None:
    """Run the batches the store lacks on the cluster; record each part as it arrives.

    Raises:
        ClusterRunError: When a batch fails after others were stored.
        ClusterError: When a batch fails before any was stored.
    """
    n_points, n_batches = store.manifest["points"], store.manifest["batches_per_point"]
    state.done = sum(p["rows"] for p in store.manifest["parts"])
    bar.update(state.done)
    missing = [(i, b) for i in range(n_points) for b in range(n_batches) if not store.has(i, b)]
    # Workers see the results directory by its absolute path (a shared filesystem).
    job = distributed.PartJob(study_toml=study.to_toml(), study_hash=store.manifest["study_hash"],
                              batch_size=batch, root=os.path.abspath(state.out))

    def on_part(meta: dict) -> None:
        store.record_part(meta["point"], meta["batch"], meta)
        state.done += meta["rows"]
        bar.update(meta["rows"])

    try:
        cluster.run_parts(job, missing, on_part)
    except distributed.ClusterError as exc:
        if store.n_parts:
            raise ClusterRunError(f"{exc}; {store.n_parts} of {n_points * n_batches} batches are kept in "
                                  f"{state.out}", store.n_parts, n_points * n_batches, state.out) from exc
        raise


# -- the results directory -----------------------------------------------------------------

def check_out_dir(out: str) -> bool:
    """Make the results directory and prove it writable before the (long) run.

    Args:
        out: The results directory.

    Returns:
        True when this call created it (so an interrupted run can remove it again).

    Raises:
        ValueError: When ``out`` is a file.
        OSError: When it cannot be made or written.
    """
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r} is a file, not a directory")
    created = not os.path.exists(out)
    os.makedirs(out, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
        pass
    return created


def _open_store(out: str, study: Study, batch: int, n_points: int, n_batches: int, n_point: int,
                resume: bool, state: _RunState) -> ResultStore:
    """Create the result store of a fresh run, or reopen the one a run left.

    Raises:
        ValueError: Without ``resume``, when ``out`` is not empty.
        StoreError: With ``resume``, when ``out`` holds another study or this study
            changed since the run there started.
    """
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r} is a file, not a directory")
    digest = study_hash(study, batch)
    if resume and os.path.exists(os.path.join(out, MANIFEST)):
        store = ResultStore.resume(out, study.name, digest)
        check_out_dir(out)
        return store
    if not is_empty_dir(out):
        what = "holds no run manifest" if resume else "is not empty"
        hint = "" if resume else "pass --resume to continue the run stored there, or "
        raise ValueError(f"results directory {out!r} {what}; {hint}choose another --out "
                         "(results are never overwritten)")
    # resume on an empty or new directory simply starts the run (handy in retry loops).
    state.created = check_out_dir(out)
    store = ResultStore.create(out, study.name, digest, n_points, n_batches, n_point)
    state.new_store = True
    return store


def write_results(out: str, files: dict[str, Callable[[str], None]]) -> list[str]:
    """Write each result file to a temporary name in ``out``, then rename all of them.

    A rename within a directory is atomic, so a reader (or an interrupted run) never
    sees a half-written parquet file; all files are written before any is renamed so
    that a failure while writing leaves the previous results whole.

    Args:
        out: Results directory.
        files: File name -> function writing that file to the path it is given.

    Returns:
        The paths written.
    """
    temps = {}
    try:
        for name, write in files.items():
            # A fresh name the writer creates itself (unlike mkstemp's 0600 file), so
            # the results get the user's usual permissions.
            tmp = os.path.join(out, f".{name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
            temps[name] = tmp
            write(tmp)
        paths = []
        for name, tmp in temps.items():
            final = os.path.join(out, name)
            os.replace(tmp, final)
            paths.append(final)
        return paths
    finally:
        for tmp in temps.values():
            if os.path.exists(tmp):
                os.remove(tmp)


def _write_text(path: str, text: str) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def summary_markdown(study: Study, n_episodes: int, wall_s: float, text: str, n_points: int = 1,
                     resumed: bool = False) -> str:
    """``summary.md``: what was run (file, overrides, installs, seed, backend, time), then the summary.

    Args:
        study: The study that ran.
        n_episodes: Episodes of the run, all points together.
        wall_s: Seconds the run took.
        text: The summary text (:func:`~asal_batch.study.summary.sweep_summary`).
        n_points: Study points.
        resumed: The run continued one that had stored parts (the time is then this call's).

    Returns:
        The Markdown text.
    """
    given = ", ".join(f"{k} = {v!r}" for k, v in study.overrides) or "none"
    lines = [f"# {study.name}", ""]
    if study.description:
        lines += [study.description, ""]
    per = f"; study points: {n_points}" if n_points > 1 else ""
    lines += [
        f"- study file: `{study.path}` (resolved copy: `study.toml`)",
        f"- command-line overrides: {given}",
        f"- installs: {study.installs}; episodes per install: {study.episodes}{per}; total: {n_episodes}",
        f"- seed {study.seed}; backend {study.backend}; batch size {study.batch_size} "
        f"(at most the run's {n_episodes // max(n_points, 1)} episodes per point)",
        f"- assembly script: {study.script or 'packaged default'}",
        f"- wall time: {wall_s:.1f} s" + (" (the last, resumed, invocation only)" if resumed else ""),
        "",
        "```text",
        text.rstrip("\n"),
        "```",
        "",
    ]
    return "\n".join(lines)
