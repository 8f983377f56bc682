"""Studies of episodes with the rendered ``vision`` sensor, the matched comparison, replay output.

:func:`run_vision_episodes` runs installs with :class:`asal_batch.vision.sensor.VisionSensor`
and returns the same outcome table as :func:`asal_batch.runner.run_episodes`;
:func:`matched_comparison` runs the same installations with both sensors and
reports whether their success rates agree; :func:`write_replay` draws an
episode's recorded camera images (``asal-batch replay``).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import tqdm

from asal_batch import constants as C
from asal_batch.episode import EpisodeConfig
from asal_batch.runner import Runner, run_episodes
from asal_batch.study.summary import wilson_interval
from asal_batch.tables import markdown_table
from asal_batch.truss.script import Scenario, load_plan
from asal_batch.vision import pipeline as PL
from asal_batch.vision.sensor import VISION_GRASP_BATCH, VisionSensor

IN = C.INCH


def run_vision_episodes(plan, cfg, installs, episodes_per_install: int, seed: int = 0, point: int = 0,
                        backend: str = "mujoco", shadows: bool = False, runner=None, progress=None,
                        records=None, batch_size: int | None = None) -> pd.DataFrame:
    """Episodes with the rendered ``vision`` sensor, as :func:`asal_batch.runner.run_episodes`.

    Same episode numbering, draws and outcome columns as the batch runs, so row
    ``k`` of both tables is the same installation seen by two sensors.

    Args:
        plan: The assembly plan.
        cfg: Study-point configuration.
        installs: Install numbers (1-based).
        episodes_per_install: Episodes per install.
        seed: Study seed.
        point: Study point.
        backend: Grasp plant, ``"mujoco"`` (C engine, default) or ``"mjx"``.
        shadows: Render shadows (slower).
        runner: Reuse a Runner.
        progress: Optional callable ``progress(n_done, n_total)`` per episode.
        records: Optional dict episode -> list of
            :class:`~asal_batch.vision.sensor.ImageRecord` (replay).
        batch_size: Episodes per batch (default
            :data:`asal_batch.vision.sensor.VISION_GRASP_BATCH`, the padded grasp size).

    Returns:
        The outcome table with an added ``sensor`` column (``"vision"``).
    """
    runner = runner or Runner(plan)
    batch_size = batch_size or VISION_GRASP_BATCH
    rows = np.array([n - 1 for n in installs], np.int32)
    inst = np.repeat(rows, episodes_per_install)
    eps = np.arange(len(inst), dtype=np.int32)
    done = [0]

    def tick():
        done[0] += 1
        if progress is not None:
            progress(done[0], len(inst))

    sensor = VisionSensor(shadows=shadows, progress=tick, records=records)
    frames = []
    for start in range(0, len(inst), batch_size):
        sl = slice(start, start + batch_size)
        frames.append(runner.run_batch(cfg, inst[sl], eps[sl], seed, point, backend, sensor=sensor))
    out = pd.concat(frames, ignore_index=True)
    out["sensor"] = "vision"
    return out


# ----------------------------------------------------------------------------- replay output
def write_replay(records: list, out_dir: str | os.PathLike, fps: float = 2.0) -> list[str]:
    """Write an episode's camera images with the detected dots and pose drawn on them.

    Args:
        records: The episode's :class:`~asal_batch.vision.sensor.ImageRecord` list.
        out_dir: Directory (created).
        fps: Frame rate of the animated GIF.

    Returns:
        Paths written (one PNG per tick with both cameras side by side, and ``episode.gif``).
    """
    import cv2  # OpenCV and PIL only where images are drawn and written
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    by_tick: dict[tuple[int, int], dict] = {}
    for r in records:
        by_tick.setdefault((r.attempt, r.tick), {})[r.side] = r
    paths, frames = [], []
    for a, t in sorted(by_tick):
        tiles = []
        for side in "lr":
            r = by_tick[(a, t)].get(side)
            if r is None:
                continue
            img = PL.annotate(r.image, r.result)
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
            label = f"attempt {a + 1} tick {t} cam {side} range {r.range_in:.2f} in light {r.intensity:.2f}: {r.result.status}"
            if r.result.ok:
                err = (r.result.position - r.truth_cam) / IN
                label += f" err [{err[0]:+.3f} {err[1]:+.3f} {err[2]:+.3f}] in"
            cv2.putText(img, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
            tiles.append(img)
        both = np.concatenate(tiles, axis=1) if len(tiles) > 1 else tiles[0]
        path = out / f"attempt{a + 1}_tick_{t:02d}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(both, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
        paths.append(str(path))
        frames.append(Image.fromarray(both))
    if frames:
        gif = out / "episode.gif"
        frames[0].save(gif, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
        paths.append(str(gif))
    return paths


# ----------------------------------------------------------------------------- matched comparison
#: Installs per scenario and episodes per install of the matched comparison. choice:
#: 13 installs x 4 episodes x 4 scenarios = 208 installations (the issue asks >= 200).
MATCHED_INSTALLS_PER_SCENARIO = 13
MATCHED_EPISODES = 4


def matched_installs(plan, per_scenario: int) -> list[int]:
    """Install numbers spread over the script, ``per_scenario`` of each scenario."""
    out = []
    for sc in Scenario:
        nums = [ins.number for ins in plan.installs if ins.scenario == sc]
        if not nums:
            continue
        idx = np.unique(np.linspace(0, len(nums) - 1, min(per_scenario, len(nums))).round().astype(int))
        out += [nums[i] for i in idx]
    return sorted(out)


def _agreement_rows(both: pd.DataFrame) -> pd.DataFrame:
    """Success with 95 % Wilson intervals per sensor, overall and per scenario, and agreement."""
    rows = []
    groups = [("all", both)] + [(sc, g) for sc, g in both.groupby("scenario")]
    for name, g in groups:
        row = {"scenario": name}
        rates = {}
        for sensor, h in g.groupby("sensor"):
            k, n = int(h.success.sum()), len(h)
            lo, hi = wilson_interval(k, n)
            rates[sensor] = (k / n, lo, hi)
            row.update({f"{sensor}_n": n, f"{sensor}_success": k / n, f"{sensor}_lo": lo, f"{sensor}_hi": hi})
        if len(rates) == 2:
            (a, alo, ahi), (b, blo, bhi) = rates["noise"], rates["vision"]
            row["agree"] = bool(blo - 1e-12 <= a <= bhi + 1e-12 and alo - 1e-12 <= b <= ahi + 1e-12)
        rows.append(row)
    return pd.DataFrame(rows)


def matched_comparison(out_dir, quick: bool = False, seed: int = 0, cfg=None, plan=None,
                       progress: bool = True) -> str:
    """The same installations with the rendered vision sensor and the statistical one.

    Both sensors run the same episodes (same draws from seed, point 0 and the
    episode index; the same controller; the C-engine grasp plant), so differences
    come from the sensors alone. Writes ``matched_episodes.csv`` (one row per
    episode and sensor), ``matched.csv`` / ``matched.md`` (success with 95 % Wilson
    intervals per scenario, failure causes, agreement) and ``matched_performance.md``
    in ``out_dir``.

    Args:
        out_dir: Report directory.
        quick: One install per scenario, one episode (a smoke run).
        seed: Study seed.
        cfg: Configuration (the paper's laboratory by default).
        plan: Assembly plan (the packaged one by default).
        progress: Show a progress bar on stderr.

    Returns:
        The Markdown section of the report.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = cfg or EpisodeConfig()
    plan = plan or load_plan(gravity_scale=cfg.gravity_scale)
    per, eps = (1, 1) if quick else (MATCHED_INSTALLS_PER_SCENARIO, MATCHED_EPISODES)
    installs = matched_installs(plan, per)
    runner = Runner(plan)
    n = len(installs) * eps
    bar = tqdm.tqdm(total=n, desc="matched: vision", unit="ep", file=sys.stderr, disable=not progress or None)
    records: dict = {}
    t0 = time.perf_counter()
    dv = run_vision_episodes(plan, cfg, installs, eps, seed=seed, runner=runner, records=records,
                             progress=lambda k, total: bar.update(k - bar.n))
    t_vision = time.perf_counter() - t0
    bar.close()
    n_images = sum(len(v) for v in records.values())
    records.clear()
    t0 = time.perf_counter()
    # Batches of the rendered path's grasp size: both sensors share the plant's compile.
    dn = run_episodes(plan, cfg, installs, eps, seed=seed, backend="mujoco", batch_size=VISION_GRASP_BATCH,
                      runner=runner)
    t_noise = time.perf_counter() - t0
    dn["sensor"] = "noise"
    both = pd.concat([dn, dv], ignore_index=True)
    both.to_csv(out / "matched_episodes.csv", index=False)
    agree = _agreement_rows(both)
    agree.to_csv(out / "matched.csv", index=False)
    causes = both.groupby(["sensor", "failure"]).size().unstack(0, fill_value=0)
    same = (dn.success.values == dv.success.values).mean()
    err_cols = [f"capture_err_{a}_{s}_in" for a in "xyz" for s in "lr"]
    diff = (dv[err_cols].values - dn[err_cols].values)
    lines = ["## Matched comparison: rendered vision sensor against the statistical model", "",
             f"{len(installs)} installs ({', '.join(map(str, installs))}) x {eps} episodes = {n} installations "
             f"per sensor, seed {seed}, the paper's laboratory configuration"
             + (" (quick: a smoke run, too small to compare rates)" if quick else "") + ".",
             "Same draws, same controller, same C-engine grasp plant; only the camera sensor differs.", "",
             "| scenario | noise success | 95 % CI | vision success | 95 % CI | agree |", "|---|---|---|---|---|---|"]
    for _, r in agree.iterrows():
        lines.append(f"| {r.scenario} | {r.noise_success:.3f} ({int(r.noise_n)}) | [{r.noise_lo:.3f}, {r.noise_hi:.3f}] "
                     f"| {r.vision_success:.3f} ({int(r.vision_n)}) | [{r.vision_lo:.3f}, {r.vision_hi:.3f}] "
                     f"| {'yes' if r.get('agree', False) else 'NO'} |")
    lines += ["", "Agree: each sensor's success rate lies inside the other's 95 % Wilson interval.", "",
              "Failure causes (episodes):", "", markdown_table(causes.reset_index()), "",
              "Operator interventions and robot time per installation (mean):", "",
              markdown_table(both.groupby("sensor")[["interventions_confirm", "interventions_manual_id",
                                                "interventions_assist", "interventions_abort", "images",
                                                "robot_time_s"]].mean().round(3).reset_index()), "",
              f"Same outcome in {100 * same:.1f} % of the {n} installation pairs. Capture error, vision minus noise, "
              f"per axis: mean |difference| X {np.nanmean(np.abs(diff[:, :2])):.3f}, "
              f"Y {np.nanmean(np.abs(diff[:, 2:4])):.3f}, Z {np.nanmean(np.abs(diff[:, 4:])):.3f} in.", ""]
    k_v, k_n = int(dv.success.sum()), int(dn.success.sum())
    lo_v, hi_v = wilson_interval(k_v, n)
    lines += [f"Images: {n_images} rendered and processed in {t_vision:.1f} s: {n_images / max(t_vision, 1e-9):.2f} "
              f"images/s, {60 * n / max(t_vision, 1e-9):.1f} episodes/min with the vision sensor "
              f"(the statistical sensor: {n} episodes in {t_noise:.1f} s on the same C-engine plant). "
              f"Vision success {k_v}/{n} [{lo_v:.3f}, {hi_v:.3f}]; noise {k_n}/{n}.", ""]
    text = "\n".join(lines)
    (out / "matched.md").write_text(text + "\n", encoding="utf-8")
    return text
