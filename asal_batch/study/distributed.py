"""Distributed study runs on a Dask cluster: ``asal-batch run STUDY.toml --cluster ADDRESS``.

The unit of work is one batch of one study point, the same unit the result store
keeps as a part (:mod:`asal_batch.study.store`). The client, the ``asal-batch run``
process, opens or resumes the store as a local run does, then submits one task per
missing (point, batch) and records each part in the manifest as its task finishes.
A task, in a worker process:

1. rebuilds the study from its resolved TOML text (:meth:`Study.to_toml`, the file a
   run writes as ``study.toml``), never a pickled JAX object, and checks that it
   resolves to the client's study hash (same ``asal_batch``, same assembly script);
2. takes the :class:`~asal_batch.runner.Runner` of the point's plan from a cache of
   its process, so a worker compiles the batch functions once for the whole run;
3. runs the batch with the installs, episode indices and padding that
   :func:`~asal_batch.runner.run_episodes` gives it in a local run
   (:func:`part_inputs`), which is why the table equals the local one exactly;
4. writes the part file atomically into ``parts/`` of the shared results directory
   (:func:`~asal_batch.study.store.write_part_file`) and returns its manifest entry.

The manifest keeps one writer, the client, so a run killed at any moment leaves a
store that ``--resume`` continues: parts the manifest lists are kept, a part file
written by a task whose result never reached the client is written again.

Why Dask distributed: it is pure Python (a ``pip install``, nothing to build); its
:class:`~distributed.LocalCluster` runs the same scheduler, worker processes and
network protocol as a multi-node cluster, so the tests exercise the code path a
real cluster takes; and a real cluster is two commands (``dask scheduler`` and
``dask worker``) or a job-queue adapter (``dask-jobqueue`` for SLURM and PBS).
Ray was the alternative: a heavier install whose local mode differs more from its
cluster mode, and nothing here needs its actors or object store.

Workers on other hosts must see the results directory (and the assembly script, if
the study names one) at the same absolute path: a shared filesystem. The client
passes absolute paths and every task checks that it sees the run's manifest.

The cluster address (:func:`parse_cluster`) is ``local`` (one worker process per
CPU core of this machine), ``local:N`` (N worker processes) or a scheduler address
such as ``tcp://HOST:8786``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import re
import signal
import socket
import sys
import tempfile
import threading
import uuid
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from asal_batch import host_device_count
from asal_batch.study.config import load_study, resolve_plan
from asal_batch.study.store import MANIFEST, study_hash, write_part_file
from asal_batch.study.sweep import point_configs

#: Seconds to wait for a scheduler to answer before ``--cluster`` fails.
CONNECT_TIMEOUT_S = 10.0
#: Seconds to wait for a remote scheduler to have at least one worker.
WORKER_WAIT_S = 30.0
#: Most worker processes ``local:N`` starts (a typo such as ``local:1000`` should
#: fail at once, not fork a thousand JAX processes).
MAX_LOCAL_WORKERS = 256
#: Scheduler address schemes Dask distributed speaks.
SCHEMES = ("tcp", "tls", "ucx", "ws", "wss")
#: File of a ``[rare_event]`` results directory holding its study hash (a rare-event run
#: has no result store, so no manifest for the workers to check).
RARE_MARKER = "rare_job.json"
#: How to install the optional dependency.
INSTALL_HINT = 'pip install -e ".[cluster]" (or pip install "dask[distributed]")'

_HOST_PORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>\d+)")


class ClusterError(ValueError):
    """A cluster that cannot run the study: a bad or unreachable address, a worker failure."""


class ClusterUnavailableError(ImportError):
    """Dask distributed, which ``--cluster`` needs, is not installed (the message says how)."""


# -- the address -------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ClusterSpec:
    """A parsed ``--cluster`` value.

    Attributes:
        text: The value as given (for messages and the resume hint).
        address: The scheduler address, or ``None`` for a local cluster.
        n_workers: Worker processes of a local cluster (``None`` for a scheduler).
    """

    text: str
    address: str | None = None
    n_workers: int | None = None

    @property
    def local(self) -> bool:
        """True for a cluster this process starts on this machine."""
        return self.address is None


def local_cores() -> int:
    """CPU cores this process may run on (:func:`asal_batch.host_device_count`)."""
    return host_device_count()


def parse_cluster(text: str) -> ClusterSpec:
    """Check a ``--cluster`` value without connecting anywhere (Dask need not be installed).

    Args:
        text: ``local``, ``local:N``, ``SCHEME://HOST:PORT`` (``tcp``, ``tls``, ``ucx``,
            ``ws``, ``wss``) or ``HOST:PORT`` (taken as ``tcp://HOST:PORT``).

    Returns:
        The :class:`ClusterSpec`.

    Raises:
        ClusterError: Naming the value and the forms allowed.
    """
    forms = ("use local, local:N (N worker processes on this machine) or a Dask scheduler address "
             "such as tcp://HOST:8786")
    t = text.strip()
    if t == "local":
        return ClusterSpec(text, n_workers=local_cores())
    if t.startswith("local:"):
        n = t[len("local:"):]
        if not n.isdigit() or not 1 <= int(n) <= MAX_LOCAL_WORKERS:
            raise ClusterError(f"--cluster {text!r}: N in local:N must be a number of worker processes "
                               f"from 1 to {MAX_LOCAL_WORKERS}")
        return ClusterSpec(text, n_workers=int(n))
    scheme, sep, rest = t.partition("://")
    if not sep:
        scheme, rest = "tcp", t
    elif scheme not in SCHEMES:
        raise ClusterError(f"--cluster {text!r}: {scheme!r} is not a Dask protocol "
                           f"({', '.join(SCHEMES)}); {forms}")
    m = _HOST_PORT.fullmatch(rest)
    if m is None or not 1 <= int(m["port"]) <= 65535:
        raise ClusterError(f"--cluster {text!r} is not a cluster address; {forms}")
    return ClusterSpec(text, address=f"{scheme}://{rest}")


def import_distributed():
    """The ``distributed`` module.

    Raises:
        ClusterUnavailableError: With the command that installs it.
    """
    try:
        import distributed  # an optional dependency: imported only when a cluster is used
    except ImportError as exc:
        raise ClusterUnavailableError(f"--cluster needs Dask distributed, which is not installed ({exc}); "
                          f"install it with: {INSTALL_HINT}") from None
    return distributed


# -- the work of one task ----------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PartJob:
    """What every task of one distributed run shares (plain text and numbers only).

    Attributes:
        study_toml: The resolved study, :meth:`Study.to_toml`.
        study_hash: :func:`~asal_batch.study.store.study_hash` of the study at
            ``batch_size``, as the run's manifest holds it.
        batch_size: Episodes per batch (the run's, at most the episodes of a point).
        root: Absolute path of the results directory, as the workers see it.
    """

    study_toml: str
    study_hash: str
    batch_size: int
    root: str


def part_inputs(installs: Iterable[int], episodes_per_install: int, batch_size: int, index: int):
    """The install rows and episode indices of one batch, as :func:`run_episodes` makes them.

    Episodes of a point are numbered 0..n-1 (each install's episodes together, in
    install order); batch ``index`` holds episodes ``index * batch_size`` onwards,
    and the last batch is padded to ``batch_size`` by repeating its last episode.

    Args:
        installs: Install numbers (1-based), in study order.
        episodes_per_install: Episodes per install.
        batch_size: Episodes per batch.
        index: Batch index within the point.

    Returns:
        ``(install_rows, episodes, k)``: two int32 arrays of length ``batch_size``
        and the number of real (not padding) episodes at their front.

    Raises:
        IndexError: When the point has no batch ``index``.
    """
    rows = np.array([n - 1 for n in installs], np.int32)
    n = len(rows) * episodes_per_install
    start = index * batch_size
    if not 0 <= start < n:
        raise IndexError(f"batch {index} of {batch_size} episodes: a point has {n} episodes")
    stop = min(start + batch_size, n)
    k = stop - start
    inst = np.repeat(rows, episodes_per_install)[start:stop]
    eps = np.arange(start, stop, dtype=np.int32)
    if k < batch_size:
        inst = np.pad(inst, (0, batch_size - k), mode="edge")
        eps = np.pad(eps, (0, batch_size - k), mode="edge")
    return inst, eps, k


@dataclasses.dataclass
class _Loaded:
    study: Any
    installs: list
    configs: list
    digest: str


# Per worker process: studies by the digest of their TOML text, Runners by plan,
# results directories already checked. A worker keeps them for its lifetime, so
# the batch functions compile once per process (and a long-lived cluster running
# several studies shares the Runners of equal plans).
_LOCK = threading.Lock()
_STUDIES: dict[str, _Loaded] = {}
_RUNNERS: dict[tuple[str | None, float], Any] = {}
_ROOTS: set[tuple[str, str]] = set()


def _load(job: PartJob) -> _Loaded:
    key = hashlib.sha256(job.study_toml.encode()).hexdigest()
    with _LOCK:
        if key in _STUDIES:
            return _STUDIES[key]
        fd, path = tempfile.mkstemp(suffix=".toml", prefix="asal-study-")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(job.study_toml)
            study = load_study(path)
        finally:
            os.remove(path)
        loaded = _Loaded(study, study.install_numbers(), point_configs(study), study_hash(study, job.batch_size))
        _STUDIES[key] = loaded
        return loaded


def _runner(script, gravity_scale: float, study=None):
    noise = None if study is None or study.noise_params is None else str(study.noise_params)
    key = (None if script is None else str(script), float(gravity_scale), noise)
    with _LOCK:
        if key not in _RUNNERS:
            # Imported here: the runner loads MJX, which only a worker's first task needs.
            from asal_batch.runner import Runner

            params = study.camera_model() if study is not None else None
            _RUNNERS[key] = Runner(resolve_plan(script, gravity_scale), noise_params=params)
        return _RUNNERS[key]


def job_study(job: PartJob):
    """A task's study, rebuilt from the job's TOML and checked against the client's hash,
    and the run's results directory checked as this worker sees it.

    Returns:
        ``(study, installs, configs)``: the :class:`~asal_batch.study.config.Study`,
        its install numbers and its point configurations (cached per process).

    Raises:
        ClusterError: As :func:`run_part`.
    """
    loaded = _load(job)
    if loaded.digest != job.study_hash:
        raise ClusterError(f"worker on {socket.gethostname()} resolves the study to hash {loaded.digest[:12]}, "
                           f"the client to {job.study_hash[:12]}: install the same asal_batch on every worker "
                           "and keep the assembly script on the shared filesystem")
    _check_root(job, RARE_MARKER if loaded.study.rare_event is not None else MANIFEST)
    return loaded.study, loaded.installs, loaded.configs


def job_runner(study, cfg):
    """The worker process's cached :class:`~asal_batch.runner.Runner` of a point's plan."""
    return _runner(study.script, cfg.gravity_scale, study)


def write_rare_marker(root: str, digest: str) -> None:
    """Mark a ``[rare_event]`` results directory with its study hash (what tasks check)."""
    os.makedirs(root, exist_ok=True)
    with open(os.path.join(root, RARE_MARKER), "w", encoding="utf-8") as fh:
        json.dump({"study_hash": digest}, fh)


def _check_root(job: PartJob, marker: str = MANIFEST) -> None:
    """The results directory must be the run's, seen from this worker (a shared filesystem)."""
    if (job.root, job.study_hash) in _ROOTS:
        return
    try:
        with open(os.path.join(job.root, marker), encoding="utf-8") as fh:
            held = json.load(fh).get("study_hash")
    except (OSError, ValueError) as exc:
        raise ClusterError(f"worker on {socket.gethostname()} cannot read the run's manifest in {job.root} "
                           f"({exc}): the results directory must be on a filesystem every worker shares, "
                           "at the same path") from None
    if held != job.study_hash:
        raise ClusterError(f"worker on {socket.gethostname()} sees another run in {job.root} (study hash "
                           f"{str(held)[:12]}, not {job.study_hash[:12]}): is it the same directory there?")
    _ROOTS.add((job.root, job.study_hash))


def run_part(job: PartJob, point: int, batch: int) -> dict:
    """Run one batch of one study point and write its part file (a worker's task).

    Args:
        job: The run's :class:`PartJob`.
        point: Study point index.
        batch: Batch index within the point.

    Returns:
        The part's manifest entry (``point``, ``batch``, ``file``, ``rows``,
        ``episodes``), for the client to record with
        :meth:`~asal_batch.study.store.ResultStore.record_part`.

    Raises:
        ClusterError: When this worker resolves the study to another hash than the
            client (another ``asal_batch`` version or assembly script), or does not
            see the run's results directory.
    """
    # Whatever a task prints goes to stderr: a local worker shares the client's stdout,
    # which is the summary's (MJX prints "Failed to import warp" on its first use).
    with contextlib.redirect_stdout(sys.stderr):
        return _run_part(job, point, batch)


def _run_part(job: PartJob, point: int, batch: int) -> dict:
    study, installs, configs = job_study(job)
    cfg = configs[point]
    inst, eps, k = part_inputs(installs, study.episodes, job.batch_size, batch)
    df = job_runner(study, cfg).run_batch(cfg, inst, eps, study.seed, point, study.backend)
    return write_part_file(job.root, point, batch, df.iloc[:k].reset_index(drop=True))


def dask_setup(worker) -> None:
    """Worker preload of a local cluster: ignore Ctrl-C.

    A terminal sends SIGINT to every process of the foreground group, the worker
    processes of a local cluster included; the client handles it (cancels, tidies,
    names ``--resume``) and stops the workers itself, so they should not also
    print a traceback each.
    """
    with contextlib.suppress(ValueError):  # not the main thread: leave it
        signal.signal(signal.SIGINT, signal.SIG_IGN)


# -- the client side -----------------------------------------------------------------------

def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class StudyCluster:
    """A Dask client, and the local cluster it started if any, ready to run parts.

    Open one with :meth:`connect`; :meth:`close` it (``contextlib.closing`` does) to
    disconnect and stop a local cluster's workers.
    """

    def __init__(self, spec: ClusterSpec, client, cluster=None):
        """Args:
            spec: The parsed address.
            client: A connected :class:`distributed.Client`.
            cluster: The :class:`distributed.LocalCluster` to close with the client.
        """
        self.spec, self.client, self.cluster = spec, client, cluster

    @classmethod
    def connect(cls, spec: ClusterSpec | str, timeout: float | None = None) -> StudyCluster:
        """Start the local cluster, or reach the scheduler and wait for a worker.

        Args:
            spec: A :class:`ClusterSpec` or a ``--cluster`` value.
            timeout: Seconds to wait for the scheduler (default :data:`CONNECT_TIMEOUT_S`).

        Raises:
            ClusterUnavailableError: When Dask distributed is not installed (the message says how).
            ClusterError: For a bad address, a scheduler that does not answer, or one
                without workers.
        """
        if isinstance(spec, str):
            spec = parse_cluster(spec)
        distributed = import_distributed()
        timeout = CONNECT_TIMEOUT_S if timeout is None else timeout
        if spec.local:
            # The scheduler serves HTTP (health, metrics; the dashboard with bokeh) on
            # 8787 by default, and warns when another cluster holds that port: any port.
            # memory_limit=0: a worker's memory is its compiled batch, nothing to spill.
            try:
                cluster = distributed.LocalCluster(
                    n_workers=spec.n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                    dashboard_address=":0", silence_logs=logging.ERROR, memory_limit=0,
                    preload=[__name__])
            except Exception as exc:  # noqa: BLE001 - any failure to start is one error line
                raise ClusterError(f"--cluster {spec.text}: cannot start a local cluster: {_one_line(exc)}") from None
            try:
                client = distributed.Client(cluster, set_as_default=False)
            except BaseException:
                cluster.close()
                raise
            return cls(spec, client, cluster)
        try:
            client = distributed.Client(spec.address, timeout=timeout, set_as_default=False)
        except OSError as exc:
            raise ClusterError(f"--cluster {spec.text}: no Dask scheduler answers at {spec.address} "
                               f"({_one_line(exc)}); start one with: dask scheduler") from None
        except Exception as exc:  # noqa: BLE001 - e.g. another service on that port
            raise ClusterError(f"--cluster {spec.text}: {spec.address} does not answer as a Dask scheduler "
                               f"({_one_line(exc)})") from None
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except BaseException as exc:
            client.close()
            if not isinstance(exc, Exception):
                raise
            raise ClusterError(f"--cluster {spec.text}: the scheduler has no workers (waited {WORKER_WAIT_S:g} s); "
                               f"start some with: dask worker {spec.address} --nthreads 1") from None
        return cls(spec, client)

    @property
    def n_workers(self) -> int:
        """Workers the scheduler knows now."""
        return len(self.client.scheduler_info().get("workers", {}))

    def describe(self) -> str:
        """For the run's banner: ``a local Dask cluster of 2 worker processes`` or the address."""
        n = self.n_workers
        if self.spec.local:
            return f"a local Dask cluster of {n} worker process{'es' if n != 1 else ''}"
        return f"the Dask cluster at {self.spec.address} ({n} worker{'s' if n != 1 else ''} now)"

    def run_parts(self, job: PartJob, parts: Iterable[tuple[int, int]], on_part: Callable[[dict], None]) -> int:
        """Run batches on the cluster; hand each finished part's entry to ``on_part``.

        Tasks are submitted in (point, batch) order; entries arrive in completion
        order. On an interrupt (Ctrl-C) or a failure the tasks not yet finished are
        cancelled (a task already running on a remote worker still finishes and
        writes its part file, which the manifest does not list, so a resume runs it
        again); the entries handed over until then stay recorded.

        Args:
            job: What the tasks share.
            parts: ``(point, batch)`` pairs to run.
            on_part: Called in this process with each entry, e.g. ``store.record_part``.

        Returns:
            The number of parts run.

        Raises:
            ClusterError: At the first failed task, naming its point and batch and
                the worker's exception, in one line.
        """
        calls = [(f"p{point:05d}-b{batch:05d}", f"point {point}, batch {batch}", (job, point, batch))
                 for point, batch in parts]
        return self.run_calls(run_part, calls, on_part)

    def run_calls(self, fn: Callable, calls: Iterable[tuple[str, str, tuple]], on_result: Callable[[Any], None]) -> int:
        """Run ``fn(*args)`` on the cluster for every call; hand each result to ``on_result``.

        Args:
            fn: A module-level function the workers can import.
            calls: ``(key, what, args)``: a short unique task key, the words that
                name the task in an error ("point 0, batch 3"), and its arguments.
            on_result: Called in this process with each result, in completion order.

        Returns:
            The number of calls run.

        Raises:
            ClusterError: At the first failed task (the others are cancelled).
        """
        distributed = import_distributed()
        token = uuid.uuid4().hex[:8]
        futures = {}
        done = 0
        try:
            for key, what, args in calls:
                futures[self.client.submit(fn, *args, key=f"asal_batch-{key}-{token}", pure=False)] = what
            for fut in distributed.as_completed(list(futures), loop=self.client.loop):
                what = futures[fut]
                if fut.status == "error":
                    raise ClusterError(f"a worker failed on {what}: {_one_line(fut.exception())}")
                if fut.status != "finished":
                    raise ClusterError(f"the task of {what} was {fut.status} (did the scheduler stop?)")
                result = fut.result()
                fut.release()
                on_result(result)
                done += 1
        finally:
            left = [f for f in futures if not f.done()]
            if left:
                with contextlib.suppress(Exception):
                    self.client.cancel(left)
        return done

    def close(self) -> None:
        """Disconnect, and stop the local cluster's workers."""
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()
