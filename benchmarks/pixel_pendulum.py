"""UA-MBRL against SAC on an image task that is not ours: Pendulum-v1 seen only through pixels (not a test).

Jobs of the one runner (:func:`~sb3_uambrl.experiments.driving_jobs.run_job`) on ``Pendulum-v1`` made with
``render_mode="rgb_array"``, whose observation is the env's own render through gymnasium's wrappers (:func:`pixels`):
grayscale, resized to ``size`` x ``size``, stacked over 3 frames (one frame has no angular velocity), so
UAMBRLSAC's image model predicts the newest frame and shifts the stack. Both sides use the paper's actor/critic
(``PaperCnnPolicy``), rl-zoo3's Pendulum learning rate (the YAML entry's 1e-3), the same seeds and one SAC update
per env step; UA-MBRL adds the image ensemble (refits of ``--model-steps`` gradient steps every 250 env steps, 64
rollouts every 25 steps). The runner evaluates ``--eval-episodes`` deterministic episodes (5) every ``--eval-freq`` steps; one result
file per (side, size, seed) in ``benchmarks/results/pixel_pendulum/``, tag ``pixels<size>``.

    python -m benchmarks.pixel_pendulum run --sizes 64 --seeds 0 1 --steps 5000
    python -m benchmarks.pixel_pendulum summarize

(``-m`` from the repository root: the jobs name :func:`pixels` as ``benchmarks.pixel_pendulum.pixels``.) The files of
the 0.1 script (its own training loop) are in ``benchmarks/results/archive/pixel_pendulum/``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import AddRenderObservation, FrameStackObservation, GrayscaleObservation, ResizeObservation

from sb3_uambrl.experiments.driving_jobs import load_results, run_job

RESULTS = Path("benchmarks/results/pixel_pendulum")
FRAMES = 3
SIDES = ("sac", "uambrl_sac")


def pixels(env: gym.Env, size: int = 64, frames: int = FRAMES) -> gym.Env:
    """``env``'s ``rgb_array`` render as a ``(frames, size, size)`` uint8 stack of grayscale frames, newest last
    (resized before the grayscale, which gymnasium computes in float64)."""
    small = ResizeObservation(AddRenderObservation(env, render_only=True), (size, size))
    return FrameStackObservation(GrayscaleObservation(small), frames)


def side_overrides(algo: str, size: int, steps: int, model_steps: int) -> dict:
    """The job's settings over the YAML entry: the pixel observation, the paper's CNNs, the benchmark's model cadence."""
    common = {
        "env_wrapper": [{"benchmarks.pixel_pendulum.pixels": {"size": size}}],
        "policy": "sb3_uambrl.uambrl.policies.PaperCnnPolicy",
        "batch_size": 64,
        "buffer_size": steps,
        "learning_starts": 500,
    }
    if algo == "sac":
        return common
    return {
        **common,
        "model_train_freq": 250,
        "model_fit_kwargs": {"max_gradient_steps": model_steps},
        "n_rollouts": 64,
        "rollout_freq": 25,
        "model_buffer_size": 10_000,
    }


def run(
    algo: str,
    size: int,
    seed: int,
    steps: int,
    model_steps: int,
    out: Path = RESULTS,
    eval_freq: int = 1000,
    eval_episodes: int = 5,
) -> Path:
    """One job (an existing result file is kept)."""
    return run_job(
        algo,
        "Pendulum-v1",
        seed,
        steps,
        out,
        f"pixels{size}",
        side_overrides(algo, size, steps, model_steps),
        env_config={"render_mode": "rgb_array"},
        eval_freq=eval_freq,
        eval_episodes=eval_episodes,
        checkpoint_freq=0,
        report=True,
    )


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
    """Per size and side: the last 5 training episodes, the last evaluation, virtual transitions and CPU per step."""
    results = load_results(folder)
    size_of = {id(r): int(r["job"]["tag"].removeprefix("pixels")) for r in results}
    lines = [
        "| size | side | seeds | last 5 training episodes (mean return) | last evaluation (mean over seeds) "
        "| virtual transitions | CPU ms per step (without evaluations) |",
        "|---|---|---|---|---|---|---|",
    ]
    finals: dict[tuple[int, str], float] = {}
    for size in sorted(set(size_of.values())):
        for algo in SIDES:
            rows = [r for r in results if size_of[id(r)] == size and r["job"]["algo"] == algo]
            if not rows:
                continue
            last = np.mean([np.mean([e["return"] for e in r["episodes"][-5:]]) for r in rows])
            finals[size, algo] = final = float(np.mean([r["evals"][-1]["return_mean"] for r in rows]))
            virtual = " / ".join(str(sum(i["stored"] for i in r["model"]["injections"])) for r in rows) if algo != "sac" else "–"
            cpu = np.mean(
                [1000 * (r["cpu_s"]["train_total"] - r["cpu_s"].get("evaluation", 0.0)) / r["job"]["steps"] for r in rows]
            )
            seeds = " ".join(str(r["job"]["seed"]) for r in rows)
            lines.append(f"| {size} | {algo} | {seeds} | {last:.0f} | {final:.0f} | {virtual} | {cpu:.0f} |")
    for size in sorted({s for s, _ in finals}):
        if (size, "sac") in finals and (size, "uambrl_sac") in finals:
            lines.append(
                f"\n{size}x{size}: last evaluation UA-MBRL - SAC = {finals[size, 'uambrl_sac'] - finals[size, 'sac']:+.0f}"
            )
    mean, std = random_return()
    lines.append(f"\nrandom actions: {mean:.0f} ± {std:.0f} (20 episodes)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run_parser = sub.add_parser("run")
    run_parser.add_argument("--algo", nargs="+", default=list(SIDES), choices=SIDES)
    run_parser.add_argument("--sizes", type=int, nargs="+", default=[64])
    run_parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    run_parser.add_argument("--steps", type=int, default=5000)
    run_parser.add_argument("--model-steps", type=int, default=20)
    run_parser.add_argument("--eval-freq", type=int, default=1000)
    run_parser.add_argument("--eval-episodes", type=int, default=5)
    run_parser.add_argument("--out", type=Path, default=RESULTS)
    sub.add_parser("summarize").add_argument("--folder", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.command == "run":
        for size in args.sizes:
            for seed in args.seeds:
                for algo in args.algo:
                    print(
                        run(algo, size, seed, args.steps, args.model_steps, args.out, args.eval_freq, args.eval_episodes),
                        flush=True,
                    )
    print(summarize(args.out if args.command == "run" else args.folder))


if __name__ == "__main__":
    main()
