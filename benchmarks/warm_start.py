"""Cold and warm start of ``asal-batch run``: how soon the first batch is done.

Runs the same study twice in fresh processes against one empty compilation
cache folder (``XDG_CACHE_HOME`` pointed at a temporary directory): the first
run compiles the batch functions and stores them, the second loads them. The
study is the paper baseline with one episode per install, so each run is
exactly one batch (102 episodes): its wall time is the time until the first
batch is done, start-up included. Results go to
``benchmarks/results/warm_start.json``.

    python benchmarks/warm_start.py [--repeats 1] [--episodes 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "studies" / "paper_baseline.toml"
RESULTS = REPO / "benchmarks" / "results" / "warm_start.json"
#: The CLI's closing line, "paper_baseline: 102 episodes in 3.4 s (...)".
RUN_LINE = re.compile(r"(\d+) episodes in ([0-9.]+) s")


def one_run(cache: str, out: str, episodes: int) -> dict:
    """One ``asal-batch run`` in a fresh process; its wall time and the run time it reports."""
    env = dict(os.environ, XDG_CACHE_HOME=cache)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("ASAL_BATCH_NO_COMPILE_CACHE", None)
    cmd = [sys.executable, "-m", "asal_batch.cli", "run", str(STUDY), "--episodes", str(episodes), "--out", out]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"asal-batch run failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    m = RUN_LINE.findall(proc.stderr + proc.stdout)
    return {"wall_s": round(wall, 2), "run_s": float(m[-1][1]) if m else None,
            "episodes": int(m[-1][0]) if m else None}


def measure(repeats: int, episodes: int) -> dict:
    """``repeats`` pairs of (cold, warm) runs, each pair with its own empty cache."""
    pairs = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory(prefix="asal-warm-") as tmp:
            cold = one_run(os.path.join(tmp, "cache"), os.path.join(tmp, "cold"), episodes)
            warm = one_run(os.path.join(tmp, "cache"), os.path.join(tmp, "warm"), episodes)
            same = (Path(tmp, "cold", "episodes.parquet").read_bytes()
                    == Path(tmp, "warm", "episodes.parquet").read_bytes())
            size = sum(f.stat().st_size for f in Path(tmp, "cache").rglob("*") if f.is_file())
        pairs.append({"cold": cold, "warm": warm, "ratio": round(cold["wall_s"] / warm["wall_s"], 2),
                      "identical_tables": same, "cache_bytes": size})
    return {"study": str(STUDY.relative_to(REPO)), "episodes_per_install": episodes, "pairs": pairs,
            "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                        "processor": platform.processor() or platform.machine()},
            "date": time.strftime("%Y-%m-%d")}


def main(argv=None) -> int:
    """Measure, print and write the JSON; returns the exit code."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=1, help="cold/warm pairs (default 1)")
    p.add_argument("--episodes", type=int, default=1, help="episodes per install (default 1: one batch)")
    p.add_argument("--out", type=Path, default=RESULTS, help=f"JSON file (default {RESULTS.relative_to(REPO)})")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.episodes < 1:
        p.error("--repeats and --episodes must be at least 1")
    res = measure(args.repeats, args.episodes)
    for k, pair in enumerate(res["pairs"]):
        print(f"pair {k}: cold {pair['cold']['wall_s']:.1f} s (run {pair['cold']['run_s']} s), "
              f"warm {pair['warm']['wall_s']:.1f} s (run {pair['warm']['run_s']} s): {pair['ratio']:.1f}x sooner; "
              f"tables identical: {pair['identical_tables']}; cache {pair['cache_bytes'] / 1e6:.1f} MB")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
