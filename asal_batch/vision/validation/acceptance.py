"""The pipeline against the statistical model per cell: predictions, summaries and the acceptance checks.

For each cell of the grid and camera side the pipeline's error per camera
axis (bias, spread) and its detection and identification rate are set
beside the model's prediction for the same images
(:func:`add_predictions`, :func:`summarise_cells`), and judged by the
acceptance criteria (:mod:`asal_batch.vision.validation.criteria`,
:func:`acceptance_table`). :func:`exact_model_misses` says how many checks a
pipeline that *is* the model would fail from sampling alone, and
:func:`outlier_onset_table` where the errors' outliers start.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import numpy as np
import pandas as pd
from scipy import stats

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.study.summary import wilson_interval
from asal_batch.vision.validation.criteria import (
    AXES,
    MIN_POSES,
    OUTLIER_EXPOSURE_BINS,
    OUTLIER_Z,
    bias_pass,
    det_pass,
    spread_pass,
)
from asal_batch.vision.validation.likelihood import batch_from_table, image_moments


def add_predictions(images, params_by_label: dict):
    """Add the statistical model's per-image prediction columns.

    For each ``label -> (params, use_shape)``: ``model_<label>_p_det`` (the
    detection probability), ``model_<label>_mean_<ax>_in`` and
    ``model_<label>_sd_<ax>_in`` (the error's mean and std per camera axis).

    Args:
        images: The per-image table (modified copy returned).
        params_by_label: ``{label: (NoiseModelParams, use_shape)}``.

    Returns:
        The table with the columns added.
    """
    out = images.copy()
    batch = batch_from_table(out)
    for label, (params, use_shape) in params_by_label.items():
        mo = image_moments(params, batch, use_shape)
        out[f"model_{label}_p_det"] = np.asarray(mo.p_detect, float)
        # Over both IPPE branches (dot-level model), and with the outlier mixture.
        mean = np.asarray(mo.mixture_mean(), float) / C.INCH
        sd = np.asarray(mo.predictive_sigma(params.outlier_scale), float) / C.INCH
        for j, ax in enumerate(AXES):
            out[f"model_{label}_mean_{ax}_in"] = mean[:, j]
            out[f"model_{label}_sd_{ax}_in"] = sd[:, j]
    return out


def model_cell_spread(sd: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """A model's error spread over a cell's poses: sqrt(mean predicted variance + variance of the predicted means).

    Args:
        sd: Predicted std per pose (n, ...) (``Moments.predictive_sigma``).
        mean: Predicted mean error per pose (n, ...).

    Returns:
        The spread, shape ``sd.shape[1:]`` (the variance of one pose's mean is 0).
    """
    sd, mean = np.asarray(sd, float), np.asarray(mean, float)
    return np.sqrt(np.mean(sd**2, axis=0) + (mean.var(axis=0) if len(mean) > 1 else 0.0))


def spread_ci(sd: float, n: int, level: float = 0.9, kurtosis: float | None = None) -> tuple[float, float]:
    """Confidence interval of a std from a sample std of n values.

    The normal (chi-square) interval, widened for heavy tails: with a sample
    excess kurtosis ``k`` > 0 the large-sample variance of ``log s`` is
    ``(2 / (n - 1) + k / n) / 4``, and the interval is the wider of the two.
    (The over-exposed cells' errors have ``k`` of 5-25, where the normal
    interval is about half as wide as a bootstrap one.)

    Args:
        sd: Sample std.
        n: Sample size.
        level: Confidence level.
        kurtosis: Sample excess kurtosis; None or <= 0: the normal interval.

    Returns:
        ``(lo, hi)``; NaN for ``n < 2``.
    """
    if n < 2 or not np.isfinite(sd):
        return (np.nan, np.nan)
    a = (1.0 - level) / 2.0
    lo = sd * math.sqrt((n - 1) / stats.chi2.ppf(1.0 - a, n - 1))
    hi = sd * math.sqrt((n - 1) / stats.chi2.ppf(a, n - 1))
    if kurtosis is not None and np.isfinite(kurtosis) and kurtosis > 0.0:
        half = stats.norm.ppf(1.0 - a) * 0.5 * math.sqrt(2.0 / (n - 1) + float(kurtosis) / n)
        lo, hi = min(lo, sd * math.exp(-half)), max(hi, sd * math.exp(half))
    return lo, hi


def summarise_cells(images, labels: Sequence[str]):
    """Per cell and camera side: the pipeline beside each model's prediction.

    Pipeline: detection (own target) rate, wrong-target and bled rates, status
    counts, bias and spread (std, ddof 1) of the error per axis over the
    detected images. Model: mean detection probability over all images; bias
    = mean predicted error mean, spread = sqrt(mean predicted variance +
    variance of the predicted means), both over the detected images (the
    images the pipeline's statistics are taken on).

    Args:
        images: Per-image table with prediction columns (:func:`add_predictions`).
        labels: Model labels to summarise.

    Returns:
        DataFrame, one row per (cell, side).
    """
    keys = ["cell", "side"]
    factor_cols = ["split", "lens", "range_in", "lighting", "light", "intensity", "dot_sigma_in", "mask_sigma_in"]
    rows = []
    for (cell, side), g in images.groupby(keys, sort=False):
        det = g["detected"].to_numpy(bool)
        row = {"cell": cell, "side": side}
        for c in factor_cols:
            row[c] = g[c].iloc[0]
        row["mean_depth_in"] = float(g["true_z_m"].mean() / C.INCH)
        row["n_images"] = len(g)
        row["n_detected"] = int(det.sum())
        row["pipe_det_rate"] = float(det.mean())
        row["pipe_wrong_target_rate"] = float(g["wrong_target"].mean())
        row["pipe_bled_rate"] = float((g["status"] == "bled").mean())
        row["statuses"] = " ".join(f"{k}:{v}" for k, v in g["status"].value_counts().items())
        gd = g[det]
        for ax in AXES:
            e = gd[f"err_{ax}_in"].to_numpy(float)
            row[f"pipe_bias_{ax}_in"] = float(e.mean()) if len(e) else np.nan
            row[f"pipe_sd_{ax}_in"] = float(e.std(ddof=1)) if len(e) > 1 else np.nan
            row[f"pipe_kurt_{ax}"] = float(pd.Series(e).kurt()) if len(e) > 3 else np.nan
        for nm in ("roll", "pitch", "yaw"):
            a = np.angle(np.exp(1j * (gd[f"est_{nm}_rad"] - gd[f"true_{nm}_rad"]).to_numpy(float)))
            row[f"pipe_angle_sd_{nm}_deg"] = float(np.degrees(a.std(ddof=1))) if len(a) > 1 else np.nan
        for lb in labels:
            row[f"{lb}_p_det"] = float(g[f"model_{lb}_p_det"].mean())
            base = gd if len(gd) else g
            for ax in AXES:
                m = base[f"model_{lb}_mean_{ax}_in"].to_numpy(float)
                s = base[f"model_{lb}_sd_{ax}_in"].to_numpy(float)
                row[f"{lb}_bias_{ax}_in"] = float(m.mean())
                row[f"{lb}_sd_{ax}_in"] = float(model_cell_spread(s, m))
        rows.append(row)
    return pd.DataFrame(rows)


def acceptance_table(cells, label: str = "calibrated", min_poses: int = MIN_POSES):
    """The acceptance criteria (:mod:`~asal_batch.vision.validation.criteria`) per cell, side and axis.

    Args:
        cells: :func:`summarise_cells` output.
        label: Model label judged.
        min_poses: Fewest pipeline poses for a cell's spread and bias to be
            judged (:data:`MIN_POSES`).

    Returns:
        DataFrame, one row per (cell, side) with, per axis, the spread ratio
        (model / pipeline), its 90 % interval from the pipeline's sample size
        and excess kurtosis (``pipe_kurt_<ax>``; :func:`spread_ci`), the bias
        difference, pass flags (None where fewer than
        ``min_poses`` poses), and the detection difference, pass flag and
        the pipeline rate's 95 % Wilson interval (``pipe_det_lo/hi``).
    """
    rows = []
    for _, c in cells.iterrows():
        row = {k: c[k] for k in ("cell", "side", "split", "lens", "range_in", "light", "dot_sigma_in",
                                 "mask_sigma_in", "n_images", "n_detected")}
        row["pipe_det_rate"] = c["pipe_det_rate"]
        row["model_p_det"] = c[f"{label}_p_det"]
        row["det_diff"] = c[f"{label}_p_det"] - c["pipe_det_rate"]
        row["det_pass"] = det_pass(row["det_diff"])
        # 95 % Wilson interval of the pipeline's rate: how far sampling alone moves it.
        row["pipe_det_lo"], row["pipe_det_hi"] = wilson_interval(c["n_detected"], c["n_images"])
        judged = c["n_detected"] >= min_poses
        for ax in AXES:
            sd_p, sd_m = c[f"pipe_sd_{ax}_in"], c[f"{label}_sd_{ax}_in"]
            ratio = sd_m / sd_p if judged and sd_p > 0 else np.nan
            kurt = c.get(f"pipe_kurt_{ax}")  # None: a cell table without the column
            lo, hi = spread_ci(sd_p, int(c["n_detected"]), kurtosis=kurt) if judged else (np.nan, np.nan)
            row[f"pipe_sd_{ax}_in"] = sd_p
            row[f"pipe_kurt_{ax}"] = kurt if kurt is not None else np.nan
            row[f"model_sd_{ax}_in"] = sd_m
            row[f"spread_ratio_{ax}"] = ratio
            # Interval of model / true pipeline spread, from the pipeline's sample.
            row[f"spread_ratio_{ax}_lo"] = sd_m / hi if judged else np.nan
            row[f"spread_ratio_{ax}_hi"] = sd_m / lo if judged else np.nan
            row[f"spread_pass_{ax}"] = spread_pass(ratio) if judged else None
            db = c[f"{label}_bias_{ax}_in"] - c[f"pipe_bias_{ax}_in"]
            row[f"bias_diff_{ax}_in"] = db if judged else np.nan
            row[f"bias_pass_{ax}"] = bias_pass(db) if judged else None
        rows.append(row)
    return pd.DataFrame(rows)


def acceptance_summary(acc) -> dict[str, tuple[int, int]]:
    """``{criterion: (passed, judged)}`` over the rows of an acceptance table."""
    out = {"detection": (int(acc["det_pass"].sum()), len(acc))}
    for ax in AXES:
        for kind in ("spread", "bias"):
            col = acc[f"{kind}_pass_{ax}"].dropna()
            out[f"{kind} {ax}"] = (int(sum(bool(v) for v in col)), len(col))
    return out


def exact_model_misses(images, params, reps: int = 200, seed: int = 0,
                       min_poses: int = MIN_POSES) -> dict[str, float]:
    """How many held-out checks a pipeline that *is* the model would fail, from sampling alone.

    A parametric bootstrap: ``reps`` times, each held-out image's detection is
    drawn from the model's probability and each detected image's error from
    the model's distribution (both IPPE branches, the outlier mixture), on the
    poses the pipeline actually detected; the draws are judged against the
    model's own predictions by the acceptance criteria (:func:`acceptance_table`).

    Args:
        images: The per-image table (the held-out rows are used).
        params: The model's parameters.
        reps: Bootstrap replicates.
        seed: Seed of the draws.
        min_poses: As :func:`acceptance_table`.

    Returns:
        ``{criterion: mean number of failed checks}`` (the criteria of
        :func:`acceptance_summary`), plus ``"P(no miss)"``, the fraction of
        replicates in which no check of any criterion failed, and ``"reps"``.
    """
    is_held = images["split"].to_numpy() == "held_out"
    held = images[is_held].reset_index(drop=True)
    # The whole table, as add_predictions batches it (its compiled shape is
    # reused), then the held-out rows.
    mo = image_moments(params, batch_from_table(images))

    def rows(x):
        return np.asarray(x, float)[is_held]

    p_det, mean, alt, sigma = rows(mo.p_detect), rows(mo.mean), rows(mo.mean_alt), rows(mo.sigma)
    p_alt, p_out, scale = rows(mo.p_alt), rows(mo.p_outlier), float(params.outlier_scale)
    pred_sd, mix_mean = rows(mo.predictive_sigma(params.outlier_scale)), rows(mo.mixture_mean())
    det = held["detected"].to_numpy(bool)
    # Per cell: its images, the detected ones judged, and the model's spread over them
    # (fixed: the draws do not change which poses the pipeline detected).
    cells = []
    for idx in held.groupby(["cell", "side"], sort=False).indices.values():
        dk = idx[det[idx]]
        cells.append((idx, dk, model_cell_spread(pred_sd[dk], mix_mean[dk]) if len(dk) >= min_poses else None))
    rng = np.random.default_rng(seed)
    fails = {k: 0.0 for k in ("detection", *(f"{c} {ax}" for ax in AXES for c in ("spread", "bias")))}
    clean = 0
    for _ in range(int(reps)):
        d_sim = rng.random(len(held)) < p_det
        branch = rng.random(len(held)) < p_alt
        out = rng.random(len(held)) < p_out
        err = (np.where(branch[:, None], alt, mean)
               + sigma * np.where(out, scale, 1.0)[:, None] * rng.standard_normal(mean.shape))
        clean += _replicate_misses(cells, d_sim, err, p_det, mix_mean, fails) == 0
    out = {k: v / reps for k, v in fails.items()}
    out["P(no miss)"] = clean / reps
    out["reps"] = float(reps)
    return out


def _replicate_misses(cells: list, d_sim: np.ndarray, err: np.ndarray, p_det: np.ndarray, mix_mean: np.ndarray,
                      fails: dict[str, float]) -> int:
    """Judge one bootstrap replicate against the model's predictions; count its failed checks into ``fails``.

    Args:
        cells: Per cell ``(images, detected images, model spread or None)``.
        d_sim: The replicate's detections (n,) bool.
        err: Its errors (n, 3) [m].
        p_det: The model's detection probabilities (n,).
        mix_mean: The model's mean errors over both IPPE branches (n, 3) [m].
        fails: Failed checks per criterion, added to.

    Returns:
        The replicate's number of failed checks.
    """
    miss = 0
    for idx, dk, model_sd in cells:
        if not det_pass(d_sim[idx].mean() - p_det[idx].mean()):
            fails["detection"] += 1
            miss += 1
        if model_sd is None:
            continue
        sample = err[dk]
        ratio = model_sd / sample.std(axis=0, ddof=1)
        bias_in = (mix_mean[dk].mean(axis=0) - sample.mean(axis=0)) / C.INCH
        for j, ax in enumerate(AXES):
            if not spread_pass(ratio[j]):
                fails[f"spread {ax}"] += 1
                miss += 1
            if not bias_pass(bias_in[j]):
                fails[f"bias {ax}"] += 1
                miss += 1
    return miss


def outlier_onset_table(images, params, z_limit: float = OUTLIER_Z,
                        bins: Sequence[float] = OUTLIER_EXPOSURE_BINS):
    """How often the pipeline's errors are outliers, against the model, by exposure and camera side.

    The blooming outliers of the model (``dot_saturated_outlier_prob``, from
    ``dot_outlier_exposure`` on) are fitted to few fit images near their
    onset; this table shows, over all detected images, where the renders'
    outliers actually start. An image is an outlier when its error, less
    the model's mean over both IPPE branches and divided by the model's std
    without outliers (``Moments.mixture_sigma``), passes ``z_limit`` on any
    axis. The model's rate is the probability of the same event under its
    own mixture, the three axes taken as independent.

    Args:
        images: Rendered-image rows (``likelihood.REQUIRED_COLUMNS`` and
            ``side``), any split.
        params: The model to compare (the calibrated one).
        z_limit: The outlier threshold on the standardised error.
        bins: Bin edges of the brightest dot's model exposure
            (``sensing.exposure_terms(...).peak``, linear).

    Returns:
        DataFrame, one row per side and non-empty bin: ``side``,
        ``exposure_lo``/``exposure_hi``, ``n`` (detected images),
        ``pipe_rate`` with its 95 % Wilson interval ``pipe_lo``/``pipe_hi``,
        ``model_rate``, and ``model_p_outlier`` (the mean mixture weight).

    Raises:
        ValueError: For a non-positive ``z_limit`` or fewer than two bin edges.
    """
    if not (math.isfinite(z_limit) and z_limit > 0.0):
        raise ValueError(f"z_limit must be a positive number, got {z_limit!r}")
    edges = np.asarray(bins, float)
    if edges.ndim != 1 or len(edges) < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"bins must be at least two increasing edges, got {bins!r}")
    columns = ["side", "exposure_lo", "exposure_hi", "n", "pipe_rate", "pipe_lo", "pipe_hi", "model_rate",
               "model_p_outlier"]
    det_mask = images["detected"].to_numpy().astype(bool)
    if not det_mask.any():
        return pd.DataFrame(columns=columns)
    peak, out, model_rate, pi = _outlier_events(images, params, z_limit, det_mask)
    sides = images["side"].to_numpy()[det_mask] if "side" in images.columns else np.full(len(pi), "-")
    k = np.digitize(peak, edges[1:-1])
    rows = []
    for side in sorted(set(sides)):
        for b in range(len(edges) - 1):
            m = (sides == side) & (k == b)
            n = int(m.sum())
            if n == 0:
                continue
            hits = int(out[m].sum())
            lo, hi = wilson_interval(hits, n)
            rows.append({"side": side, "exposure_lo": edges[b], "exposure_hi": edges[b + 1], "n": n,
                         "pipe_rate": hits / n, "pipe_lo": lo, "pipe_hi": hi,
                         "model_rate": float(model_rate[m].mean()), "model_p_outlier": float(pi[m].mean())})
    return pd.DataFrame(rows, columns=columns)


def _outlier_events(images, params, z_limit: float, det_mask: np.ndarray):
    """Per detected image: brightest-dot exposure, outlier or not, the model's outlier rate and weight.

    Returns:
        ``(peak, out, model_rate, pi)`` over the rows of ``det_mask``: the
        brightest dot's model exposure (linear), whether the pipeline's
        standardised error passes ``z_limit`` on any axis, the model's
        probability of that event, and its outlier mixture weight.
    """
    # The whole table, as add_predictions batches it: the jitted pose solves
    # and moments are then reused at that shape instead of compiled again for
    # the detected subset; the undetected rows are dropped after.
    batch = batch_from_table(images)
    mo = image_moments(params, batch)
    peak = jax.vmap(lambda p, u, v, i: N.exposure_terms(params, p, u, v, i).peak)(
        batch.p, batch.u, batch.v, batch.intensity)
    peak = np.exp(np.asarray(peak, float))[det_mask]
    err = np.asarray(batch.err, float)[det_mask]
    sd = np.asarray(mo.mixture_sigma(), float)[det_mask]
    z = (err - np.asarray(mo.mixture_mean(), float)[det_mask]) / sd
    out = np.max(np.abs(z), axis=1) > z_limit
    # The model's chance of the same event: per axis a normal of std s (in
    # units of the regular std) passes z_limit with probability 2 Phi(-z/s).
    sigma = np.asarray(mo.sigma, float)[det_mask]
    branch = np.maximum(sd**2 - sigma**2, 0.0)
    s_out = np.sqrt(params.outlier_scale**2 * sigma**2 + branch) / sd
    p_reg = 1.0 - (1.0 - 2.0 * stats.norm.sf(z_limit)) ** 3
    p_big = 1.0 - np.prod(1.0 - 2.0 * stats.norm.sf(z_limit / s_out), axis=1)
    pi = np.asarray(mo.p_outlier, float)[det_mask]
    return peak, out, (1.0 - pi) * p_reg + pi * p_big, pi
