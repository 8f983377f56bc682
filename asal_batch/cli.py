"""The ``asal-batch`` command line.

Subcommands live in :data:`SUBCOMMANDS`, a name -> :class:`Subcommand` table; adding
one (``run``, ``validate``, ``report``, ``replay``) is one entry there with a
function that adds its arguments and one that runs it and returns an exit code.

Errors caused by the user's input (a broken script, a bad value, a missing file)
end the command with one line ``asal-batch: error: ...`` on stderr and exit code 2,
the same convention argparse uses for bad arguments, so a shell script or a batch
driver can tell "you asked for something impossible" from a crash.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import importlib
import inspect
import os
import sys
from typing import Any, Callable, Sequence

from asal_batch import constants as C

PROG = "asal-batch"
#: Exit code for errors in the user's input (argparse's own convention).
EXIT_USAGE = 2
#: Exit code when the command cannot finish: an optional component is unavailable
#: or the output pipe was closed.
EXIT_FAILURE = 1

#: Columns of the printed assembly table, in the order the paper's reader needs
#: them; the CSV written by ``--csv`` keeps every column of ``AssemblyPlan.table()``.
TRUSS_COLUMNS = (
    "install", "strut", "nodes", "new_node", "scenario", "movable",
    "separation_minus_ee_in", "movable_sag_in",
)

# Exceptions that mean "bad input", reported in one line rather than a traceback.
# ScriptError is a ValueError; OSError covers FileNotFoundError and unwritable outputs.
_USER_ERRORS = (ValueError, KeyError, OSError)


@dataclasses.dataclass(frozen=True)
class Subcommand:
    """One subcommand: its help line, its argument builder and its runner."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# -- truss ---------------------------------------------------------------------------------

def _add_truss_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--script", metavar="FILE.csv", default=None,
                   help="assembly script (install,strut[,note]); default: the packaged script")
    p.add_argument("--gravity-scale", metavar="G", type=float, default=1.0,
                   help="gravity in units of 1 g: 1 = the laboratory, 0 = orbit (default 1)")
    p.add_argument("--csv", metavar="OUT.csv", default=None,
                   help="also write the assembly table as CSV")
    p.add_argument("--render", metavar="INSTALL", type=int, default=None,
                   help="render the camera views at the vision approach point of this install")
    p.add_argument("--out", metavar="FILE.png", default=None, help="image file for --render")
    p.add_argument("--lens", choices=sorted(C.LENS_FOCAL_MM), default=C.DEFAULT_LENS,
                   help=f"camera lens for --render (default {C.DEFAULT_LENS})")


def scenario_summary(plan) -> str:
    """One line counting the installs of each scenario.

    Args:
        plan: An :class:`~asal_batch.truss.script.AssemblyPlan`.

    Returns:
        For example ``"102 installs: 28 single, 18 direct, 31 greater, 25 less"``.
    """
    from asal_batch.truss.script import Scenario

    counts = collections.Counter(ins.scenario for ins in plan.installs)
    parts = ", ".join(f"{counts.get(s, 0)} {s.value}" for s in Scenario)
    return f"{len(plan)} installs: {parts}"


#: Modules searched, in order, for ``render_vap_view(plan, install_number, out_path,
#: lens="12mm") -> dict``: it was planned for ``scene`` and lives in ``render``.
RENDER_MODULES = ("asal_batch.vision.render", "asal_batch.vision.scene")


def find_renderer() -> Callable[..., dict]:
    """The VAP-view renderer, imported on first use.

    Imported lazily because rendering pulls in MuJoCo, the scene builder and an
    OpenGL backend, none of which the table needs.

    Returns:
        The ``render_vap_view`` function of the first module in
        :data:`RENDER_MODULES` that defines it.

    Raises:
        ImportError: When no module provides it; the message says why for each.
    """
    reasons = []
    for name in RENDER_MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError as exc:
            reasons.append(f"{name}: {exc}")
            continue
        fn = getattr(module, "render_vap_view", None)
        if callable(fn):
            return fn
        reasons.append(f"{name} defines no render_vap_view")
    raise ImportError("; ".join(reasons))


def _run_truss(args: argparse.Namespace) -> int:
    # Looked up at call time (not imported at the top) so that ``--help`` and the
    # argument errors answer without loading the deflection model.
    from asal_batch.truss.script import load_plan

    # Check the cheap argument combinations before the (second-long) plan resolve.
    if args.render is not None and not args.out:
        raise ValueError("--render needs --out FILE.png")
    if args.out and args.render is None:
        raise ValueError("--out is only used with --render INSTALL")
    plan = load_plan(args.script, gravity_scale=args.gravity_scale)

    if args.render is not None:
        if not 1 <= args.render <= len(plan):
            raise ValueError(f"--render {args.render}: installs are 1..{len(plan)}")
        try:
            render_vap_view = find_renderer()
        except ImportError as exc:
            print(f"{PROG}: error: rendering is not available ({exc})", file=sys.stderr)
            return EXIT_FAILURE
        kwargs = {"lens": args.lens}
        # The scene must sag as the plan that decided the scenarios did; pass the
        # scale to a renderer that takes one (the agreed minimal signature does not).
        if "gravity_scale" in inspect.signature(render_vap_view).parameters:
            kwargs["gravity_scale"] = args.gravity_scale
        render_vap_view(plan, args.render, args.out, **kwargs)
        print(args.out)
        return 0

    table = plan.table()
    # Rounded float noise (e.g. -2e-16 m on the base struts) would print as "-0.000";
    # adding 0.0 turns negative zeros into zeros and leaves every other value alone.
    for col in ("separation_minus_ee_in", "movable_sag_in"):
        table[col] = table[col] + 0.0
    print(f"assembly script: {plan.source}; gravity scale {args.gravity_scale:g} g")
    print("separation_minus_ee_in: receptacle separation in the insertion plane minus the "
          "end-effector length [in]; movable_sag_in: sag of the movable receptacle [in]")
    print(table.loc[:, list(TRUSS_COLUMNS)].to_string(index=False))
    print(scenario_summary(plan))
    if args.csv:
        table.to_csv(args.csv, index=False)
        print(f"wrote {args.csv}")
    return 0


# -- run -----------------------------------------------------------------------------------

#: Exit code after Ctrl-C (128 + SIGINT), the shell's convention.
EXIT_INTERRUPTED = 130


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    # Numbers are read as text and converted by _run_overrides, so a bad value gets
    # the same one-line "asal-batch: error:" as a bad value in the file, and the
    # backend is checked by the study validator rather than argparse's choices.
    p.add_argument("study", metavar="STUDY.toml", help="the study file (see studies/README.md)")
    p.add_argument("--episodes", metavar="N", default=None, help="episodes per install (overrides the file)")
    p.add_argument("--installs", metavar="SPEC", default=None,
                   help='installs to run: "all", "1-8,20", ... (overrides the file)')
    p.add_argument("--backend", metavar="mjx|mujoco", default=None,
                   help="physics backend: mjx (batched JAX) or mujoco (C engine) (overrides the file)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="results directory (default results/<study name>)")
    p.add_argument("--seed", metavar="S", default=None, help="study seed (overrides the file)")
    p.add_argument("--batch-size", metavar="B", default=None, help="episodes per jitted batch (overrides the file)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in the results directory: completed batches are kept "
                        "and skipped; refused if the study changed")
    p.add_argument("--noise-params", metavar="FILE.json", default=None,
                   help="camera-model parameters (e.g. noise_params.json from asal-batch validate) "
                        "(overrides the file's noise_params)")
    p.add_argument("--cluster", metavar="ADDRESS", default=None,
                   help="run the batches on a Dask cluster: local (one worker process per core), local:N "
                        "(N worker processes) or a scheduler address tcp://HOST:PORT; the results directory "
                        "must be on a filesystem the workers share (see studies/README.md)")


def _run_overrides(args: argparse.Namespace) -> dict:
    """The ``[study]`` values the options override, integers converted."""
    from asal_batch.study.config import StudyError

    out = {"installs": args.installs, "backend": args.backend}
    if getattr(args, "noise_params", None) is not None:
        # Given on the command line: relative to the working directory, not the study file.
        out["noise_params"] = os.path.abspath(args.noise_params) if args.noise_params.strip() else ""
    for key, flag in (("episodes", "--episodes"), ("seed", "--seed"), ("batch_size", "--batch-size")):
        text = getattr(args, key)
        if text is None:
            continue
        try:
            out[key] = int(text)
        except ValueError:
            raise StudyError(f"{flag} {text!r} must be an integer") from None
    return out


def _check_out_dir(out: str) -> bool:
    """Make the results directory and prove it writable before the (long) run.

    Returns:
        True when this call created it (so an interrupted run can remove it again).
    """
    import tempfile

    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r} is a file, not a directory")
    created = not os.path.exists(out)
    os.makedirs(out, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
        pass
    return created


def _write_results(out: str, files: dict[str, Callable[[str], None]]) -> list[str]:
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
    import uuid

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


def _summary_markdown(study, n_episodes: int, wall_s: float, text: str, n_points: int = 1,
                      resumed: bool = False) -> str:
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


def _write_text(path: str, text: str) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def _sweep_summary(df, points: list[dict]) -> str:
    """The summary of a run: as before for one point; per point for a sweep.

    A sweep gets a table of the points first (overrides, episodes, success rate with
    its Wilson interval), then the full summary of each point under its heading.
    """
    from asal_batch.study.summary import summarize, wilson_interval

    if len(points) == 1:
        return summarize(df)
    rows, blocks = [], []
    for i, over in enumerate(points):
        g = df[df["point"] == i]
        desc = ", ".join(f"{k}={v!r}" for k, v in over.items())
        k, n = int(g["success"].sum()), len(g)
        lo, hi = wilson_interval(k, n)
        rows.append(f"{i:>5}  {n:>8}  {100 * k / n:>8.1f}  [{100 * lo:5.1f}, {100 * hi:5.1f}]  {desc}")
        blocks.append(f"== point {i}: {desc} ==\n{summarize(g.reset_index(drop=True))}")
    head = f"{'point':>5}  {'episodes':>8}  {'success%':>8}  {'95% CI':>14}  overrides"
    return "\n".join([f"study points: {len(points)}", head, *rows, ""]) + "\n" + "\n".join(blocks)


class _PartRunner:
    """Stands between :func:`run_episodes` and a :class:`Runner`: stores each batch as a
    part when it completes, and hands back the stored part instead of running a batch
    that a previous (interrupted) run completed.

    ``run_episodes`` numbers the episodes of a point 0..n-1 and pads the last batch
    by repeating its last episode, so a batch's index is its first episode index
    divided by the batch size, and its real rows are the first ``min(batch, n - start)``.
    """

    def __init__(self, runner, store, batch: int, n_point: int):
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


def _run_run(args: argparse.Namespace) -> int:
    # What the interrupt handler needs to say what happened and to tidy up.
    state = {"out": None, "created": False, "done": 0, "total": None, "store": None, "new_store": False}
    try:
        return _run_study(args, state)
    except BaseException as exc:
        store = state["store"]
        kept = store.n_parts if store is not None else 0
        if kept == 0:
            # Nothing worth resuming: leave no trace, so that the next plain run is not
            # refused for a non-empty directory this run made.
            if store is not None and state["new_store"]:
                from asal_batch.study.store import MANIFEST, PARTS

                manifest = os.path.join(state["out"], MANIFEST)
                if os.path.exists(manifest):
                    os.remove(manifest)
                try:
                    os.rmdir(os.path.join(state["out"], PARTS))
                except OSError:
                    pass
            if state["created"]:
                try:
                    os.rmdir(state["out"])
                except OSError:
                    pass
        if not isinstance(exc, KeyboardInterrupt):
            raise
        where = (f"after {state['done']} of {state['total']} episodes" if state["total"] is not None
                 else "before the run started")
        if kept:
            total = store.manifest["points"] * store.manifest["batches_per_point"]
            print(f"{PROG}: interrupted {where}; {kept} of {total} batches are kept in {state['out']}: "
                  f"continue with {PROG} run {args.study} --resume"
                  + (f" --out {args.out}" if args.out else ""), file=sys.stderr)
        else:
            print(f"{PROG}: interrupted {where}; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED


def _open_store(out: str, study, batch: int, n_points: int, n_batches: int, n_point: int, resume: bool, state):
    """Create the result store of a fresh run, or reopen the one a run left.

    Raises:
        ValueError: Without ``--resume``, when ``out`` is not empty.
        StoreError: With ``--resume``, when ``out`` holds another study or this study
            changed since the run there started.
    """
    from asal_batch.study.store import MANIFEST, ResultStore, is_empty_dir, study_hash

    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r} is a file, not a directory")
    digest = study_hash(study, batch)
    if resume and os.path.exists(os.path.join(out, MANIFEST)):
        store = ResultStore.resume(out, study.name, digest)
        _check_out_dir(out)
        return store
    if not is_empty_dir(out):
        what = "holds no run manifest" if resume else "is not empty"
        hint = "" if resume else "pass --resume to continue the run stored there, or "
        raise ValueError(f"results directory {out!r} {what}; {hint}choose another --out "
                         "(results are never overwritten)")
    # --resume on an empty or new directory simply starts the run (handy in retry loops).
    state["created"] = _check_out_dir(out)
    store = ResultStore.create(out, study.name, digest, n_points, n_batches, n_point)
    state["new_store"] = True
    return store


def _open_cluster(args: argparse.Namespace):
    """The :class:`~asal_batch.study.distributed.StudyCluster` of ``--cluster``, or None.

    The address is checked, and the scheduler reached (or the local workers
    started), before the results directory is made or anything compiles.

    Raises:
        ClusterError: A bad or unreachable address (a ValueError: one error line).
        ImportError: Dask distributed is not installed (the message says how).
    """
    text = getattr(args, "cluster", None)
    if text is None:
        return None
    from asal_batch.study.distributed import StudyCluster, parse_cluster

    return StudyCluster.connect(parse_cluster(text))


def _run_on_cluster(cluster, study, store, batch: int, n_points: int, n_batches: int, bar, state, args) -> None:
    """Run the batches the store lacks on the cluster; record each part as it arrives."""
    from asal_batch.study.distributed import ClusterError, PartJob

    state["done"] = sum(p["rows"] for p in store.manifest["parts"])
    bar.update(state["done"])
    missing = [(i, b) for i in range(n_points) for b in range(n_batches) if not store.has(i, b)]
    # Workers see the results directory by its absolute path (a shared filesystem).
    job = PartJob(study_toml=study.to_toml(), study_hash=store.manifest["study_hash"], batch_size=batch,
                  root=os.path.abspath(state["out"]))

    def on_part(meta: dict) -> None:
        store.record_part(meta["point"], meta["batch"], meta)
        state["done"] += meta["rows"]
        bar.update(meta["rows"])

    try:
        cluster.run_parts(job, missing, on_part)
    except ClusterError as exc:
        if store.n_parts:
            exc.args = (f"{exc}; {store.n_parts} of {n_points * n_batches} batches are kept in {state['out']}: "
                        f"continue with {PROG} run {args.study} --resume --cluster {args.cluster}"
                        + (f" --out {args.out}" if args.out else ""),)
        raise


def _run_study(args: argparse.Namespace, state: dict) -> int:
    from asal_batch.study.config import load_study

    # Everything the run needs is checked here, before JAX compiles anything.
    study = load_study(args.study, _run_overrides(args))
    try:
        cluster = _open_cluster(args)
    except ImportError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    try:
        return _run_loaded_study(args, state, study, cluster)
    finally:
        if cluster is not None:
            cluster.close()


def _run_loaded_study(args: argparse.Namespace, state: dict, study, cluster) -> int:
    import math
    import time

    from asal_batch.study.config import resolve_plan
    from asal_batch.study.sweep import point_configs

    plan = study.plan()
    installs = study.install_numbers(plan)
    points = study.points()
    configs = point_configs(study)
    n_point = len(installs) * study.episodes
    n_total = n_point * len(points)
    out = args.out or os.path.join("results", study.name)
    state["out"] = out

    # A batch larger than a point would only simulate padding (a 4-episode trial of a
    # study with batch_size 1024 would run 1024); episode draws do not depend on it.
    # Every point has the same episode count, so every batch of the run has one
    # shape, and (configuration being traced) the run compiles once.
    batch = min(study.batch_size, n_point)
    n_batches = math.ceil(n_point / batch)
    store = _open_store(out, study, batch, len(points), n_batches, n_point, getattr(args, "resume", False), state)
    state["store"] = store
    resumed = store.n_parts > 0

    import contextlib

    import tqdm

    from asal_batch.study.store import load_results

    used = f" ({batch} used)" if batch < study.batch_size else ""
    pts = f" x {len(points)} points" if len(points) > 1 else ""
    print(f"{study.name}: {n_total} episodes ({len(installs)} installs x {study.episodes}{pts}), "
          f"backend {study.backend}, batch {study.batch_size}{used}, seed {study.seed} -> {out}", file=sys.stderr)
    if resumed:
        print(f"{study.name}: resuming; {store.n_parts} of {len(points) * n_batches} batches already done",
              file=sys.stderr)
    if cluster is not None:
        print(f"{study.name}: running on {cluster.describe()}", file=sys.stderr)
    state["total"] = n_total
    # disable=None: the bar shows on a terminal and stays out of logs and pipes.
    bar = tqdm.tqdm(total=n_total, desc=study.name, unit="ep", file=sys.stderr, disable=None,
                    dynamic_ncols=True)

    # One Runner per plan: a gravity_scale factor resolves the plan (the scenarios)
    # afresh, but the install table keeps its shape, so the compile is still shared.
    runners: dict[float, Any] = {}
    t0 = time.perf_counter()
    try:
        if cluster is not None:
            _run_on_cluster(cluster, study, store, batch, len(points), n_batches, bar, state, args)
        else:
            # MJX prints "Failed to import warp" to stdout when it is imported without the
            # optional warp package; stdout is for the summary (``run x.toml > summary.txt``).
            with contextlib.redirect_stdout(sys.stderr):
                from asal_batch.runner import Runner, run_episodes
            for i, cfg in enumerate(configs):
                point_plan = plan if cfg.gravity_scale == study.config.gravity_scale else \
                    resolve_plan(study.script, cfg.gravity_scale)
                if cfg.gravity_scale not in runners:
                    runners[cfg.gravity_scale] = Runner(point_plan, noise_params=study.camera_model())
                parts = _PartRunner(runners[cfg.gravity_scale], store, batch, n_point)

                def progress(done: int, total: int, base: int = i * n_point) -> None:
                    state["done"] = base + done
                    bar.update(state["done"] - bar.n)

                run_episodes(point_plan, cfg, installs, study.episodes, seed=study.seed, point=i,
                             backend=study.backend, batch_size=batch, progress=progress, runner=parts)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    # The table is read back from the parts whether the run went in one go or was
    # resumed, so both give the same table, value for value and dtype for dtype.
    df = load_results(out)
    text = _sweep_summary(df, points)
    paths = _write_results(out, {
        "episodes.parquet": lambda p: df.to_parquet(p, index=False),
        "study.toml": lambda p: _write_text(p, study.to_toml()),
        "summary.md": lambda p: _write_text(
            p, _summary_markdown(study, n_total, wall, text, len(points), resumed)),
    })
    print(f"{study.name}: {n_total} episodes in {wall:.1f} s ({n_total / max(wall, 1e-9):.1f} episodes/s)",
          file=sys.stderr)
    print(text, end="")
    print("wrote " + ", ".join(paths))
    return 0


# -- replay, validate, report ------------------------------------------------------------------
# Their modules load on first use, so that ``--help`` and the other commands do not
# import JAX, MuJoCo or matplotlib.

def _lazy(module: str, add: str, run: str) -> tuple[Callable, Callable]:
    def add_arguments(p: argparse.ArgumentParser) -> None:
        getattr(importlib.import_module(module), add)(p)

    def run_command(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(module), run)(args)

    return add_arguments, run_command


_REPLAY = _lazy("asal_batch.vision.replay", "add_replay_arguments", "run_replay")
_VALIDATE = _lazy("asal_batch.vision.validation.validate", "add_validate_arguments", "run_validate")
_REPORT = _lazy("asal_batch.study.report", "add_report_arguments", "run_report")


#: The subcommands, in the order ``--help`` lists them.
SUBCOMMANDS: dict[str, Subcommand] = {
    "truss": Subcommand(
        help="print the assembly script with the scenario of each install, or render a VAP view",
        add_arguments=_add_truss_arguments,
        run=_run_truss,
    ),
    "run": Subcommand(
        help="run a study file: episodes of the listed installs, outcome table and summary",
        add_arguments=_add_run_arguments,
        run=_run_run,
    ),
    "report": Subcommand(
        help="analyse a results directory: tables, figures, paper comparison, sensitivity indices",
        add_arguments=_REPORT[0],
        run=_REPORT[1],
    ),
    "replay": Subcommand(
        help="run one episode of a study again and write its camera images (PNG frames, GIF) and row",
        add_arguments=_REPLAY[0],
        run=_REPLAY[1],
    ),
    "validate": Subcommand(
        help="validate and calibrate the statistical camera model against rendered images",
        add_arguments=_VALIDATE[0],
        run=_VALIDATE[1],
    ),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with one sub-parser per entry of :data:`SUBCOMMANDS`.

    Args:
        only: Build the arguments of this subcommand alone (the others are listed
            with their help line): some subcommands' argument builders import
            their module, and a command should not load what it does not use.
            None builds every subcommand's arguments.
    """
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Batched simulation of NASA Langley's ASAL vision-guided strut installation.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, cmd in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        if only is None or name == only:
            cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _command_name(argv: Sequence[str]) -> str:
    """The subcommand named in ``argv`` (its first word that is not an option), or ""."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line.

    Args:
        argv: Arguments without the program name; ``None`` reads ``sys.argv[1:]``.

    Returns:
        The exit code: 0 on success, 2 for bad arguments or bad input (with one
        ``asal-batch: error: ...`` line on stderr), 1 when an optional component
        is unavailable or the reader of stdout went away.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(only=_command_name(argv))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        # argparse exits on --help (0) and on bad arguments (2); return the code so
        # that main() can be called from Python and tests.
        return int(exc.code) if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return args._run(args)
    except BrokenPipeError:
        # The reader went away (``asal-batch truss | head``): not an error in the input.
        # Point stdout at devnull so that the interpreter's final flush stays quiet.
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):
            pass  # stdout is not a file descriptor (captured in a test): nothing to flush
        return EXIT_FAILURE
    except _USER_ERRORS as exc:
        # One line whatever the message holds, so that it greps and logs as one record.
        print(f"{PROG}: error: {' '.join(_message(exc).split())}", file=sys.stderr)
        return EXIT_USAGE


def _message(exc: BaseException) -> str:
    # KeyError's str() is the repr of its argument (quoted); show the text itself.
    if isinstance(exc, KeyError) and exc.args:
        return str(exc.args[0])
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.strerror or exc}: {exc.filename}"
    return str(exc) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
