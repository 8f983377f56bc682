"""Calibration of the statistical camera model on rendered images: Adam on the likelihood.

Fitting: Adam (optax) on the mean NLL per image
(:mod:`asal_batch.vision.validation.likelihood`), over the parameters the
data identify (:func:`asal_batch.vision.validation.parameters.identifiable_parameters`;
the others stay at their start values), each in its free coordinate
(:data:`asal_batch.vision.validation.parameters.TRANSFORMS`).

Spread stage (dot-level model, tables with cells): the likelihood's Gaussian
core with a 5x tail is only an approximation of the rendered centroid errors,
and under it the maximum-likelihood noise terms need not reproduce each
cell's error spread, which is what the batch runs' tolerance margins depend
on. A second Adam stage therefore refines the noise and outlier parameters
(:data:`~asal_batch.vision.validation.parameters.SPREAD_PARAMETERS`) on
``NLL + w * L_spread`` with ``L_spread`` the mean over cells ``c`` and axes
``k`` of ``(log sd_ck(theta) - log sd_ck(pipeline))^2``
(:func:`~asal_batch.vision.validation.likelihood.spread_loss`;
``sd_ck(theta)`` as the validation report computes it) and ``w`` =
:data:`SPREAD_WEIGHT`, chosen by cross-validation over the fit ranges
(:func:`cross_validate_spread_weight`). The NLL term keeps the stage on
parameters the images make likely; the held-out cells stay the check.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pandas as pd

from asal_batch import sensing as N
from asal_batch.vision.validation.criteria import SPREAD_TOLERANCE
from asal_batch.vision.validation.likelihood import (
    SPREAD_GROUP_COLUMNS,
    SPREAD_MIN_IMAGES,
    ImageBatch,
    SpreadGroups,
    batch_from_table,
    image_moments,
    log_spread_ratios,
    negative_log_likelihood,
    nll_of_moments,
    spread_groups,
    spread_loss,
    spread_of_moments,
    uses_outliers,
)
from asal_batch.vision.validation.parameters import (
    DOT_FIT_LIMIT_START_PX,
    DOT_PARAMETERS,
    DOT_TAIL_PARAMETERS,
    SHAPE_PARAMETERS,
    SPREAD_PARAMETERS,
    TARGET_LEVEL_PARAMETERS,
    TRANSFORMS,
    from_free,
    identifiable_parameters,
    start_params,
    to_free,
)

#: Weight of the spread term in the second stage of a dot-level calibration
#: (objective: mean NLL per image + weight *
#: :func:`~asal_batch.vision.validation.likelihood.spread_loss`). choice:
#: 1000, by leave-one-fit-range-out cross-validation on the shipped rendered
#: grid (:func:`cross_validate_spread_weight` on its fit part, 6048 images at
#: 12, 9 and 5.75 in, rendered with the fitted take and the 2 px centroid
#: window): the left-out range's mean squared log spread ratio was 0.0159
#: with the likelihood alone, 0.0047 at 10, 0.0037 at 30, 0.0036 at 100,
#: 0.0038 at 300 and 0.0030 at 1000 (group-axes within 20 %: 177, 187, 191,
#: 191, 189, 191 of 195). Why a second stage at all: the renders' centroid
#: errors are not sensor noise but deterministic, pose-dependent rendering
#: errors (on perfect targets, re-exposing each render 4 times gives the
#: CCD's shot and read noise 6-31 % of the estimate's variance per axis and
#: side, 12 mm lens at 7.5 in, with the fitted take, the 2 px window and
#: supersample 2), so their distribution is not the Gaussian core plus 5x
#: tail the likelihood assumes, and the maximum-likelihood noise terms miss
#: the per-cell spreads by up to 49 % on the perfect targets. The stage
#: matches the sample spreads a cell shows: where a rare tail is mostly
#: absent from a cell's sample (a 5 % tail in 30 poses), it trades that tail
#: for the typical spread.
SPREAD_WEIGHT = 1000.0


@dataclasses.dataclass
class CalibrationResult:
    """Outcome of :func:`fit`.

    Attributes:
        params: The fitted parameter set (a new :class:`NoiseModelParams`).
        start: The parameter set the fit started from (after :data:`~asal_batch.vision.validation.parameters.FIT_START`).
        names: Names of the fitted parameters.
        nll_start: Mean NLL per image at the start.
        nll_end: Mean NLL per image at the end.
        history: Mean NLL per Adam step (steps,).
        n_images: Images in the fit.
        n_detected: Of which with a pose of the own target.
        reasons: Why each parameter was fitted or kept (from
            :func:`identifiable_parameters`, when it chose).
        nll_ml: Mean NLL per image at the end of the maximum-likelihood
            stage (``nll_end`` when no spread stage ran).
        spread_start: Spread loss (:func:`spread_loss`) at the start; NaN
            without spread groups.
        spread_ml: Spread loss after the maximum-likelihood stage.
        spread_end: Spread loss at the end.
        spread_weight: Weight of the spread term in the last stage (0: none ran).
        spread_names: Parameters the spread stage refined.
    """

    params: N.NoiseModelParams
    start: N.NoiseModelParams
    names: tuple[str, ...]
    nll_start: float
    nll_end: float
    history: np.ndarray
    n_images: int
    n_detected: int
    reasons: dict[str, str] = dataclasses.field(default_factory=dict)
    nll_ml: float = float("nan")
    spread_start: float = float("nan")
    spread_ml: float = float("nan")
    spread_end: float = float("nan")
    spread_weight: float = 0.0
    spread_names: tuple[str, ...] = ()



def fit(batch: ImageBatch, start: N.NoiseModelParams | None = None, names: Sequence[str] = (),
        steps: int = 1500, learning_rate: float = 0.05, use_shape: bool = True,
        spread: SpreadGroups | None = None, spread_weight: float = 0.0) -> CalibrationResult:
    """Fit parameters by maximum likelihood (Adam on the mean NLL), optionally with the spread term.

    Args:
        batch: The images (:func:`batch_from_table`).
        start: Parameters to start from (defaults if None); the unfitted
            ones stay at these values.
        names: Parameters to fit (keys of :data:`TRANSFORMS`).
        steps: Adam steps.
        learning_rate: Peak learning rate (cosine decay to a tenth).
        use_shape: Include the fabrication shape terms.
        spread: Groups of the spread term (:func:`spread_groups`); None: no
            spread term (and NaN spread losses in the result).
        spread_weight: The objective is ``NLL + spread_weight *
            spread_loss`` (0: maximum likelihood).

    Returns:
        The :class:`CalibrationResult`.

    Raises:
        ValueError: For a parameter that cannot be fitted.
    """
    start = N.NoiseModelParams() if start is None else start
    names = tuple(names)
    for nm in names:
        if nm not in TRANSFORMS:
            raise ValueError(f"cannot fit {nm!r}; fittable: {sorted(TRANSFORMS)}")
    start = start_params(start, names)
    mixture = bool({"outlier_prob", "dot_saturated_outlier_prob"} & set(names)) or uses_outliers(start)
    n_img = int(batch.p.shape[0])
    n_det = int(np.sum(np.asarray(batch.detected)))
    if not names:
        nll = float(negative_log_likelihood(start, batch, use_shape, mixture))
        sp = float(spread_loss(start, batch, spread, use_shape)) if spread is not None else float("nan")
        return CalibrationResult(start, start, names, nll, nll, np.zeros(0), n_img, n_det, nll_ml=nll,
                                 spread_start=sp, spread_ml=sp, spread_end=sp)
    with_spread = spread is not None and float(spread_weight) > 0.0
    terms, loss = _objective(batch, start.to_dict(), names, use_shape, mixture, spread, spread_weight,
                             with_spread)
    x0 = jnp.asarray([to_free(nm, float(getattr(start, nm))) for nm in names], jnp.float32)
    x, hist = _adam(loss, x0, steps, learning_rate)
    fitted = {nm: float(from_free(nm, x[i])) for i, nm in enumerate(names)}
    params = start.replace(**fitted)
    evaluate = jax.jit(terms)
    (nll0, sp0), (nll1, sp1) = [tuple(float(t) for t in evaluate(v)) for v in (x0, x)]
    return CalibrationResult(params, start, names, nll0, nll1, np.asarray(hist), n_img, n_det,
                             nll_ml=nll0 if with_spread else nll1, spread_start=sp0,
                             spread_ml=sp0 if with_spread else sp1, spread_end=sp1,
                             spread_weight=float(spread_weight) if with_spread else 0.0,
                             spread_names=names if with_spread else ())


def _objective(batch: ImageBatch, fixed: dict, names: tuple[str, ...], use_shape: bool, mixture: bool,
               spread: SpreadGroups | None, spread_weight: float, with_spread: bool):
    """The fit's functions of the free coordinates ``x`` of ``names`` (the other parameters ``fixed``).

    Returns:
        ``(terms, loss)``: ``terms(x) -> (nll, spread loss)`` (NaN without
        ``spread``) and the objective ``loss(x)``, the NLL plus, with the
        spread stage, ``spread_weight`` times the spread loss.
    """

    def build(x):
        vals = {k: jnp.asarray(v, jnp.float32) for k, v in fixed.items()}
        for i, nm in enumerate(names):
            vals[nm] = from_free(nm, x[i])
        return N.NoiseModelParams(**vals)

    def terms(x):
        p = build(x)
        mo = image_moments(p, batch, use_shape)
        nll = nll_of_moments(p, mo, batch, mixture)
        sp = spread_of_moments(p, mo, spread) if spread is not None else jnp.full((), jnp.nan)
        return nll, sp

    def loss(x):
        if not with_spread:
            return negative_log_likelihood(build(x), batch, use_shape, mixture)
        nll, sp = terms(x)
        return nll + spread_weight * sp

    return terms, loss


def _adam(loss, x0: jnp.ndarray, steps: int, learning_rate: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Adam on ``loss`` from ``x0``, the learning rate's cosine decay to a tenth, in one jitted scan.

    Returns:
        ``(x, history)``: the end point and the loss at each step.
    """
    sched = optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=0.1)
    opt = optax.adam(sched)

    @jax.jit
    def run(x):
        def step(carry, _):
            x, st = carry
            val, g = jax.value_and_grad(loss)(x)
            g = jnp.where(jnp.isfinite(g), g, 0.0)  # a stray inf in one step must not poison Adam
            upd, st = opt.update(g, st, x)
            return (optax.apply_updates(x, upd), st), val

        (x, _), hist = jax.lax.scan(step, (x, opt.init(x)), None, length=steps)
        return x, hist

    return run(x0)


def calibrate(table, out_json: str | os.PathLike | None = None, start: N.NoiseModelParams | None = None,
              names: Sequence[str] | None = None, steps: int = 1500,
              learning_rate: float = 0.05, use_shape: bool = True, dot_model: bool = False,
              batch: ImageBatch | None = None, spread_weight: float | None = None) -> CalibrationResult:
    """Calibrate the statistical camera model on a table of rendered-image results.

    Args:
        table: DataFrame, one row per image (:data:`REQUIRED_COLUMNS`).
        out_json: Write the fitted parameters here with
            :meth:`NoiseModelParams.save_json` (loadable by
            :meth:`NoiseModelParams.load_json`, i.e. by a study's
            ``noise_params`` file); nothing is written if None.
        start: Parameters to start from (defaults if None).
        names: Parameters to fit; None lets :func:`identifiable_parameters`
            choose from the table.
        steps: Adam steps.
        learning_rate: Peak learning rate.
        use_shape: Fit the model with the fabrication shape terms (for
            batch runs that pass ``fab_shape``). False fits the model as
            batch runs without them use it: the shape-only parameters
            (:data:`SHAPE_PARAMETERS`) are dropped and the pixel-noise terms
            absorb what fabrication does to the estimate.
        dot_model: Fit the dot-level model (``dot_model`` = 1 in the result:
            the planar pose of the fabricated dots with centroid noise): its
            parameters (:data:`DOT_PARAMETERS`) replace the target-level ones
            (:data:`TARGET_LEVEL_PARAMETERS`), with the outlier probability
            (:data:`DOT_TAIL_PARAMETERS`); the rejection limit starts at
            the pipeline's 1.5 px, and the exposure is the housing lamps'
            lighting of each dot (``exposure_model`` = 1).
        batch: ``batch_from_table(table)`` if already built (it solves every
            image's planar pose; two fits of one table can share it).
        spread_weight: Weight of the spread stage (dot-level model only):
            after the maximum-likelihood fit, the parameters of
            :data:`SPREAD_PARAMETERS` that were fitted are refined on ``NLL +
            spread_weight * spread_loss`` over the table's cells
            (:data:`SPREAD_GROUP_COLUMNS`; skipped for a table without them).
            None: :data:`SPREAD_WEIGHT` for the dot-level model; 0: maximum
            likelihood only.

    Returns:
        The :class:`CalibrationResult` (``params`` is the new parameter set).

    Raises:
        ValueError: For a negative ``spread_weight``.
    """
    if spread_weight is not None and float(spread_weight) < 0.0:
        raise ValueError(f"spread_weight must be >= 0, got {spread_weight}")
    reasons: dict[str, str] = {}
    if names is None:
        names, reasons = identifiable_parameters(table)
    start = N.NoiseModelParams() if start is None else start
    reasons["dot_model"] = ("set: the dot-level model is calibrated" if dot_model
                            else "set: the target-level model is calibrated")
    if dot_model:
        start, names = _dot_level_setup(start, names, reasons)
    else:
        start, names = _target_level_setup(start, names, reasons)
    if not use_shape and not dot_model:
        names = [nm for nm in names if nm not in SHAPE_PARAMETERS]
        for nm in SHAPE_PARAMETERS:
            reasons[nm] = "kept: acts only through fab_shape (fit without it)"
    batch = batch_from_table(table) if batch is None else batch
    weight = (SPREAD_WEIGHT if dot_model else 0.0) if spread_weight is None else float(spread_weight)
    # The groups are also kept without a spread stage: the result reports the spread loss.
    groups = spread_groups(table, batch) if dot_model else None
    res = fit(batch, start, names, steps=steps, learning_rate=learning_rate, use_shape=use_shape, spread=groups)
    refine = [nm for nm in SPREAD_PARAMETERS if nm in res.names]
    if groups is not None and refine and weight > 0.0:
        res = refine_spread(res, batch, groups, weight, refine, steps=steps, learning_rate=learning_rate,
                            use_shape=use_shape)
    res.reasons = reasons
    if res.spread_weight > 0.0:
        for nm in res.spread_names:
            res.reasons[nm] = (res.reasons.get(nm, "fitted") + "; refined by the spread stage "
                               f"(weight {res.spread_weight:g})")
    if out_json is not None:
        res.params.save_json(out_json)
    return res


def _dot_level_setup(start: N.NoiseModelParams, names: Sequence[str],
                     reasons: dict[str, str]) -> tuple[N.NoiseModelParams, list[str]]:
    """Start and parameters of a dot-level fit (``reasons`` updated in place)."""
    # The dot-level model lights each dot with the housing lamps (the
    # bleeding of the closest pair, the dimmest dot's lighting).
    start = start.replace(dot_model=1.0, exposure_model=1.0, bleed_reach_law=1.0)
    reasons["exposure_model"] = "set: each dot lit by the housing lamps and the room light"
    reasons["bleed_reach_law"] = "set: the bleeding threshold follows the bloom's reach"
    # The reach law's blur margin takes the exponent's place: it is
    # identified by the same bled images spanning the image scales.
    why = reasons.get("exposure_bleed_size_exponent", "no bled images")
    if "exposure_bleed_size_exponent" in names:
        names = [nm for nm in names if nm != "exposure_bleed_size_exponent"] + ["bleed_blur_px"]
        reasons["bleed_blur_px"] = "fitted (the blur margin of the bloom-reach law): " + why
    else:
        reasons["bleed_blur_px"] = "kept: " + why
    reasons["exposure_bleed_size_exponent"] = "kept: not used by the bloom-reach law"
    reasons["beam_exponent"] = "kept: not used by the housing-light exposure"
    names = [nm for nm in names if nm != "beam_exponent"]
    if float(start.fab_fit_limit_px) >= 1e3:
        start = start.replace(fab_fit_limit_px=DOT_FIT_LIMIT_START_PX)
    names = [nm for nm in names if nm not in TARGET_LEVEL_PARAMETERS]
    for nm in TARGET_LEVEL_PARAMETERS:
        reasons[nm] = "kept: not used by the dot-level model"
    return start, names


def _target_level_setup(start: N.NoiseModelParams, names: Sequence[str],
                        reasons: dict[str, str]) -> tuple[N.NoiseModelParams, list[str]]:
    """Start and parameters of a target-level fit (``reasons`` updated in place)."""
    start = start.replace(dot_model=0.0)
    names = [nm for nm in names if nm not in DOT_PARAMETERS + DOT_TAIL_PARAMETERS]
    for nm in DOT_PARAMETERS:
        reasons[nm] = "kept: used by the dot-level model only"
    for nm in DOT_TAIL_PARAMETERS:
        reasons[nm] = "kept: not asked for (no heavy tail fitted)"
    return start, names


def refine_spread(res: CalibrationResult, batch: ImageBatch, groups: SpreadGroups, weight: float = SPREAD_WEIGHT,
                  names: Sequence[str] = SPREAD_PARAMETERS, steps: int = 1500, learning_rate: float = 0.05,
                  use_shape: bool = True) -> CalibrationResult:
    """The spread stage: refine a maximum-likelihood result on NLL + weight * spread loss.

    Args:
        res: The maximum-likelihood result (its ``params`` are the start).
        batch: Its images.
        groups: Their cells (:func:`spread_groups`).
        weight: Weight of the spread term.
        names: Parameters to refine.
        steps: Adam steps.
        learning_rate: Peak learning rate.
        use_shape: Include the fabrication shape terms.

    Returns:
        A result with the refined parameters; ``start``, ``names``,
        ``nll_start`` and ``spread_start`` are those of ``res`` (the whole
        calibration's), ``nll_ml`` and ``spread_ml`` its end values.
    """
    two = fit(batch, res.params, tuple(names), steps=steps, learning_rate=learning_rate, use_shape=use_shape,
              spread=groups, spread_weight=weight)
    return dataclasses.replace(
        two, start=res.start, names=res.names, nll_start=res.nll_start, nll_ml=res.nll_end,
        spread_start=res.spread_start, spread_ml=res.spread_end,
        history=np.concatenate([res.history, two.history]), reasons=dict(res.reasons))


def cross_validate_spread_weight(table, weights: Sequence[float], fold_column: str = "range_in",
                                 steps: int = 1500, learning_rate: float = 0.05, tolerance: float | None = None,
                                 start: N.NoiseModelParams | None = None, progress: bool = False):
    """Choose the spread stage's weight by leave-one-fold-out cross-validation.

    For each value of ``fold_column`` (by default each range of the fit
    part): the dot-level model is calibrated on the other values (the
    maximum-likelihood stage once, the spread stage once per weight) and the
    left-out part's spread loss is taken with the refined parameters.

    Args:
        table: The calibration table (the fit part of a validation grid).
        weights: Spread weights to try (0 is maximum likelihood alone).
        fold_column: Column whose values are the folds.
        steps: Adam steps of each stage.
        learning_rate: Peak learning rate.
        tolerance: A group-axis counts as matched when ``|sd_model /
            sd_pipeline - 1| <= tolerance``; None: the validation's
            criterion (:data:`asal_batch.vision.validation.criteria.SPREAD_TOLERANCE`).
        start: Parameters to start from (defaults if None).
        progress: Print a line per fold.

    Returns:
        DataFrame, one row per weight: ``weight``, ``cv_spread_loss`` (mean
        squared log spread ratio over the left-out groups and axes),
        ``matched`` and ``n`` (group-axes within ``tolerance``, of how many).

    Raises:
        ValueError: For fewer than two folds, a negative weight, or a table
            without spread groups.
    """
    if tolerance is None:
        tolerance = SPREAD_TOLERANCE
    weights = [float(w) for w in weights]
    if any(w < 0.0 for w in weights):
        raise ValueError(f"spread weights must be >= 0, got {weights}")
    folds = sorted(table[fold_column].unique())
    if len(folds) < 2:
        raise ValueError(f"need at least two values of {fold_column!r} to cross-validate, got {folds}")
    sq = {w: [] for w in weights}
    for fold in folds:
        train, test = table[table[fold_column] != fold], table[table[fold_column] == fold]
        b_train, b_test = batch_from_table(train), batch_from_table(test)
        g_train, g_test = spread_groups(train, b_train), spread_groups(test, b_test)
        if g_train is None or g_test is None:
            raise ValueError(f"fold {fold_column} = {fold}: no spread groups (columns {SPREAD_GROUP_COLUMNS}, "
                             f">= {SPREAD_MIN_IMAGES} poses)")
        ml = calibrate(train, start=start, steps=steps, learning_rate=learning_rate, dot_model=True,
                       batch=b_train, spread_weight=0.0)
        refine = [nm for nm in SPREAD_PARAMETERS if nm in ml.names]
        for w in weights:
            p = (refine_spread(ml, b_train, g_train, w, refine, steps=steps, learning_rate=learning_rate).params
                 if w > 0.0 and refine else ml.params)
            r = np.asarray(log_spread_ratios(p, image_moments(p, b_test), g_test))
            sq[w].append(r[np.asarray(g_test.use)].reshape(-1))
        if progress:
            print(f"cross-validation: fold {fold_column} = {fold} done", flush=True)
    rows = []
    for w in weights:
        r = np.concatenate(sq[w])
        rows.append({"weight": w, "cv_spread_loss": float(np.mean(r**2)),
                     "matched": int(np.sum(np.abs(np.exp(r) - 1.0) <= tolerance)), "n": int(r.size)})
    return pd.DataFrame(rows)
