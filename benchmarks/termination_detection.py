"""Which rule ends virtual crashes? The learned termination head vs ``semantic_crash`` on predicted frames.

Trains UAMBRLSAC on ``uambrl/Urban-v0`` with the shipped YAML (``--params`` overrides it) and, after
every refit, takes D_E's held-out transitions (never trained on): all terminal ones and up to
``--negatives`` others. For each it reports

* the rule on the *real* next frame (the ceiling of a frame-based rule),
* the rule on the ensemble-mean predicted frame and on a frame sampled as rollouts sample it
  (one member, fixed noise), as true/false positive rates against D_E's terminal flags,
* the learned head's mean probability on terminal and on other transitions (what rollouts drew
  termination from before ``termination_fn`` was set).

It also runs ``--random-steps`` of a noisy random steering driver on the real env and scores the rule
on its frames (crashes from ``info["crashed"]``).

    python benchmarks/termination_detection.py --steps 5100 --seed 1
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.envs.semantic_crash import semantic_crash
from sb3_uambrl.experiments.driving_jobs import algorithm_kwargs, make_training_env
from sb3_uambrl.uambrl.rollouts import sample_transition


def rates(flags: np.ndarray, terminal: np.ndarray) -> dict[str, float]:
    return {"tpr": float(flags[terminal].mean()) if terminal.any() else float("nan"),
            "fpr": float(flags[~terminal].mean()) if (~terminal).any() else float("nan")}


def random_driver(steps: int, seed: int) -> dict[str, float]:
    """The rule on real frames of a random steering driver (AR(1) steering, resets at episode ends)."""
    env = gym.make("uambrl/Urban-v0")
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    frames, crashed, steering = [], [], 0.0
    for _ in range(steps):
        steering = float(np.clip(0.8 * steering + 0.5 * rng.normal(), -1.0, 1.0))
        obs, _, terminated, truncated, info = env.step(np.array([steering], dtype=np.float32))
        frames.append(obs["image"])
        crashed.append(bool(info["crashed"]))
        if terminated or truncated:
            env.reset()
            steering = 0.0
    flags = semantic_crash(None, None, {"image": th.as_tensor(np.stack(frames)).float()}).numpy()
    crashed_array = np.asarray(crashed)
    return {"steps": steps, "crashes": int(crashed_array.sum()), **rates(flags, crashed_array)}


@th.no_grad()
def measure(model: UAMBRLSAC, negatives: int, rng: np.random.Generator) -> dict[str, float]:
    data, slots = model.real_transitions()
    terminal = data.terminals.flatten().cpu().numpy() > 0
    holdout = model._holdout_slots[slots]
    others = np.flatnonzero(~terminal & holdout)
    rows = np.concatenate([np.flatnonzero(terminal & holdout), rng.choice(others, min(negatives, len(others)), replace=False)])
    batch = data.select(th.as_tensor(rows, device=model.device))
    is_terminal = batch.terminals.flatten().cpu().numpy() > 0
    prediction = model.ensemble(batch.observations, batch.actions)
    mean_frame, _ = model.ensemble.decode(batch.observations, prediction.normalized.mean(dim=0))
    sampled_frame, _, _, _ = sample_transition(model.ensemble, prediction, batch.observations, batch.actions, model.model_noise_std)
    out = {"step": model.num_timesteps, "terminal": int(is_terminal.sum()), "other": int((~is_terminal).sum())}
    for name, frames in (("real", batch.next_observations), ("mean", mean_frame), ("sampled", sampled_frame)):
        out.update({f"{name}_{key}": value for key, value in rates(semantic_crash(None, None, frames).cpu().numpy(), is_terminal).items()})
    if prediction.terminal_logits is not None:
        probability = th.sigmoid(prediction.terminal_logits).mean(dim=0).cpu().numpy()
        out.update(head_p_terminal=float(probability[is_terminal].mean()) if is_terminal.any() else float("nan"),
                   head_p_other=float(probability[~is_terminal].mean()))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5100)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--negatives", type=int, default=600)
    parser.add_argument("--random-steps", type=int, default=4000)
    parser.add_argument("--params", type=json.loads, default={}, help="JSON overrides of the YAML entry")
    parser.add_argument("--tag", default="")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    th.set_num_threads(1)

    result = {"random_driver": random_driver(args.random_steps, args.seed)}
    print("real frames of a random driver:", result["random_driver"], flush=True)
    kwargs, wrappers = algorithm_kwargs("uambrl_sac", "uambrl/Urban-v0", args.seed, args.params)
    env = make_training_env("uambrl/Urban-v0", wrappers, None, None)
    env.reset(seed=args.seed)
    model = UAMBRLSAC(env=env, verbose=0, **kwargs)
    rng = np.random.default_rng(args.seed)
    points: list[dict] = []
    fit = model.fit_model

    def fit_and_measure() -> None:
        fit()
        points.append(measure(model, args.negatives, rng))
        print(points[-1], flush=True)

    model.fit_model = fit_and_measure  # type: ignore[method-assign]
    model.learn(args.steps)
    result.update(points=points, steps=args.steps, seed=args.seed, params=args.params)
    print("\n| after refit (env step) | terminal / other rows | rule on real frame: TPR / FPR | mean predicted frame | "
          "sampled frame | learned head p: terminal / other |\n|---|---|---|---|---|---|")
    for p in points:
        print(f"| {p['step']} | {p['terminal']} / {p['other']} | {p['real_tpr']:.2f} / {p['real_fpr']:.3f} | "
              f"{p['mean_tpr']:.2f} / {p['mean_fpr']:.3f} | {p['sampled_tpr']:.2f} / {p['sampled_fpr']:.3f} | "
              f"{p.get('head_p_terminal', float('nan')):.3f} / {p.get('head_p_other', float('nan')):.3f} |")
    name = f"termination_detection_urban{'-' + args.tag if args.tag else ''}_s{args.seed}.json"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / name).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out / name}")


if __name__ == "__main__":
    main()
