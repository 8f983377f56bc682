"""The validation study: render, calibrate, compare and report; and its command line.

The batch runs trust the statistical camera model (:mod:`asal_batch.sensing`)
to stand for the vision system; this study checks that trust. Over the grid
(:mod:`asal_batch.vision.validation.grid`) it renders many images of install
5 with MuJoCo and runs the CCD model and the OpenCV pose pipeline on them
(:mod:`asal_batch.vision.validation.shooter`). For each cell it sets the
pipeline's error per camera axis (bias, spread) and its detection and
identification rates beside the statistical model's prediction for the same
images (:mod:`asal_batch.vision.validation.acceptance`), with the default
parameters and with parameters calibrated by maximum likelihood
(:mod:`asal_batch.vision.validation.fit`) on the *fit* part of the grid; the
*held-out* part (alternate ranges) checks the calibration against the
acceptance criteria (:mod:`asal_batch.vision.validation.criteria`). The
report's matched-episode section is
:func:`asal_batch.vision.episodes.matched_comparison` (the same
installations run with the rendered vision sensor and the statistical one).

Entry points: :func:`run_validation` (library), :func:`reanalyse` (calibrate
and report again from a saved ``images.csv``), and for the command line
:func:`add_validate_arguments` / :func:`run_validate` (``asal-batch
validate``).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pandas as pd

from asal_batch import sensing as N
from asal_batch.truss.script import load_plan
from asal_batch.vision.episodes import matched_comparison
from asal_batch.vision.validation import report as RP
from asal_batch.vision.validation.acceptance import (
    acceptance_summary,
    acceptance_table,
    add_predictions,
    exact_model_misses,
    outlier_onset_table,
    summarise_cells,
)
from asal_batch.vision.validation.criteria import EXACT_MODEL_REPS, MIN_POSES
from asal_batch.vision.validation.fit import calibrate
from asal_batch.vision.validation.grid import DEFAULT_INSTALL, GRIDS, build_grid
from asal_batch.vision.validation.likelihood import batch_from_table
from asal_batch.vision.validation.shooter import render_images


def matched_comparison_section(out_dir, quick: bool, seed: int, plan=None, progress: bool = True) -> str:
    """The matched-episode comparison (:func:`asal_batch.vision.episodes.matched_comparison`).

    Args:
        out_dir: Report folder (the comparison writes its own files there).
        quick: Its smoke size.
        seed: Study seed.
        plan: Assembly plan (the default plan if None).
        progress: Show progress bars.

    Returns:
        Markdown: the comparison's section of the report.
    """
    text = matched_comparison(str(out_dir), quick, seed, plan=plan, progress=progress)
    return text if text.lstrip().startswith("#") else "## Matched episodes\n\n" + text


# ---------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------
def run_validation(out_dir, quick: bool = False, seed: int = 0, progress: bool = True,
                   images_per_cell: int | None = None, grid: str | None = None, steps: int = 1500,
                   plan=None, matched: bool | None = None, spread_weight: float | None = None,
                   workers: int = 1) -> dict:
    """Run the validation study and write its report.

    Args:
        out_dir: Report folder (created).
        quick: The small grid (:data:`~asal_batch.vision.validation.grid.GRIDS`
            ``"quick"``: 12 mm lens, four ranges, a minute or two on two
            cores) instead of the full one.
        seed: Seed of every draw.
        progress: tqdm bar on stderr over the rendering loop.
        images_per_cell: Perturbed poses per cell (the grid's default if None).
        grid: Grid preset overriding ``quick`` (``"tiny"`` for tests).
        steps: Adam steps of the calibration.
        plan: Assembly plan (the default plan if None).
        matched: Run the matched-episode comparison
            (:func:`matched_comparison_section`); None: run it except on the
            ``"tiny"`` grid (tests).
        spread_weight: Weight of the calibration's spread stage
            (:func:`asal_batch.vision.validation.fit.calibrate`); None: its
            default, 0: maximum likelihood only.
        workers: Rendering processes
            (:func:`~asal_batch.vision.validation.shooter.render_images`).

    Returns:
        Dict with ``out_dir``, ``files`` (written, relative), ``n_images``,
        ``images_per_s``, ``params`` (the calibrated NoiseModelParams),
        ``calibration`` (the CalibrationResult), ``acceptance`` (criterion ->
        (passed, judged) on the held-out cells, calibrated) and
        ``acceptance_default`` (the same for the default parameters),
        ``params_target`` / ``acceptance_target`` (the fit of the target-level
        model with its fabrication shape terms, for comparison),
        ``exact_model_misses``
        (:func:`~asal_batch.vision.validation.acceptance.exact_model_misses`
        of the calibrated parameters).

    Raises:
        ValueError: For ``images_per_cell < 1``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    preset = grid or ("quick" if quick else "full")
    cells_grid = build_grid(preset)
    n_per = int(images_per_cell or GRIDS[preset]["images"])
    if n_per < 1:
        raise ValueError(f"images_per_cell must be >= 1, got {n_per}")
    try:
        load_start = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        load_start = "-"
    if plan is None:
        plan = load_plan()
    n_held = max(n_per, int(GRIDS[preset].get("held_out_images", 0)))
    images, wall = render_images(cells_grid, n_per, seed=seed, progress=progress, plan=plan,
                                 held_out_images=n_held, workers=workers)
    if matched is None:
        matched = preset != "tiny"
    header = (f"Grid `{preset}`: {len(cells_grid)} cells x {n_per} poses ({n_held} per held-out cell) x "
              f"camera sides = {len(images)} rendered images of install {DEFAULT_INSTALL}, seed {seed}.")
    return _analyse(images, out, wall, load_start, header, steps=steps, matched=matched,
                    quick=preset != "full", seed=seed, plan=plan, progress=progress, spread_weight=spread_weight)


def reanalyse(images_csv, out_dir, steps: int = 1500, spread_weight: float | None = None) -> dict:
    """Calibrate and report again from a saved ``images.csv``, without rendering.

    Args:
        images_csv: ``images.csv`` of an earlier :func:`run_validation`.
        out_dir: Report folder (may be the same).
        steps: Adam steps.
        spread_weight: As :func:`run_validation`.

    Returns:
        As :func:`run_validation` (``images_per_s`` from the saved per-image times).
    """
    images = pd.read_csv(images_csv)
    images = images[[c for c in images.columns if not c.startswith("model_")]]
    for col in ("detected", "wrong_target", "saturated", "angles_ambiguous"):
        images[col] = images[col].astype(bool)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall = float(images[["t_render_s", "t_ccd_s", "t_pipeline_s"]].to_numpy().sum())
    header = (f"Re-analysis of `{images_csv}`: {len(images)} rendered images (render time: the sum of the "
              "saved per-image times).")
    return _analyse(images, out, wall, "-", header, steps=steps, matched=False, quick=True, seed=0,
                    spread_weight=spread_weight)


def _calibrate_fit_part(images, out: Path, steps: int, spread_weight: float | None):
    """The two fits on the fit part: the dot-level model (``noise_params.json``) and the target-level one.

    The dot-level model (the pipeline's own estimator on the fabricated dots)
    is the calibrated model; the target-level model with its fabrication
    shape terms is fitted beside it for comparison (``noise_params_target.json``).
    """
    fit_rows = images[images["split"] == "fit"]
    fit_batch = batch_from_table(fit_rows)  # shared by both fits
    res = calibrate(fit_rows, out / "noise_params.json", steps=steps, dot_model=True, batch=fit_batch,
                    spread_weight=spread_weight)
    res_ns = calibrate(fit_rows, out / "noise_params_target.json", steps=steps, use_shape=True, batch=fit_batch)
    return res, res_ns


def _write_tables(images, out: Path, res, res_ns, seed: int):
    """Predict, summarise, judge and write the tables, pages and figures of the report.

    Returns:
        ``(images, acceptance, exact, files)``: the per-image table with the
        prediction columns, the held-out acceptance tables (``calibrated``,
        ``default``, ``target``), the sampling check
        (:func:`~asal_batch.vision.validation.acceptance.exact_model_misses`)
        and the files written.
    """
    images = add_predictions(images, {"default": (N.NoiseModelParams(), False), "calibrated": (res.params, True),
                                      "target": (res_ns.params, True)})
    cells = summarise_cells(images, ["default", "calibrated", "target"])
    held = cells[cells["split"] == "held_out"]
    acc = {"calibrated": acceptance_table(held, "calibrated"), "default": acceptance_table(held, "default"),
           "target": acceptance_table(held, "target")}
    acc_fit = acceptance_table(cells[cells["split"] == "fit"], "calibrated")
    exact = exact_model_misses(images, res.params, reps=EXACT_MODEL_REPS, seed=seed)
    images.to_csv(out / "images.csv", index=False)
    cells.to_csv(out / "cells.csv", index=False)
    acc["calibrated"].assign(model="calibrated").to_csv(out / "acceptance.csv", index=False)
    (out / "cells.md").write_text(RP.cells_md(cells), encoding="utf-8")
    (out / "calibration.md").write_text(RP.calibration_md(res, acc["calibrated"], acc["default"], acc_fit, images,
                                                          res_ns, acc["target"], exact), encoding="utf-8")
    files = ["images.csv", "cells.csv", "acceptance.csv", "cells.md", "calibration.md", "performance.md",
             "noise_params.json", "noise_params_target.json"]
    onset = outlier_onset_table(images, res.params)
    onset.to_csv(out / "outliers.csv", index=False)
    (out / "outliers.md").write_text(RP.outliers_md(onset), encoding="utf-8")
    files += ["outliers.csv", "outliers.md"]
    files += RP.figures(images, cells, out, onset)
    return images, acc, exact, files


def _analyse(images, out: Path, wall: float, load_start: str, header: str, steps: int, matched: bool,
             quick: bool, seed: int, plan=None, progress: bool = False,
             spread_weight: float | None = None) -> dict:
    """Calibrate on the fit part, predict, summarise, check, plot and write the report."""
    t_stage = time.perf_counter()
    res, res_ns = _calibrate_fit_part(images, out, steps, spread_weight)
    t_cal = time.perf_counter() - t_stage
    t_stage = time.perf_counter()
    images, acc, exact, files = _write_tables(images, out, res, res_ns, seed)
    t_report = time.perf_counter() - t_stage
    t_matched = time.perf_counter()
    if matched:
        matched_md = matched_comparison_section(out, quick, seed, plan=plan, progress=progress)
    else:
        matched_md = ("## Matched episodes (vision sensor vs statistical sensor)\n\n"
                      "Not run (switched off for this run).\n")
    t_matched = time.perf_counter() - t_matched
    summ = acceptance_summary(acc["calibrated"])
    summ_def = acceptance_summary(acc["default"])
    summ_ns = acceptance_summary(acc["target"])
    (out / "report.md").write_text(RP.report_md(header, summ, summ_ns, summ_def, matched_md), encoding="utf-8")
    files.append("report.md")
    stages = {"render + CCD + pipeline": wall, "calibration (optax, incl. JIT compile)": t_cal,
              "predictions, tables, figures": t_report,
              "matched-episode hook": t_matched if matched else float("nan")}
    (out / "performance.md").write_text(RP.performance_md(images, wall, RP.machine_info(), load_start, stages),
                                        encoding="utf-8")
    return {"out_dir": str(out), "files": files, "n_images": len(images), "images_per_s": len(images) / wall,
            "params": res.params, "calibration": res, "acceptance": summ, "acceptance_default": summ_def,
            "exact_model_misses": exact,
            "params_target": res_ns.params, "acceptance_target": summ_ns}


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------
def add_validate_arguments(p) -> None:
    """Arguments of ``asal-batch validate``."""
    p.add_argument("--quick", action="store_true",
                   help="small grid (12 mm lens, 4 ranges, few images): a minute or two on two cores")
    p.add_argument("--out", metavar="DIR", default=os.path.join("results", "validation"),
                   help="report folder (default results/validation)")
    p.add_argument("--seed", type=int, default=0, help="seed of every draw (default 0)")
    p.add_argument("--images-per-cell", metavar="N", type=int, default=None,
                   help=f"perturbed poses per cell (default {GRIDS['full']['images']}, "
                        f"{GRIDS['quick']['images']} with --quick)")
    p.add_argument("--spread-weight", metavar="W", type=float, default=None,
                   help="weight of the calibration's spread stage (default: the cross-validated "
                        "asal_batch.vision.validation.fit.SPREAD_WEIGHT; 0: maximum likelihood only)")
    p.add_argument("--workers", metavar="N", type=int, default=1,
                   help="rendering processes (default 1; the images are the same for any N)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_validate(args) -> int:
    """Run ``asal-batch validate`` and print the acceptance summary.

    Args:
        args: The parsed arguments (:func:`add_validate_arguments`).

    Returns:
        0.

    Raises:
        ValueError: For ``--images-per-cell`` < 1, a negative ``--spread-weight``
            or ``--workers`` < 1.
    """
    if args.images_per_cell is not None and args.images_per_cell < 1:
        raise ValueError(f"--images-per-cell must be >= 1, got {args.images_per_cell}")
    if args.spread_weight is not None and args.spread_weight < 0:
        raise ValueError(f"--spread-weight must be >= 0, got {args.spread_weight}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    t0 = time.perf_counter()
    res = run_validation(args.out, quick=args.quick, seed=args.seed, progress=not args.no_progress,
                         images_per_cell=args.images_per_cell, spread_weight=args.spread_weight,
                         workers=args.workers)
    print(f"validation: {res['n_images']} images ({res['images_per_s']:.2f} images/s), "
          f"{time.perf_counter() - t0:.0f} s; report in {res['out_dir']}")
    for k, (p, n) in res["acceptance"].items():
        ns, de = res["acceptance_target"][k], res["acceptance_default"][k]
        ex = res["exact_model_misses"].get(k, float("nan"))
        if n == 0:
            print(f"  held-out {k:9s}: not judged (no held-out cell has {MIN_POSES} poses of the own target)")
            continue
        print(f"  held-out {k:9s}: {p}/{n} cells pass (target-level model {ns[0]}/{ns[1]}, "
              f"default params {de[0]}/{de[1]}; an exact model would miss {ex:.2f} from sampling)")
    print("  calibrated parameters: " + json.dumps({k: round(v, 6) for k, v in res["params"].to_dict().items()}))
    return 0
