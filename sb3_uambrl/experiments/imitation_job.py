"""The imitation-learning experiment of Sec. VI (IL [34], Figs. 6-8): the PI expert's demonstrations on scenario
(a), behaviour cloning of the Table III actor (:mod:`sb3_uambrl.baselines.imitation`), the clone's evaluation on
the urban scenarios with and without action noise and on the straight road, and the saved policy.

Command (progress bars for the demonstrations and the epochs; prints where the policy went)::

    python -m sb3_uambrl.experiments.imitation_job --env uambrl/Urban-v0 --episodes 20 --epochs 20 --out logs/il
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th

from sb3_uambrl.baselines.imitation import action_error, behaviour_cloning, collect_demonstrations
from sb3_uambrl.experiments.driving_jobs import final_evaluation


def main(argv: list[str] | None = None) -> None:
    """Collect demonstrations, clone them, evaluate the clone (Figs. 6-8 numbers) and save it."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="uambrl/Urban-v0", help="training scenario (the paper: scenario (a))")
    parser.add_argument("--episodes", type=int, default=20, help="expert episodes")
    parser.add_argument(
        "--noise-std", type=float, default=0.1, help="executed-action noise of the demonstrations (DART; 0: plain BC)"
    )
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--learning-rate", type=float, default=3e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per scenario and noise level (0: none)")
    parser.add_argument("--out", default="logs/il", help="folder of bc_policy.zip and il_result.json")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    started = time.perf_counter()
    demonstrations = collect_demonstrations(args.env, args.episodes, args.seed, args.noise_std, progress_bar=True)
    print(
        f"expert: {np.mean(demonstrations.successes):.0%} of {args.episodes} episodes reached the target; "
        f"{len(demonstrations)} (observation, action) pairs"
    )
    env = gym.make(args.env)
    policy, losses = behaviour_cloning(
        demonstrations,
        env.observation_space,
        env.action_space,
        args.epochs,
        args.batch_size,
        args.learning_rate,
        args.seed,
        progress_bar=True,
    )
    error = action_error(policy, demonstrations)
    print(
        f"behaviour cloning: training MSE {losses[-1]:.5f} (first epoch {losses[0]:.5f}); action MSE on the demonstrations {error:.5f}"
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policy.save(out / "bc_policy.zip")  # type: ignore[arg-type]  # SB3 annotates str; th.save takes a Path
    result: dict[str, Any] = {
        "args": vars(args),
        "expert_success": demonstrations.successes,
        "lengths": demonstrations.lengths,
        "losses": losses,
        "action_mse": error,
    }
    if args.eval_episodes:
        result["final"] = final_evaluation(
            cast(Any, policy), args.eval_episodes
        )  # annotated BaseAlgorithm; it calls predict() only
        for key, runs in result["final"].items():
            if isinstance(runs, list):
                print(
                    f"  {key:32s} success {np.mean([r['success'] for r in runs]):.0%}  duration {np.mean([r['duration_s'] for r in runs]):5.1f} s"
                )
    result["wall_s"] = time.perf_counter() - started
    (out / "il_result.json").write_text(json.dumps(result, separators=(",", ":")))
    print(f"saved the policy to {out / 'bc_policy.zip'} (load: PaperCnnPolicy.load) and the results to {out / 'il_result.json'}")


if __name__ == "__main__":
    main()
