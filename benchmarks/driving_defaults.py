"""Which SAC learning rate / entropy coefficient to use as default on the driving ids (not a test).

Plain SB3 SAC on ``uambrl/Urban-v0`` (scenario (a): three parked cars, two pedestrians) with the
image-only observation (``image_only=True``, 64x64 uint8), no reward shaping, a paper-size CNN
(Appendix Tables II-III: conv 8/16/32, kernel 6, stride 2, dense 256 then 64) and the Table III
settings that are not under test (batch 64, gamma 0.97, tau 0.005). Each configuration differs only
in ``learning_rate`` and ``ent_coef``; the rest is identical and all run side by side from this
script.

Measured per run, on the training episodes (stochastic policy): the env step at which an episode
first got past the k-th parked car (k = 1, 2, 3) and first reached x_tar (success), the number of
cars passed and the success rate over the last ``--window`` episodes; on a deterministic evaluation
every ``--eval-freq`` steps (``--eval-episodes`` episodes): the mean progress x_ego / x_tar and the
success rate; and the entropy coefficient over time.

SAC updates dominate the cost on CPU (about 50 ms per update of this CNN at batch 64 on one core),
so ``--train-freq`` (env steps per update) lets a bounded CPU budget cover more env steps; it is the
same for every configuration.

    python benchmarks/driving_defaults.py --configs zoo paper fixed_alpha --seeds 0 --steps 18000 --train-freq 2
    python benchmarks/driving_defaults.py --summarize benchmarks/results/driving_defaults_*.json
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl.experiments.driving_jobs import cars_passed
from sb3_uambrl.uambrl.policies import PaperCnnExtractor

ENV_ID = "uambrl/Urban-v0"

#: name -> (learning_rate, ent_coef); everything else is shared (see ``COMMON``)
CONFIGS: dict[str, dict[str, Any]] = {
    "zoo": dict(learning_rate=3e-4, ent_coef="auto"),  # SB3 defaults for both
    "paper": dict(learning_rate=1e-4, ent_coef=0.005),  # Table III
    "fixed_alpha": dict(learning_rate=3e-4, ent_coef=0.005),  # Table III's alpha at SB3's learning rate
    "slow_auto": dict(learning_rate=1e-4, ent_coef="auto"),  # Table III's learning rate, learned alpha
}

#: Table III settings held fixed in every configuration
COMMON: dict[str, Any] = dict(batch_size=64, gamma=0.97, tau=0.005, buffer_size=50_000, learning_starts=1_000)


POLICY_KWARGS: dict[str, Any] = dict(features_extractor_class=PaperCnnExtractor, net_arch=dict(pi=[64], qf=[64, 64]))


class DrivingProgress(BaseCallback):
    """Record training episodes, periodic deterministic evaluations and the entropy coefficient.

    :param eval_freq: evaluate every this many env steps
    :param eval_episodes: deterministic evaluation episodes each time
    :param seed: seed of the evaluation env
    """

    def __init__(self, eval_freq: int, eval_episodes: int, seed: int) -> None:
        super().__init__()
        self.eval_freq = eval_freq
        self.eval_episodes = eval_episodes
        self.eval_env = gym.make(ENV_ID, image_only=True)
        self.eval_env.reset(seed=10_000 + seed)
        config = self.eval_env.unwrapped.config
        self.car_xs = sorted(float(x) for x, _lane in config["stationary_cars"])
        self.x_tar = float(config["x_tar"])
        self.episodes: list[dict[str, Any]] = []
        self.evaluations: list[dict[str, Any]] = []
        self.ent_coef: list[tuple[int, float]] = []
        self.eval_seconds = 0.0

    def _current_ent_coef(self) -> float:
        log_ent = getattr(self.model, "log_ent_coef", None)
        if log_ent is not None:
            return float(th.exp(log_ent.detach()).item())
        return float(self.model.ent_coef_tensor.item())

    def _evaluate(self) -> None:
        started = time.perf_counter()
        progress, successes = [], []
        for _ in range(self.eval_episodes):
            obs, _ = self.eval_env.reset()
            done = False
            info: dict[str, Any] = {}
            while not done:
                action, _ = self.model.predict(obs, deterministic=True)
                obs, _reward, terminated, truncated, info = self.eval_env.step(action)
                done = terminated or truncated
            progress.append(min(info["x_ego"] / self.x_tar, 1.0))
            successes.append(bool(info["success"]))
        self.evaluations.append(
            dict(step=self.num_timesteps, progress=float(np.mean(progress)), success=float(np.mean(successes)))
        )
        self.eval_seconds += time.perf_counter() - started

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                self.episodes.append(
                    dict(
                        step=self.num_timesteps,
                        x_ego=float(info["x_ego"]),
                        cars=cars_passed(info["x_ego"], self.car_xs),
                        success=bool(info["success"]),
                        crashed=bool(info["crashed"]),
                    )
                )
        if self.num_timesteps % self.eval_freq == 0:
            self.ent_coef.append((self.num_timesteps, self._current_ent_coef()))
            self._evaluate()
        return True


def run(config_name: str, seed: int, steps: int, train_freq: int, eval_freq: int, eval_episodes: int) -> dict[str, Any]:
    """Train one configuration on one seed and return its record."""
    env = gym.make(ENV_ID, image_only=True)
    model = SAC(
        "CnnPolicy",
        env,
        train_freq=train_freq,
        policy_kwargs=POLICY_KWARGS,
        seed=seed,
        verbose=0,
        device="cpu",
        **COMMON,
        **CONFIGS[config_name],
    )
    callback = DrivingProgress(eval_freq, eval_episodes, seed)
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(steps, callback=callback)
    return dict(
        config=config_name,
        seed=seed,
        steps=steps,
        train_freq=train_freq,
        hyperparams={**COMMON, **CONFIGS[config_name]},
        wall_s=time.perf_counter() - wall,
        cpu_s=time.process_time() - cpu,
        eval_s=callback.eval_seconds,
        episodes=callback.episodes,
        evaluations=callback.evaluations,
        ent_coef=callback.ent_coef,
        car_xs=callback.car_xs,
    )


def first_step(episodes: list[dict[str, Any]], predicate: Any) -> int | None:
    """Env step at the end of the first episode satisfying ``predicate`` (None if none did)."""
    return next((e["step"] for e in episodes if predicate(e)), None)


def summarize(record: dict[str, Any], window: int) -> dict[str, Any]:
    """One table row of a run record."""
    episodes = record["episodes"]
    last = episodes[-window:]
    evaluations = record["evaluations"]
    ent = record["ent_coef"]
    return dict(
        config=record["config"],
        seed=record["seed"],
        lr=record["hyperparams"]["learning_rate"],
        ent_coef=record["hyperparams"]["ent_coef"],
        first_car1=first_step(episodes, lambda e: e["cars"] >= 1),
        first_car2=first_step(episodes, lambda e: e["cars"] >= 2),
        first_car3=first_step(episodes, lambda e: e["cars"] >= 3),
        first_success=first_step(episodes, lambda e: e["success"]),
        episodes=len(episodes),
        last_cars=float(np.mean([e["cars"] for e in last])) if last else math.nan,
        last_success=float(np.mean([e["success"] for e in last])) if last else math.nan,
        best_eval_progress=max((e["progress"] for e in evaluations), default=math.nan),
        final_eval_progress=evaluations[-1]["progress"] if evaluations else math.nan,
        final_eval_success=evaluations[-1]["success"] if evaluations else math.nan,
        alpha_mid=ent[len(ent) // 2][1] if ent else math.nan,
        alpha_end=ent[-1][1] if ent else math.nan,
        cpu_min=record["cpu_s"] / 60,
    )


def binned(record: dict[str, Any], bin_steps: int) -> dict[str, Any]:
    """Success rate / mean cars passed of the training episodes ending in each ``bin_steps`` window."""
    row: dict[str, Any] = {"config": record["config"], "seed": record["seed"]}
    for start in range(0, max((e["step"] for e in record["episodes"]), default=0) + 1, bin_steps):
        window = [e for e in record["episodes"] if start <= e["step"] < start + bin_steps]
        if window:
            row[f"{start // 1000}k-{(start + bin_steps) // 1000}k"] = (
                f"{np.mean([e['success'] for e in window]):.2f} / {np.mean([e['cars'] for e in window]):.2f}"
            )
    return row


def print_table(rows: list[dict[str, Any]]) -> None:
    """Print the summary rows as a Markdown table."""
    if not rows:
        return
    keys = list(rows[0])

    def fmt(value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, float):
            return f"{value:.3g}"
        return str(value)

    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for row in rows:
        print("| " + " | ".join(fmt(row[k]) for k in keys) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=["zoo", "paper", "fixed_alpha"], choices=sorted(CONFIGS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--steps", type=int, default=18_000)
    parser.add_argument("--train-freq", type=int, default=2, help="env steps per SAC update (same for all configs)")
    parser.add_argument("--eval-freq", type=int, default=3_000)
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--window", type=int, default=20, help="last training episodes averaged in the table")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--summarize", nargs="+", type=Path, help="only print the table of saved records")
    parser.add_argument("--bins", type=int, default=None, help="with --summarize: also success / cars per window of this many steps")
    args = parser.parse_args()

    if args.summarize:
        records = [json.loads(path.read_text()) for path in args.summarize]
        print_table([summarize(r, args.window) for r in records])
        if args.bins:
            print()
            print_table([binned(r, args.bins) for r in records])
        return

    th.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        for name in args.configs:
            record = run(name, seed, args.steps, args.train_freq, args.eval_freq, args.eval_episodes)
            path = args.out / f"driving_defaults_{name}_s{seed}.json"
            path.write_text(json.dumps(record))
            rows.append(summarize(record, args.window))
            print(f"saved {path}", flush=True)
    print_table(rows)


if __name__ == "__main__":
    main()
