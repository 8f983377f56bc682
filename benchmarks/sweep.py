#!/usr/bin/env python
"""A sweep compiles once, and runs as fast per episode as a single study point.

The configuration is traced by the runner's jitted functions
(:func:`asal_batch.runner.batch_functions`: ``sample``, ``approach``, ``grasp_mjx``), so
every point of a sweep should reuse the executables of the first batch. This
benchmark checks it on a Latin-hypercube sweep of ``--points`` points (default 20)
over ``robot_bias_sigma`` (the arm's absolute positioning error, 0.004..0.008 m
about the 0.00635 m default), expanded from a study file by
:func:`asal_batch.study.config.load_study` exactly as ``asal-batch run`` expands
it, ``--episodes`` episodes per point (default 2,000: installs 1-100 x 20),
batches of ``--batch-size`` (default 500, so every batch has the same shape and
none is padded).

(a) Compiles. Counted two ways, per phase (warm-up, sweep, single point):

* the jit cache size of each of the three batch functions (``_cache_size()``):
  one entry per compiled batch shape; the check is that the warm-up batch adds
  exactly one to each and the rest of the run adds none;
* ``jax.monitoring`` events ``/jax/core/compile/backend_compile_duration`` (every
  XLA compile, the small eager ops included), with their seconds.

(b) Throughput. After one warm-up batch (compile + run, not timed), the sweep runs
each point's episodes through :meth:`asal_batch.runner.Runner.run_batch` in
fixed-size batches, as :func:`asal_batch.runner.run_episodes` does for
``asal-batch run``. The single-point run is the same total number of episodes
(``--single-episodes``, default points x episodes) at the base configuration,
point 0, with continuing episode indices. The two are interleaved chunk by chunk
(a sweep point, then as many single-point episodes) so that load from other work
on the machine falls on both alike. Reported: episodes/s of each, their ratio
(sweep / single) and whether it is within ``--tolerance`` (default 20 %). Batches
in which an operator abort made the runner re-run the batch (``attempts > 1``) are
counted for each, since they cost a second pass.

Usage (see benchmarks/README.md)::

    python benchmarks/sweep.py                                        # 20 x 2000 + 40,000 single
    python benchmarks/sweep.py --points 3 --episodes 200 --batch-size 100   # quick try

Exit code 1 when the compile check fails (or, with ``--strict``, when the ratio is
outside the tolerance).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import tempfile
import time
from pathlib import Path

from throughput import log, machine_info  # benchmarks/throughput.py, beside this file

FACTOR = "robot_bias_sigma"
FACTOR_RANGE = (0.004, 0.008)  # m: about the default 0.00635 m (0.25 in), paper §1.2 names the error
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
BATCH_FUNCTIONS = ("sample", "approach", "grasp_mjx")


def parse_args(argv=None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    p = argparse.ArgumentParser(description="Check that a sweep compiles once and matches single-point throughput.")
    p.add_argument("--points", type=int, default=20, help="sweep points (default 20)")
    p.add_argument("--episodes", type=int, default=2000, help="episodes per point (default 2000)")
    p.add_argument("--batch-size", type=int, default=500, help="episodes per jitted batch (default 500)")
    p.add_argument("--single-episodes", type=int, default=None,
                   help="episodes of the single-point run (default: points x episodes, the sweep's total)")
    p.add_argument("--installs", type=int, default=100,
                   help="installs 1..N share each point's episodes (default 100; episodes must be a multiple)")
    p.add_argument("--seed", type=int, default=0, help="study seed (default 0)")
    p.add_argument("--tolerance", type=float, default=0.2, help="allowed |1 - ratio| (default 0.2)")
    p.add_argument("--strict", action="store_true", help="exit 1 when the ratio is outside the tolerance")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/sweep.json"),
                   help="JSON output (default benchmarks/results/sweep.json)")
    a = p.parse_args(argv)
    if a.points < 2:
        p.error("--points must be >= 2 (a sweep)")
    if a.batch_size < 1 or a.episodes < 1:
        p.error("--episodes and --batch-size must be >= 1")
    if not 1 <= a.installs <= 102 or a.episodes % a.installs:
        p.error("--installs must be 1..102 and divide --episodes")
    if a.single_episodes is None:
        a.single_episodes = a.points * a.episodes
    if a.single_episodes < a.points:
        p.error("--single-episodes must be at least --points (one chunk per sweep point)")
    return a


def sweep_study(path: Path, args) -> Path:
    """Write the study file of the sweep (an lhs over ``robot_bias_sigma``)."""
    per_install = args.episodes // args.installs
    text = f"""# benchmarks/sweep.py: {args.points}-point lhs over {FACTOR}
[study]
name = "bench_sweep"
seed = {args.seed}
episodes = {per_install}
installs = "1-{args.installs}"
batch_size = {args.batch_size}

[sweep]
method = "lhs"
points = {args.points}

[sweep.factors]
{FACTOR} = {{ low = {FACTOR_RANGE[0]}, high = {FACTOR_RANGE[1]} }}
"""
    path.write_text(text)
    return path


def main(argv=None) -> int:
    """Run the benchmark; returns the exit code."""
    args = parse_args(argv)
    t_start = time.perf_counter()
    import jax
    import numpy as np

    from asal_batch.runner import Runner, batch_functions
    from asal_batch.study.config import load_study
    from asal_batch.study.sweep import point_configs

    events: list[tuple[str, float]] = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: events.append((event, secs)) if event == COMPILE_EVENT else None)

    machine = machine_info(jax)
    log(f"{machine['cpu_model']}, {machine['cores_available']} cores, jax {machine['jax']}, "
        f"load average {Path('/proc/loadavg').read_text().split()[:3]}")
    with tempfile.TemporaryDirectory() as tmp:
        study = load_study(sweep_study(Path(tmp) / "bench_sweep.toml", args))
    configs = point_configs(study)
    points = study.points()
    plan = study.plan()
    runner = Runner(plan)
    rows = np.array(study.install_numbers(plan), np.int32) - 1
    per_install = study.episodes
    log(f"{len(points)} points x {args.episodes} episodes ({len(rows)} installs x {per_install}), "
        f"batch {args.batch_size}; single point: {args.single_episodes} episodes")

    fns = batch_functions()

    def cache_sizes() -> dict[str, int]:
        return {name: int(fns[name]._cache_size()) for name in BATCH_FUNCTIONS}

    def run(cfg, point: int, first: int, n: int) -> tuple[float, int, int]:
        """Episodes first..first+n-1 of a point in fixed batches: (seconds, batches, re-run batches)."""
        # (install, episode) order as run_episodes; a chunk of another length cycles through it.
        inst = np.resize(np.repeat(rows, per_install), n)
        eps = np.arange(first, first + n, dtype=np.int32)
        t0, batches, reruns = time.perf_counter(), 0, 0
        for start in range(0, n, args.batch_size):
            sl = slice(start, min(start + args.batch_size, n))
            k = sl.stop - sl.start
            bi = np.pad(inst[sl], (0, args.batch_size - k), mode="edge")
            be = np.pad(eps[sl], (0, args.batch_size - k), mode="edge")
            df = runner.run_batch(cfg, bi, be, study.seed, point, "mjx")
            batches += 1
            reruns += int((df.attempts > 1).any())
        return time.perf_counter() - t0, batches, reruns

    phases = {}

    def phase(name: str, before_sizes: dict, before_events: int, seconds: float, **extra) -> None:
        after = cache_sizes()
        new = events[before_events:]
        phases[name] = {"jit_cache_added": {k: after[k] - before_sizes[k] for k in after},
                        "backend_compiles": len(new), "backend_compile_s": float(sum(s for _, s in new)),
                        "seconds": seconds, **extra}

    base = study.config
    sizes0, ev0 = cache_sizes(), len(events)
    log("warm-up: one batch of the base configuration (compile + run) ...")
    t0 = time.perf_counter()
    run(base, 0, 10**8, args.batch_size)  # episode indices apart from every timed one
    phase("warm_up", sizes0, ev0, time.perf_counter() - t0)
    log(f"warm-up {phases['warm_up']['seconds']:.1f} s, jit cache added {phases['warm_up']['jit_cache_added']}")

    chunks = [args.single_episodes // len(points) + (1 if i < args.single_episodes % len(points) else 0)
              for i in range(len(points))]
    sweep_s = single_s = 0.0
    sweep_b = sweep_r = single_b = single_r = 0
    per_point = []
    sweep_events: list[tuple[str, float]] = []
    single_events: list[tuple[str, float]] = []
    single_added = {k: 0 for k in BATCH_FUNCTIONS}
    sweep_added = {k: 0 for k in BATCH_FUNCTIONS}
    first_single = 0
    for i, (cfg, chunk) in enumerate(zip(configs, chunks)):
        sz, ev = cache_sizes(), len(events)
        dt, b, r = run(cfg, i, 0, args.episodes)
        after = cache_sizes()
        sweep_added = {k: sweep_added[k] + after[k] - sz[k] for k in after}
        sweep_events += events[ev:]
        sweep_s, sweep_b, sweep_r = sweep_s + dt, sweep_b + b, sweep_r + r
        sz, ev = cache_sizes(), len(events)
        dt1, b1, r1 = run(base, 0, first_single, chunk)
        after = cache_sizes()
        single_added = {k: single_added[k] + after[k] - sz[k] for k in after}
        single_events += events[ev:]
        first_single += chunk
        single_s, single_b, single_r = single_s + dt1, single_b + b1, single_r + r1
        per_point.append({"point": i, FACTOR: points[i][FACTOR], "sweep_s": dt, "sweep_episodes_per_s": args.episodes / dt,
                          "sweep_rerun_batches": r, "single_episodes": chunk, "single_s": dt1,
                          "single_rerun_batches": r1})
        log(f"point {i + 1}/{len(points)} ({FACTOR} = {points[i][FACTOR]:.5f} m): {dt:.1f} s "
            f"({args.episodes / dt:.0f} ep/s, {r} re-run batches); single {chunk} episodes {dt1:.1f} s "
            f"({chunk / dt1:.0f} ep/s)")
    phases["sweep"] = {"jit_cache_added": sweep_added, "backend_compiles": len(sweep_events),
                       "backend_compile_s": float(sum(s for _, s in sweep_events)), "seconds": sweep_s,
                       "batches": sweep_b, "rerun_batches": sweep_r}
    phases["single"] = {"jit_cache_added": single_added, "backend_compiles": len(single_events),
                        "backend_compile_s": float(sum(s for _, s in single_events)), "seconds": single_s,
                        "batches": single_b, "rerun_batches": single_r}

    total_sweep = len(points) * args.episodes
    sweep_rate = total_sweep / sweep_s
    single_rate = args.single_episodes / single_s
    ratio = sweep_rate / single_rate
    within = abs(1.0 - ratio) <= args.tolerance
    final = cache_sizes()
    compiled_once = (all(v == 1 for v in phases["warm_up"]["jit_cache_added"].values())
                     and not any(phases["sweep"]["jit_cache_added"].values())
                     and not any(phases["single"]["jit_cache_added"].values()))
    total_s = time.perf_counter() - t_start

    fmt_added = ", ".join(f"{k} +{v}" for k, v in phases["warm_up"]["jit_cache_added"].items())
    lines = [
        (f"## Sweep vs single point: {len(points)}-point lhs over {FACTOR} "
        f"[{FACTOR_RANGE[0]}, {FACTOR_RANGE[1]}] m, {args.episodes} episodes a point"),
        "",
        (f"Machine: {machine['cpu_model']}; {machine['cores_available']} cores; {machine['memory_gib']} GiB; "
        f"jax {machine['jax']}, mujoco-mjx {machine['mujoco_mjx']}, backend {machine['jax_backend']}"),
        f"Installs 1-{len(rows)} x {per_install} episodes a point, batch {args.batch_size}, seed {study.seed}.",
        "",
        "| run | episodes | batches | re-run batches | seconds | episodes/s | jit cache added | XLA compiles |",
        "|---|---:|---:|---:|---:|---:|---|---:|",
        (f"| warm-up (base config) | {args.batch_size} | 1 | - | {phases['warm_up']['seconds']:.1f} | - | "
        f"{fmt_added} | {phases['warm_up']['backend_compiles']} |"),
        (f"| sweep ({len(points)} points) | {total_sweep} | {sweep_b} | {sweep_r} | {sweep_s:.1f} | "
        f"{sweep_rate:.1f} | {sum(sweep_added.values())} | {phases['sweep']['backend_compiles']} |"),
        (f"| single point | {args.single_episodes} | {single_b} | {single_r} | {single_s:.1f} | "
        f"{single_rate:.1f} | {sum(single_added.values())} | {phases['single']['backend_compiles']} |"),
        "",
        (f"Compiles once: {'yes' if compiled_once else 'NO'} (jit cache sizes at the end: "
        f"{', '.join(f'{k} {v}' for k, v in final.items())})."),
        (f"Throughput ratio sweep / single = {ratio:.3f}: "
        f"{'within' if within else 'NOT within'} {100 * args.tolerance:.0f} %."),
        f"Total wall time {total_s:.0f} s.",
    ]
    text = "\n".join(lines)
    print(text)
    result = {
        "created": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).as_posix(), *(argv if argv is not None else sys.argv[1:])]),
        "machine": machine,
        "load_average_end": Path("/proc/loadavg").read_text().split()[:3],
        "settings": {"points": len(points), "episodes_per_point": args.episodes, "batch_size": args.batch_size,
                     "installs": f"1-{len(rows)}", "episodes_per_install": per_install, "seed": study.seed,
                     "factor": FACTOR, "range": FACTOR_RANGE, "method": "lhs",
                     "single_episodes": args.single_episodes, "tolerance": args.tolerance},
        "phases": phases,
        "jit_cache_final": final,
        "compiled_once": compiled_once,
        "sweep_episodes_per_s": sweep_rate,
        "single_episodes_per_s": single_rate,
        "ratio": ratio,
        "within_tolerance": within,
        "per_point": per_point,
        "total_s": total_s,
        "markdown": text,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    log(f"wrote {args.out}")
    if not compiled_once:
        return 1
    return 1 if args.strict and not within else 0


if __name__ == "__main__":
    sys.exit(main())
