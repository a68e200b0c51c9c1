"""UA-MBRL against SAC on an image task that is not ours: Pendulum-v1 seen only through pixels (not a test).

The observation is gymnasium's own rendering of Pendulum-v1, converted to grayscale, resized to
``size`` x ``size`` and stacked over 3 frames by SB3's ``VecFrameStack`` (one frame has no angular
velocity), so UAMBRLSAC's image model predicts the newest frame and shifts the stack. Both sides use
the paper's actor/critic (``PaperCnnPolicy``), rl-zoo3's Pendulum learning rate (1e-3), the same
seeds and one SAC update per env step; UA-MBRL adds the image ensemble (refits of
``--model-steps`` gradient steps every 250 env steps, 64 rollouts every 25 steps). One job per
(algorithm, size, seed) writes ``benchmarks/results/pixel_pendulum/<algo>_<size>_s<seed>.json``
(every training episode's return, a final 5-episode deterministic evaluation, CPU seconds per part)
and is skipped when its file exists.

    python benchmarks/pixel_pendulum.py run --sizes 64 --seeds 0 1 --steps 5000
    python benchmarks/pixel_pendulum.py summarize
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecFrameStack

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.experiments.driving_jobs import PartTimer
from sb3_uambrl.uambrl.policies import PaperCnnPolicy

RESULTS = Path("benchmarks/results/pixel_pendulum")
FRAMES = 3


class PendulumPixels(gym.ObservationWrapper):
    """Pendulum-v1's ``rgb_array`` frame as a grayscale ``(1, size, size)`` uint8 image."""

    def __init__(self, env: gym.Env, size: int) -> None:
        super().__init__(env)
        self.size = size
        self.observation_space = spaces.Box(0, 255, (1, size, size), np.uint8)

    def observation(self, observation):
        frame = cv2.cvtColor(self.env.render(), cv2.COLOR_RGB2GRAY)
        return cv2.resize(frame, (self.size, self.size), interpolation=cv2.INTER_AREA)[None]


def make_env(size: int, seed: int):
    env = make_vec_env(lambda: PendulumPixels(gym.make("Pendulum-v1", render_mode="rgb_array"), size), n_envs=1, seed=seed)
    return VecFrameStack(env, n_stack=FRAMES, channels_order="first")


def run(algo: str, size: int, seed: int, steps: int, model_steps: int, out: Path = RESULTS) -> Path:
    path = out / f"{algo}_{size}_s{seed}.json"
    if path.exists():
        return path
    th.set_num_threads(1)
    started = time.process_time()
    common = dict(learning_rate=1e-3, batch_size=64, buffer_size=steps, learning_starts=500, seed=seed, verbose=0)
    env = make_env(size, seed)
    if algo == "sac":
        model = SAC(PaperCnnPolicy, env, **common)
        timer = PartTimer(model, {"sac_updates": "train"})
    else:
        model = UAMBRLSAC(PaperCnnPolicy, env, model_train_freq=250, model_fit_kwargs={"max_gradient_steps": model_steps},
                          n_rollouts=64, rollout_freq=25, model_buffer_size=10_000, **common)
        timer = PartTimer(model, {"sac_updates": "train", "model_fits": "fit_model", "rollouts": "inject_rollouts"})
    model.learn(steps)
    train_cpu = time.process_time() - started
    returns = [float(r) for r in env.get_attr("episode_returns")[0]]  # Monitor keeps every episode
    mean, std = evaluate_policy(model, make_env(size, 1000 + seed), n_eval_episodes=5, deterministic=True)
    result = {"algo": algo, "size": size, "seed": seed, "steps": steps, "model_steps": model_steps,
              "episode_returns": returns, "final_return": float(mean), "final_return_std": float(std),
              "cpu_s": {"train_total": train_cpu, **timer.seconds},
              "virtual_transitions": getattr(model, "counts", {}).get("virtual_transitions", 0)}
    out.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, path)
    return path


def random_return(episodes: int = 20) -> tuple[float, float]:
    """Mean and std of the return of uniformly random actions (seeds 0..episodes-1): the no-learning level."""
    env, returns = gym.make("Pendulum-v1"), []
    for seed in range(episodes):
        env.reset(seed=seed)
        env.action_space.seed(seed)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    return float(np.mean(returns)), float(np.std(returns))


def summarize(folder: Path = RESULTS) -> str:
    results = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    lines = ["| size | side | seeds | last 5 training episodes (mean return) | final eval return (5 episodes, mean over seeds) | CPU ms/step |",
             "|---|---|---|---|---|---|"]
    finals: dict[tuple[int, str], float] = {}
    for size in sorted({r["size"] for r in results}):
        for algo in ("sac", "uambrl_sac"):
            rows = [r for r in results if r["size"] == size and r["algo"] == algo]
            if not rows:
                continue
            last = np.mean([np.mean(r["episode_returns"][-5:]) for r in rows])
            final = float(np.mean([r["final_return"] for r in rows]))
            finals[size, algo] = final
            cpu = np.mean([1000 * r["cpu_s"]["train_total"] / r["steps"] for r in rows])
            seeds = " ".join(str(r["seed"]) for r in rows)
            lines.append(f"| {size} | {algo} | {seeds} | {last:.0f} | {final:.0f} | {cpu:.0f} |")
    for size in sorted({s for s, _ in finals}):
        if (size, "sac") in finals and (size, "uambrl_sac") in finals:
            lines.append(f"\n{size}x{size}: final return UA-MBRL - SAC = {finals[size, 'uambrl_sac'] - finals[size, 'sac']:+.0f}")
    mean, std = random_return()
    lines.append(f"\nrandom actions: {mean:.0f} ± {std:.0f} (20 episodes)")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run_parser = sub.add_parser("run")
    run_parser.add_argument("--algo", nargs="+", default=["sac", "uambrl_sac"], choices=["sac", "uambrl_sac"])
    run_parser.add_argument("--sizes", type=int, nargs="+", default=[64])
    run_parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    run_parser.add_argument("--steps", type=int, default=5000)
    run_parser.add_argument("--model-steps", type=int, default=20)
    run_parser.add_argument("--out", type=Path, default=RESULTS)
    sub.add_parser("summarize").add_argument("--folder", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.command == "run":
        for size in args.sizes:
            for seed in args.seeds:
                for algo in args.algo:
                    print(run(algo, size, seed, args.steps, args.model_steps, args.out), flush=True)
    print(summarize(args.out if args.command == "run" else args.folder))


if __name__ == "__main__":
    main()
