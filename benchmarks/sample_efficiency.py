"""Sample efficiency on Pendulum-v1 at matched SAC updates per env step: jobs of the one runner (not a test).

Every side is a job of :func:`~sb3_uambrl.experiments.driving_jobs.run_job` on ``Pendulum-v1`` with its shipped
YAML entry (rl-zoo3's tuned SAC learning rate 1e-3 on every side, each algorithm's library defaults otherwise)
and the ``gradient_steps`` of the command line, in the job's tag (``gs10``, ``gs10-h5``, ...):

- ``sac``: SB3's SAC;
- ``uambrl``: UAMBRLSAC;
- ``exact``: UA-MBRL's loop with copies of the simulator as its model (``uambrl_sac_exact``, the same
  mechanism as the driving ceiling): the ceiling of what virtual data adds at these updates;
- ``mab5`` / ``mab10``: MAB-SAC with 5- and 10-step rollouts; ``mve10``: MVE-SAC with H = 10 (Fig. 5's baselines).

The runner evaluates the deterministic policy every ``--eval-freq`` env steps on ``--episodes`` episodes and
records CPU seconds per part (one torch thread). ``report`` reads the result files alone: per seed, env steps
until the mean evaluation return first reaches ``--threshold``; per side, the median ratio SAC / side of those
step counts over shared seeds, the mean evaluation return over the run and the CPU per env step without the
evaluations.

    python benchmarks/sample_efficiency.py run --seeds 0 1 2 --gradient-steps 1 10
    python benchmarks/sample_efficiency.py run --sides sac uambrl --seeds 0 --gradient-steps 10 --params '{"omega": 5}' --tag omega5
    python benchmarks/sample_efficiency.py report benchmarks/results/pendulum

The files of the 0.1 script (one JSON list per process, ``se_gs*.json``) are in
``benchmarks/results/archive/pendulum/``; docs/research/pendulum_sample_efficiency.md cites them.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np

from sb3_uambrl.experiments.driving_jobs import load_results, run_job

ENV_ID = "Pendulum-v1"
RESULTS = Path("benchmarks/results/pendulum")
#: side -> (runner algorithm, tag suffix, constructor arguments over the YAML entry)
SIDES = {
    "sac": ("sac", "", {}),
    "uambrl": ("uambrl_sac", "", {}),
    "exact": ("uambrl_sac_exact", "", {}),
    "mab5": ("mab_sac", "h5", {"rollout_horizon": 5}),
    "mab10": ("mab_sac", "h10", {"rollout_horizon": 10}),
    "mve10": ("mve_sac", "h10", {"mve_horizon": 10}),
}
NAMES = {
    "sac": "SAC",
    "uambrl": "UA-MBRL",
    "exact": "exact-model UA-MBRL",
    "mab5": "MAB-SAC (5)",
    "mab10": "MAB-SAC (10)",
    "mve10": "MVE-SAC (10)",
}
#: the sides that take ``--params`` (UA-MBRL's arguments)
UAMBRL_SIDES = ("uambrl", "exact")


def side_tag(side: str, gradient_steps: int, tag: str = "") -> str:
    """The job tag of ``side`` at ``gradient_steps``: ``gs10``, ``gs10-h5``, ``gs10-omega5`` (a ``--params`` variant)."""
    suffix = SIDES[side][1]
    return "-".join(part for part in (f"gs{gradient_steps}", suffix, tag if side in UAMBRL_SIDES else "") if part)


def run_side(
    side: str,
    seed: int,
    gradient_steps: int,
    budget: int,
    out: Path,
    eval_freq: int,
    episodes: int,
    params: dict | None = None,
    tag: str = "",
) -> Path:
    """One job of ``side`` (an existing result file is kept)."""
    algo, _, overrides = SIDES[side]
    overrides = {**overrides, **(params if side in UAMBRL_SIDES else {}), "gradient_steps": gradient_steps}
    return run_job(
        algo,
        ENV_ID,
        seed,
        budget,
        out,
        side_tag(side, gradient_steps, tag),
        overrides,
        eval_freq=eval_freq,
        eval_episodes=episodes,
        checkpoint_freq=0,
        report=True,
    )


def side_of(result: dict) -> tuple[int, str, str]:
    """(gradient_steps, side, variant tag) of a result file."""
    job = result["job"]
    parts = job["tag"].split("-")
    gradient_steps = int(parts[0][2:])
    for side, (algo, suffix, _) in SIDES.items():
        if algo == job["algo"] and (parts[1:2] == [suffix] if suffix else True):
            return gradient_steps, side, "-".join(parts[2 if suffix else 1 :])
    raise ValueError(f"{result.get('file')}: no side runs {job['algo']} with tag {job['tag']!r}")


def curve(result: dict) -> list[tuple[int, float]]:
    return [(e["step"], e["return_mean"]) for e in result["evals"]]


def mean_return(result: dict) -> float:
    """Mean of the evaluation curve over the run: all of learning counts, not only the first evaluation past the threshold."""
    return float(np.mean([value for _, value in curve(result)]))


def steps_to(points: list[tuple[int, float]], threshold: float) -> int | None:
    return next((step for step, value in points if value >= threshold), None)


def cpu_per_step(result: dict, part: str = "train_total") -> float:
    """CPU seconds per env step of ``part``; the total without the evaluations."""
    cpu = result["cpu_s"]
    seconds = cpu["train_total"] - cpu.get("evaluation", 0.0) if part == "train_total" else cpu.get(part, 0.0)
    return seconds / result["job"]["steps"]


def label(name: str) -> str:
    """A side's name in the tables: ``"uambrl (omega5)"`` -> ``"UA-MBRL (omega5)"``."""
    side, _, variant = name.partition(" ")
    return NAMES[side] + (f" {variant}" if variant else "")


def report(results: list[dict], threshold: float) -> str:
    """The tables of every side against SAC (same seed, ``gradient_steps`` and budget) in ``results``."""
    keyed = {}
    for result in results:
        gradient_steps, side, variant = side_of(result)
        keyed[(gradient_steps, result["job"]["steps"], side + (f" ({variant})" if variant else ""), result["job"]["seed"])] = (
            result
        )
    lines = [
        f"{ENV_ID}: env steps until the mean deterministic evaluation return first reaches {threshold:g}; "
        "'>B' = not within the budget B (counted as 2B in the ratio)",
        "",
        "| gradient_steps | budget | side | seeds | steps to the threshold per seed | median steps ratio SAC/it "
        "| mean eval return (SAC / it) | CPU ms per step (SAC / it) | ratio it/SAC | SAC updates / model fits / rollouts (it) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for gradient_steps, budget in sorted({key[:2] for key in keyed}):
        names = sorted(
            {key[2] for key in keyed if key[:2] == (gradient_steps, budget)},
            key=lambda name: (list(SIDES).index(name.split(" ")[0]), name),
        )
        for name in names:
            seeds = sorted(seed for g, b, n, seed in keyed if (g, b, n) == (gradient_steps, budget, name))
            runs = [keyed[(gradient_steps, budget, name, seed)] for seed in seeds]
            reached = [steps_to(curve(r), threshold) for r in runs]
            per_seed = ", ".join(f"{seed}: {step if step else f'>{budget}'}" for seed, step in zip(seeds, reached))
            sac = {seed: keyed.get((gradient_steps, budget, "sac", seed)) for seed in seeds}
            paired = [(sac[seed], run, step) for seed, run, step in zip(seeds, runs, reached) if sac[seed] is not None]
            if name == "sac" or not paired:
                lines.append(f"| {gradient_steps} | {budget} | {label(name)} | {len(seeds)} | {per_seed} | | | | | |")
                continue
            ratios = [(steps_to(curve(s), threshold) or 2 * budget) / (step or 2 * budget) for s, _, step in paired]
            sac_cpu, cpu = (float(np.mean([cpu_per_step(r[i]) for r in paired])) for i in (0, 1))
            parts = " / ".join(
                f"{1e3 * float(np.mean([cpu_per_step(r[1], part) for r in paired])):.2f}"
                for part in ("sac_updates", "model_fits", "rollouts")
            )
            lines.append(
                f"| {gradient_steps} | {budget} | {label(name)} | {len(paired)} "
                f"| {per_seed} | {statistics.median(ratios):.2f} "
                f"| {np.mean([mean_return(r[0]) for r in paired]):.0f} / {np.mean([mean_return(r[1]) for r in paired]):.0f} "
                f"| {1e3 * sac_cpu:.2f} / {1e3 * cpu:.2f} | {cpu / sac_cpu:.2f} | {parts} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run the jobs (one result file each; existing files are kept)")
    run.add_argument("--sides", nargs="+", default=["sac", "uambrl", "mab5", "mab10", "mve10"], choices=list(SIDES))
    run.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    run.add_argument("--gradient-steps", type=int, nargs="+", default=[1, 10])
    run.add_argument(
        "--budget",
        type=int,
        nargs="+",
        default=None,
        help="env steps per gradient-steps value (default 6000 at 1, 2500 otherwise)",
    )
    run.add_argument("--eval-freq", type=int, default=250)
    run.add_argument("--episodes", type=int, default=10)
    run.add_argument(
        "--params", type=json.loads, default={}, help="UAMBRLSAC arguments over the YAML entry for the UA-MBRL sides, JSON"
    )
    run.add_argument("--tag", default="", help="names a --params variant (part of the UA-MBRL sides' tags)")
    run.add_argument("--out", type=Path, default=RESULTS)
    summary = commands.add_parser("report", help="print the tables of a folder of result files")
    summary.add_argument("folder", type=Path, nargs="?", default=RESULTS)
    for command in (run, summary):
        command.add_argument("--threshold", type=float, default=-200.0)
    args = parser.parse_args(argv)
    if args.command == "report":
        print(report(load_results(args.folder), args.threshold))
        return
    if args.params and not args.tag:
        parser.error("--params needs a --tag that names the variant")
    budgets = args.budget or [6000 if g == 1 else 2500 for g in args.gradient_steps]
    if len(budgets) == 1:
        budgets = budgets * len(args.gradient_steps)
    for gradient_steps, budget in zip(args.gradient_steps, budgets):
        for seed in args.seeds:
            for side in args.sides:  # side by side, one after the other in this process
                run_side(side, seed, gradient_steps, budget, args.out, args.eval_freq, args.episodes, args.params, args.tag)
    print(report(load_results(args.out), args.threshold))
    print(f"\nresult files: {args.out}")


if __name__ == "__main__":
    main()
