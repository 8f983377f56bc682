#!/usr/bin/env python
"""Episodes per second of the MJX plant on 1 and on N devices, of the C-engine plant, and 10,000 episodes.

Every run uses the SAME paper-baseline episodes: ``EpisodeConfig()`` defaults,
seed ``--seed``, point 0, and global episode index ``e`` paired with install row
``e % 102`` (the installs cycle through all rows 0..101). Every measured call goes
through the public API, :meth:`asal_batch.runner.Runner.run_batch`, so a timing
is the whole batch: sampling, approach and search, physics fields, grasp with
physics, operator retries and the outcome table.

In one run, back to back:

1. **Devices** (``--device-counts``, default ``1`` and the cores this process may
   use): the device count is fixed per process, so each count runs in a worker
   subprocess of this script with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
   (on a GPU machine the workers see the GPUs instead). The workers stay alive
   together: each makes a first call at ``--device-batch`` (compile, or a load from
   the persistent compile cache) and one at the operator-retry shape, then the
   ``--device-repeats x --device-rounds`` timed calls alternate between them, the
   same new episodes on every count (order 1, N, N, 1, ...), so that load from
   other jobs falls on all counts alike. Reported: episodes/s per count, the ratio
   to the first count, and whether the timed episodes' outcome columns are
   identical (and how far the float columns moved).
2. **MJX batch sizes** (``--batch-sizes``) in this process (all its devices): the
   first call compiles, ``--repeats`` further calls on new episodes are timed.
3. **C engine** (``--native-episodes``, 0 to skip): the same, ``backend="mujoco"``,
   and the outcomes of the episodes both plants ran are compared.
4. **10,000 episodes** (``--full``): :func:`asal_batch.runner.run_episodes` on 102
   installs x 99 episodes = 10,098 at the fastest batch size, its shapes (the batch
   and the retry shape) compiled beforehand, so compile is excluded.

Usage (see docs/performance.md)::

    python benchmarks/throughput.py --batch-sizes 1024 --repeats 2 --native-episodes 0 --full
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

N_INSTALL_ROWS = 102
TARGET_EPISODES = 10_000
#: The issue-19 reference: 10,098 paper-baseline episodes took this long at its start
#: (commit 7cf1dbc, compile excluded, ``run_episodes``); the target is twice as fast.
ISSUE19_START_10K_S = 36.8
TARGET_SPEEDUP = 2.0
TARGET_SECONDS = ISSUE19_START_10K_S / TARGET_SPEEDUP
#: Acceptance of issue 19: MJX on 2 host devices against 1 device.
TARGET_DEVICE_RATIO = 1.25
CAPTURE_COLS = [f"capture_err_{a}_{s}_in" for s in "lr" for a in "xyz"]
KEEP_COLS = ["episode", "install", "failure", *CAPTURE_COLS]
HOST_DEVICE_FLAG = "--xla_force_host_platform_device_count"


def parse_args(argv=None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1024],
                   help="MJX batch sizes run in this process (default 1024)")
    p.add_argument("--repeats", type=int, default=2, help="timed MJX calls per batch size (default 2)")
    p.add_argument("--device-counts", type=int, nargs="*", default=None,
                   help="device counts compared in worker processes (default: 1 and the cores available; "
                        "none: skip)")
    p.add_argument("--device-batch", type=int, default=1024, help="batch size of the device comparison")
    p.add_argument("--device-repeats", type=int, default=3, help="timed calls per round (default 3)")
    p.add_argument("--device-rounds", type=int, default=2,
                   help="rounds of the device comparison (default 2: 6 timed calls on each count)")
    p.add_argument("--native-episodes", type=int, default=128,
                   help="episodes per C-engine call (default 128; 0 skips the C engine)")
    p.add_argument("--native-repeats", type=int, default=1, help="timed C-engine calls (default 1)")
    p.add_argument("--seed", type=int, default=0, help="study seed (default 0)")
    p.add_argument("--full", action="store_true",
                   help="also run 10,098 paper-baseline episodes with run_episodes at the fastest batch size")
    p.add_argument("--xla-devices", type=int, default=None, metavar="N",
                   help="host devices of this process (XLA_FLAGS, set before jax is imported)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/throughput.json"),
                   help="JSON output (default benchmarks/results/throughput.json)")
    p.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if any(b < 1 for b in a.batch_sizes) or a.device_batch < 1:
        p.error("batch sizes must be >= 1")
    if min(a.repeats, a.device_repeats, a.device_rounds, a.native_repeats) < 1:
        p.error("--repeats, --device-repeats, --device-rounds and --native-repeats must be >= 1")
    if a.native_episodes < 0:
        p.error("--native-episodes must be >= 0")
    if a.xla_devices is not None and a.xla_devices < 1 or any(d < 1 for d in a.device_counts or ()):
        p.error("device counts must be >= 1")
    a.batch_sizes = list(dict.fromkeys(a.batch_sizes))  # unique, in the given order
    return a


def log(msg: str) -> None:
    """A progress line with the time of day, on stderr (stdout carries the report)."""
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def mem_total_gib() -> float | None:
    """Total memory [GiB]."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def version(dist: str) -> str | None:
    """An installed distribution's version."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def git_commit() -> str | None:
    """The commit of the working tree (``+dirty`` when it has changes), or None outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+dirty" if dirty else "")


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (other work sharing the cores)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine_info(jax) -> dict:
    """Machine, versions and devices of this process."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    return {
        "cpu_model": cpu_model(), "logical_cores": os.cpu_count(), "cores_available": affinity,
        "memory_gib": mem_total_gib(), "platform": platform.platform(), "python": platform.python_version(),
        "jax": version("jax"), "jaxlib": version("jaxlib"), "mujoco": version("mujoco"),
        "mujoco_mjx": version("mujoco-mjx"), "numpy": version("numpy"), "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()], "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "commit": git_commit(),
    }


def episodes_range(start: int, n: int):
    """Install rows and episode indices of episodes ``start .. start + n - 1``."""
    import numpy as np

    eps = np.arange(start, start + n, dtype=np.int32)
    return eps % N_INSTALL_ROWS, eps


def timed_batch(runner, cfg, start: int, n: int, seed: int, backend: str):
    """One ``run_batch`` call on episodes ``start ..``: (seconds, outcome table)."""
    installs, eps = episodes_range(start, n)
    t0 = time.perf_counter()
    df = runner.run_batch(cfg, installs, eps, seed, 0, backend)  # a host DataFrame: blocks
    dt = time.perf_counter() - t0
    if len(df) != n:
        raise RuntimeError(f"{backend}: {len(df)} rows for {n} episodes")
    return dt, df


def warm_retry_shape(runner, cfg, seed: int) -> float:
    """Compile the operator-retry shape (``runner.RETRY_BATCH`` episodes), so that a
    retry inside a timed call loads nothing; returns its seconds."""
    from asal_batch.runner import RETRY_BATCH

    return timed_batch(runner, cfg, 0, RETRY_BATCH, seed, "mjx")[0]


def fmt(x, nd=2):
    """A number for the report ('-' for none)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}" if isinstance(x, float) else str(x)


# -- 1. devices: one worker process per device count -------------------------------------------

def run_worker(args) -> int:
    """Worker mode: compile, then time one MJX batch per ``run START`` line on stdin.

    Prints one JSON line when ready (compile times) and one per timed call; each
    call's outcome rows go to ``--worker`` with ``_START.parquet`` appended.
    """
    import jax

    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import Runner, device_count
    from asal_batch.truss.script import load_plan

    runner, cfg, B = Runner(load_plan()), EpisodeConfig(), args.device_batch
    first_s = timed_batch(runner, cfg, 0, B, args.seed, "mjx")[0]
    retry_s = warm_retry_shape(runner, cfg, args.seed)
    print(json.dumps({"devices": device_count(), "jax_devices": [str(d) for d in jax.devices()],
                      "xla_flags": os.environ.get("XLA_FLAGS", ""), "first_call_s": first_s,
                      "retry_shape_first_call_s": retry_s}), flush=True)
    for line in sys.stdin:
        cmd, *rest = line.split()
        if cmd != "run":
            break
        start = int(rest[0])
        dt, df = timed_batch(runner, cfg, start, B, args.seed, "mjx")
        df.to_parquet(f"{args.worker}_{start}.parquet")
        print(json.dumps({"start": start, "s": dt}), flush=True)
    return 0


def _worker_env(devices: int) -> dict:
    env = dict(os.environ)
    env.pop("JAX_NUM_CPU_DEVICES", None)
    env["XLA_FLAGS"] = f"{HOST_DEVICE_FLAG}={devices}"
    return env


def compare_outcomes(a, b) -> dict:
    """Outcome columns identical? How many float values moved, and by how much at most."""
    import numpy as np

    same_cols, moved, max_diff = True, 0, 0.0
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f":
            off = ~((x == y) | (np.isnan(x) & np.isnan(y)))
            moved += int(off.sum())
            if off.any():
                max_diff = max(max_diff, float(np.nanmax(np.abs(x[off] - y[off]))))
        else:
            same_cols &= bool((x == y).all())
    return {"outcome_columns_identical": same_cols, "float_values_moved": moved,
            "float_values": int(sum(a[c].dtype.kind == "f" for c in a.columns) * len(a)),
            "max_float_diff": max_diff}


def _start_worker(args, n: int, prefix: Path):
    """A worker process with ``n`` devices, returned once it has compiled (with its ready line)."""
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", str(prefix), "--seed", str(args.seed),
           "--device-batch", str(args.device_batch)]
    proc = subprocess.Popen(cmd, env=_worker_env(n), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    ready = json.loads(proc.stdout.readline())
    if ready["devices"] != n and "cpu" in ready["jax_devices"][0].lower():
        raise RuntimeError(f"worker asked for {n} host devices and got {ready['devices']}")
    return proc, ready


def measure_devices(args, counts: list[int]) -> dict | None:
    """One worker per device count, alive together, timed calls alternating between them.

    Both compile first (one after the other); then each timed batch of episodes
    runs on every count in turn (order reversed every other batch), so that load
    from other jobs falls on all counts alike. The same episodes' outcome tables
    are compared.
    """
    import numpy as np
    import pandas as pd

    if not counts:
        return None
    B, calls = args.device_batch, args.device_repeats * args.device_rounds
    with tempfile.TemporaryDirectory(prefix="asal_throughput_") as tmp:
        workers, ready = {}, {}
        try:
            for n in counts:
                log(f"devices: starting the {n}-device worker (compile at batch {B}) ...")
                workers[n], ready[n] = _start_worker(args, n, Path(tmp) / f"w{n}")
            times = {n: [] for n in counts}
            for c in range(calls):
                start = (c + 1) * B
                for n in (counts if c % 2 == 0 else counts[::-1]):
                    workers[n].stdin.write(f"run {start}\n")
                    workers[n].stdin.flush()
                    times[n].append(json.loads(workers[n].stdout.readline())["s"])
                log("devices: " + ", ".join(f"{n}: {times[n][-1]:.2f} s" for n in counts))
        finally:
            for proc in workers.values():
                proc.communicate("quit\n", timeout=60)
        tables = {n: pd.concat([pd.read_parquet(Path(tmp) / f"w{n}_{(c + 1) * B}.parquet") for c in range(calls)],
                               ignore_index=True) for n in counts}
    rows = []
    for n in counts:
        run_s = float(np.mean(times[n]))
        rows.append({"devices": n, "jax_devices": ready[n]["jax_devices"], "batch": B,
                     "first_call_s": ready[n]["first_call_s"], "run_s_each": times[n], "run_s": run_s,
                     "run_s_median": float(np.median(times[n])), "episodes_per_s": B / run_s})
    for r in rows:
        r["ratio_to_first"] = r["episodes_per_s"] / rows[0]["episodes_per_s"]
        r["same_outcomes_as_first"] = compare_outcomes(tables[counts[0]], tables[r["devices"]])
    return {"rows": rows, "calls": calls, "episodes_compared": int(len(tables[counts[0]]))}


# -- 2., 3. batch sizes and the C engine in this process ---------------------------------------

def measure_mjx(runner, cfg, args, frames: list) -> list[dict]:
    """First call (compile) and ``--repeats`` timed calls per MJX batch size."""
    import numpy as np

    rows = []
    for B in args.batch_sizes:
        log(f"MJX batch {B}: first call (compile + run) ...")
        first_s, df = timed_batch(runner, cfg, 0, B, args.seed, "mjx")
        frames.append(df[KEEP_COLS].assign(plant="mjx"))
        runs = []
        for r in range(1, args.repeats + 1):
            dt, df = timed_batch(runner, cfg, r * B, B, args.seed, "mjx")
            runs.append(dt)
            frames.append(df[KEEP_COLS].assign(plant="mjx"))
            log(f"MJX batch {B}: run {r}/{args.repeats} {dt:.2f} s ({B / dt:.1f} episodes/s)")
        run_s = float(np.mean(runs))
        rows.append({"batch_size": B, "first_call_s": first_s, "compile_s": max(first_s - run_s, 0.0),
                     "run_s": run_s, "run_s_each": runs, "episodes_per_s": B / run_s})
    return rows


def measure_native(runner, cfg, args, frames: list) -> dict | None:
    """The C-engine plant: a first call, then ``--native-repeats`` timed calls."""
    import numpy as np

    N = args.native_episodes
    if N == 0:
        return None
    log(f"C engine: first call on {N} episodes ...")
    first_s, df = timed_batch(runner, cfg, 0, N, args.seed, "mujoco")
    frames.append(df[KEEP_COLS].assign(plant="native"))
    runs = []
    for r in range(1, args.native_repeats + 1):
        dt, df = timed_batch(runner, cfg, r * N, N, args.seed, "mujoco")
        runs.append(dt)
        frames.append(df[KEEP_COLS].assign(plant="native"))
        log(f"C engine: run {r}/{args.native_repeats} {dt:.2f} s ({N / dt:.2f} episodes/s)")
    run_s = float(np.mean(runs))
    return {"episodes": N, "first_call_s": first_s, "run_s": run_s, "run_s_each": runs, "episodes_per_s": N / run_s}


def compare_plants(frames: list) -> dict:
    """Failure agreement and the largest capture-error difference on the episodes both plants ran."""
    import numpy as np
    import pandas as pd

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
    return parity


# -- 4. 10,000 episodes ------------------------------------------------------------------------

def run_ten_thousand(plan, runner, cfg, args, batch_size: int) -> dict:
    """``run_episodes`` on 102 installs x 99 episodes, its shapes compiled beforehand."""
    from asal_batch.runner import run_episodes

    per_install = math.ceil(TARGET_EPISODES / N_INSTALL_ROWS)
    n_full = per_install * N_INSTALL_ROWS
    warm_s = warm_retry_shape(runner, cfg, args.seed)
    log(f"--full: run_episodes {N_INSTALL_ROWS} installs x {per_install} = {n_full} episodes, batch {batch_size} "
        f"(compiled already; retry shape {warm_s:.1f} s) ...")
    t0 = time.perf_counter()
    df = run_episodes(plan, cfg, list(range(1, N_INSTALL_ROWS + 1)), per_install, seed=args.seed, point=0,
                      backend="mjx", batch_size=batch_size, runner=runner)
    wall = time.perf_counter() - t0
    log(f"--full: {len(df)} episodes in {wall:.1f} s")
    return {"episodes": int(len(df)), "batch_size": batch_size, "wall_s": wall, "episodes_per_s": len(df) / wall,
            "success_rate": float(df.success.mean()), "retried": int((df.attempts > 1).sum()),
            "issue19_start_s": ISSUE19_START_10K_S, "target_s": TARGET_SECONDS,
            "speedup_vs_issue19_start": ISSUE19_START_10K_S / wall, "meets_target": wall <= TARGET_SECONDS}


# -- report ------------------------------------------------------------------------------------

def device_table(dev: dict) -> list[str]:
    """Markdown lines of the device comparison."""
    lines = ["| devices | batch | MJX run s | MJX episodes/s | ratio | outcome columns | float values moved |",
             "|---:|---:|---:|---:|---:|---|---:|"]
    for r in dev["rows"]:
        s = r["same_outcomes_as_first"]
        lines.append(f"| {r['devices']} | {r['batch']} | {r['run_s']:.2f} | {r['episodes_per_s']:.1f} | "
                     f"{r['ratio_to_first']:.2f} | {'identical' if s['outcome_columns_identical'] else 'DIFFER'} | "
                     f"{s['float_values_moved']} of {s['float_values']} (max {s['max_float_diff']:.2g}) |")
    return lines


def report_text(machine, dev, mjx_rows, native, parity, ten_k, load) -> str:
    """The Markdown report printed on stdout (and kept in the JSON)."""
    lines = [
        "## ASAL batch throughput (paper baseline: EpisodeConfig() defaults, installs cycling rows 0..101)", "",
        f"Machine: {machine['cpu_model']}; {machine['cores_available']} cores available "
        f"({machine['logical_cores']} logical); {machine['memory_gib']} GiB; commit {machine['commit']}",
        f"Versions: python {machine['python']}, jax {machine['jax']}, mujoco {machine['mujoco']}, mujoco-mjx "
        f"{machine['mujoco_mjx']}; backend {machine['jax_backend']}, {len(machine['jax_devices'])} device(s) in "
        f"this process; XLA_FLAGS={machine['xla_flags']!r}; load average at start {load['start']}, end {load['end']}",
        "",
    ]
    if dev:
        lines += ["Devices (worker processes, timed calls after the compile):", "", *device_table(dev), ""]
    lines += ["| batch size | MJX compile s | MJX run s | MJX episodes/s |", "|---:|---:|---:|---:|"]
    lines += [f"| {r['batch_size']} | {r['compile_s']:.1f} | {r['run_s']:.2f} | {r['episodes_per_s']:.1f} |"
              for r in mjx_rows]
    if native:
        lines += ["", f"C engine: {native['episodes']} episodes a call, first call {native['first_call_s']:.1f} s, "
                      f"run {native['run_s']:.2f} s -> {native['episodes_per_s']:.1f} episodes/s; "
                      f"{parity['episodes_compared']} episodes run by both plants, failure agreement "
                      f"{fmt(parity.get('failure_agreement'), 3)}, max capture-error difference "
                      f"{fmt(parity.get('max_capture_err_diff_in'), 4)} in."]
    if ten_k:
        lines += ["", f"10,000 episodes: run_episodes ran {ten_k['episodes']} paper-baseline episodes at batch "
                      f"{ten_k['batch_size']} in {ten_k['wall_s']:.1f} s, compile excluded "
                      f"({ten_k['episodes_per_s']:.1f} episodes/s, {ten_k['retried']} operator retries); "
                      f"{ten_k['speedup_vs_issue19_start']:.2f}x the {ISSUE19_START_10K_S} s at the start of "
                      f"issue 19 (target {TARGET_SPEEDUP:.0f}x: <= {TARGET_SECONDS:.1f} s)."]
    return "\n".join(lines)


def main(argv=None) -> int:
    """Run the benchmark (or, with ``--worker``, one device-count worker)."""
    args = parse_args(argv)
    if args.xla_devices is not None:
        os.environ["XLA_FLAGS"] = f"{HOST_DEVICE_FLAG}={args.xla_devices}"
    if args.worker is not None:
        return run_worker(args)
    t_start, load = time.perf_counter(), {"start": load_average()}
    import asal_batch  # before jax: asks XLA for the host devices
    import jax

    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import Runner
    from asal_batch.truss.script import load_plan

    machine = machine_info(jax)
    log(f"{machine['cpu_model']}, {machine['cores_available']} cores, jax {machine['jax']}, "
        f"devices {len(machine['jax_devices'])}, commit {machine['commit']}")
    counts = args.device_counts if args.device_counts is not None else \
        list(dict.fromkeys([1, asal_batch.host_device_count()]))
    dev = measure_devices(args, counts)
    plan = load_plan()
    runner, cfg, frames = Runner(plan), EpisodeConfig(), []
    mjx_rows = measure_mjx(runner, cfg, args, frames)
    native = measure_native(runner, cfg, args, frames)
    parity = compare_plants(frames) if native else None
    best = max(mjx_rows, key=lambda r: r["episodes_per_s"])
    ten_k = run_ten_thousand(plan, runner, cfg, args, best["batch_size"]) if args.full else None
    load["end"] = load_average()
    text = report_text(machine, dev, mjx_rows, native, parity, ten_k, load)
    print(text)
    result = {
        "created": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).as_posix(), *(argv if argv is not None else sys.argv[1:])]),
        "machine": machine, "load_average": load,
        "settings": {"episode_config": "EpisodeConfig() defaults (paper baseline)", "seed": args.seed, "point": 0,
                     "installs": "episode e -> install row e % 102", **{k: v for k, v in vars(args).items()
                                                                          if k not in ("out", "worker")}},
        "devices": dev, "mjx": mjx_rows, "native": native, "same_episodes": parity, "ten_thousand": ten_k,
        "total_s": time.perf_counter() - t_start, "markdown": text,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str) + "\n")
    log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
