"""Which SAC learning rate / entropy coefficient to use as default on the driving ids (not a test).

Jobs of the one runner (:func:`~sb3_uambrl.experiments.driving_jobs.run_job`): SB3's SAC on ``uambrl/Urban-v0``
(scenario (a)) with the shipped ``hyperparams/sac.yml`` entry (the paper's networks, ``PaperCnnPolicy``, the eq. (27)
reward wrappers, Table III's batch, gamma and tau), each configuration differing only in ``learning_rate`` and
``ent_coef`` (tag ``lr-<name>``). Measured from the result files alone: the env step at which a training
episode first got past the k-th parked car (k = 1, 2, 3) and first reached x_tar (success), the number of cars
passed and the success rate over the last ``--window`` episodes, and the runner's deterministic evaluations
(mean progress x_ego / x_tar).

    python benchmarks/driving_defaults.py run --configs zoo paper fixed_alpha --seeds 0 --steps 18000
    python benchmarks/driving_defaults.py summarize benchmarks/results/driving_defaults

docs/cli.md ("Driving defaults") gives the 0.1 measurement that chose the shipped values, made by this script's
0.1 version (its own training loop, on the image-only observation without reward shaping:
``git show 03f518c:benchmarks/driving_defaults.py``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

from sb3_uambrl.experiments.driving_jobs import load_results, run_job

ENV_ID = "uambrl/Urban-v0"
RESULTS = Path("benchmarks/results/driving_defaults")
#: name -> the constructor arguments under test, over the YAML entry
CONFIGS: dict[str, dict[str, Any]] = {
    "zoo": {"learning_rate": 3e-4, "ent_coef": "auto"},  # SB3 defaults for both
    "paper": {"learning_rate": 1e-4, "ent_coef": 0.005},  # Table III
    "fixed_alpha": {"learning_rate": 3e-4, "ent_coef": 0.005},  # Table III's alpha at SB3's learning rate
    "slow_auto": {"learning_rate": 1e-4, "ent_coef": "auto"},  # Table III's learning rate, learned alpha
}


def run(
    name: str, seed: int, steps: int, out: Path = RESULTS, eval_freq: int = 3000, eval_episodes: int = 2, final_episodes: int = 5
) -> Path:
    """One configuration on one seed (an existing result file is kept)."""
    return run_job(
        "sac",
        ENV_ID,
        seed,
        steps,
        out,
        f"lr-{name}",
        CONFIGS[name],
        eval_freq=eval_freq,
        eval_episodes=eval_episodes,
        final_episodes=final_episodes,
        report=True,
    )


def first_step(episodes: list[dict[str, Any]], predicate: Any) -> int | None:
    """Env step at the end of the first episode satisfying ``predicate`` (None if none did)."""
    return next((e["step"] for e in episodes if predicate(e)), None)


def row(result: dict[str, Any], window: int) -> dict[str, Any]:
    """One table row of a result file."""
    episodes, evals = result["episodes"], result["evals"]
    last = episodes[-window:]
    overrides = result["job"]["overrides"]
    return {
        "config": result["job"]["tag"].removeprefix("lr-"),
        "seed": result["job"]["seed"],
        "lr": overrides.get("learning_rate"),
        "ent_coef": overrides.get("ent_coef"),
        **{f"first_car{k}": first_step(episodes, lambda e, k=k: e["cars_passed"] >= k) for k in (1, 2, 3)},
        "first_success": first_step(episodes, lambda e: e["success"]),
        "episodes": len(episodes),
        "last_cars": float(np.mean([e["cars_passed"] for e in last])) if last else math.nan,
        "last_success": float(np.mean([e["success"] for e in last])) if last else math.nan,
        "best_eval_progress": max((e["progress"] for e in evals), default=math.nan),
        "final_eval_progress": evals[-1]["progress"] if evals else math.nan,
        "cpu_min": result["cpu_s"]["train_total"] / 60,
    }


def table(rows: list[dict[str, Any]]) -> str:
    """The rows as a Markdown table."""
    if not rows:
        return ""

    def fmt(value: Any) -> str:
        return "-" if value is None else f"{value:.3g}" if isinstance(value, float) else str(value)

    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    return "\n".join(lines + ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows])


def summarize(folder: Path = RESULTS, window: int = 20) -> str:
    results = [r for r in load_results(folder) if r["job"]["tag"].startswith("lr-")]
    return table([row(r, window) for r in sorted(results, key=lambda r: (r["job"]["seed"], r["job"]["tag"]))])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run_parser = sub.add_parser("run")
    run_parser.add_argument("--configs", nargs="+", default=["zoo", "paper", "fixed_alpha"], choices=sorted(CONFIGS))
    run_parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    run_parser.add_argument("--steps", type=int, default=18_000)
    run_parser.add_argument("--eval-freq", type=int, default=3_000)
    run_parser.add_argument("--eval-episodes", type=int, default=2)
    run_parser.add_argument(
        "--final-episodes", type=int, default=5, help="episodes per scenario in the runner's final evaluation"
    )
    run_parser.add_argument("--out", type=Path, default=RESULTS)
    summary = sub.add_parser("summarize")
    summary.add_argument("folder", type=Path, nargs="?", default=RESULTS)
    for command in (run_parser, summary):
        command.add_argument("--window", type=int, default=20, help="last training episodes averaged in the table")
    args = parser.parse_args(argv)
    if args.command == "run":
        for seed in args.seeds:
            for name in args.configs:
                print(run(name, seed, args.steps, args.out, args.eval_freq, args.eval_episodes, args.final_episodes), flush=True)
    print(summarize(args.out if args.command == "run" else args.folder, args.window))


if __name__ == "__main__":
    main()
