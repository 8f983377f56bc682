#!/usr/bin/env python
"""Where a batch's time goes: sampling, approach and search, physics fields, grasp, outcome table.

Times each phase of :meth:`asal_batch.runner.Runner.run_batch` separately (each
blocked until its result is ready) on paper-baseline episodes (installs cycling
rows 0..101, seed 0), for the MJX plant at ``--batch`` and the C-engine plant at
``--native``: one untimed call per shape first (compile), then the mean of
``--repeats`` calls on new episodes. The batch is split across this process's
devices (``XLA_FLAGS`` as the package sets it). Also reports how many grasp
slots each scenario's episodes ran before they were done. Writes JSON (``--out``).

    python benchmarks/phases.py                       # batch 1024, native 128, ~3 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

PHASES = ("sample", "approach", "fields", "grasp", "outcome")


def _phases(runner, cfg, start: int, n: int, backend: str) -> dict:
    import jax
    import numpy as np

    from asal_batch.plants import batch_model as bm
    from asal_batch.plants import native as NV
    from asal_batch.runner import NOISE_SENSOR, batch_functions, outcome_frame, to_devices

    fns, knobs = batch_functions(), cfg.knobs()
    eps = np.arange(start, start + n, dtype=np.int32)
    installs = (eps % 102).astype(np.int32)
    out, t = {}, time.perf_counter()

    def lap(name, value):
        nonlocal t
        jax.block_until_ready(value)
        now = time.perf_counter()
        out[name] = now - t
        t = now
        return value

    params = lap("sample", fns["sample"](runner.table, knobs, 0, 0, installs, eps))
    ap = lap("approach", NOISE_SENSOR.approach(runner, cfg, params, 0, 0))
    fields = bm.episode_fields(runner.table_np, installs, np.asarray(params.groove_offset),
                               np.asarray(params.ee_roll_stiffness))
    jf = lap("fields", to_devices(fields))
    if backend == "mjx":
        g = lap("grasp", fns["grasp_mjx"](runner.table, knobs, params, ap, jf))
    else:
        g = lap("grasp", NV.run_grasp_native(knobs, runner.table, params, ap, fields,
                                            geometry=cfg.capture_geometry()))
    lap("outcome", outcome_frame(runner.table_np, params, ap, g, 0, 0))
    out["slots"] = _slot_use(runner, installs, np.asarray(g.slot))
    return out


def _slot_use(runner, installs, slots) -> dict:
    """Grasp slots each scenario's episodes ran before they were done (the rest of the
    ``GRASP_SLOTS`` are physics a shorter loop could skip), and the share of all
    (episode, slot) pairs that ran for a done episode."""
    import numpy as np

    from asal_batch.episode import SCENARIO_NAMES
    from asal_batch.guidance import procedure as P

    scen = runner.table_np.scenario[installs]
    per = {SCENARIO_NAMES[s]: float(slots[scen == s].mean()) for s in np.unique(scen)}
    return {"mean_slots_run": per, "max_slots_run": int(slots.max()), "slots": P.GRASP_SLOTS,
            "done_share": float(1 - slots.sum() / (P.GRASP_SLOTS * len(slots)))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1024, help="MJX batch size (default 1024)")
    p.add_argument("--native", type=int, default=128, help="C-engine batch size (default 128)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--skip-native", action="store_true", help="MJX only")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/phases.json"))
    args = p.parse_args(argv)
    import asal_batch  # noqa: F401  (sets MUJOCO_GL before MuJoCo loads)
    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import Runner, device_count
    from asal_batch.truss.script import load_plan

    runner, cfg = Runner(load_plan()), EpisodeConfig()
    result = {}
    for backend, n in (("mjx", args.batch), ("mujoco", args.native))[:1 if args.skip_native else 2]:
        first = _phases(runner, cfg, 0, n, backend)
        runs = [_phases(runner, cfg, (r + 1) * n, n, backend) for r in range(args.repeats)]
        mean = {k: sum(r[k] for r in runs) / len(runs) for k in PHASES}
        total = sum(mean.values())
        result[backend] = {"batch": n, "first_call_s": first, "mean_s": mean, "total_s": total,
                           "episodes_per_s": n / total, "slots": [r["slots"] for r in runs],
                           "devices": device_count()}
        shares = ", ".join(f"{k} {mean[k]:.2f} s ({100 * mean[k] / total:.0f} %)" for k in PHASES)
        print(f"{backend} batch {n} on {device_count()} device(s): {total:.2f} s a batch, "
              f"{n / total:.1f} episodes/s: {shares}; slots run: {runs[-1]['slots']}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
