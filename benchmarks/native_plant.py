#!/usr/bin/env python
"""Episodes per second of the C-engine plant against its reference loop and the MJX plant.

The three grasp plants run the SAME paper-baseline episodes (``EpisodeConfig()``
defaults, seed ``--seed``, point 0, episode ``e`` at install row ``e % 102``):

* ``loop``: :func:`asal_batch.plants.native.run_grasp_native_loop`, the Python loop
  over ``mj_step`` that the C-engine plant was before issue 19;
* ``native``: :func:`asal_batch.plants.native.run_grasp_native`, the plant that
  ``--backend mujoco`` runs now (rollouts on every core);
* ``mjx``: the runner's jitted, sharded MJX grasp (``batch_functions()["grasp_mjx"]``).

Per batch size (``--sizes``): the episodes are sampled, approached and given their
physics fields once (the phases every plant shares, timed once, ``shared_s``); each
plant makes one untimed call (compile), then ``--repeats`` rounds time one call of
each plant, interleaved (loop, native, mjx, loop, ...) so that load from other jobs
falls on all alike. Only the grasp plant is timed. Reported: each plant's
episodes/s (median over the rounds), the native/loop speed-up (median of the
rounds' ratios) against the issue's 3x, MJX/native, and whether the plants agree:
the outcome tables (``asal_batch.runner.outcome_frame``) of native and loop, and of
MJX and native, compared column by column. Writes JSON (``--out``).

    python benchmarks/native_plant.py                  # 128 and 512 episodes, ~4 min on 2 cores
    python benchmarks/native_plant.py --sizes 128 --repeats 3
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path

N_INSTALL_ROWS = 102
#: Issue 19's acceptance: the C-engine plant at least this much faster than the loop.
TARGET_SPEEDUP = 3.0
PLANTS = ("loop", "native", "mjx")
CAPTURE_COLS = [f"capture_err_{a}_{s}_in" for s in "lr" for a in "xyz"]


def _machine() -> dict:
    """What the numbers were measured on, and what else was running."""
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").exists() else ""
    import asal_batch
    import jax

    out = {"cpu": cpu, "cores": asal_batch.host_device_count(), "jax_devices": len(jax.local_devices()),
           "python": platform.python_version(), "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                       check=True).stdout.strip()
        out["dirty"] = bool(subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True,
                                           check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        out["commit"] = None
    return out


def _load() -> dict:
    """Load average and the busiest other processes now."""
    la = os.getloadavg() if hasattr(os, "getloadavg") else (None,) * 3
    try:
        ps = subprocess.run(["ps", "-eo", "pid,pcpu,args", "--sort=-pcpu"], capture_output=True, text=True,
                            check=True).stdout.splitlines()[1:]
    except (OSError, subprocess.CalledProcessError):
        ps = []
    me = str(os.getpid())
    busy = [" ".join(line.split()[1:])[:120] for line in ps if line.split()[0] != me][:4]
    return {"loadavg": la, "busiest_other_processes": busy}


def compare_frames(a, b) -> dict:
    """How far two outcome tables of the same episodes are apart.

    Returns:
        ``same_failure`` (share of episodes with the same ``failure``),
        ``same_success``, ``max_abs_diff`` of every float column that differs
        (NaN-aware), ``max_capture_err_diff_in``, and ``identical`` (every column equal).
    """
    import numpy as np

    same = a.failure.values == b.failure.values
    diffs = {}
    for c in a.columns:
        x, y = a[c].values, b[c].values
        if x.dtype.kind == "f":
            both = np.isfinite(x) & np.isfinite(y)
            d = float(np.max(np.abs(x[both] - y[both]), initial=0.0))
            if d > 0 or not (np.isfinite(x) == np.isfinite(y)).all():
                diffs[c] = d
    cap = np.abs(a[CAPTURE_COLS].values - b[CAPTURE_COLS].values)
    return {"episodes": len(a), "same_failure": round(float(same.mean()), 6),
            "same_success": round(float((a.success.values == b.success.values).mean()), 6),
            "max_capture_err_diff_in": float(np.nanmax(cap)) if np.isfinite(cap).any() else 0.0,
            "max_abs_diff": diffs, "identical": bool(a.equals(b))}


def bench_size(runner, cfg, n: int, repeats: int, seed: int) -> dict:
    """Time the three plants on the same ``n`` episodes (see the module docstring)."""
    import jax
    import numpy as np

    from asal_batch.plants import batch_model as bm
    from asal_batch.plants import native as NV
    from asal_batch.runner import NOISE_SENSOR, batch_functions, outcome_frame, to_devices

    fns, knobs = batch_functions(), cfg.knobs()
    geometry = cfg.capture_geometry()
    eps = np.arange(n, dtype=np.int32)
    installs = (eps % N_INSTALL_ROWS).astype(np.int32)
    t = time.perf_counter()
    params = fns["sample"](runner.table, knobs, seed, 0, installs, eps)
    ap = NOISE_SENSOR.approach(runner, cfg, params, seed, 0)
    fields = bm.episode_fields(runner.table_np, installs, np.asarray(params.groove_offset),
                               np.asarray(params.ee_roll_stiffness))
    jfields = jax.block_until_ready(to_devices(fields))
    jax.block_until_ready((params, ap))
    first_shared = time.perf_counter() - t

    plants = {
        "loop": lambda: NV.run_grasp_native_loop(knobs, runner.table, params, ap, fields, geometry=geometry),
        "native": lambda: NV.run_grasp_native(knobs, runner.table, params, ap, fields, geometry=geometry),
        "mjx": lambda: fns["grasp_mjx"](runner.table, knobs, params, ap, jfields),
    }
    first, times, frames = {}, {k: [] for k in plants}, {}
    for name, run in plants.items():
        t = time.perf_counter()
        gs = jax.block_until_ready(run())
        first[name] = time.perf_counter() - t
        frames[name] = outcome_frame(runner.table_np, params, ap, gs, seed, 0)
        print(f"  {n} episodes, {name}: first call {first[name]:.1f} s", flush=True)
    cache_before = NV.controller_cache_sizes()
    for r in range(repeats):
        for name, run in plants.items():
            t = time.perf_counter()
            gs = jax.block_until_ready(run())
            times[name].append(time.perf_counter() - t)
            again = outcome_frame(runner.table_np, params, ap, gs, seed, 0)
            if not again.equals(frames[name]):
                raise RuntimeError(f"{name}: a repeat of the same episodes gave another table")
        print(f"  {n} episodes, round {r + 1}: " + ", ".join(f"{k} {times[k][-1]:.3f} s" for k in plants),
              flush=True)
    # The shared phases once more, warm (sampling, approach, fields, outcome table), for
    # the end-to-end rates.
    t = time.perf_counter()
    p2 = fns["sample"](runner.table, knobs, seed, 0, installs, eps)
    a2 = NOISE_SENSOR.approach(runner, cfg, p2, seed, 0)
    f2 = bm.episode_fields(runner.table_np, installs, np.asarray(p2.groove_offset), np.asarray(p2.ee_roll_stiffness))
    jax.block_until_ready((p2, a2, to_devices(f2)))
    outcome_frame(runner.table_np, params, ap, gs, seed, 0)
    shared = time.perf_counter() - t
    med = {k: float(np.median(v)) for k, v in times.items()}
    ratios = [lo / na for lo, na in zip(times["loop"], times["native"])]
    out = {
        "episodes": n, "first_call_s": first, "first_shared_s": first_shared, "times_s": times,
        "median_s": med, "episodes_per_s": {k: n / v for k, v in med.items()},
        "native_over_loop": float(np.median(ratios)), "native_over_loop_rounds": ratios,
        "meets_target": bool(np.median(ratios) >= TARGET_SPEEDUP),
        "mjx_over_native": med["native"] / med["mjx"],
        "shared_phases_s": shared,
        "end_to_end_episodes_per_s": {k: n / (shared + v) for k, v in med.items()},
        "controller_recompiled": NV.controller_cache_sizes() != cache_before,
        "native_vs_loop": compare_frames(frames["native"], frames["loop"]),
        "mjx_vs_native": compare_frames(frames["mjx"], frames["native"]),
    }
    return out


def main(argv=None) -> int:
    """Run the benchmark (see the module docstring); 0 when every size meets the target."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 512], help="episodes per call (default 128 512)")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds per size (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/native_plant.json"))
    args = p.parse_args(argv)
    import asal_batch  # noqa: F401  (sets MUJOCO_GL and the host devices before JAX loads)
    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import Runner
    from asal_batch.truss.script import load_plan

    start = _dt.datetime.now().isoformat(timespec="seconds")
    load_start = _load()
    runner, cfg = Runner(load_plan()), EpisodeConfig()
    result = {"date": start, "machine": _machine(), "seed": args.seed, "repeats": args.repeats,
              "target_speedup": TARGET_SPEEDUP, "load_start": load_start, "sizes": {}}
    t0 = time.perf_counter()
    for n in args.sizes:
        r = bench_size(runner, cfg, n, args.repeats, args.seed)
        result["sizes"][str(n)] = r
        eps = r["episodes_per_s"]
        nl, mj = r["native_vs_loop"], r["mjx_vs_native"]
        print(f"{n} episodes: loop {eps['loop']:.0f}, native {eps['native']:.0f}, MJX {eps['mjx']:.0f} episodes/s "
              f"(grasp plant only); native/loop {r['native_over_loop']:.2f}x (target {TARGET_SPEEDUP:.0f}x: "
              f"{'met' if r['meets_target'] else 'NOT met'}), MJX/native {r['mjx_over_native']:.2f}; "
              f"native vs loop: same failure {100 * nl['same_failure']:.1f} %, identical tables {nl['identical']}; "
              f"MJX vs native: same failure {100 * mj['same_failure']:.1f} %, max capture-error difference "
              f"{mj['max_capture_err_diff_in']:.4f} in; controller recompiled: {r['controller_recompiled']}",
              flush=True)
    result["wall_s"] = time.perf_counter() - t0
    result["load_end"] = _load()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"load average {load_start['loadavg']} at the start, {result['load_end']['loadavg']} at the end; "
          f"wrote {args.out}")
    return 0 if all(r["meets_target"] for r in result["sizes"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
