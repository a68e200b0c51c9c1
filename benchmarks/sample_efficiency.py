"""Sample efficiency of UA-MBRL against SAC at matched SAC updates per env step (not a test).

Both sides use rl-zoo3's tuned SAC hyperparameters for Pendulum-v1 (learning rate 1e-3, SB3 defaults
otherwise) and the same ``gradient_steps``; UAMBRLSAC and the Fig. 5 baselines (MABSAC with 5- and
10-step rollouts, MVESAC with H = 10) use their library defaults (MAB-SAC adds its imagined updates,
each taken with probability sigma_hat^2, to the ``gradient_steps`` real ones, as its Algorithm 1 does). Every ``--eval-freq``
env steps the deterministic policy is evaluated on 10 episodes. Printed per seed: env steps until the
mean return first reaches ``--threshold``, and the return at the budget; then the median ratio
SAC / UA-MBRL of those step counts, the mean evaluation return over the run (paired seeds) and the wall-clock per env step split into SAC updates, model fitting
and rollouts (evaluation excluded), in CPU time of the single-threaded process.

    python benchmarks/sample_efficiency.py                     # SAC, UA-MBRL, MAB-SAC (5, 10), MVE-SAC (10): 3 seeds, gradient_steps 1 and 10
    python benchmarks/sample_efficiency.py --seeds 0 --gradient-steps 1 --budget 3000
    python benchmarks/sample_efficiency.py --report benchmarks/results/*.json   # merge split runs
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_uambrl import MABSAC, MVESAC, UAMBRLSAC
from sb3_uambrl.uambrl.arguments import GROUP_DEFAULTS, migrate_arguments

try:
    from pendulum_oracle import ExactModelAgent, PendulumOracleEnsemble
except ImportError:  # run as a module from the repository root
    from benchmarks.pendulum_oracle import ExactModelAgent, PendulumOracleEnsemble

ENV_ID = "Pendulum-v1"
ZOO_SAC = dict(learning_rate=1e-3)  # rl-zoo3 hyperparams/sac.yml, Pendulum-v1


class CpuTimed:
    """Accumulates this process's CPU time per phase. The machines here are shared, so CPU time of a
    single-threaded process (torch.set_num_threads(1)) is a steadier cost measure than wall-clock."""

    def _timed(self, phase: str, method, *args, **kwargs):
        self.cpu_spent = getattr(self, "cpu_spent", {})
        started = time.process_time()
        try:
            return method(*args, **kwargs)
        finally:
            self.cpu_spent[phase] = self.cpu_spent.get(phase, 0.0) + time.process_time() - started


class TimedSAC(CpuTimed, SAC):
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self._timed("sac_updates", super().train, gradient_steps, batch_size)


class TimedUAMBRLSAC(CpuTimed, UAMBRLSAC):
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self._timed("sac_updates", super().train, gradient_steps, batch_size)

    def fit_model(self) -> None:
        self._timed("model_fit", super().fit_model)

    def inject_rollouts(self) -> None:
        self._timed("rollouts", super().inject_rollouts)


class TimedMABSAC(TimedUAMBRLSAC, MABSAC):
    """MAB-SAC (Kalweit & Boedecker) with the same timers."""


class TimedMVESAC(TimedUAMBRLSAC, MVESAC):
    """MVE-SAC (Feinberg et al.) with the same timers."""


class TimedOracleUAMBRLSAC(ExactModelAgent, TimedUAMBRLSAC):
    """UA-MBRL's loop with the exact Pendulum equations as its model: the ceiling of the virtual data."""


ORACLE = dict(model_class=PendulumOracleEnsemble, uncertainty_kwargs={"noise_std": 0.0})
#: --algos name -> (class, constructor arguments over the library defaults); the baselines of Fig. 5
ALGOS = {
    "sac": (TimedSAC, {}),
    "uambrl": (TimedUAMBRLSAC, {}),
    "oracle": (TimedOracleUAMBRLSAC, ORACLE),
    "mab5": (TimedMABSAC, dict(rollout_horizon=5)),
    "mab10": (TimedMABSAC, dict(rollout_horizon=10)),
    "mve10": (TimedMVESAC, dict(mve_horizon=10)),
}


class Evaluator(BaseCallback):
    """Evaluate the deterministic policy every ``eval_freq`` env steps; time spent here is excluded."""

    def __init__(self, eval_freq: int, n_episodes: int, seed: int) -> None:
        super().__init__()
        self.eval_freq = eval_freq
        self.n_episodes = n_episodes
        self.env = make_vec_env(ENV_ID, n_envs=n_episodes, seed=10_000 + seed)
        self.curve: list[tuple[int, float]] = []
        self.eval_seconds = 0.0
        self.eval_cpu_seconds = 0.0

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq == 0:
            started, cpu_started = time.perf_counter(), time.process_time()
            mean, _ = evaluate_policy(self.model, self.env, n_eval_episodes=self.n_episodes, deterministic=True)
            self.curve.append((self.num_timesteps, float(mean)))
            self.eval_seconds += time.perf_counter() - started
            self.eval_cpu_seconds += time.process_time() - cpu_started
        return True


def run(algo: str, seed: int, gradient_steps: int, budget: int, eval_freq: int, n_episodes: int, uambrl_kwargs: dict | None = None) -> dict:
    th.manual_seed(seed)
    cls, extra = ALGOS[algo]
    if algo in ("uambrl", "oracle"):
        given = migrate_arguments(uambrl_kwargs or {})  # a 0.1 command line's names (error_model_kwargs, ...) still run
        merged = {group: {**given[group], **extra[group]} for group in GROUP_DEFAULTS if group in given and group in extra}
        extra = {**given, **extra, **merged}  # the oracle's noise_std over the given uncertainty_kwargs, key by key
    model = cls("MlpPolicy", ENV_ID, seed=seed, gradient_steps=gradient_steps, **ZOO_SAC, **extra)
    evaluator = Evaluator(eval_freq, n_episodes, seed)
    started, cpu_started = time.perf_counter(), time.process_time()
    model.learn(budget, callback=evaluator)
    seconds = time.perf_counter() - started - evaluator.eval_seconds
    cpu_seconds = time.process_time() - cpu_started - evaluator.eval_cpu_seconds
    spent = dict(model.cpu_spent)
    result = {
        "algo": algo,
        "seed": seed,
        "gradient_steps": gradient_steps,
        "curve": evaluator.curve,
        "wall_seconds_per_step": seconds / budget,
        "seconds_per_step": cpu_seconds / budget,
        "split_per_step": {name: value / budget for name, value in spent.items()},
    }
    if algo.startswith("mab"):
        result["mab"] = {"updates": dict(model.updates), "imagination_probability": model.imagination_probability}
    if algo != "sac":
        result["counts"] = dict(model.counts)
        result["model_fits"] = model.model_fits
        logged = model.logger.name_to_value
        result["last_logged"] = {k: float(v) for k, v in logged.items() if k.startswith(("uambrl/", "model/"))}
    return result


def mean_return(result: dict) -> float:
    """Mean of the evaluation curve over the run (the area under it per evaluation): all of learning
    counts, not only the first evaluation past the threshold."""
    return float(np.mean([value for _, value in result["curve"]]))


def steps_to(curve: list[tuple[int, float]], threshold: float) -> int | None:
    return next((step for step, value in curve if value >= threshold), None)


def main() -> None:
    th.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--gradient-steps", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--budget", type=int, nargs="+", default=None, help="env steps per gradient-steps value (default 6000 at 1, 2500 otherwise)")
    parser.add_argument("--eval-freq", type=int, default=250)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--threshold", type=float, default=-200.0)
    parser.add_argument("--uambrl-kwargs", type=json.loads, default={}, help='UAMBRLSAC arguments over its defaults, JSON (e.g. \'{"real_ratio": 0.2}\')')
    parser.add_argument("--algos", nargs="+", default=["sac", "uambrl", "mab5", "mab10", "mve10"], choices=sorted(ALGOS),
                        help="oracle: UA-MBRL with the exact Pendulum equations as its model (the ceiling of model data); "
                             "mab5/mab10: MAB-SAC with 5/10-step rollouts; mve10: MVE-SAC with H = 10 (Fig. 5)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/sample_efficiency.json"))
    parser.add_argument("--report", type=Path, nargs="+", help="only print the tables of earlier --out files (runs split over processes)")
    args = parser.parse_args()
    if args.report:
        report([r for path in args.report for r in json.loads(path.read_text())], args.threshold, args.eval_freq, args.episodes)
        return
    budgets = args.budget or [6000 if g == 1 else 2500 for g in args.gradient_steps]
    if len(budgets) == 1:
        budgets = budgets * len(args.gradient_steps)

    results = []
    for gradient_steps, budget in zip(args.gradient_steps, budgets):
        for seed in args.seeds:
            for algo in args.algos:  # side by side, same process
                result = run(algo, seed, gradient_steps, budget, args.eval_freq, args.episodes, args.uambrl_kwargs)
                result["budget"] = budget
                results.append(result)
                reached = steps_to(result["curve"], args.threshold)
                print(f"  gs={gradient_steps} seed={seed} {algo:6s}: reaches {args.threshold:g} at {reached}, "
                      f"final {result['curve'][-1][1]:.0f}, {1000 * result['seconds_per_step']:.1f} CPU ms/step", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    if "sac" in args.algos and len(args.algos) > 1:
        report(results, args.threshold, args.eval_freq, args.episodes)
    print(f"\nraw results: {args.out}")


NAMES = {"sac": "SAC", "uambrl": "UA-MBRL", "oracle": "exact-model UA-MBRL", "mab5": "MAB-SAC (5)", "mab10": "MAB-SAC (10)",
         "mve10": "MVE-SAC (10)"}


def report(results: list[dict], threshold: float, eval_freq: int, episodes: int) -> None:
    """Print the tables for every algorithm against SAC (same seed and gradient_steps) in ``results``."""
    print(f"\n{ENV_ID}: env steps until the mean deterministic return (over {episodes} episodes, "
          f"every {eval_freq} steps) first reaches {threshold:g}; '>B' = not within the budget B (counted as 2B in the ratio)")
    algos = [algo for algo in NAMES if any(r["algo"] == algo for r in results)]
    others = [algo for algo in algos if algo != "sac"]
    header = "| gradient_steps | seed | " + " | ".join(f"{NAMES[a]} steps" for a in algos) + " | " + " | ".join(f"{NAMES[a]} final" for a in algos) + " |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    summary = []
    for gradient_steps in sorted({r["gradient_steps"] for r in results}):
        group = [r for r in results if r["gradient_steps"] == gradient_steps]
        ratios: dict[str, list[float]] = {algo: [] for algo in others}
        areas: dict[str, list[tuple[float, float]]] = {algo: [] for algo in others}  # (SAC, it) per shared seed
        for seed in sorted({r["seed"] for r in group}):
            run_of = {r["algo"]: r for r in group if r["seed"] == seed}
            if "sac" not in run_of:
                continue
            budget = {algo: r["budget"] for algo, r in run_of.items()}
            reached = {algo: steps_to(r["curve"], threshold) for algo, r in run_of.items()}
            for algo in others:
                if algo in run_of:  # not reached counts as twice the budget
                    ratios[algo].append((reached["sac"] or 2 * budget["sac"]) / (reached[algo] or 2 * budget[algo]))
                    areas[algo].append((mean_return(run_of["sac"]), mean_return(run_of[algo])))
            steps = " | ".join(str(reached[a]) if reached.get(a) else (f">{budget[a]}" if a in run_of else "-") for a in algos)
            finals = " | ".join(f"{run_of[a]['curve'][-1][1]:.0f}" if a in run_of else "-" for a in algos)
            print(f"| {gradient_steps} | {seed} | {steps} | {finals} |")
        def mean_over(algo: str, values) -> float:
            return float(np.mean([values(r) for r in group if r["algo"] == algo]))  # noqa: B023 (used in this iteration)

        for algo in others:
            if ratios[algo]:
                summary.append((
                    gradient_steps, NAMES[algo], statistics.median(ratios[algo]), *np.mean(areas[algo], axis=0),
                    mean_over("sac", lambda r: r["seconds_per_step"]), mean_over(algo, lambda r: r["seconds_per_step"]),
                    *(mean_over(who, lambda r, key=key: r["split_per_step"].get(key, 0.0))
                      for who, key in (("sac", "sac_updates"), (algo, "sac_updates"), (algo, "model_fit"), (algo, "rollouts"))),
                ))  # fmt: skip
    print("\nCost per env step in CPU ms (one torch thread; evaluation excluded):")
    print("| gradient_steps | algorithm | median steps ratio SAC/it | mean eval return (SAC / it) | SAC | it | ratio it/SAC "
          "| SAC updates (SAC / it) | model fit | rollouts |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for g, name, ratio, sac_area, area, sac_t, t, sac_up, up, fit, roll in summary:
        print(f"| {g} | {name} | {ratio:.2f} | {sac_area:.0f} / {area:.0f} | {1e3 * sac_t:.2f} | {1e3 * t:.2f} | {t / sac_t:.2f} | {1e3 * sac_up:.2f} / {1e3 * up:.2f} | {1e3 * fit:.2f} | {1e3 * roll:.2f} |")  # noqa: E501 (a table row)


if __name__ == "__main__":
    main()
