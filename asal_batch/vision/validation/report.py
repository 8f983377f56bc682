"""The validation report: its figures and Markdown pages.

Written by :func:`asal_batch.vision.validation.run.run_validation` into the
report folder: ``report.md`` (:func:`report_md`), ``cells.md``
(:func:`cells_md`), ``calibration.md`` (:func:`calibration_md`),
``outliers.md`` (:func:`outliers_md`), ``performance.md``
(:func:`performance_md`) and the figures (:func:`figures`).
"""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import stats

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.tables import markdown_table
from asal_batch.vision.validation.acceptance import acceptance_summary
from asal_batch.vision.validation.criteria import (
    AXES,
    AXIS_LABELS,
    BIAS_TOLERANCE_IN,
    DETECTION_TOLERANCE,
    MIN_POSES,
    OUTLIER_Z,
    SPREAD_TOLERANCE,
)
from asal_batch.vision.validation.grid import BASELINE_FAB


def outliers_md(table) -> str:
    """The onset table as Markdown, with how to read it."""
    head = ["# Outliers versus exposure", "",
            (f"Detected images whose error passes {OUTLIER_Z:g} model standard deviations (without outliers) on "
             "any axis, per camera side and bin of the brightest dot's model exposure: the pipeline's rate with "
             "its 95 % Wilson interval, and the model's rate of the same event. Where the pipeline's interval "
             "excludes the model's rate, the model's blooming-outlier onset (`dot_outlier_exposure`) or its "
             "size (`dot_saturated_outlier_prob`) does not hold there."), ""]
    if table.empty:
        return "\n".join(head + ["No detected images.", ""])
    t = table.assign(exposure=[f"{a:g}-{b:g}" for a, b in zip(table["exposure_lo"], table["exposure_hi"])],
                     pipeline=[f"{r:.3f} [{lo:.3f}, {hi:.3f}]" for r, lo, hi in
                               zip(table["pipe_rate"], table["pipe_lo"], table["pipe_hi"])])
    md = _markdown(t, ["side", "exposure", "n", "pipeline", "model_rate", "model_p_outlier"],
                   ["side", "brightest dot exposure", "detected", "pipeline outlier rate [95 %]", "model rate",
                    "model outlier weight"], digits=3)
    return "\n".join(head + [md, ""])



# ---------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------
def figures(images, cells, out: Path, onset=None) -> list[str]:
    """Write the report's figures.

    Args:
        images: Per-image table with prediction columns (``default`` and ``calibrated``).
        cells: :func:`~asal_batch.vision.validation.acceptance.summarise_cells` output.
        out: Report folder.
        onset: :func:`~asal_batch.vision.validation.acceptance.outlier_onset_table`
            output (its figure is drawn when given and not empty).

    Returns:
        The file names written.
    """
    # matplotlib (with its headless backend) only where figures are drawn.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = [_error_figure(images, out, plt), _detection_figure(cells, out, plt), _spread_figure(cells, out, plt)]
    if onset is not None and len(onset):
        files.append(_onset_figure(onset, out, plt))
    return files


def _error_figure(images, out: Path, plt) -> str:
    """Per-axis error histograms and QQ plots, pipeline against the model, over all detected images."""
    det = images[images["detected"]]
    rng = np.random.default_rng(0)
    fig, axs = plt.subplots(2, 3, figsize=(13, 7.5))
    for j, ax in enumerate(AXES):
        e = det[f"err_{ax}_in"].to_numpy(float)
        a = axs[0, j]
        if len(e):
            samples = {}
            for lb in ("default", "calibrated"):
                m = det[f"model_{lb}_mean_{ax}_in"].to_numpy(float)
                s = det[f"model_{lb}_sd_{ax}_in"].to_numpy(float)
                samples[lb] = m + s * rng.standard_normal(len(m))
            lim = np.nanpercentile(np.abs(np.concatenate([e, samples["calibrated"]])), 99) * 1.2 or 1e-3
            bins = np.linspace(-lim, lim, 41)
            a.hist(e, bins=bins, histtype="stepfilled", alpha=0.4, label="pipeline (rendered)", density=True)
            a.hist(samples["calibrated"], bins=bins, histtype="step", lw=1.8, label="model, calibrated", density=True)
            a.hist(np.clip(samples["default"], -lim, lim), bins=bins, histtype="step", lw=1.2, ls="--",
                   label="model, default (clipped)", density=True)
            z = (e - det[f"model_calibrated_mean_{ax}_in"].to_numpy(float)) / det[
                f"model_calibrated_sd_{ax}_in"].to_numpy(float)
            q = np.sort(z)
            th = stats.norm.ppf((np.arange(1, len(q) + 1) - 0.5) / len(q))
            axs[1, j].plot(th, q, ".", ms=3)
            axs[1, j].plot([-4, 4], [-4, 4], "k-", lw=0.8)
            axs[1, j].set_ylim(-8, 8)
        a.set_title(f"error, {AXIS_LABELS[ax]} [in]")
        a.legend(fontsize=7)
        axs[1, j].set_title(f"QQ: (error - model mean) / model sd, {ax}")
        axs[1, j].set_xlabel("normal quantile")
        axs[1, j].set_ylabel("standardised pipeline error (calibrated model)")
    fig.suptitle("Pipeline errors on rendered images vs the statistical model (all detected images)")
    fig.tight_layout()
    fig.savefig(out / "errors_hist_qq.png", dpi=110)
    plt.close(fig)
    return "errors_hist_qq.png"


def _detection_figure(cells, out: Path, plt) -> str:
    """Detection rate vs range per lighting mode (baseline fabrication), per lens and side."""
    base = cells[(cells["dot_sigma_in"] == BASELINE_FAB[0]) & (cells["mask_sigma_in"] == BASELINE_FAB[1])]
    panels = sorted({(r.lens, r.side) for r in base.itertuples()})
    fig, axs = plt.subplots(1, max(len(panels), 1), figsize=(4.5 * max(len(panels), 1), 4), squeeze=False)
    for a, (lens, side) in zip(axs[0], panels):
        sub = base[(base["lens"] == lens) & (base["side"] == side)]
        for i, (light, g) in enumerate(sub.groupby("light")):
            g = g.sort_values("range_in")
            col = f"C{i}"
            a.plot(g["range_in"], g["pipe_det_rate"], "o", color=col, label=f"{light}: pipeline")
            a.plot(g["range_in"], g["calibrated_p_det"], "-", color=col, label=f"{light}: model (cal.)")
            a.plot(g["range_in"], g["default_p_det"], ":", color=col)
        a.set_title(f"{lens}, {'left' if side == 'l' else 'right'} camera")
        a.set_xlabel("range [in]")
        a.set_ylabel("detection + identification rate")
        a.set_ylim(-0.05, 1.05)
        a.invert_xaxis()
    if panels:
        axs[0][0].legend(fontsize=7)
    fig.suptitle("Detection vs range per lighting mode (dotted: default model)")
    fig.tight_layout()
    fig.savefig(out / "detection_vs_range.png", dpi=110)
    plt.close(fig)
    return "detection_vs_range.png"


def _spread_figure(cells, out: Path, plt) -> str:
    """Spread vs range per axis (variable light), one line per fabrication level and side."""
    var = cells[(cells["lighting"] == "variable") & (cells["n_detected"] >= 2)]
    lenses = sorted(var["lens"].unique()) or ["12mm"]
    fig, axs = plt.subplots(len(lenses), 3, figsize=(13, 3.8 * len(lenses)), squeeze=False)
    for li, lens in enumerate(lenses):
        sub = var[var["lens"] == lens]
        for j, ax in enumerate(AXES):
            a = axs[li, j]
            for i, ((dot, mask, side), g) in enumerate(sub.groupby(["dot_sigma_in", "mask_sigma_in", "side"])):
                g = g.sort_values("range_in")
                col = f"C{i}"
                lab = f"dot {dot:.2f} mask {mask:.2f} {side}"
                a.plot(g["range_in"], g[f"pipe_sd_{ax}_in"], "o", color=col, label=lab)
                a.plot(g["range_in"], g[f"calibrated_sd_{ax}_in"], "-", color=col)
            a.set_yscale("log")
            a.set_title(f"{lens}: spread, {AXIS_LABELS[ax]}")
            a.set_xlabel("range [in]")
            a.set_ylabel("std [in] (dots: pipeline, lines: model cal.)")
            a.invert_xaxis()
        axs[li, 0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "spread_vs_range.png", dpi=110)
    plt.close(fig)
    return "spread_vs_range.png"


def _onset_figure(onset, out: Path, plt) -> str:
    """Outlier rate vs the brightest dot's exposure, pipeline (with intervals) and model, per side."""
    fig, a = plt.subplots(figsize=(6.5, 4.2))
    for i, (side, g) in enumerate(onset.groupby("side")):
        # A bin is drawn at its centre; the open-ended last one at its lower edge.
        hi = np.where(np.isfinite(g["exposure_hi"]), g["exposure_hi"], g["exposure_lo"])
        x = 0.5 * (g["exposure_lo"].to_numpy(float) + hi)
        col = f"C{i}"
        name = {"l": "left", "r": "right"}.get(side, side)
        a.errorbar(x, g["pipe_rate"], yerr=[g["pipe_rate"] - g["pipe_lo"], g["pipe_hi"] - g["pipe_rate"]],
                   fmt="o", color=col, ms=4, capsize=2, label=f"{name}: pipeline")
        a.plot(x, g["model_rate"], "-", color=col, label=f"{name}: model")
    a.set_xlabel("brightest dot's exposure (model)")
    a.set_ylabel(f"fraction of detected images beyond {OUTLIER_Z:g} sd")
    a.set_ylim(-0.02, 1.0)
    a.legend(fontsize=7)
    a.set_title("Blooming outliers: where they start")
    fig.tight_layout()
    fig.savefig(out / "outlier_onset.png", dpi=110)
    plt.close(fig)
    return "outlier_onset.png"

# ---------------------------------------------------------------------------
# Reports
# ---------------------------------------------------------------------------
def _markdown(df, columns: Sequence[str], headers: Sequence[str] | None = None, digits: int = 4) -> str:
    """Columns of a table as Markdown (:func:`asal_batch.tables.markdown_table`): floats to ``digits``
    significant digits, pass flags as pass/FAIL, unjudged cells as ``-``."""
    headers = list(headers or columns)
    t = df[list(columns)].reset_index(drop=True)

    def flag(v):
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return "-"
        return ("pass" if v else "FAIL") if isinstance(v, (bool, np.bool_)) else v

    for c in t.columns:
        if t[c].dtype == bool or (t[c].dtype == object and t[c].map(lambda v: isinstance(v, (bool, np.bool_))).any()):
            t[c] = t[c].map(flag)
    t.columns = headers
    return markdown_table(t, digits={h: f".{digits}g" for h in headers})


def cells_md(cells) -> str:
    """``cells.md``: the cells table, pipeline against the default and calibrated model."""
    out = ["# Validation cells: pipeline on rendered images vs the statistical model", "",
           ("One row per cell and camera side. Errors in the camera frame [in] (x right, y down, "
           "z = range); pipeline statistics over the images where it reported the own target. "
           "`det`: detection + identification rate (pipeline) or mean probability (model); "
           "`default`: NoiseModelParams() as the batch runs use it (no fabrication shape terms); "
           "`cal`: calibrated parameters with the fabrication shape terms."), ""]
    cols = ["cell", "side", "split", "n_images", "pipe_det_rate", "default_p_det", "calibrated_p_det",
            "pipe_wrong_target_rate"]
    heads = ["cell", "side", "split", "n", "det pipe", "det default", "det cal", "wrong tgt"]
    for ax in AXES:
        cols += [f"pipe_bias_{ax}_in", f"calibrated_bias_{ax}_in", f"pipe_sd_{ax}_in", f"calibrated_sd_{ax}_in",
                 f"default_sd_{ax}_in"]
        heads += [f"bias {ax} pipe", f"bias {ax} cal", f"sd {ax} pipe", f"sd {ax} cal", f"sd {ax} default"]
    out.append(_markdown(cells, cols, heads, 3))
    out += ["", "Status counts per cell:", ""]
    out.append(_markdown(cells, ["cell", "side", "statuses"]))
    return "\n".join(out) + "\n"


def _acceptance_md(acc, title: str) -> str:
    """An acceptance table as a Markdown section."""
    cols = ["cell", "side", "n_detected", "pipe_det_rate", "model_p_det", "det_pass"]
    heads = ["cell", "side", "n det", "det pipe", "det model", "det"]
    for ax in AXES:
        cols += [f"pipe_sd_{ax}_in", f"model_sd_{ax}_in", f"spread_ratio_{ax}", f"spread_pass_{ax}",
                 f"bias_diff_{ax}_in", f"bias_pass_{ax}"]
        heads += [f"sd {ax} pipe", f"sd {ax} model", f"ratio {ax}", f"spread {ax}", f"dbias {ax}", f"bias {ax}"]
    return f"### {title}\n\n" + _markdown(acc, cols, heads, 3) + "\n"


def _failed(flag) -> bool:
    """A pass flag of an acceptance table that is False (not None/NaN: not judged)."""
    return flag is not None and not (isinstance(flag, float) and math.isnan(flag)) and not bool(flag)


def _misses_md(acc) -> str:
    """The failed checks of an acceptance table, each with the pipeline's sampling interval."""
    lines = []
    for _, r in acc.iterrows():
        name = f"{r['cell']} {r['side']}"
        if _failed(r["det_pass"]):
            inside = "inside" if r["pipe_det_lo"] <= r["model_p_det"] <= r["pipe_det_hi"] else "outside"
            lines.append(f"- {name}: detection, model {r['model_p_det']:.3f} against {r['pipe_det_rate']:.3f} "
                         f"({int(r['n_detected'])}/{int(r['n_images'])}; 95 % interval "
                         f"{r['pipe_det_lo']:.3f}-{r['pipe_det_hi']:.3f}, the model {inside} it)")
        for ax in AXES:
            if _failed(r[f"spread_pass_{ax}"]):
                lines.append(f"- {name}: spread {ax}, ratio {r[f'spread_ratio_{ax}']:.3f} (90 % interval from "
                             f"the pipeline's {int(r['n_detected'])} poses and their excess kurtosis "
                             f"{r.get(f'pipe_kurt_{ax}', float('nan')):.1f}: {r[f'spread_ratio_{ax}_lo']:.3f}-"
                             f"{r[f'spread_ratio_{ax}_hi']:.3f})")
            if _failed(r[f"bias_pass_{ax}"]):
                lines.append(f"- {name}: bias {ax}, {r[f'bias_diff_{ax}_in']:+.4f} in")
    return "\n".join(lines) if lines else "- none"


def summary_md(summ: dict) -> str:
    """An acceptance summary (:func:`~asal_batch.vision.validation.acceptance.acceptance_summary`) as a table."""
    lines = ["| criterion | passed | judged |", "|---|---|---|"]
    for k, (p, n) in summ.items():
        lines.append(f"| {k} | {p} | {n} |")
    return "\n".join(lines)


def _spread_stage_md(res) -> str:
    """The calibration's spread stage, in a paragraph (or why it did not run)."""
    if res.spread_weight <= 0.0:
        why = ("switched off (`spread_weight` 0)" if np.isfinite(res.spread_start)
               else "not run (no cells with enough poses of the own target)")
        return f"Spread stage: {why}; spread loss at the end {res.spread_end:.4f}."
    return (f"Then a spread stage (`fit.refine_spread`): the centroid-noise and outlier parameters "
            f"({', '.join(f'`{n}`' for n in res.spread_names)}) refined on the mean NLL plus "
            f"{res.spread_weight:g} x the spread loss, the mean over the fit cells and axes of the squared log "
            f"ratio of the model's error spread to the pipeline's (the weight is cross-validated over the fit "
            f"ranges, see `fit.SPREAD_WEIGHT`). Spread loss: {res.spread_start:.4f} at the start, "
            f"{res.spread_ml:.4f} after maximum likelihood, {res.spread_end:.4f} at the end; mean NLL per image "
            f"{res.nll_ml:.4f} after maximum likelihood, {res.nll_end:.4f} at the end. The renders' centroid "
            "errors are deterministic pose-by-pose rendering errors, not Gaussian sensor noise, so the "
            "likelihood alone does not reproduce the cells' spreads.")


def _exact_md(exact: dict | None) -> str:
    """The parametric bootstrap of :func:`~asal_batch.vision.validation.acceptance.exact_model_misses`, in a paragraph."""
    if not exact:
        return "Sampling check: not run."
    per = ", ".join(f"{k} {v:.2f}" for k, v in exact.items() if k not in ("P(no miss)", "reps"))
    return (f"Sampling check (`acceptance.exact_model_misses`, {exact.get('reps', 0):.0f} replicates): were the "
            f"pipeline exactly the calibrated model, these held-out cells would still fail on average: {per} "
            f"checks, and pass every check in {exact['P(no miss)']:.1%} of replicates.")


def calibration_md(res, acc_cal, acc_def, acc_fit, images, res_ns, acc_ns, exact=None) -> str:
    """``calibration.md``: the fits, their parameters and the acceptance tables.

    Args:
        res: The calibrated (dot-level) model's
            :class:`~asal_batch.vision.validation.fit.CalibrationResult`.
        acc_cal: Its acceptance table on the held-out cells.
        acc_def: The default parameters' acceptance table there.
        acc_fit: The calibrated model's acceptance table on the fit cells.
        images: The per-image table.
        res_ns: The target-level fit's result.
        acc_ns: Its acceptance table on the held-out cells.
        exact: :func:`~asal_batch.vision.validation.acceptance.exact_model_misses` output.

    Returns:
        The Markdown text.
    """
    default = N.NoiseModelParams()
    fit_r = sorted(set(images.loc[images["split"] == "fit", "range_in"]), reverse=True)
    held_r = sorted(set(images.loc[images["split"] == "held_out", "range_in"]), reverse=True)
    out = ["# Calibration of the statistical camera model", "",
           ("Maximum likelihood (optax Adam on the mean negative log-likelihood per image; the likelihood is "
           "documented in `asal_batch/vision/validation/likelihood.py`) on the *fit* part of the grid, checked on the "
           "*held-out* part."), "", _spread_stage_md(res), "",
           (f"- fit ranges [in]: {', '.join(f'{r:g}' for r in fit_r)}; held-out ranges [in]: "
           f"{', '.join(f'{r:g}' for r in held_r)} (every lighting, fabrication, lens and side at each)."),
           (f"- images in the fit: {res.n_images} ({res.n_detected} with a pose of the own target); "
           f"held-out images: {int((images['split'] == 'held_out').sum())}."),
           f"- mean NLL per image: {res.nll_start:.4f} at the start, {res.nll_end:.4f} fitted.",
           "- written to `noise_params.json` (flat `{name: value}`, `NoiseModelParams.load_json`).", "",
           "## Parameters", "",
           "| parameter | default | start | fitted | fitted? | why |", "|---|---|---|---|---|---|"]
    for name in N.NoiseModelParams.field_names():
        d, s, f = getattr(default, name), getattr(res.start, name), getattr(res.params, name)
        why = res.reasons.get(name, "kept: not identified by these images")
        out.append(f"| {name} | {d:.5g} | {s:.5g} | {f:.5g} | {'yes' if name in res.names else 'no'} | {why} |")
    out += ["", ("Lengths in metres as in `NoiseModelParams`. With `dot_model = 1` the target-level terms "
            "(`pixel_sigma_*`, `fab_gain`, the shape gains) are unused; `fab_fit_limit_px` is the limit on "
            "the planar pose's RMS reprojection error (the pipeline's is 1.5 px)."), "",
            "## Acceptance (held-out cells)", "",
            (f"Criteria: per-axis spread within {SPREAD_TOLERANCE:.0%} (|model sd / pipeline sd - 1|), bias "
            f"within {BIAS_TOLERANCE_IN} in, detection probability within {DETECTION_TOLERANCE}. Spread and "
            f"bias are judged where the pipeline gave at least {MIN_POSES} poses. The spread ratio's 90 % "
            "interval from the pipeline's sample size is in `acceptance.csv` (`spread_ratio_*_lo/hi`): with "
            "few images per cell a 20 % criterion is at the edge of what the sample resolves."), "",
            "Calibrated parameters:", "", summary_md(acceptance_summary(acc_cal)), "",
            "Failed checks of the calibrated parameters:", "", _misses_md(acc_cal), "",
            _exact_md(exact), "",
            "Default parameters (for comparison):", "", summary_md(acceptance_summary(acc_def)), "",
            ("The target-level model with its fabrication shape terms, calibrated the same way "
             "(`noise_params_target.json`, for comparison; mean NLL per image "
             f"{res_ns.nll_start:.4f} -> {res_ns.nll_end:.4f}):"), "",
            summary_md(acceptance_summary(acc_ns)), "",
            ("`noise_params.json` is the dot-level model (`dot_model = 1`): every batch episode projects its "
             "drawn per-dot offsets and mask shift through the true camera pose and solves the pipeline's "
             "planar pose (`sensing.planar_pose`, IPPE in JAX), so fabrication reaches the estimate through the "
             "estimator itself. Each dot is lit by the housing lamps and the room light (`exposure_model = "
             "1`): the dimmest dot decides whether the target is lit, the closest pair whether it bleeds. "
             "Fitted: the centroid noise (with its saturated part, stronger along the CCD columns), the "
             "apparent plane of the dots, the outlier rates (with their onset at the blooming exposure), the "
             "lighting thresholds and the fit-rejection limit."),
            "",
            "Calibrated parameters on the fit cells (in-sample):", "", summary_md(acceptance_summary(acc_fit)), "",
            _acceptance_md(acc_cal, "Held-out cells, calibrated parameters"), "",
            _acceptance_md(acc_def, "Held-out cells, default parameters"), "",
            _acceptance_md(acc_ns, "Held-out cells, target-level model with shape terms"), "",
            "## Parameters of the target-level fit", "",
            "| parameter | fitted | fitted? |", "|---|---|---|"]
    for name in N.NoiseModelParams.field_names():
        out.append(f"| {name} | {getattr(res_ns.params, name):.5g} | {'yes' if name in res_ns.names else 'no'} |")
    return "\n".join(out) + "\n"


def machine_info() -> dict:
    """The machine a run used (platform, CPU, load, MuJoCo version), for ``performance.md``."""
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", ""), "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "")}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        info["load_average"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        pass
    try:
        import mujoco  # its version, for the record

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    return info


def performance_md(images, wall_s: float, machine: dict, load_start: str, stages: dict) -> str:
    """``performance.md``: images per second, time per stage, and the machine."""
    n = len(images)
    per = {k: float(images[k].mean()) for k in ("t_render_s", "t_ccd_s", "t_pipeline_s")}
    lines = ["# Performance: render + CCD + pipeline", "",
             (f"- images: {n} ({n // max(images['side'].nunique(), 1)} poses x cameras), "
             f"{C.IMAGE_WIDTH_PX} x {C.IMAGE_HEIGHT_PX} px, shadows off"),
             (f"- wall time of the rendering loop: {wall_s:.1f} s -> **{n / wall_s:.2f} images/s** "
             f"({wall_s / max(n, 1) * 1000:.0f} ms per image, scene updates and bookkeeping included)"),
             (f"- mean per image: render (HDR radiance, dimmed takes only when clipped) "
             f"{per['t_render_s'] * 1000:.0f} ms, CCD model {per['t_ccd_s'] * 1000:.0f} ms, pipeline "
             f"{per['t_pipeline_s'] * 1000:.0f} ms"),
             (f"- pipeline time, 95th percentile: {images['t_pipeline_s'].quantile(0.95) * 1000:.0f} ms "
             "(many blobs: other targets of the node in view)")]
    if "supersample" in images:  # not every saved table records these settings
        lines.append(f"- renders: supersample {sorted(images['supersample'].unique().tolist())}, fitted take "
                     f"{sorted(images['fitted_take'].astype(bool).unique().tolist())}, centroid window "
                     f"{sorted(images['centroid_window_px'].unique().tolist())} px")
    lines += ["", "## Stages [s]", ""]
    lines += [f"- {k}: {v:.1f}" for k, v in stages.items()]
    lines += ["", "## Machine", ""]
    lines += [f"- {k}: {v}" for k, v in machine.items()]
    lines.append(f"- load average at the start: {load_start}")
    lines += ["", ("The load average counts other jobs sharing the machine: the numbers are what this run got, "
              "not the hardware's best.")]
    return "\n".join(lines) + "\n"


def report_md(header: str, summ: dict, summ_target: dict, summ_default: dict, matched_md: str) -> str:
    """``report.md``: the run, its files, the held-out acceptance and the rendering notes.

    Args:
        header: The run's one-paragraph description (grid, images, seed).
        summ: Acceptance summary of the calibrated (dot-level) model.
        summ_target: The same for the target-level model with shape terms.
        summ_default: The same for the default parameters.
        matched_md: The matched-episode section.

    Returns:
        The Markdown text.
    """
    report = ["# Vision validation study", "",
              header, "",
              "- `cells.md` / `cells.csv`: per cell and side, pipeline vs model (default and calibrated)",
              ("- `calibration.md`, `noise_params.json` (the dot-level model), `noise_params_target.json` "
               "(the target-level model with fabrication shape terms, for comparison), "
               "`acceptance.csv`: the fits, the split, the acceptance table"),
              "- `images.csv`: one row per rendered image (the calibration's input)",
              ("- `outliers.md` / `outliers.csv`: how often the errors are outliers, pipeline vs model, by the "
               "brightest dot's exposure and camera side"),
              ("- `errors_hist_qq.png`, `detection_vs_range.png`, `spread_vs_range.png`, `outlier_onset.png`: "
               "figures"),
              "- `performance.md`: images per second", "",
              "## Acceptance on the held-out cells", "",
              "Calibrated (with `fab_shape`, `noise_params.json`):", "", summary_md(summ), "",
              "Target-level model with shape terms, calibrated (`noise_params_target.json`):", "",
              summary_md(summ_target), "",
              "Default parameters:", "", summary_md(summ_default), "",
              "## Rendering notes", "",
              ("- Only the rendering camera's housing lights are on: MuJoCo's OpenGL renderer uses at most 8 "
              "lights (headlight included), and with both housings (10 lights) the right camera lost three of "
              "its five, rendering its target at half brightness."),
              "- Shadows off: the model's shadow term is given `shadow_scale = 0` for these images.",
              ("- Fabrication is drawn per image and per target (per-dot N(0, dot sigma) per axis, mask shift "
              "N(0, mask sigma) per axis) and moved into the model's dot geoms; the truth is the nominal "
              "(unfabricated) target centre."), "", matched_md]
    return "\n".join(report) + "\n"
