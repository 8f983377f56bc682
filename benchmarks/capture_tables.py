#!/usr/bin/env python
"""Build the capture-zone tables shipped with the package (asal_batch/plants/capture_tables).

One table per finger and receptacle geometry that a shipped study (every point of
studies/*.toml) or a test uses, measured with the installed MuJoCo (its version
is part of each table's key, so a table measured with another version is not
read). Run after changing the contact model, the table recipe or a study's
capture keys:

    python benchmarks/capture_tables.py
"""

from __future__ import annotations

import glob
import time

#: Geometries the tests use beyond the shipped studies' points ([config] overrides).
TEST_GEOMETRIES = [
    {}, {"vee_groove_width_in": 0.22}, {"vee_groove_width_in": 0.25}, {"vee_groove_width_in": 0.3},
    {"vee_groove_width_in": 0.4}, {"vee_groove_width_in": 0.7}, {"finger_chamfer_in": 0.02},
    {"finger_chamfer_in": 0.3}, {"finger_tip_clearance_in": 0.95}, {"finger_tip_clearance_in": 1.1},
    {"finger_tip_clearance_in": 1.3},
]


def main() -> int:
    import numpy as np

    from asal_batch.episode import EpisodeConfig
    from asal_batch.plants import capture_table as T
    from asal_batch.study.config import load_study
    from asal_batch.study.sweep import point_configs

    geoms = {EpisodeConfig(**c).capture_geometry() for c in TEST_GEOMETRIES}
    for path in sorted(glob.glob("studies/*.toml")):
        geoms |= {cfg.capture_geometry() for cfg in point_configs(load_study(path))}
    T.SHIPPED_DIR.mkdir(exist_ok=True)
    for old in T.SHIPPED_DIR.glob("*.npy"):
        old.unlink()
    for g in sorted(geoms, key=repr):
        t = time.perf_counter()
        T.boundary_table.cache_clear()
        radius = T.boundary_table(g)  # the user cache, or built now
        key = T._cache_key(g)
        np.save(T.SHIPPED_DIR / f"{key}.npy", radius)
        print(f"{key}: {g} ({time.perf_counter() - t:.1f} s)", flush=True)
    print(f"{len(geoms)} tables in {T.SHIPPED_DIR}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
