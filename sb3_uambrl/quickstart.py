"""A short UA-MBRL training on the default driving scenario (the README's main job).

    python -m sb3_uambrl.quickstart                 # 2,000 steps on uambrl/Urban-v0
    python -m sb3_uambrl.quickstart --steps 20000 --out runs/longer

Trains ``UAMBRLSAC("CnnPolicy", ...)`` — the paper's networks on the Dict(image, physical) observation —
with Table III's batch size, gamma and tau, SB3's learned entropy coefficient, learning rate 3e-4
(docs/cli.md), the driving YAML's model (physical state, reward and termination predicted; virtual
frames drawn from the predicted ego motion) with refits small enough for a CPU, shows a progress bar and
SB3's log table, then evaluates the deterministic policy and prints where everything went. This is a
smoke-sized run: driving well takes ~10^5 steps (``sb3-uambrl-train --algo uambrl_sac --env uambrl/Urban-v0``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.zoo import shipped_entry

QUICK_SETTINGS: dict[str, Any] = dict(
    learning_rate=3e-4,  # Table III's 1e-4 stalled in our driving runs (docs/cli.md)
    batch_size=64,  # Table III
    gamma=0.97,  # Table III
    tau=0.005,  # Table III
    buffer_size=50_000,
    learning_starts=500,
    # Table III's model learning rate and batch; 20 gradient steps per refit (the YAML's 50), for a smoke run
    model_fit_kwargs={"learning_rate": 5e-4, "batch_size": 128, "max_gradient_steps": 20},
    n_rollouts=32,
    rollout_freq=20,
    model_buffer_size=20_000,
)
#: taken from the env's entry of hyperparams/uambrl_sac.yml, so the smoke run trains the model the YAML ships
#: (on the driving envs: no decoder, ego-motion virtual frames, refits every 500 steps, the footprint crash rule
#: against the road users' boxes, which `yaml_env_kwargs` has the env observe,
#: 5-step rollouts from the last 1,000 real states)
YAML_MODEL_KEYS = (
    "virtual_image",
    "model_kwargs",
    "model_train_freq",
    "termination_fn",
    "rollout_horizon",
    "rollout_start_window",
)


#: the closing lines: what a smoke-budget agent does, and the command that trains one that drives
NEXT_STEPS = """
What to expect: {steps} steps teach the loop, not the road. Such an agent drives into the first parked car, and
as the parked cars stand where they stood, its evaluation episodes end in the same crash whatever the seed
(the pedestrians differ, but it never reaches them). An agent that passes the parked cars takes some 10^4 steps
with the YAML's settings, about an hour on one core per 20,000 steps:
    sb3-uambrl-train --algo uambrl_sac --env {env} -n 20000 --seed 0 --num-threads 1
"""


def yaml_model_settings(env_id: str) -> dict:
    """The model choices of ``env_id``'s entry in the shipped ``uambrl_sac.yml`` (none for an env without one)."""
    entry = shipped_entry("uambrl_sac", env_id, missing_ok=True)  # no entry: the library's defaults
    return {key: entry[key] for key in YAML_MODEL_KEYS if key in entry}


def yaml_env_kwargs(env_id: str) -> dict:
    """The env arguments of ``env_id``'s entry (the driving entries observe the road users' boxes their crash rule
    reads)."""
    return dict(shipped_entry("uambrl_sac", env_id, missing_ok=True).get("env_kwargs") or {})


def build_agent(env: gym.Env, env_id: str, seed: int) -> UAMBRLSAC:
    """The main job's agent: ``QUICK_SETTINGS`` and the YAML's model choices for ``env_id``."""
    return UAMBRLSAC("CnnPolicy", env, seed=seed, verbose=1, **QUICK_SETTINGS, **yaml_model_settings(env_id))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="uambrl/Urban-v0")
    parser.add_argument("--steps", type=int, default=2_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: small nets on a shared CPU run faster)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default runs/quickstart-<time>)")
    args = parser.parse_args()
    if args.steps < 1:
        parser.error("--steps must be >= 1")
    th.set_num_threads(args.threads)
    out = args.out or Path("runs") / f"quickstart-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)

    env = Monitor(gym.make(args.env, **yaml_env_kwargs(args.env)), str(out / "monitor"))
    model = build_agent(env, args.env, args.seed)
    model.set_logger(configure(str(out), ["stdout", "csv", "tensorboard"]))
    print(f"UA-MBRL on {args.env} for {args.steps} steps; logs in {out}", flush=True)
    model.learn(args.steps, progress_bar=True, log_interval=5)
    model.save(out / "uambrl_sac")

    eval_env = gym.make(args.env, **yaml_env_kwargs(args.env))
    for episode in range(args.eval_episodes):
        obs, info = eval_env.reset(seed=10_000 + episode)
        done, total, steps = False, 0.0, 0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = eval_env.step(action)
            total, steps, done = total + float(reward), steps + 1, terminated or truncated
        print(
            f"eval episode {episode}: return {total:.2f}, {steps} steps, success={info['success']}, "
            f"crashed={info['crashed']}, {info['distance_to_target']:.0f} m short of the target"
        )

    print(
        f"\nvirtual transitions generated: {model.counts['virtual_transitions']}, "
        f"ensemble refits: {model.model_fits}, mean k* of the last rollouts: "
        f"{model.logger.name_to_value.get('uambrl/k_star_mean', float('nan')):.2f}"
    )
    print(f"model:        {out / 'uambrl_sac.zip'}  (UAMBRLSAC.load)")
    print(f"logs:         {out} (progress.csv, TensorBoard: tensorboard --logdir {out})")
    print(f"episodes:     {out / 'monitor.monitor.csv'}")
    print("time spent:   " + ", ".join(f"{k} {v:.0f} s" for k, v in model.time_spent.items()))
    print(NEXT_STEPS.format(env=args.env, steps=args.steps))


if __name__ == "__main__":
    main()
