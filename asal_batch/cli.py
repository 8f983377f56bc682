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
import os
import sys
from typing import Callable, Sequence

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
    # Imported here, as in _run_truss: the script module loads the deflection model.
    from asal_batch.truss.script import Scenario

    counts = collections.Counter(ins.scenario for ins in plan.installs)
    parts = ", ".join(f"{counts.get(s, 0)} {s.value}" for s in Scenario)
    return f"{len(plan)} installs: {parts}"


def find_renderer() -> Callable[..., dict]:
    """The VAP-view renderer, :func:`asal_batch.vision.render.render_vap_view`.

    Imported on use: rendering pulls in MuJoCo's GL context and the scene
    builder, which the assembly table does not need.

    Raises:
        ImportError: When the rendering module cannot be loaded.
    """
    from asal_batch.vision.render import render_vap_view

    return render_vap_view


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
        # The scene sags as the plan that decided the scenarios does.
        render_vap_view(plan, args.render, args.out, lens=args.lens, gravity_scale=args.gravity_scale)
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
    # Imported here: the study package loads JAX (see _run_study).
    from asal_batch.study.schema import StudyError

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


def _run_run(args: argparse.Namespace) -> int:
    try:
        return _run_study(args)
    except KeyboardInterrupt as exc:
        # A RunInterrupted says what the run kept; a Ctrl-C before the run started
        # (while JAX loads, say) carries nothing.
        total, kept = getattr(exc, "total", None), getattr(exc, "kept", 0)
        where = f"after {exc.done} of {total} episodes" if total is not None else "before the run started"
        if kept:
            print(f"{PROG}: interrupted {where}; {kept} of {exc.batches} batches are kept in {exc.out}: "
                  f"continue with {_resume_command(args)}" + (f" --out {args.out}" if args.out else ""),
                  file=sys.stderr)
        else:
            print(f"{PROG}: interrupted {where}; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED


def _run_study(args: argparse.Namespace) -> int:
    # Imported here: the study package loads JAX, which ``--help`` and the other
    # subcommands do not need.
    from asal_batch.study.distributed import ClusterUnavailableError
    from asal_batch.study.run import ClusterRunError, run_study

    try:
        result = run_study(args.study, args.out or None, overrides=_run_overrides(args),
                           resume=getattr(args, "resume", False), cluster=getattr(args, "cluster", None))
    except ClusterUnavailableError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except ClusterRunError as exc:
        raise ValueError(f"{exc}: continue with {_resume_command(args)} --cluster {args.cluster}"
                         + (f" --out {args.out}" if args.out else "")) from exc
    print(result.summary, end="")
    print("wrote " + ", ".join(result.paths))
    return 0


def _resume_command(args: argparse.Namespace) -> str:
    """The command that continues this run, up to its ``--cluster`` and ``--out`` options."""
    return f"{PROG} run {args.study} --resume"


# -- capture-zone --------------------------------------------------------------------------

def _add_capture_zone_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", metavar="STUDY.toml", nargs="?", default=None,
                   help="study file whose [config] geometry keys to use (default: the paper's hardware)")
    p.add_argument("--backend", metavar="mjx|mujoco", default="mujoco",
                   help="physics backend: mujoco (C engine, default) or mjx (batched JAX)")
    p.add_argument("--out", metavar="DIR", default="results/capture_zone",
                   help="output directory for capture_zone.csv and capture_zone.png "
                        "(default results/capture_zone)")


def _run_capture_zone(args: argparse.Namespace) -> int:
    if args.backend not in ("mjx", "mujoco"):
        raise ValueError(f"--backend {args.backend!r}: expected mjx or mujoco")
    # Imported here: the capture model loads MuJoCo (and, for mjx, JAX), which
    # --help and the other subcommands do not need.
    from asal_batch.episode import EpisodeConfig
    from asal_batch.plants.capture import capture_zone, plot_capture_zone
    from asal_batch.study.config import load_study

    # The study's [config] is validated as `run` would (same messages); defaults without a file.
    cfg = load_study(args.study).config if args.study else EpisodeConfig()
    g = cfg.capture_geometry()
    zone, sweep = capture_zone(g, backend=args.backend)
    os.makedirs(args.out, exist_ok=True)
    csv_path = os.path.join(args.out, "capture_zone.csv")
    zone.to_csv(csv_path, index=False)
    png_path = plot_capture_zone(sweep, zone, os.path.join(args.out, "capture_zone.png"))
    print(f"capture zone ({args.backend}): half-width per tool axis and sign [in], beside the paper's (§3)")
    print(zone.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"wrote {csv_path}, {png_path}")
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
_VALIDATE = _lazy("asal_batch.vision.validation.run", "add_validate_arguments", "run_validate")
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
    "capture-zone": Subcommand(
        help="measure the receptacle capture zone of the contact physics along each tool axis",
        add_arguments=_add_capture_zone_arguments,
        run=_run_capture_zone,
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
