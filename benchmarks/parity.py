#!/usr/bin/env python
"""Outcome parity of the MJX plant and the C engine's on identical episodes.

The C engine is the reference for the contact capture: at every finger close it
runs the contact model (:mod:`asal_batch.plants.capture`) at the offset the pair
closes at; the MJX plant reads the same physics from its capture-zone table
(:mod:`asal_batch.plants.capture_table`). Both run the SAME episodes (seed,
installs, draws): ``--episodes`` per install over all 102 installs, at the paper's
laboratory and at a setting where captures are decided near the zone's edge (the
narrowest vee groove under a 3x hand-eye calibration error). Prints and writes
(``--out``, JSON) the share of episodes with the same outcome, the disagreements,
and the largest capture-error difference.

    python benchmarks/parity.py                 # 408 episodes per setting, ~4 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

#: Settings compared: the paper's laboratory, and one where captures are close calls.
SETTINGS = {
    "paper_baseline": {},
    "narrow_groove_large_error": {"vee_groove_width_in": 0.22, "camera_mount_sigma": 3e-3},
}
CAPTURE_COLS = [f"capture_err_{a}_{s}_in" for s in "lr" for a in "xyz"]


def compare(runner, cfg, episodes: int, seed: int) -> dict:
    """Run both plants on the same episodes; their agreement."""
    from asal_batch.runner import run_episodes

    out, frames = {}, {}
    for backend in ("mjx", "mujoco"):
        t = time.perf_counter()
        frames[backend] = run_episodes(runner.plan, cfg, range(1, 103), episodes, seed=seed, backend=backend,
                                       batch_size=102 * episodes, runner=runner)
        out[f"{backend}_s"] = round(time.perf_counter() - t, 1)
    a, b = frames["mjx"], frames["mujoco"]
    same = a.failure.values == b.failure.values
    diff = np.abs(a[CAPTURE_COLS].values - b[CAPTURE_COLS].values)
    out.update({
        "episodes": len(a), "same_outcome": int(same.sum()), "agreement": round(float(same.mean()), 4),
        "mjx_success": round(float(a.success.mean()), 4), "mujoco_success": round(float(b.success.mean()), 4),
        "limit_state_sign_matches_success": bool(((a.limit_state >= 0) == a.success).all()
                                                 and ((b.limit_state >= 0) == b.success).all()),
        "max_capture_err_diff_in": round(float(np.nanmax(diff)), 5),
        "disagreements": [{"install": int(r.install), "episode": int(r.episode), "mjx": r.failure,
                           "mujoco": b.failure.iloc[i]} for i, r in enumerate(a.itertuples()) if not same[i]],
    })
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4, help="episodes per install (default 4: 408 per setting)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/parity.json")
    args = p.parse_args(argv)
    import asal_batch  # noqa: F401  (sets MUJOCO_GL before MuJoCo loads)
    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import Runner
    from asal_batch.truss.script import load_plan

    runner = Runner(load_plan())
    results = {"seed": args.seed, "episodes_per_install": args.episodes, "settings": {}}
    for name, changes in SETTINGS.items():
        r = compare(runner, EpisodeConfig(**changes), args.episodes, args.seed)
        results["settings"][name] = {"config": changes, **r}
        print(f"{name}: {r['same_outcome']}/{r['episodes']} same outcome ({100 * r['agreement']:.2f} %), "
              f"success MJX {100 * r['mjx_success']:.2f} % / C {100 * r['mujoco_success']:.2f} %, "
              f"max capture-error difference {r['max_capture_err_diff_in']:.4f} in, "
              f"limit_state sign = success: {r['limit_state_sign_matches_success']}; "
              f"MJX {r['mjx_s']} s, C {r['mujoco_s']} s", flush=True)
        for d in r["disagreements"]:
            print(f"    install {d['install']} episode {d['episode']}: MJX {d['mjx']}, C engine {d['mujoco']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
