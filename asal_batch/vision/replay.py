"""``asal-batch replay``: one episode of a study again, with its camera images.

An episode is fixed by (seed, point, episode index), so any row of a study's table
can be run again on its own: with the rendered ``vision`` sensor (the controller
acts on the OpenCV pipeline's estimates) or with the batch runs' statistical
``noise`` sensor (the row is the batch row; the images along the same approach are
still rendered and processed, to show what the cameras would have seen). Either
way the output directory gets one PNG per approach image pair with the detected
dots and the estimated pose drawn on them, an animated GIF, and the episode's row.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

import jax
import numpy as np

from asal_batch.study.config import load_study, resolve_plan
from asal_batch.study.sweep import point_configs

SENSOR_CHOICES = ("vision", "noise")


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``asal-batch replay``."""
    p.add_argument("study", metavar="STUDY.toml", help="the study file whose episode to replay")
    p.add_argument("--episode", metavar="K", type=int, required=True,
                   help="episode index within the point (the table's 'episode' column)")
    p.add_argument("--point", metavar="P", type=int, default=0, help="study point of a sweep (default 0)")
    p.add_argument("--sensor", choices=SENSOR_CHOICES, default="vision",
                   help="vision: rendered images through the OpenCV pipeline drive the controller; "
                        "noise: the statistical model does, as in the batch runs (default vision)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output directory (default results/<study>/replay/point<P>_episode<K>_<sensor>)")
    p.add_argument("--shadows", action="store_true", help="render the lights' shadows (slower)")


def run_replay(args: argparse.Namespace) -> int:
    """Run ``asal-batch replay``; user errors raise ValueError (one line from the CLI)."""
    study = load_study(args.study)
    points = study.points()
    if not 0 <= args.point < len(points):
        raise ValueError(f"--point {args.point} is out of range: the study has {len(points)} point(s), "
                         f"0..{len(points) - 1}")
    cfg = point_configs(study)[args.point]
    plan = resolve_plan(study.script, cfg.gravity_scale)
    installs = study.install_numbers(plan)
    n_point = len(installs) * study.episodes
    if not 0 <= args.episode < n_point:
        raise ValueError(f"--episode {args.episode} is out of range: a point of this study has {n_point} "
                         f"episodes ({len(installs)} installs x {study.episodes}), 0..{n_point - 1}")
    install = installs[args.episode // study.episodes]
    out = args.out or os.path.join("results", study.name, "replay",
                                   f"point{args.point}_episode{args.episode}_{args.sensor}")
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r} is a file, not a directory")
    os.makedirs(out, exist_ok=True)

    # MJX prints "Failed to import warp" on stdout; stdout is for the result.
    with contextlib.redirect_stdout(sys.stderr):
        from asal_batch.runner import Runner
        from asal_batch.vision.episodes import write_replay
        from asal_batch.vision.sensor import VisionSensor, vision_approach

    runner = Runner(plan)
    rows, eps = np.array([install - 1], np.int32), np.array([args.episode], np.int32)
    print(f"{study.name}: replaying point {args.point} episode {args.episode} (install {install}) with the "
          f"{args.sensor} sensor -> {out}", file=sys.stderr)
    records: dict = {}
    if args.sensor == "vision":
        df = runner.run_batch(cfg, rows, eps, study.seed, args.point, "mujoco",
                              sensor=VisionSensor(shadows=args.shadows, records=records))
    else:
        df = runner.run_batch(cfg, rows, eps, study.seed, args.point, study.backend)
        # The images along the same approach, the statistical model deciding as it did.
        params = runner.sample(cfg, rows, eps, study.seed, args.point)
        p1 = jax.tree.map(lambda x: x[0], params)
        recs = records.setdefault(args.episode, [])
        for k in range(int(df["attempts"].iloc[0])):
            pk = p1 if k == 0 else p1._replace(key=jax.random.fold_in(p1.key, 1000 + k))
            n0 = len(recs)
            vision_approach(runner, cfg, pk, (study.seed, args.point, args.episode, k), shadows=args.shadows,
                            records=recs, decide_with="noise")
            for r in recs[n0:]:
                r.attempt = k
    df["sensor"] = args.sensor
    paths = write_replay(records.get(args.episode, []), out)
    row_path = os.path.join(out, "episode.csv")
    df.to_csv(row_path, index=False)
    r = df.iloc[0]
    print(f"install {int(r.install)} ({r.scenario}), episode {int(r.episode)}: "
          f"{'installed' if r.success else 'FAILED: ' + r.failure}; attempts {int(r.attempts)}, "
          f"images {int(r.images)}, robot time {r.robot_time_s:.1f} s")
    print(f"wrote {len(paths)} image files ({os.path.join(out, 'episode.gif')}) and {row_path}")
    return 0
