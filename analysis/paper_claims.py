"""Reproduce the paper-claim figures of the batch simulator (paper §3, §7, §8).

Runs every install of the truss under the paper baseline, under fixed lighting and
with the receptacle's vee groove (the Y capture zone) narrowed and widened, and prints for each: success, failure
causes, estimator statistics (share of translation estimates within +/-0.25 in,
angle estimates more than 5 deg off), the target search, identification failures
by range, operator interventions and robot time.

    python analysis/paper_claims.py --episodes 5        # 510 episodes per case, ~5 min on 2 cores
"""

from __future__ import annotations

import argparse

import asal_batch  # noqa: F401  (sets MUJOCO_GL before MuJoCo loads)
from asal_batch import constants as K
from asal_batch.episode import EpisodeConfig
from asal_batch.runner import Runner, run_episodes
from asal_batch.truss.script import load_plan

CASES = {
    "baseline": {},
    "fixed lighting": {"lighting": "fixed"},
    **{f"vee groove {w} in": {"vee_groove_width_in": w} for w in K.PAPER_CLAIMS_VEE_GROOVES_IN},
    "tracking approach": {"approach": "tracking"},
}


def report(name, df) -> None:
    """Print one case's figures."""
    images = df.images.sum()
    print(f"== {name}: {len(df)} episodes, success {df.success.mean():.4f}")
    print("   failures:", df.failure.value_counts().to_dict())
    within = {a: round(float(df[f"within_{a}"].sum() / images), 5) for a in "xyz"}
    print(f"   estimates within +/-{K.POSE_ACCURACY_IN:g} in: {within} of {images}; "
          f"angles > {K.ANGLE_ESTIMATE_BAD_DEG:g} deg off: {df.angle_off_5deg.sum() / images:.3f}")
    print(f"   second target needed search: {df.needed_search.sum()}, found: {df.search_found.sum()}")
    near = f"{K.ID_FAIL_NEAR_RANGE_IN:g} in"
    print(f"   identification failures: {df.id_fail_below_8in.sum()} below {near}, "
          f"{df.id_fail_above_8in.sum()} at {near} or more (of {df.in_view.sum()} in-view images)")
    inter = {c.removeprefix("interventions_"): int(df[c].sum()) for c in df.columns if c.startswith("interventions_")}
    print(f"   interventions: {inter}; mean robot time {df.robot_time_s.mean():.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=5, help="episodes per install and case")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    plan = load_plan()
    runner = Runner(plan)
    batch = K.N_STRUTS * args.episodes
    for name, changes in CASES.items():
        df = run_episodes(plan, EpisodeConfig(**changes), range(1, K.N_STRUTS + 1), args.episodes, seed=args.seed,
                          batch_size=min(batch, 1024), runner=runner)
        report(name, df)


if __name__ == "__main__":
    main()
