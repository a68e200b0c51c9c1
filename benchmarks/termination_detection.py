"""Which rule ends virtual crashes? The learned termination head vs ``semantic_crash`` on predicted,
held and ego-motion frames.

Trains UAMBRLSAC on ``uambrl/Urban-v0`` with the shipped YAML (``--params`` overrides it) and, after
every refit, takes D_E's held-out transitions (never trained on): all terminal ones and up to
``--negatives`` others. For each it reports

* the rule on the *real* next frame (the ceiling of a frame-based rule),
* the rule on the ensemble-mean predicted frame and on a frame sampled as rollouts sample it
  (one member, fixed noise), as true/false positive rates against D_E's terminal flags,
* the rule on the start frame moved by the predicted pose (``virtual_image="ego_motion"``,
  :mod:`sb3_uambrl.envs.ego_motion_frames`): from the ensemble-mean physical state and as rollouts sample it,
* the learned head's mean probability on terminal and on other transitions (what rollouts drew
  termination from before ``termination_fn`` was set).

It also runs ``--random-steps`` of a noisy random steering driver on the real env and scores the rule
on its frames (crashes from ``info["crashed"]``): on the real next frame, on the held start frame
(``virtual_image="held"``) and on the start frame moved by the real next pose, one and two steps
before the scored step, and, per contact class (off-road, vehicle, pedestrian), how many real next frames
that class flags at an off-road crash, at a collision and at no crash. ``--steps 0`` runs the random driver only.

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
from sb3_uambrl.envs.semantic_crash import CONTACT_CLASSES, semantic_crash
from sb3_uambrl.experiments.driving_jobs import algorithm_kwargs, make_training_env
from sb3_uambrl.uambrl.rollouts import sample_transition


def rates(flags: np.ndarray, terminal: np.ndarray) -> dict[str, float]:
    return {"tpr": float(flags[terminal].mean()) if terminal.any() else float("nan"),
            "fpr": float(flags[~terminal].mean()) if (~terminal).any() else float("nan")}


def stacked(observations: list[dict]) -> dict[str, th.Tensor]:
    return {key: th.as_tensor(np.stack([obs[key] for obs in observations])).float() for key in ("image", "physical")}


def random_driver(steps: int, seed: int) -> dict[str, float]:
    """The rule on frames of a random steering driver (AR(1) steering, resets at episode ends): the real
    next frame (``tpr``/``fpr``), the held start frame and the start frame moved by the real next pose,
    the start one (``held_1``, ``ego_motion_1``) or two (``*_2``, within the episode) steps before."""
    env = gym.make("uambrl/Urban-v0")
    rule = env.unwrapped.ego_motion_frames()
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    before, after, crashed, off_road, episode_steps, steering = [], [], [], [], [], 0.0
    t = 0
    for _ in range(steps):
        steering = float(np.clip(0.8 * steering + 0.5 * rng.normal(), -1.0, 1.0))
        next_obs, _, terminated, truncated, info = env.step(np.array([steering], dtype=np.float32))
        before.append(obs)
        after.append(next_obs)
        crashed.append(bool(info["crashed"]))
        off_road.append(bool(info["off_road"]))
        episode_steps.append(t)
        obs, t = next_obs, t + 1
        if terminated or truncated:
            obs, _ = env.reset()
            steering, t = 0.0, 0
    crashed_array, nexts = np.asarray(crashed), stacked(after)
    off_road_array = np.asarray(off_road)
    out = {"steps": steps, "crashes": int(crashed_array.sum()), "off_road_crashes": int(off_road_array.sum()),
           **rates(semantic_crash(None, None, nexts).numpy(), crashed_array)}
    # per contact class on the real next frame: steps flagged, at an off-road crash, at a collision, at no crash
    for name in CONTACT_CLASSES:
        flags = semantic_crash(None, None, nexts, contact_classes=(name,)).numpy()
        out[f"by_class_{name}"] = {"flagged": int(flags.sum()), "at_off_road": int((flags & off_road_array).sum()),
                                   "at_collision": int((flags & crashed_array & ~off_road_array).sum()),
                                   "at_no_crash": int((flags & ~crashed_array).sum())}
    for k in (1, 2):
        scored = np.flatnonzero(np.asarray(episode_steps) >= k - 1)  # a start k steps before, same episode
        start = stacked([before[i - (k - 1)] for i in scored])
        moved = rule(None, start, start, {"image": start["image"], "physical": nexts["physical"][scored]}, k)
        out.update({f"held_{k}_{key}": value for key, value in rates(semantic_crash(None, None, start).numpy(), crashed_array[scored]).items()})
        out.update({f"ego_motion_{k}_{key}": value for key, value in rates(semantic_crash(None, None, moved).numpy(), crashed_array[scored]).items()})
    return out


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
    rule = model.env.env_method("ego_motion_frames", indices=0)[0]
    start = batch.observations
    moved_mean = rule(None, start, start, mean_frame, 1)
    moved_sampled, _, _, _ = sample_transition(model.ensemble, prediction, start, batch.actions, model.model_noise_std, frames=rule)
    held = model.ensemble.hold_frames(start, mean_frame)
    out = {"step": model.num_timesteps, "terminal": int(is_terminal.sum()), "other": int((~is_terminal).sum())}
    for name, frames in (("real", batch.next_observations), ("mean", mean_frame), ("sampled", sampled_frame), ("held", held),
                         ("ego_motion_mean", moved_mean), ("ego_motion_sampled", moved_sampled)):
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
    driver = result["random_driver"]
    print(f"\nrandom driver, {driver['steps']} steps, {driver['crashes']} crashes: the rule on\n"
          "| frame | TPR | FPR |\n|---|---|---|", flush=True)
    for label, key in (("real next frame", ""), ("held, 1 step", "held_1_"), ("ego motion, 1 step", "ego_motion_1_"),
                       ("held, 2 steps", "held_2_"), ("ego motion, 2 steps", "ego_motion_2_")):
        print(f"| {label} | {driver[key + 'tpr']:.3f} | {driver[key + 'fpr']:.3f} |")
    print(f"\nper contact class on the real next frame ({driver['off_road_crashes']} of the crashes off-road)\n"
          "| class | steps flagged | at an off-road crash | at a collision | at no crash |\n|---|---|---|---|---|")
    for name in CONTACT_CLASSES:
        c = driver[f"by_class_{name}"]
        print(f"| {name} | {c['flagged']} | {c['at_off_road']} | {c['at_collision']} | {c['at_no_crash']} |")
    if args.steps == 0:
        write(result, args)
        return
    kwargs, wrappers = algorithm_kwargs("uambrl_sac", "uambrl/Urban-v0", args.seed, args.params)
    env = make_training_env("uambrl/Urban-v0", wrappers, None, None, args.seed)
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
    columns = ("real", "mean", "sampled", "held", "ego_motion_mean", "ego_motion_sampled")
    print("\nTPR / FPR of the rule per frame, then the learned head's p (terminal / other)\n"
          f"| after refit (env step) | terminal / other rows | {' | '.join(columns)} | head p |\n|{'---|' * (len(columns) + 3)}")
    for p in points:
        rates_text = " | ".join(f"{p[c + '_tpr']:.2f} / {p[c + '_fpr']:.3f}" for c in columns)
        print(f"| {p['step']} | {p['terminal']} / {p['other']} | {rates_text} | "
              f"{p.get('head_p_terminal', float('nan')):.3f} / {p.get('head_p_other', float('nan')):.3f} |")
    write(result, args)


def write(result: dict, args: argparse.Namespace) -> None:
    name = f"termination_detection_urban{'-' + args.tag if args.tag else ''}_s{args.seed}.json"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / name).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out / name}")


if __name__ == "__main__":
    main()
