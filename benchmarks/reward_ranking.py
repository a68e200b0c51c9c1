"""Does the driving reward rank driving as a driver would? (issue: success > progress > crash)

For every scenario, drives the reference policies of
:mod:`sb3_uambrl.experiments.reward_ranking` (scripted driver over several seeds, the same with
10% action noise, zero and constant ±steering) and prints, per policy, the success count, the mean
length and the objective (eq. (24)) and shaped (eq. (27) without NGU) returns, undiscounted and
discounted (γ = 0.97), once per terminal handling of the potential term, then every violation of
the ranking. ``--config '{"crash_cost": 1}'`` tries other weights.

    python benchmarks/reward_ranking.py --seeds 10 --json benchmarks/results/reward_ranking.json
"""

from __future__ import annotations

import argparse
import json
import os
from collections import defaultdict

import numpy as np

import sb3_uambrl  # noqa: F401  (registers the ids)
from sb3_uambrl.envs import ENV_IDS
from sb3_uambrl.experiments.reward_ranking import POLICIES, as_rows, ranking_violations, run_episode

TERMINAL_OPTIONS = {"real terminal potential (default)": False, "zero terminal potential": True}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds of the scripted drivers")
    parser.add_argument("--gamma", type=float, default=0.97)
    parser.add_argument("--config", type=json.loads, default={}, help="env config overrides (JSON)")
    parser.add_argument("--json", default=None, help="write every episode here")
    args = parser.parse_args()
    out = {"config": args.config, "gamma": args.gamma, "seeds": args.seeds, "options": {}}
    for name, zero in TERMINAL_OPTIONS.items():
        shaping = {"potential_kwargs": {"zero_terminal_potential": zero}}
        episodes = [
            run_episode(env_id, policy, seed, args.gamma, args.config, shaping)
            for env_id in ENV_IDS
            for policy in POLICIES
            for seed in (range(args.seeds) if policy.startswith("scripted") else [0])
        ]
        print(f"\n## {name}  (config {args.config or 'default'}, gamma {args.gamma})\n")
        print(
            "| scenario | policy | episodes | success | crash | mean length | objective | objective disc. | eq. (27) w/o NGU | disc. | r_P jump at crash |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        groups = defaultdict(list)
        for e in episodes:
            groups[(e.env_id, e.policy)].append(e)
        for (env_id, policy), eps in groups.items():
            mean = lambda key: np.mean([getattr(e, key) for e in eps])  # noqa: E731, B023 (used in this iteration)
            jumps = [e.crash_step_potential_gain for e in eps if e.crashed]
            print(
                f"| {env_id} | {policy} | {len(eps)} | {sum(e.success for e in eps)} | {sum(e.crashed for e in eps)} "
                f"| {mean('steps'):.0f} | {mean('objective'):.2f} | {mean('objective_discounted'):.2f} "
                f"| {mean('shaped'):.2f} | {mean('shaped_discounted'):.2f} "
                f"| {f'{np.mean(jumps):+.3f}' if jumps else '-'} |"
            )
        violations = ranking_violations(episodes, args.gamma)
        print(f"\nranking violations: {len(violations)}")
        for v in violations:
            print("  " + v)
        out["options"][name] = {"violations": violations, "episodes": as_rows(episodes)}
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
