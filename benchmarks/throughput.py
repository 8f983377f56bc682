#!/usr/bin/env python
"""Episodes per second of the MJX plant and of the native (MuJoCo C engine) plant.

Both plants run the SAME paper-baseline episodes: ``EpisodeConfig()`` defaults,
seed ``--seed``, point 0, and global episode index ``e`` always paired with
install row ``e % 102`` (the installs cycle through all rows 0..101). Every
measured call goes through the public API, :meth:`asal_batch.runner.Runner.run_batch`
(``backend="mjx"`` or ``"mujoco"``), so a timing is the whole batch: sampling,
approach and search, physics fields, grasp with physics and the outcome table.

MJX, per batch size ``B`` (``--batch-sizes``):

* first call on episodes ``0..B-1``: compile + run of that batch shape;
* ``--repeats`` further calls on new episodes ``B..2B-1``, ``2B..3B-1``, ...:
  run only. ``run s`` is their mean, ``compile s`` is ``first call - run s``.

Native: a first call on episodes ``0..N-1`` (``N = --native-episodes``), then
``--native-repeats`` calls on episodes ``N..2N-1``, ... whose mean gives the
native episodes/s. The C engine has no compile, but the JAX parts of its path
(sampling, approach, controller) are jitted per batch shape, so the first call is
kept out of the rate the same way as for MJX.

The outcomes of the episodes both plants ran are compared (failure agreement and
the largest capture-error difference) to show that the rates are for the same work.

The time for 10,000 paper-baseline episodes (compile excluded; target <= 60 s on
a 2-core machine) is computed from the fastest batch size's rate, both as
``10000 / rate`` and as ``run_episodes`` would do it (``ceil(10000 / B)`` padded
batches of ``run s`` each); ``--full`` also runs it for real with
:func:`asal_batch.runner.run_episodes` (102 installs x 99 episodes = 10,098).

Usage (see benchmarks/README.md)::

    python benchmarks/throughput.py                       # default, ~6-10 min on 2 cores
    python benchmarks/throughput.py --batch-sizes 256 --repeats 1 --native-episodes 32   # quick
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

N_INSTALL_ROWS = 102
TARGET_EPISODES = 10_000
TARGET_SECONDS = 60.0
CAPTURE_COLS = [f"capture_err_{a}_{s}_in" for s in "lr" for a in "xyz"]
KEEP_COLS = ["episode", "install", "failure", *CAPTURE_COLS]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description="Measure episodes/s of the MJX and native plants on the same paper-baseline episodes.")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 1024, 4096, 8192],
                   help="MJX batch sizes (default: 256 1024 4096 8192). Lower them if a size takes too long.")
    p.add_argument("--repeats", type=int, default=2,
                   help="MJX run-only calls per batch size after the first (compile) call (default 2)")
    p.add_argument("--native-episodes", type=int, default=256,
                   help="episodes per native-plant call (default 256)")
    p.add_argument("--native-repeats", type=int, default=1,
                   help="native calls after the first one, averaged for the native rate (default 1)")
    p.add_argument("--seed", type=int, default=0, help="study seed (default 0)")
    p.add_argument("--full", action="store_true",
                   help="also run 10,000 paper-baseline episodes for real with run_episodes at the fastest batch size")
    p.add_argument("--xla-devices", type=int, default=None, metavar="N",
                   help="set XLA_FLAGS=--xla_force_host_platform_device_count=N before importing jax "
                        "(recorded only: the runner does not shard across devices yet)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/throughput.json"),
                   help="JSON output (default benchmarks/results/throughput.json)")
    a = p.parse_args(argv)
    if any(b < 1 for b in a.batch_sizes):
        p.error("--batch-sizes must be >= 1")
    if a.repeats < 1:
        p.error("--repeats must be >= 1")
    if a.native_episodes < 1 or a.native_repeats < 1:
        p.error("--native-episodes and --native-repeats must be >= 1")
    if a.xla_devices is not None and a.xla_devices < 1:
        p.error("--xla-devices must be >= 1")
    a.batch_sizes = list(dict.fromkeys(a.batch_sizes))  # unique, in the given order
    return a


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def mem_total_gib() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info(jax) -> dict:
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    return {
        "cpu_model": cpu_model(),
        "logical_cores": os.cpu_count(),
        "cores_available": affinity,
        "memory_gib": mem_total_gib(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": version("jax"), "jaxlib": version("jaxlib"),
        "mujoco": version("mujoco"), "mujoco_mjx": version("mujoco-mjx"),
        "numpy": version("numpy"),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def episodes_range(start: int, n: int):
    import numpy as np

    eps = np.arange(start, start + n, dtype=np.int32)
    return eps % N_INSTALL_ROWS, eps


def timed_batch(runner, cfg, start, n, seed, backend):
    installs, eps = episodes_range(start, n)
    t0 = time.perf_counter()
    df = runner.run_batch(cfg, installs, eps, seed, 0, backend)  # returns host DataFrame: blocks
    dt = time.perf_counter() - t0
    if len(df) != n:
        raise RuntimeError(f"{backend}: {len(df)} rows for {n} episodes")
    return dt, df[KEEP_COLS]


def fmt(x, nd=2):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def markdown_table(rows, native_rate) -> str:
    head = "| batch size | MJX compile s | MJX run s | MJX episodes/s | native episodes/s | ratio |"
    lines = [head, "|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['batch_size']} | {fmt(r['compile_s'], 1)} | {fmt(r['run_s'], 2)} | "
                     f"{fmt(r['episodes_per_s'], 1)} | {fmt(native_rate, 1)} | {fmt(r['ratio'], 1)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.xla_devices is not None:
        flag = f"--xla_force_host_platform_device_count={args.xla_devices}"
        os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS", ""), flag]))
    t_start = time.perf_counter()

    # jax (and everything that imports it) only after XLA_FLAGS is set.
    import jax
    import numpy as np
    import pandas as pd

    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import Runner, run_episodes
    from asal_batch.truss.script import load_plan

    machine = machine_info(jax)
    log(f"{machine['cpu_model']}, {machine['cores_available']} cores, jax {machine['jax']}, "
        f"mujoco {machine['mujoco']}, mjx {machine['mujoco_mjx']}, devices {len(machine['jax_devices'])}")

    t0 = time.perf_counter()
    plan = load_plan()
    runner = Runner(plan)
    load_s = time.perf_counter() - t0
    if len(plan) != N_INSTALL_ROWS:
        raise RuntimeError(f"the default plan has {len(plan)} installs, expected {N_INSTALL_ROWS}")
    cfg = EpisodeConfig()
    log(f"plan loaded ({len(plan)} installs) in {load_s:.1f} s")

    frames = []  # outcome rows of every call, for the same-episode comparison
    mjx_rows = []
    for B in args.batch_sizes:
        log(f"MJX batch {B}: first call (compile + run) ...")
        first_s, df = timed_batch(runner, cfg, 0, B, args.seed, "mjx")
        frames.append(df.assign(plant="mjx"))
        runs = []
        for r in range(1, args.repeats + 1):
            dt, df = timed_batch(runner, cfg, r * B, B, args.seed, "mjx")
            runs.append(dt)
            frames.append(df.assign(plant="mjx"))
            log(f"MJX batch {B}: run {r}/{args.repeats} {dt:.2f} s ({B / dt:.1f} episodes/s)")
        run_s = float(np.mean(runs))
        n_batches = math.ceil(TARGET_EPISODES / B)
        mjx_rows.append({
            "batch_size": B, "first_call_s": first_s, "compile_s": max(first_s - run_s, 0.0),
            "run_s": run_s, "run_s_each": runs, "episodes_per_s": B / run_s,
            "est_10k_s_from_rate": TARGET_EPISODES * run_s / B,
            "est_10k_s_padded": n_batches * run_s, "batches_10k": n_batches,
        })
        log(f"MJX batch {B}: first call {first_s:.1f} s, run {run_s:.2f} s, {B / run_s:.1f} episodes/s")

    N = args.native_episodes
    log(f"native: first call on {N} episodes ...")
    native_first_s, df = timed_batch(runner, cfg, 0, N, args.seed, "mujoco")
    frames.append(df.assign(plant="native"))
    native_runs = []
    for r in range(1, args.native_repeats + 1):
        dt, df = timed_batch(runner, cfg, r * N, N, args.seed, "mujoco")
        native_runs.append(dt)
        frames.append(df.assign(plant="native"))
        log(f"native: run {r}/{args.native_repeats} {dt:.2f} s ({N / dt:.2f} episodes/s)")
    native_run_s = float(np.mean(native_runs))
    native_rate = N / native_run_s
    for row in mjx_rows:
        row["native_episodes_per_s"] = native_rate
        row["ratio"] = row["episodes_per_s"] / native_rate

    # Same episodes, same outcomes: compare each native episode with the MJX run of it.
    allf = pd.concat(frames, ignore_index=True)
    mjx = allf[allf.plant == "mjx"].drop_duplicates("episode").set_index("episode")
    nat = allf[allf.plant == "native"].drop_duplicates("episode").set_index("episode")
    common = nat.index.intersection(mjx.index)
    parity = {"episodes_compared": int(len(common)), "native_episodes": int(len(nat))}
    if len(common):
        m, n = mjx.loc[common], nat.loc[common]
        diff = np.abs(m[CAPTURE_COLS].to_numpy(float) - n[CAPTURE_COLS].to_numpy(float))
        parity.update({
            "install_rows_match": bool((m.install.values == n.install.values).all()),
            "failure_agreement": float((m.failure.values == n.failure.values).mean()),
            "max_capture_err_diff_in": float(np.nanmax(diff)) if np.isfinite(diff).any() else None,
        })

    best = max(mjx_rows, key=lambda r: r["episodes_per_s"])
    ten_k = {
        "episodes": TARGET_EPISODES, "target_s": TARGET_SECONDS, "batch_size": best["batch_size"],
        "from_rate_s": best["est_10k_s_from_rate"], "padded_batches_s": best["est_10k_s_padded"],
        "batches": best["batches_10k"],
        "meets_target_from_rate": best["est_10k_s_from_rate"] <= TARGET_SECONDS,
        "meets_target_padded": best["est_10k_s_padded"] <= TARGET_SECONDS,
        "full": None,
    }
    if args.full:
        per_install = math.ceil(TARGET_EPISODES / N_INSTALL_ROWS)
        n_full = per_install * N_INSTALL_ROWS
        log(f"--full: run_episodes {N_INSTALL_ROWS} installs x {per_install} = {n_full} episodes, "
            f"batch {best['batch_size']} (compiled already) ...")
        t0 = time.perf_counter()
        df = run_episodes(plan, cfg, list(range(1, N_INSTALL_ROWS + 1)), per_install, seed=args.seed,
                          point=0, backend="mjx", batch_size=best["batch_size"], runner=runner)
        wall = time.perf_counter() - t0
        ten_k["full"] = {"episodes": int(len(df)), "wall_s": wall, "episodes_per_s": len(df) / wall,
                         "success_rate": float(df.success.mean()),
                         "scaled_to_10k_s": wall * TARGET_EPISODES / len(df)}
        log(f"--full: {len(df)} episodes in {wall:.1f} s")

    table = markdown_table(mjx_rows, native_rate)
    total_s = time.perf_counter() - t_start
    notes = [
        "MJX compile s = first call of the batch shape (compile + run) minus MJX run s; "
        "MJX run s = mean of the run-only calls on new episode indices.",
        "Each timing is one Runner.run_batch call end to end (sampling, approach/search, "
        "physics fields, grasp with physics, outcome DataFrame).",
        f"native episodes/s: mean of {args.native_repeats} call(s) of {N} episodes after a first call "
        f"of {native_first_s:.1f} s (per-shape jit of the JAX parts of the native path).",
        "ratio = MJX episodes/s / native episodes/s. Native calls carry a fixed per-call cost, so the "
        "native rate (and the ratio) depends on --native-episodes: compare ratios at the same value.",
    ]
    if args.xla_devices is not None:
        notes.append(f"--xla-devices {args.xla_devices}: jax sees {len(machine['jax_devices'])} device(s); "
                     "the runner does not shard across devices yet, so this is recorded only.")

    lines = [
        "## ASAL batch throughput (paper baseline: EpisodeConfig() defaults, installs cycling rows 0..101)",
        "",
        f"Machine: {machine['cpu_model']}; {machine['cores_available']} cores available "
        f"({machine['logical_cores']} logical); {machine['memory_gib']} GiB; {machine['platform']}",
        f"Versions: python {machine['python']}, jax {machine['jax']}, jaxlib {machine['jaxlib']}, "
        f"mujoco {machine['mujoco']}, mujoco-mjx {machine['mujoco_mjx']}; backend {machine['jax_backend']}, "
        f"{len(machine['jax_devices'])} device(s); XLA_FLAGS={machine['xla_flags']!r}",
        "",
        table,
        "",
        f"Native: {N} episodes/call; first call {native_first_s:.1f} s, run {native_run_s:.2f} s "
        f"-> {native_rate:.2f} episodes/s.",
        "Same episodes: " + (
            f"{parity['episodes_compared']} episodes run by both plants, failure agreement "
            f"{parity['failure_agreement']:.3f}, max capture-error difference "
            f"{fmt(parity['max_capture_err_diff_in'], 4)} in."
            if parity["episodes_compared"] else "no episode was run by both plants."),
        f"10,000 episodes with MJX at batch {best['batch_size']} (compile excluded, target <= "
        f"{TARGET_SECONDS:.0f} s): {ten_k['from_rate_s']:.1f} s from the rate; "
        f"{ten_k['padded_batches_s']:.1f} s as run_episodes pads ({ten_k['batches']} batches).",
    ]
    if ten_k["full"]:
        f = ten_k["full"]
        lines.append(f"--full: run_episodes ran {f['episodes']} episodes in {f['wall_s']:.1f} s "
                     f"({f['episodes_per_s']:.1f} episodes/s; {f['scaled_to_10k_s']:.1f} s per 10,000).")
    lines += ["", *[f"- {n}" for n in notes], "", f"Total benchmark wall time: {total_s:.0f} s."]
    text = "\n".join(lines)
    print(text)

    result = {
        "created": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).as_posix(), *(argv if argv is not None else sys.argv[1:])]),
        "machine": machine,
        "settings": {
            "episode_config": "EpisodeConfig() defaults (paper baseline)", "seed": args.seed, "point": 0,
            "installs": "episode e -> install row e % 102", "batch_sizes": args.batch_sizes,
            "repeats": args.repeats, "native_episodes": N, "native_repeats": args.native_repeats,
            "xla_devices": args.xla_devices, "sharded": False, "full": args.full,
        },
        "plan": {"installs": len(plan), "load_s": load_s},
        "mjx": mjx_rows,
        "native": {"episodes": N, "first_call_s": native_first_s, "run_s": native_run_s,
                   "run_s_each": native_runs, "episodes_per_s": native_rate},
        "same_episodes": parity,
        "ten_thousand": ten_k,
        "total_s": total_s,
        "notes": notes,
        "markdown": text,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
