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

    python -m benchmarks.termination_detection --steps 5100 --seed 1

``--offline`` trains nothing: it scores the crash rules against the simulator's crash on transitions of a
random driver and of trained agents (``--agents``: SB3 zips of ``SAC``/``UAMBRLSAC`` driving stochastically,
as in training), per contact class (off-road, vehicle, pedestrian):

* one-step transitions: ``semantic_crash`` on the real next frame and on the start frame moved by the real
  next pose, and ``footprint_crash`` (:mod:`sb3_uambrl.envs.footprint_crash`) from the start frame and that pose,
  against the frame's pixels and (``footprint_crash_boxes``) against the road users' boxes the env observes with
  ``config["road_users"]`` (the drives record them; the agents read the image and the pose only);
* open-loop rollouts of ``--horizon`` steps from the same start states with the same actions, the pose the
  real one (frames moved by the real pose) or the learned one (``--model``: a ``UAMBRLSAC`` zip whose
  ensemble predicts the pose, sampled as rollouts sample it): each rule's terminations, false ones included,
  per virtual step, next to the simulator's;
* the simulator's exact geometry: the gap between the ego's box and the nearest road user's at each road-user crash
  (the simulator pushes overlapping boxes apart to touching), how often crash-free steps pass closer than 0.1, 0.2 and
  0.4 m (the view's pixel is 0.4 m), and the real gap where the real-pose rules end a run falsely;
* the rule a finer check could run (``exact_boxes``): the ego's exact box at the real pose against the road users'
  exact boxes at the step's (or run's) start, without and with the simulator's 0.2 m look-ahead, one-step and
  open-loop with the real pose.

    python -m benchmarks.termination_detection --offline --random-steps 4000 --agent-steps 4000 \
        --agents sac.zip uambrl_sac.zip --model uambrl_sac.zip --seed 1

Result files, in ``benchmarks/results/termination_detection/`` (``--tag`` names a variant): the random driver and
the offline scores are measurement jobs (:mod:`sb3_uambrl.experiments.measurement_jobs`:
``termination_random_driver_s<seed>.json``, ``termination_offline_s<seed>.json``, under ``"measurements"``); the
training run is a job of the one runner with :class:`RefitTerminationProbe` riding along (tag ``termination``, under
``"probe"``; run from the repository root with ``-m``, the job names its probe by module). The 0.1 script's files
(``git show 03f518c:benchmarks/termination_detection.py``) are in ``benchmarks/results/archive/termination_detection/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.envs.footprint_crash import FootprintCrash
from sb3_uambrl.envs.objective import clearance, rectangle
from sb3_uambrl.envs.semantic_crash import CONTACT_CLASSES, semantic_crash
from sb3_uambrl.experiments.driving_jobs import run_job
from sb3_uambrl.experiments.measurement_jobs import run_measurement
from sb3_uambrl.uambrl.rollouts import sample_transition

RESULTS = Path("benchmarks/results/termination_detection")


def rates(flags: np.ndarray, terminal: np.ndarray) -> dict[str, float]:
    return {
        "tpr": float(flags[terminal].mean()) if terminal.any() else float("nan"),
        "fpr": float(flags[~terminal].mean()) if (~terminal).any() else float("nan"),
    }


def stacked(observations: list[dict]) -> dict[str, th.Tensor]:
    return {key: th.as_tensor(np.stack([obs[key] for obs in observations])).float() for key in observations[0]}


#: road users whose boxes the offline drives observe (the env's ``config["road_users"]``), for ``footprint_crash_boxes``
ROAD_USERS = 4


def frame_and_pose(observations: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    """The keys an agent trained on the paper's observation reads (the image and the physical state)."""
    return {key: observations[key] for key in ("image", "physical")}


def model_keys(observations: dict[str, th.Tensor], agent: UAMBRLSAC | None) -> dict[str, th.Tensor]:
    """The keys ``agent``'s ensemble takes: the image and pose, and the keys it carries (the road users' boxes of an
    agent trained with them)."""
    carried = getattr(agent.ensemble, "carried_keys", []) if agent is not None else []
    return {**frame_and_pose(observations), **{key: observations[key] for key in carried}}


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
    out = {
        "steps": steps,
        "crashes": int(crashed_array.sum()),
        "off_road_crashes": int(off_road_array.sum()),
        **rates(semantic_crash(None, None, nexts).numpy(), crashed_array),
    }
    # per contact class on the real next frame: steps flagged, at an off-road crash, at a collision, at no crash
    for name in CONTACT_CLASSES:
        flags = semantic_crash(None, None, nexts, contact_classes=(name,)).numpy()
        out[f"by_class_{name}"] = {
            "flagged": int(flags.sum()),
            "at_off_road": int((flags & off_road_array).sum()),
            "at_collision": int((flags & crashed_array & ~off_road_array).sum()),
            "at_no_crash": int((flags & ~crashed_array).sum()),
        }
    for k in (1, 2):
        scored = np.flatnonzero(np.asarray(episode_steps) >= k - 1)  # a start k steps before, same episode
        start = stacked([before[i - (k - 1)] for i in scored])
        moved = rule(None, start, start, {"image": start["image"], "physical": nexts["physical"][scored]}, k)
        out.update(
            {
                f"held_{k}_{key}": value
                for key, value in rates(semantic_crash(None, None, start).numpy(), crashed_array[scored]).items()
            }
        )
        out.update(
            {
                f"ego_motion_{k}_{key}": value
                for key, value in rates(semantic_crash(None, None, moved).numpy(), crashed_array[scored]).items()
            }
        )
    return out


# ---------------------------------------------------------------------------------- --offline
def drive_transitions(env: gym.Env, act: Any, steps: int, seed: int) -> dict[str, Any]:
    """``steps`` real transitions of the driver ``act(obs) -> action`` (episodes reset at their end): the
    observations, actions, the crash and its class (``none``, ``off_road``, ``vehicle``, ``pedestrian``)
    and where each episode starts."""
    obs, _ = env.reset(seed=seed)
    observations, actions, kinds, episode, gaps, users, egos = [obs], [], [], [], [], [], []
    index = 0
    for _ in range(steps):
        action = act(obs)
        users.append(road_user_corners(env))  # where the road users stand at the step's start
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(np.asarray(action, dtype=np.float32))
        kinds.append(crash_kind(env, info))
        gaps.append(road_user_gap(env))
        egos.append((env.unwrapped.vehicle.position.copy(), float(env.unwrapped.vehicle.heading)))
        episode.append(index)
        observations.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            observations[-1] = {"end": observations[-1], "reset": obs}  # the step's next state, then the new start
            index += 1
    return {
        "observations": observations,
        "actions": actions,
        "kinds": kinds,
        "episode": np.asarray(episode),
        "gaps": np.asarray(gaps),
        "road_users": users,
        "egos": egos,
        "ego_size": (env.unwrapped.vehicle.LENGTH, env.unwrapped.vehicle.WIDTH),
    }


def road_user_corners(env: gym.Env) -> list[tuple[str, np.ndarray]]:
    """Every road user's kind and exact box (corners, highway-env's frame)."""
    u = env.unwrapped
    return [
        ("pedestrian" if type(o).__name__ == "Pedestrian" else "vehicle", rectangle(o.position, o.heading, o.LENGTH, o.WIDTH))
        for o in (*u.road.vehicles, *u.road.objects)
        if o is not u.vehicle
    ]


#: metres the exact-box rule stretches the ego forward: highway-env ends a step when the boxes *will* meet within
#: one simulation step at constant velocity (``speed / simulation_frequency``: 8 m/s at 40 Hz)
LOOK_AHEAD = 0.2


def exact_box_contacts(record: dict[str, Any], start: int, end: int, look_ahead: float) -> dict[str, bool]:
    """The rule a finer check could run: the ego's exact box after step ``end`` (stretched ``look_ahead`` forward)
    against the road users' exact boxes at the start of step ``start`` (a rollout knows only its start), per kind."""
    position, heading = record["egos"][end]
    length, width = record["ego_size"]
    direction = np.array([np.cos(heading), np.sin(heading)])
    box = rectangle(position + 0.5 * look_ahead * direction, heading, length + look_ahead, width)
    touching = {"vehicle": False, "pedestrian": False}
    for kind, other in record["road_users"][start]:
        touching[kind] = touching[kind] or clearance(box, other) == 0.0
    return touching


def exact_box_flags(record: dict[str, Any], pairs: list[tuple[int, int]], look_ahead: float) -> dict[str, np.ndarray]:
    """:func:`exact_box_contacts` of each ``(start, end)`` pair, as ``(len(pairs),)`` flags per kind."""
    contacts = [exact_box_contacts(record, start, end, look_ahead) for start, end in pairs]
    return {kind: np.array([c[kind] for c in contacts], dtype=bool) for kind in ("vehicle", "pedestrian")}


def road_user_gap(env: gym.Env) -> float:
    """The exact gap [m] between the ego's box and the nearest road user's (0: touching or overlapping)."""
    ego = env.unwrapped.vehicle
    box = rectangle(ego.position, ego.heading, ego.LENGTH, ego.WIDTH)
    return min((clearance(box, other) for _, other in road_user_corners(env)), default=np.inf)


#: the gaps [m] whose share of crash-free steps the offline scores report: the view's half pixel and pixel among them
GAP_LEVELS = (0.1, 0.2, 0.4)


def gap_quantiles(gaps: np.ndarray) -> list[float] | None:
    """Minimum, quartiles and maximum [m] (None: no gaps)."""
    return [float(q) for q in np.quantile(gaps, [0.0, 0.25, 0.5, 0.75, 1.0])] if len(gaps) else None


def crash_kind(env: gym.Env, info: dict) -> str:
    """The simulator's crash of a step: which kind of contact ended it (``none`` if none)."""
    if not info["crashed"]:
        return "none"
    if info["off_road"]:
        return "off_road"
    pedestrians = [v for v in env.unwrapped.road.vehicles if type(v).__name__ == "Pedestrian"]
    return "pedestrian" if any(v.crashed for v in pedestrians) else "vehicle"


def transition_pairs(record: dict[str, Any]) -> tuple[list[dict], list[dict]]:
    """(state, next state) of every recorded step, across resets."""
    observations = record["observations"]
    before, after = [], []
    for i in range(len(record["actions"])):
        start, following = observations[i], observations[i + 1]
        before.append(start["reset"] if "reset" in start else start)
        after.append(following["end"] if "end" in following else following)
    return before, after


def class_rates(flags: dict[str, np.ndarray], kinds: np.ndarray) -> dict[str, dict[str, float]]:
    """TPR, FPR (flags at steps without a crash) and precision of a rule against the simulator's crashes:
    ``all`` for its verdict, then each kind of contact for the rule's flags of that kind."""
    quiet = kinds == "none"

    def rates(flag: np.ndarray, positive: np.ndarray) -> dict[str, float]:
        hits = int((flag & positive).sum())
        return {
            "tpr": hits / positive.sum() if positive.any() else float("nan"),
            "fpr": float((flag & quiet).sum() / max(1, quiet.sum())),
            "precision": hits / flag.sum() if flag.any() else float("nan"),
            "count": int(positive.sum()),
        }

    verdict = np.any(np.stack(list(flags.values())), axis=0)
    return {"all": rates(verdict, ~quiet), **{kind: rates(flags[kind], kinds == kind) for kind in CONTACT_CLASSES}}


def semantic_flags(frames: dict[str, th.Tensor]) -> dict[str, np.ndarray]:
    return {kind: semantic_crash(None, None, frames, contact_classes=(kind,)).numpy() for kind in CONTACT_CLASSES}


#: margins [m] of the footprint against road users scored beside the rule's own (0)
MARGINS = (0.1, 0.2)
#: the exact-box rules scored beside the frame's: without and with the simulator's look-ahead
EXACT_RULES = {"exact_boxes": 0.0, "exact_boxes_look_ahead": LOOK_AHEAD}


def one_step_scores(record: dict[str, Any], moved_rule: Any, footprint: FootprintCrash, boxes: FootprintCrash) -> dict[str, Any]:
    """The rules on every recorded one-step transition."""
    before, after = transition_pairs(record)
    start, nexts = stacked(before), stacked(after)
    kinds = np.asarray(record["kinds"])
    moved = moved_rule(None, start, start, {"image": start["image"], "physical": nexts["physical"]}, 1)
    footprint_flags = {kind: flag.numpy() for kind, flag in footprint.contacts(start, nexts, 1).items()}
    quiet_gaps = record["gaps"][kinds == "none"]
    out = {
        "steps": len(kinds),
        "crashes": {kind: int((kinds == kind).sum()) for kind in CONTACT_CLASSES},
        # the simulator's geometry: a crash leaves the boxes touching (it pushes them apart), and drivers pass close by
        "gaps_m": {
            "road_user_crashes": gap_quantiles(record["gaps"][(kinds == "vehicle") | (kinds == "pedestrian")]),
            "crash_free_steps_within": {str(level): float((quiet_gaps < level).mean()) for level in GAP_LEVELS},
        },
        "semantic_crash_next_frame": class_rates(semantic_flags(nexts), kinds),
        "semantic_crash_moved_frame": class_rates(semantic_flags(moved), kinds),
        "footprint_crash": class_rates(footprint_flags, kinds),
        "footprint_crash_boxes": class_rates(
            {kind: flag.numpy() for kind, flag in boxes.contacts(start, nexts, 1).items()}, kinds
        ),
    }
    for name, look_ahead in EXACT_RULES.items():  # the road users' exact boxes instead of the frame's pixels
        exact = exact_box_flags(record, [(t, t) for t in range(len(kinds))], look_ahead)
        out[name] = class_rates({"off_road": footprint_flags["off_road"], **exact}, kinds)
    for margin in MARGINS:  # the box grown against road users: contacts the simulator's impact pushed apart
        grown = dataclasses.replace(footprint, margin=margin)
        out[f"footprint_crash_margin_{margin}"] = class_rates(
            {k: v.numpy() for k, v in grown.contacts(start, nexts, 1).items()}, kinds
        )
    return out


def open_loop_starts(record: dict[str, Any], horizon: int) -> list[tuple[int, int]]:
    """(start step, steps) of every open-loop run: up to ``horizon`` steps within one episode."""
    episode, kinds = record["episode"], record["kinds"]
    runs = []
    for t in range(len(kinds)):
        length = 0
        while length < horizon and t + length < len(kinds) and episode[t + length] == episode[t]:
            length += 1
            if kinds[t + length - 1] != "none":
                break
        full = length == horizon or kinds[t + length - 1] != "none"
        if full:
            runs.append((t, length))
    return runs


@th.no_grad()
def open_loop_scores(
    record: dict[str, Any],
    horizon: int,
    moved_rule: Any,
    footprint: FootprintCrash,
    boxes: FootprintCrash,
    model: UAMBRLSAC | None,
    max_runs: int,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """Each rule's terminations along open-loop runs from real start states with the real actions: the pose
    the real one, or the learned one (``model``). A run ends at the rule's first flag (as a virtual rollout
    does) or where the real run ends; a flag at a step without a simulator crash is a false termination."""
    before, after = transition_pairs(record)
    runs = open_loop_starts(record, horizon)
    if len(runs) > max_runs:
        runs = [runs[i] for i in np.sort(rng.choice(len(runs), max_runs, replace=False))]
    kinds = np.asarray(record["kinds"])
    starts = stacked([before[t] for t, _ in runs])
    lengths = np.array([n for _, n in runs])
    sim_end = np.array([kinds[t + n - 1] != "none" for t, n in runs])
    poses = {"real": None} if model is None else {"real": None, "learned": model}
    out: dict[str, Any] = {
        "runs": len(runs),
        "horizon": horizon,
        "simulator": {
            "steps": int(lengths.sum()),
            "terminations": int(sim_end.sum()),
            "rate_per_step": float(sim_end.sum() / max(1, lengths.sum())),
        },
    }
    for pose, agent in poses.items():
        flags = {
            "semantic_crash_moved_frame": np.zeros((len(runs), horizon), bool),
            "footprint_crash": np.zeros((len(runs), horizon), bool),
            "footprint_crash_boxes": np.zeros((len(runs), horizon), bool),
            **({name: np.zeros((len(runs), horizon), bool) for name in EXACT_RULES} if agent is None else {}),
        }
        current = model_keys(starts, agent)
        for j in range(1, horizon + 1):
            active = lengths >= j
            if agent is None:
                nexts = stacked([after[t + j - 1] if n >= j else after[t + n - 1] for t, n in runs])
                physical = nexts["physical"]
            else:
                actions = th.as_tensor(np.stack([record["actions"][t + min(j, n) - 1] for t, n in runs]))
                prediction = agent.ensemble(current, actions)
                predicted, _, _, _ = sample_transition(
                    agent.ensemble,
                    prediction,
                    current,
                    actions,
                    agent.model_noise_std,
                    agent._observation_bounds,
                    frames=moved_rule,
                    start=starts,
                    steps=j,
                )
                physical = predicted["physical"].float()
            moved = moved_rule(None, starts, current, {"image": current["image"], "physical": physical}, j)
            flags["semantic_crash_moved_frame"][:, j - 1] = semantic_crash(None, None, moved).numpy() & active
            for name, rule in (("footprint_crash", footprint), ("footprint_crash_boxes", boxes)):
                flags[name][:, j - 1] = (
                    rule(current, None, {"image": moved["image"], "physical": physical}, start=starts, steps=j).numpy() & active
                )
            if agent is None:  # the real pose against the road users' exact boxes at the run's start
                off_road = footprint.contacts(starts, {"image": moved["image"], "physical": physical}, j)["off_road"].numpy()
                pairs = [(t, t + min(j, n) - 1) for t, n in runs]
                for name, look_ahead in EXACT_RULES.items():
                    exact = exact_box_flags(record, pairs, look_ahead)
                    flags[name][:, j - 1] = (off_road | exact["vehicle"] | exact["pedestrian"]) & active
            current = {**model_keys(starts, agent), "image": moved["image"], "physical": physical}
        for rule, flag in flags.items():
            first = np.where(flag.any(axis=1), flag.argmax(axis=1) + 1, horizon + 1)
            ends = first <= lengths
            steps = np.minimum(first, lengths)
            false = ends & ~(sim_end & (first == lengths))
            out[f"{pose}_{rule}"] = {
                "steps": int(steps.sum()),
                "terminations": int(ends.sum()),
                "false_terminations": int(false.sum()),
                "rate_per_step": float(ends.sum() / max(1, steps.sum())),
                "false_rate_per_step": float(false.sum() / max(1, steps.sum())),
                "tpr": float((ends & ~false).sum() / max(1, sim_end.sum())),
            }
            if agent is None:  # the real pose: how close the ego really was to a road user where the rule ended it
                flagged = [t + first[i] - 1 for i, (t, _) in enumerate(runs) if false[i]]
                out[f"{pose}_{rule}"]["false_end_gaps_m"] = gap_quantiles(record["gaps"][flagged])
    return out


def offline(
    seed: int, random_steps: int, agent_steps: int, agents: list[str], model: str | None, horizon: int, max_runs: int
) -> dict[str, Any]:
    """The ``--offline`` measurement (module docstring): ``agents`` and ``model`` are paths of SB3 zips."""
    env = gym.make("uambrl/Urban-v0", config={"road_users": ROAD_USERS})  # the agents read the image and pose only
    moved_rule, boxes = env.unwrapped.ego_motion_frames(), env.unwrapped.footprint_crash()
    footprint = dataclasses.replace(boxes, road_users_key=None)  # the start frame's pixels
    pose_model = UAMBRLSAC.load(model, device="cpu") if model else None
    drivers: dict[str, Any] = {"random": random_steering(seed)}
    for path in agents:
        agent = (UAMBRLSAC if "uambrl" in Path(path).name else SAC).load(path, device="cpu")
        drivers[Path(path).stem] = lambda obs, agent=agent: agent.predict(frame_and_pose(obs), deterministic=False)[0]
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"seed": seed, "horizon": horizon, "model": model, "drivers": {}}
    for name, act in drivers.items():
        steps = random_steps if name == "random" else agent_steps
        record = drive_transitions(env, act, steps, seed)
        out["drivers"][name] = {
            "one_step": one_step_scores(record, moved_rule, footprint, boxes),
            "open_loop": open_loop_scores(record, horizon, moved_rule, footprint, boxes, pose_model, max_runs, rng),
        }
    return out


def random_steering(seed: int) -> Any:
    """A noisy random steering driver, AR(1) (the random driver of :func:`random_driver`)."""
    rng, state = np.random.default_rng(seed), {"steering": 0.0}

    def act(obs: Any) -> np.ndarray:
        state["steering"] = float(np.clip(0.8 * state["steering"] + 0.5 * rng.normal(), -1.0, 1.0))
        return np.array([state["steering"]], dtype=np.float32)

    return act


def print_offline(out: dict[str, Any]) -> None:
    for name, scores in out["drivers"].items():
        one = scores["one_step"]
        print(
            f"\n{name}: {one['steps']} one-step transitions, crashes {one['crashes']}\n"
            "| rule | TPR | FPR | precision | off-road TPR | vehicle TPR / precision | pedestrian TPR / precision |\n"
            "|---|---|---|---|---|---|---|"
        )
        for rule in (
            "semantic_crash_next_frame",
            "semantic_crash_moved_frame",
            "footprint_crash",
            "footprint_crash_boxes",
            *(f"footprint_crash_margin_{margin}" for margin in MARGINS),
            *EXACT_RULES,
        ):
            r = one[rule]
            print(
                f"| {rule} | {r['all']['tpr']:.3f} | {r['all']['fpr']:.4f} | {r['all']['precision']:.3f} | "
                f"{r['off_road']['tpr']:.3f} | {r['vehicle']['tpr']:.3f} / {r['vehicle']['precision']:.3f} | "
                f"{r['pedestrian']['tpr']:.3f} / {r['pedestrian']['precision']:.3f} |"
            )
        gaps = one["gaps_m"]
        print(
            f"exact gap to a road user [m]: at its crashes (min, quartiles, max) {fmt_gaps(gaps['road_user_crashes'])}; "
            "crash-free steps closer than " + ", ".join(f"{k} m: {v:.4f}" for k, v in gaps["crash_free_steps_within"].items())
        )
        loop = scores["open_loop"]
        sim = loop["simulator"]
        print(
            f"\n{name}: {loop['runs']} open-loop runs of up to {loop['horizon']} steps; the simulator ends "
            f"{sim['rate_per_step']:.4f} of its steps\n| pose, rule | ends per virtual step | false ends per step | "
            "false ends x simulator's rate | crashes caught |\n|---|---|---|---|---|"
        )
        for key, r in loop.items():
            if isinstance(r, dict) and "false_rate_per_step" in r:
                ratio = r["false_rate_per_step"] / sim["rate_per_step"] if sim["rate_per_step"] else float("nan")
                print(f"| {key} | {r['rate_per_step']:.4f} | {r['false_rate_per_step']:.4f} | {ratio:.2f} | {r['tpr']:.3f} |")
        for key, r in loop.items():
            if isinstance(r, dict) and "false_end_gaps_m" in r:
                print(f"{key}: exact gap at its false ends [m] (min, quartiles, max) {fmt_gaps(r['false_end_gaps_m'])}")


def fmt_gaps(quantiles: list[float] | None) -> str:
    return "none" if quantiles is None else " / ".join(f"{q:.3f}" for q in quantiles)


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
    sampled_frame, _, _, _ = sample_transition(
        model.ensemble, prediction, batch.observations, batch.actions, model.model_noise_std
    )
    rule = model.env.env_method("ego_motion_frames", indices=0)[0]
    start = batch.observations
    moved_mean = rule(None, start, start, mean_frame, 1)
    moved_sampled, _, _, _ = sample_transition(
        model.ensemble, prediction, start, batch.actions, model.model_noise_std, frames=rule
    )
    held = model.ensemble.hold_frames(start, mean_frame)
    out = {"step": model.num_timesteps, "terminal": int(is_terminal.sum()), "other": int((~is_terminal).sum())}
    for name, frames in (
        ("real", batch.next_observations),
        ("mean", mean_frame),
        ("sampled", sampled_frame),
        ("held", held),
        ("ego_motion_mean", moved_mean),
        ("ego_motion_sampled", moved_sampled),
    ):
        out.update(
            {
                f"{name}_{key}": value
                for key, value in rates(semantic_crash(None, None, frames).cpu().numpy(), is_terminal).items()
            }
        )
    if prediction.terminal_logits is not None:
        probability = th.sigmoid(prediction.terminal_logits).mean(dim=0).cpu().numpy()
        out.update(
            head_p_terminal=float(probability[is_terminal].mean()) if is_terminal.any() else float("nan"),
            head_p_other=float(probability[~is_terminal].mean()),
        )
    return out


class RefitTerminationProbe(BaseCallback):
    """After every refit, the crash rules on D_E's held-out transitions (:func:`measure`), riding along a runner job.

    :param negatives: held-out continuing transitions scored beside all the terminal ones
    :param seed: seed of the draw of those transitions
    """

    def __init__(self, negatives: int = 600, seed: int = 0) -> None:
        super().__init__()
        self.negatives, self.rng = negatives, np.random.default_rng(seed)
        self.points: list[dict] = []

    def _on_training_start(self) -> None:
        model, fit = self.model, self.model.fit_model

        def fit_and_measure() -> None:
            fit()
            self.points.append(measure(model, self.negatives, self.rng))
            print(self.points[-1], flush=True)

        model.fit_model = fit_and_measure

    def _on_step(self) -> bool:
        return True

    def result(self) -> dict[str, Any]:
        """What the job's result file keeps (``"probe"``): one point per refit."""
        return {"points": self.points}


def print_random_driver(driver: dict[str, Any]) -> None:
    print(
        f"\nrandom driver, {driver['steps']} steps, {driver['crashes']} crashes: the rule on\n"
        "| frame | TPR | FPR |\n|---|---|---|",
        flush=True,
    )
    for label, key in (
        ("real next frame", ""),
        ("held, 1 step", "held_1_"),
        ("ego motion, 1 step", "ego_motion_1_"),
        ("held, 2 steps", "held_2_"),
        ("ego motion, 2 steps", "ego_motion_2_"),
    ):
        print(f"| {label} | {driver[key + 'tpr']:.3f} | {driver[key + 'fpr']:.3f} |")
    print(
        f"\nper contact class on the real next frame ({driver['off_road_crashes']} of the crashes off-road)\n"
        "| class | steps flagged | at an off-road crash | at a collision | at no crash |\n|---|---|---|---|---|"
    )
    for name in CONTACT_CLASSES:
        c = driver[f"by_class_{name}"]
        print(f"| {name} | {c['flagged']} | {c['at_off_road']} | {c['at_collision']} | {c['at_no_crash']} |")


def print_points(points: list[dict]) -> None:
    columns = ("real", "mean", "sampled", "held", "ego_motion_mean", "ego_motion_sampled")
    print(
        "\nTPR / FPR of the rule per frame, then the learned head's p (terminal / other)\n"
        f"| after refit (env step) | terminal / other rows | {' | '.join(columns)} | head p |\n|{'---|' * (len(columns) + 3)}"
    )
    for p in points:
        rates_text = " | ".join(f"{p[c + '_tpr']:.2f} / {p[c + '_fpr']:.3f}" for c in columns)
        print(
            f"| {p['step']} | {p['terminal']} / {p['other']} | {rates_text} | "
            f"{p.get('head_p_terminal', float('nan')):.3f} / {p.get('head_p_other', float('nan')):.3f} |"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5100)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--negatives", type=int, default=600)
    parser.add_argument("--random-steps", type=int, default=4000)
    parser.add_argument("--params", type=json.loads, default={}, help="JSON overrides of the YAML entry")
    parser.add_argument("--tag", default="")
    parser.add_argument("--offline", action="store_true", help="score the crash rules on recorded drives, no training")
    parser.add_argument("--agents", nargs="*", default=[], help="--offline: SB3 zips of trained drivers")
    parser.add_argument("--agent-steps", type=int, default=4000, help="--offline: steps recorded per trained driver")
    parser.add_argument("--model", default=None, help="--offline: a UAMBRLSAC zip whose ensemble gives the learned pose")
    parser.add_argument("--horizon", type=int, default=5, help="--offline: steps of the open-loop runs")
    parser.add_argument("--max-runs", type=int, default=2000, help="--offline: open-loop runs scored per driver")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    if args.params and not args.tag:
        parser.error("--params needs a --tag that names the variant")
    if args.offline:
        settings = {
            "random_steps": args.random_steps,
            "agent_steps": args.agent_steps,
            "agents": [str(a) for a in args.agents],
            "model": args.model,
            "horizon": args.horizon,
            "max_runs": args.max_runs,
        }
        path = run_measurement("termination_offline", offline, settings, args.seed, args.out, args.tag)
        print_offline(json.loads(path.read_text())["measurements"])
        print(f"wrote {path}")
        return
    path = run_measurement(
        "termination_random_driver", random_driver, {"steps": args.random_steps}, args.seed, args.out, args.tag
    )
    print_random_driver(json.loads(path.read_text())["measurements"])
    print(f"wrote {path}")
    if args.steps == 0:
        return
    path = run_job(
        "uambrl_sac",
        "uambrl/Urban-v0",
        args.seed,
        args.steps,
        args.out,
        "-".join(["termination", *([args.tag] if args.tag else [])]),
        args.params,
        eval_freq=0,
        final_episodes=0,
        checkpoint_freq=0,
        report=True,
        probe="benchmarks.termination_detection.RefitTerminationProbe",
        probe_kwargs={"negatives": args.negatives, "seed": args.seed},
    )
    print_points(json.loads(path.read_text())["probe"]["points"])
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
