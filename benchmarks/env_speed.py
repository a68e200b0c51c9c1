"""Environment speed: env steps per second with image observations, per scenario id.

Usage (from the repository root)::

    python benchmarks/env_speed.py [--steps 4000] [--repeats 3]

Each id is stepped with uniformly random steering from a seeded generator, resetting when an
episode ends (resets are included in the time). The best of ``--repeats`` runs is reported
(this machine is shared; the best run is the least disturbed one). Also reported: a zero-steering
policy (longer episodes) and ``render_mode="rgb_array"`` frames per second.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import sb3_uambrl  # noqa: F401  (registers the ids)
from sb3_uambrl.envs import ENV_IDS


def steps_per_second(env_id: str, steps: int, policy: str, repeats: int) -> float:
    env = gym.make(env_id)
    best = 0.0
    for r in range(repeats):
        rng = np.random.default_rng(r)
        env.reset(seed=r)
        t0 = time.perf_counter()
        for _ in range(steps):
            a = rng.uniform(-1, 1, 1).astype(np.float32) if policy == "random" else np.zeros(1, np.float32)
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        best = max(best, steps / (time.perf_counter() - t0))
    env.close()
    return best


def render_fps(env_id: str, frames: int) -> float:
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(frames):
        env.render()
    return frames / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{'env id':26s} {'random steps/s':>15s} {'zero-steer steps/s':>19s} {'rgb_array fps':>14s}")
    for env_id in ENV_IDS:
        rand = steps_per_second(env_id, args.steps, "random", args.repeats)
        zero = steps_per_second(env_id, args.steps, "zero", args.repeats)
        fps = render_fps(env_id, 200)
        print(f"{env_id:26s} {rand:15.0f} {zero:19.0f} {fps:14.0f}")


if __name__ == "__main__":
    main()
