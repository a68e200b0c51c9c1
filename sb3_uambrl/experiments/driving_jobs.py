"""The driving job runner: one job = (algorithm, env id, seed, budget, tag) -> one small JSON file.

Every experiment of Sec. VI (the learning-efficiency comparison of Fig. 5, the test scenarios of
Figs. 6-7, the smoothness test of Fig. 8, the model diagnostics of Figs. 4 and 9) is made of these
jobs, and every table or figure is drawn from their files alone. A job whose file exists is never
run again, so later sessions add seeds instead of repeating them.

The two sides differ only in the model: ``sac`` is SB3's :class:`~stable_baselines3.SAC` with the
settings of this package's ``hyperparams/sac.yml`` entry (the paper networks, ``PaperCnnPolicy``);
``uambrl_sac`` is :class:`~sb3_uambrl.UAMBRLSAC` with its ``uambrl_sac.yml`` entry, whose SAC part
is the same (tests/test_cli.py checks it). Both train on the same eq. (27) reward wrappers (the
YAML's ``env_wrapper``), with the same seeds, ``train_freq`` and ``gradient_steps``.

A result file holds:

* ``episodes``: every training episode (env step at its end, length, objective return of eq. (24),
  shaped return of eq. (27), success, crash, progress = distance driven / (x_tar - x_0), cars
  passed) — read from the step ``info``, so the reward wrappers decide nothing about it;
* ``evals``: a deterministic evaluation every ``eval_freq`` steps on the unshaped scenario
  (success rate, mean progress, mean objective return);
* ``final``: the trained policy on the three urban scenarios with and without Gaussian action
  noise (std 10% of the control range, Fig. 7) — episode duration, success, progress — and one
  deterministic drive on ``uambrl/Straight-v0`` with its lateral position, lateral velocity and
  yaw-rate traces and their mean absolute values (Fig. 8);
* ``model``: for UA-MBRL (and the model-based baselines), per refit the holdout MSE of image, physical state and reward, the
  ensemble's raw disagreement σ² (Fig. 4), the squared error of its mean and the calibration factor; per injection the k*
  distribution (eq. 18) and the number of rollouts cut by uncertainty; k* and σ² at the spawn state at every episode's first step (Fig. 9);
  after training, the Fig. 4 strips: real and ensemble-mean predicted frames of 5 steps of constant
  full left and full right steering from the spawn state (base64 uint8);
* ``code``: the commit of the git checkout the job ran from, and whether tracked files differed from it;
* ``cpu_s``: CPU seconds of the whole job and of SAC updates, model fits, rollouts and the periodic
  evaluations (process time, measured the same way on both sides), and of reading and writing
  checkpoints (not in the total);
* ``resumes`` (only in a job that was stopped and resumed): per resume, the step of its checkpoint and
  the code version that went on from it.

Command line (also ``benchmarks/driving_efficiency.py``)::

    python -m sb3_uambrl.experiments.driving_jobs run --algo sac uambrl_sac --seeds 1 2 3 --steps 20000
    python -m sb3_uambrl.experiments.driving_jobs summarize benchmarks/results/driving
    python -m sb3_uambrl.experiments.driving_jobs mujoco --env Hopper-v5 --seeds 1 --sides zoo

A job stopped part-way (a session's time limit) goes on from where it was when the same command runs
again: every ``--checkpoint-freq`` env steps (default 10,000; 0: none) it writes a checkpoint beside its
result file, ``<job name>.checkpoint/`` (:mod:`sb3_uambrl.experiments.checkpoints`: the agent with both
buffers, the training env, the records so far and the random states; ~1.3 GB at the driving YAML's
buffer sizes), which the next run resumes from and deletes once the result file is written. The result
is the one the job writes without a stop, except its timing and the ``resumes`` record (:func:`run_job`).

``summarize`` compares a side only with SAC runs of the same budget, ``train_freq`` and
``gradient_steps`` (one table per setting; e.g. ``--params '{"gradient_steps": 2}' --tag gs2`` on both
sides gives a second table at two updates per env step).
"""

from __future__ import annotations

import argparse
import base64
import copy
import importlib
import json
import math
import os
import platform
import re
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import set_random_seed

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl.baselines import MABSAC, MVESAC
from sb3_uambrl.envs.driving_env import observation_config
from sb3_uambrl.experiments import checkpoints
from sb3_uambrl.experiments.exact_model import ExactModelUAMBRLSAC
from sb3_uambrl.experiments.vector_tasks import MUJOCO_SIDES, MUJOCO_TASKS, VectorTaskRecorder, is_driving, mujoco_sides
from sb3_uambrl.models.ensemble_training import select_rows
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel
from sb3_uambrl.uambrl import UAMBRLSAC
from sb3_uambrl.uambrl.arguments import GROUP_DEFAULTS, migrate_arguments
from sb3_uambrl.uambrl.calibration import calibrate
from sb3_uambrl.uambrl.model_buffer import to_numpy
from sb3_uambrl.wrappers import make_shaped_env
from sb3_uambrl.zoo import shipped_entry

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {
    "sac": SAC,
    "uambrl_sac": UAMBRLSAC,
    "uambrl_sac_exact": ExactModelUAMBRLSAC,
    "mab_sac": MABSAC,
    "mve_sac": MVESAC,
}
#: the shipped YAML each algorithm reads (the exact-model ceiling runs UA-MBRL's settings)
YAML_OF = {"uambrl_sac_exact": "uambrl_sac"}
#: entries over a driving YAML's, the settings of the ceiling's committed untagged runs: the simulator's frames, not
#: the YAML's ego-motion ones; an ensemble (read only by ``learned_parts``) with a decoder, so every part can be swapped
#: in; rollouts that start anywhere in its history, not in the YAML's last 1,000 states. ``--params`` overrides them.
#: A vector task's ceiling runs its YAML entry as it is.
ALGORITHM_DEFAULTS = {
    "uambrl_sac_exact": {"virtual_image": "predicted", "model_kwargs": {"residual_image": True}, "rollout_start_window": None}
}
RESULTS_DIR = Path("benchmarks/results/driving_crn")  # the common-random-numbers generation (archive/: older ones)
URBAN_TESTS = ("uambrl/Urban-v0", "uambrl/UrbanShifted-v0", "uambrl/UrbanDense-v0")
STRAIGHT = "uambrl/Straight-v0"
#: std of the evaluation action noise of Fig. 7: 10% of the control range [-1, 1]
ACTION_NOISE_STD = 0.2
FORMAT_VERSION = 1
#: issue 16's target, after Sec. VI-B's "improvement of 42.8% in learning efficiency": SAC's episodes / the side's
PAPER_EPISODES_RATIO = 1.428
#: UA-MBRL library defaults a result file records as the model ran them (the YAML need not name them)
UAMBRL_SETTINGS = ("uncertainty", "mixing", "real_ratio", "rollout_horizon", "k_base", "omega", "rollout_start_window")


# ---------------------------------------------------------------------------------- settings
def job_name(algo: str, env_id: str, seed: int, steps: int, tag: str = "") -> str:
    """File stem of a job: ``{algo}[-{tag}]_{scenario}_s{seed}_{steps}``."""
    scenario = env_id.split("/")[-1]
    return f"{algo}{'-' + tag if tag else ''}_{scenario}_s{seed}_{steps}"


def yaml_hyperparams(algo: str, env_id: str, conf: str | None = None) -> dict[str, Any]:
    """The shipped rl-zoo3 entry of ``env_id`` for ``algo`` (``hyperparams/<algo>.yml``, or the file :data:`YAML_OF` names;
    ``conf``: the named configuration's, e.g. ``"paper"`` for ``hyperparams/paper/``)."""
    return shipped_entry(YAML_OF.get(algo, algo), env_id, conf=conf)


def _resolve(dotted: str) -> Any:
    module, _, name = dotted.rpartition(".")
    return getattr(importlib.import_module(module), name)


def make_training_env(
    env_id: str, wrappers: list, env_config: dict | None, shaping: dict | None, seed: int | None = None
) -> gym.Env:
    """The scenario with the YAML's reward wrappers (eq. (27)); ``shaping`` overrides their arguments.

    :param seed: seed Python's, NumPy's and torch's generators first (SB3's ``set_random_seed``, as rl-zoo3
        does before it builds its envs): a wrapper that draws its own seed from them (NGU's networks,
        when its ``seed`` is unset) then follows the job's seed. Without it, torch's generator starts
        from a random seed in every process, so reruns of a job differed.
    """
    if seed is not None:
        set_random_seed(seed)
    env = gym.make(env_id, config=env_config or {}) if is_driving(env_id) else gym.make(env_id, **(env_config or {}))
    for entry in wrappers or []:
        name, kwargs = next(iter(entry.items())) if isinstance(entry, dict) else (entry, {})
        kwargs = {**(kwargs or {}), **(shaping or {})}
        if name == "sb3_uambrl.wrappers.make_shaped_env":
            env = make_shaped_env(env, **kwargs)
        else:
            env = _resolve(name)(env, **kwargs)
    return env


def algorithm_kwargs(algo: str, env_id: str, seed: int, overrides: dict | None, conf: str | None = None) -> tuple[dict, list]:
    """Constructor arguments from the YAML entry (policy resolved, no zoo-only keys) and its wrappers.

    ``overrides`` replace the entry's keys, except the grouped dicts (``model_fit_kwargs``, ``uncertainty_kwargs``,
    ``virtual_data_kwargs``), whose keys replace the entry's one by one. 0.1's argument names (a result file's
    recorded settings) are moved to their 0.2 homes (:func:`~sb3_uambrl.uambrl.arguments.migrate_arguments`), a
    ``model_seed`` into the entry's ``model_kwargs``, so every recorded job runs again as it ran. An ``env_wrapper``
    override replaces the entry's wrappers (rl-zoo3's key: a list of dotted names, or of ``{name: kwargs}``)."""
    params = {**yaml_hyperparams(algo, env_id, conf), **(ALGORITHM_DEFAULTS.get(algo, {}) if is_driving(env_id) else {})}
    for key in ("n_timesteps", "normalize", "frame_stack", "callback", "env_kwargs", "vec_env_wrapper"):
        params.pop(key, None)
    overrides = dict(overrides or {})
    wrappers = overrides.pop("env_wrapper", params.pop("env_wrapper", []))
    model_seed = overrides.pop("model_seed", None)
    for key, value in migrate_arguments(overrides).items():
        grouped = key in GROUP_DEFAULTS and isinstance(params.get(key), dict) and isinstance(value, dict)
        params[key] = {**params[key], **value} if grouped else value
    if model_seed is not None:
        params["model_kwargs"] = {**(params.get("model_kwargs") or {}), "seed": model_seed}
    policy = params.pop("policy")
    if "." in policy:
        policy = _resolve(policy)
    return {"policy": policy, "seed": seed, **params}, wrappers


def yaml_env_config(algo: str, env_id: str, conf: str | None = None) -> dict[str, Any]:
    """The scenario config the YAML entry sets (rl-zoo3's ``env_kwargs: {config: ...}``; a vector task's ``env_kwargs``):
    a job's ``env_config`` goes over it."""
    env_kwargs = dict(yaml_hyperparams(algo, env_id, conf).get("env_kwargs") or {})
    return dict(env_kwargs.get("config") or {}) if is_driving(env_id) else env_kwargs


def recorded_hyperparams(kwargs: dict[str, Any], env_config: dict[str, Any] | None = None) -> dict[str, Any]:
    """Constructor arguments as a result file records them (plain values as they are, the rest as ``repr``), and
    the YAML's scenario config (:func:`yaml_env_config`) as ``"env_kwargs"`` where it sets one."""
    recorded = {k: (v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)) for k, v in kwargs.items()}
    return {**recorded, "env_kwargs": repr(env_config)} if env_config else recorded


def recorded_settings(algo: str, env_id: str, seed: int, overrides: dict | None, conf: str | None = None) -> dict[str, Any]:
    """What a result file records as its ``"hyperparams"``: the constructor arguments and the YAML's scenario config."""
    kwargs, _ = algorithm_kwargs(algo, env_id, seed, overrides, conf)
    return recorded_hyperparams(kwargs, yaml_env_config(algo, env_id, conf))


def runs_current_settings(result: dict) -> bool:
    """Whether a result file recorded exactly the settings its job (algorithm, env, seed, overrides) runs today: a
    file made before the shipped YAML changed is not current."""
    job = result["job"]
    recorded = recorded_settings(job["algo"], job["env_id"], job["seed"], job.get("overrides"), job.get("conf"))
    return result.get("hyperparams") == recorded


def runs_the_shipped_yaml(result: dict) -> bool:
    """Whether a result file's UA-MBRL run recorded exactly the settings of the shipped YAML entry of its env."""
    job = result["job"]
    if job["algo"] != "uambrl_sac" or any(job.get(key) for key in ("overrides", "env_config", "shaping", "conf")):
        return False
    return runs_current_settings(result)


# ---------------------------------------------------------------------------------- measurement
def cars_passed(x_ego: float, car_xs: list[float], margin: float = 5.0) -> int:
    """Parked cars whose centre the ego's centre has passed by ``margin`` metres."""
    return int(sum(x_ego > x + margin for x in car_xs))


def drive(
    model: BaseAlgorithm | None,
    env: gym.Env,
    seed: int,
    noise_std: float = 0.0,
    trace: bool = False,
    policy: Callable | None = None,
) -> dict[str, Any]:
    """One episode of the deterministic policy (plus Gaussian action noise) on an unshaped scenario."""
    obs, info = env.reset(seed=seed)
    x0, x_tar = info["x_ego"], cast(Any, env.unwrapped).config["x_tar"]
    rng = np.random.default_rng(seed)
    objective, steps, physical, yaw_rate = 0.0, 0, [], []
    while True:
        action = (
            policy(env) if policy is not None else cast(BaseAlgorithm, model).predict(obs, deterministic=True)[0]
        )  # one of them is given
        if noise_std:
            action = np.clip(action + rng.normal(0.0, noise_std, np.shape(action)), -1.0, 1.0)
        obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
        objective += float(reward)
        steps += 1
        if trace:
            physical.append(info["physical"].tolist())
            yaw_rate.append(info["yaw_rate"])
        if terminated or truncated:
            break
    out = {
        "steps": steps,
        "duration_s": steps / cast(Any, env.unwrapped).config["policy_frequency"],
        "success": bool(info["success"]),
        "crashed": bool(info["crashed"]),
        "progress": float((info["x_ego"] - x0) / (x_tar - x0)),
        "objective": objective,
    }
    if trace:
        p = np.array(physical)
        out["trace"] = {
            "lateral_position": p[:, 1].round(4).tolist(),
            "lateral_velocity": p[:, 2].round(4).tolist(),
            "yaw_rate": np.round(yaw_rate, 4).tolist(),
        }
        out["mean_abs"] = {
            "lateral_velocity": float(np.abs(p[:, 2]).mean()),
            "yaw_rate": float(np.abs(yaw_rate).mean()),
            "lateral_position_offset": float(np.abs(p[:, 1] - p[0, 1]).mean()),
        }
    return out


def final_evaluation(model: BaseAlgorithm, episodes: int) -> dict[str, Any]:
    """Figs. 6-8 of the trained policy: the urban scenarios with and without noise, the straight road (each
    observed as the policy was trained: :func:`~sb3_uambrl.envs.driving_env.observation_config`)."""
    final: dict[str, Any] = {}
    config = observation_config(model.observation_space)
    for env_id in URBAN_TESTS:
        env = gym.make(env_id, config=config)
        for label, noise in (("clean", 0.0), ("noise", ACTION_NOISE_STD)):
            final[f"{env_id}|{label}"] = [drive(model, env, 1000 + k, noise) for k in range(episodes)]
        env.close()
    env = gym.make(STRAIGHT, config=config)
    final[STRAIGHT] = drive(model, env, 1000, trace=True)
    env.close()
    return final


class JobRecorder(BaseCallback):
    """Records training episodes, periodic evaluations and (UA-MBRL) model diagnostics."""

    #: process CPU seconds of the evaluations (a class default: a recorder restored from an older checkpoint has none)
    eval_cpu_s = 0.0

    def __init__(self, env_id: str, eval_freq: int, eval_episodes: int, env_config: dict | None, job: str = "") -> None:
        super().__init__()
        self.env_id = env_id
        self.job = job  # a job name: print one progress line per evaluation ("": silent)
        self.eval_freq = eval_freq
        self.eval_episodes = eval_episodes
        self.eval_env = gym.make(env_id, config=env_config or {})
        self.car_xs = [
            float(x) for x, _ in cast(Any, self.eval_env.unwrapped).config["stationary_cars"]
        ]  # a driving env's config
        self.x_tar = float(cast(Any, self.eval_env.unwrapped).config["x_tar"])
        self.x0 = float(cast(Any, self.eval_env.unwrapped).config["ego_x"])
        self.episodes: list[dict] = []
        self.evals: list[dict] = []
        self.spawn: list[dict] = []
        self._objective = self._shaped = 0.0
        self._length = 0
        self._new_episode = True

    def _spawn_horizon(self) -> None:
        """k* (eq. 18) and σ² at the spawn state of the episode that starts now (Fig. 9)."""
        model = self.model
        if not isinstance(model, UAMBRLSAC) or not model._model_fitted or isinstance(model, ExactModelUAMBRLSAC):
            return  # the simulator has sigma^2 = 0: k* = k_base at every state
        obs = self.locals["new_obs"] if "new_obs" in self.locals else None
        if obs is None:
            return
        with th.no_grad():
            tensor, _ = model.policy.obs_to_tensor(obs)
            action = model._rollout_action(tensor)
            prediction = model.ensemble(tensor, action)
            raw = model.ensemble.uncertainty(prediction, model.model_noise_std**2)  # eq. (16)
            sigma2, k_star = model._truncation.at_start(
                model.ensemble, prediction, model.model_noise_std, tensor, action
            )  # as the rollouts
        k = int(k_star[0])
        self.spawn.append(
            {
                "step": self.num_timesteps,
                "episode": len(self.episodes),
                "k_star": k,
                "sigma2": float(sigma2[0]),
                "raw_sigma2": float(raw[0]),
            }
        )

    def _on_step(self) -> bool:
        info = self.locals["infos"][0]
        self._objective += float(info.get("r_objective", 0.0))
        self._shaped += float(self.locals["rewards"][0])
        self._length += 1
        if self.locals["dones"][0]:
            self.episodes.append(
                {
                    "step": self.num_timesteps,
                    "length": self._length,
                    "objective": round(self._objective, 4),
                    "shaped": round(self._shaped, 4),
                    "success": bool(info["success"]),
                    "crashed": bool(info["crashed"]),
                    "progress": round((info["x_ego"] - self.x0) / (self.x_tar - self.x0), 4),
                    "cars_passed": cars_passed(info["x_ego"], self.car_xs),
                }
            )
            self._objective = self._shaped = 0.0
            self._length = 0
            self._spawn_horizon()
        if self.eval_freq and self.num_timesteps % self.eval_freq == 0:
            started = time.process_time()
            runs = [drive(self.model, self.eval_env, 500 + k) for k in range(self.eval_episodes)]
            self.eval_cpu_s += time.process_time() - started
            self.evals.append(
                {
                    "step": self.num_timesteps,
                    "success_rate": float(np.mean([r["success"] for r in runs])),
                    "progress": float(np.mean([r["progress"] for r in runs])),
                    "objective": float(np.mean([r["objective"] for r in runs])),
                }
            )
            if self.job:
                print(self.progress_line(), flush=True)
        return True

    def progress_line(self) -> str:
        """Where the job stands: episodes, smoothed training progress, the last evaluation and k* at the spawn state."""
        recent = [e["progress"] for e in self.episodes[-10:]]
        line = (
            f"{self.job}: step {self.num_timesteps}/{self.model._total_timesteps}, {len(self.episodes)} episodes, "
            f"progress (last 10) {np.mean(recent) if recent else float('nan'):.2f}, "
            f"eval success {self.evals[-1]['success_rate']:.2f}"
        )
        spawn = [s["k_star"] for s in self.spawn[-10:]]  # one per episode once the model is fitted
        return line + (f", k* at spawn (last 10) {np.mean(spawn):.1f}" if spawn else "")


class PartTimer:
    """Accumulates process CPU seconds spent in some methods of a model (the same on both sides)."""

    def __init__(self, model: BaseAlgorithm, parts: dict[str, str], after: dict[str, Callable] | None = None) -> None:
        self.seconds = {part: 0.0 for part in parts}
        self.methods = list(parts.values())  # the instance attributes it sets (a checkpoint leaves them out)
        for part, method in parts.items():
            setattr(model, method, self._timed(part, getattr(model, method), (after or {}).get(part)))

    def _timed(self, part: str, function: Callable, after: Callable | None) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            started = time.process_time()
            result = function(*args, **kwargs)
            self.seconds[part] += time.process_time() - started
            if after is not None:
                after()
            return result

        return timed


def holdout_diagnostics(model: UAMBRLSAC, max_rows: int = 256) -> dict[str, float]:
    """Holdout MSE per output (eq. (4) parts), for images beside that of predicting no change, and σ² (eq. 16)
    on held-out real transitions (Fig. 4); with
    ``uncertainty="error_model"`` also the error model's mean prediction there (``predicted_error``)."""
    data, slots = model.real_transitions()
    rows = np.flatnonzero(model._holdout_slots[slots])[:max_rows]
    if len(rows) == 0:
        return {}
    index = th.as_tensor(rows, device=model.device)
    with th.no_grad():
        _, parts = model.ensemble.loss(*data.select(index.unsqueeze(0).expand(model.ensemble_size, -1)))
    held_out = data.select(index)
    calibration = calibrate(model.ensemble, held_out, model.model_noise_std**2)
    out = {f"holdout_{name}": float(value.mean()) for name, value in parts.items()}
    if hasattr(model.ensemble, "no_change_image_mse"):  # the image MSE of a model that predicts no change
        out["holdout_image_mse_no_change"] = float(
            model.ensemble.no_change_image_mse(held_out.observations, held_out.next_observations).mean()
        )
    out.update(sigma2=calibration.disagreement, error=calibration.error, calibration_factor=model.uncertainty_calibration)
    if model.error_model is not None:  # uncertainty="error_model": the uncalibrated σ² the rollouts read
        out["predicted_error"] = calibrate(
            model.ensemble, held_out, model.model_noise_std**2, error_model=model.error_model
        ).disagreement
    if model.last_multistep is not None:  # k-step error and kept fraction of rollouts, k = 1..K
        cast("dict[str, Any]", out).update(
            k_step_error=model.last_multistep.error, k_step_kept=model.last_multistep.kept
        )  # lists
    return out


def encode_frames(frames: list[np.ndarray]) -> dict[str, Any]:
    """uint8 frames as base64 text with their shape (small enough for a result file)."""
    array = np.ascontiguousarray(np.stack(frames).astype(np.uint8))
    return {"shape": list(array.shape), "uint8_base64": base64.b64encode(array.tobytes()).decode("ascii")}


def decode_frames(encoded: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(base64.b64decode(encoded["uint8_base64"]), dtype=np.uint8).reshape(encoded["shape"])


def _newest_frame(obs: Any) -> np.ndarray:
    """The last channel (newest frame) of an image observation or of a Dict's ``"image"``, as uint8 array."""
    return np.asarray(to_numpy(obs["image"] if isinstance(obs, dict) else obs))[-1]


@th.no_grad()
def rollout_strips(model: UAMBRLSAC, env_id: str = "uambrl/Urban-v0", steps: int = 5, seed: int = 0) -> dict[str, Any]:
    """Fig. 4: from the spawn state, the real frames and the ensemble-mean predicted frames of ``steps``
    steps under constant full left (-1) and full right (+1) steering (the newest frame of the image); the
    predicted frames are those rollouts store (the agent's ``virtual_image`` rule, else the decoder's)."""
    strips: dict[str, Any] = {}
    frames = model.virtual_frames
    for label, steering in (("left", -1.0), ("right", 1.0)):
        env = gym.make(env_id, config=observation_config(model.observation_space))
        obs, _ = env.reset(seed=seed)
        real, predicted = [_newest_frame(obs)], [_newest_frame(obs)]
        state = start = model.policy.obs_to_tensor(obs)[0]
        action = th.full((1, *cast("tuple[int, ...]", model.action_space.shape)), steering, device=model.device)
        for step in range(1, steps + 1):
            obs, *_ = env.step(np.full(model.action_space.shape, steering, dtype=np.float32))
            real.append(_newest_frame(obs))
            prediction = model.ensemble(state, action)
            decoded, _ = model.ensemble.decode(state, prediction.normalized.mean(dim=0))
            state = decoded if frames is None else frames(model.ensemble, start, state, decoded, step)
            predicted.append(_newest_frame(select_rows(state, 0)))
        env.close()
        strips[label] = {"real": encode_frames(real), "predicted": encode_frames(predicted)}
    return strips


# ---------------------------------------------------------------------------------- one job
def run_job(
    algo: str,
    env_id: str,
    seed: int,
    steps: int,
    out_dir: str | os.PathLike = RESULTS_DIR,
    tag: str = "",
    overrides: dict | None = None,
    env_config: dict | None = None,
    shaping: dict | None = None,
    eval_freq: int = 2000,
    eval_episodes: int = 3,
    final_episodes: int = 5,
    device: str = "auto",
    progress_bar: bool = False,
    report: bool = False,
    save_agent: str | os.PathLike | None = None,
    checkpoint_freq: int = 10_000,
    conf: str | None = None,
    probe: str | None = None,
    probe_kwargs: dict | None = None,
) -> Path:
    """Train one job and write its result file; return the path. An existing file is kept as is.

    A job stopped part-way goes on from its last checkpoint when it is called again: every
    ``checkpoint_freq`` env steps it writes ``<out_dir>/<job name>.checkpoint/`` (atomically, see
    :mod:`~sb3_uambrl.experiments.checkpoints`): the algorithm object whole (networks, optimisers,
    ensemble, D_E, D_M, the training VecEnv with its wrappers and generators, SB3's counters and
    ``_last_obs``), the recorder callback with its eval env, the refit and injection records, the part
    timers and the global random states. A call that finds one continues SB3's ``learn`` from it
    (``reset_num_timesteps=False``, so no env reset); one written with other settings raises a
    ``ValueError`` that names them. The checkpoint is deleted once the result file is written.

    A resumed job is bit-identical to the job run without a stop: its result file holds the same values
    (tests/test_checkpoints.py, for SAC and UA-MBRL, one stop a killed process; the exact-model ceiling,
    MAB-SAC, MVE-SAC and ``uncertainty="error_model"`` checked by hand with a stop in the process) except
    the timing fields and one record. ``cpu_s``
    and ``wall_s`` count the stopped process up to its last checkpoint only (the steps after it are run
    again); ``cpu_s["checkpoints"]`` is the CPU of reading and writing checkpoints, left out of
    ``train_total``. ``resumes`` lists each resume's step and code version (``code`` stays the job's
    first). This holds for a resume by the same code, torch build and device; a resume after a change of
    the code runs the new code from the checkpoint (and fails where the pickled objects no longer load).

    :param algo: a key of :data:`ALGORITHMS`
    :param env_id: training scenario
    :param seed: seed of the algorithm (and of its envs)
    :param steps: env steps of training
    :param out_dir: folder of the result files
    :param tag: variant name (part of the file name), e.g. ``"raw-sigma"``
    :param overrides: constructor arguments over the YAML entry (same keys as the YAML)
    :param env_config: scenario config overrides (reward weights, ...); on a vector task, ``gym.make``'s keyword
        arguments (``{"render_mode": "rgb_array"}`` for a task seen through its renders)
    :param shaping: arguments of the YAML's reward wrapper over its own
    :param eval_freq: env steps between deterministic evaluations (0: none)
    :param eval_episodes: episodes per evaluation
    :param final_episodes: episodes per scenario and noise level in the final evaluation (0: the straight road only)
    :param device: torch device
    :param progress_bar: show SB3's progress bar while training
    :param report: print one progress line per evaluation (the command line does)
    :param save_agent: folder to save the trained agent in (``<job name>.zip``, SB3's ``save``), or None
    :param checkpoint_freq: env steps between checkpoints (0: none); not a setting of the result, so a
        resume may use another
    :param conf: a shipped configuration (``"paper"``: ``hyperparams/paper/``, Table III and Table I as printed) in
        place of the default YAML; recorded in the job (give the job a ``tag`` of its own)
    :param probe: a measurement that rides along the training (a benchmark's): the dotted name of a
        :class:`~stable_baselines3.common.callbacks.BaseCallback` class built with ``probe_kwargs`` (JSON values) and
        run after the recorder, whose ``result()`` dict the result file keeps as ``"probe"``; recorded in the job
        (give the job a ``tag`` of its own). A probe's job writes no checkpoints: probes may wrap the model's methods.
    :param probe_kwargs: the probe's keyword arguments
    """
    if algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {sorted(ALGORITHMS)}, got {algo!r}")
    if isinstance(checkpoint_freq, bool) or not isinstance(checkpoint_freq, (int, np.integer)) or checkpoint_freq < 0:
        raise ValueError(f"checkpoint_freq must be an int >= 0 (0: no checkpoints), got {checkpoint_freq!r}")
    if probe is not None and checkpoint_freq:
        raise ValueError(f"a job with a probe ({probe}) writes no checkpoints: pass checkpoint_freq=0")
    path = Path(out_dir) / f"{job_name(algo, env_id, seed, steps, tag)}.json"
    folder = checkpoints.checkpoint_folder(path)
    if path.exists():
        checkpoints.remove_checkpoint(folder)  # left by a stop between writing the result and deleting it
        return path
    th.set_num_threads(1)
    started_wall, started_cpu = time.perf_counter(), time.process_time()
    job = {
        "algo": algo,
        "env_id": env_id,
        "seed": seed,
        "steps": steps,
        "tag": tag,
        "overrides": overrides or {},
        "env_config": env_config or {},
        "shaping": shaping or {},
        **({"conf": conf} if conf else {}),
        **({"probe": probe, "probe_kwargs": probe_kwargs or {}} if probe else {}),
    }
    # what the result depends on: a checkpoint resumes only a call with the same
    settings = {**job, "eval_freq": eval_freq, "eval_episodes": eval_episodes, "final_episodes": final_episodes, "device": device}
    checkpoint = checkpoints.read_checkpoint(folder, settings)
    if checkpoint is None:
        code = code_version()  # what runs, read before a checkout can move on under the job
        kwargs, wrappers = algorithm_kwargs(algo, env_id, seed, overrides, conf)
        shipped_config = yaml_env_config(algo, env_id, conf)
        hyperparams = recorded_hyperparams(kwargs, shipped_config)  # as recorded_settings gives them
        config = {**shipped_config, **(env_config or {})}
        env = make_training_env(env_id, wrappers, config, shaping, seed)
        env.reset(seed=seed)
        model = ALGORITHMS[algo](env=env, device=device, verbose=0, **kwargs)
        recorder = (
            JobRecorder(env_id, eval_freq, eval_episodes, config)
            if is_driving(env_id)  # the unshaped scenario
            else VectorTaskRecorder(env_id, eval_freq, eval_episodes, make_training_env(env_id, wrappers, config, None))
        )
        refits: list[dict] = []
        injections: list[dict] = []
        resumes: list[dict] = []
        earlier = {"cpu_s": 0.0, "checkpoint_cpu_s": 0.0, "wall_s": 0.0}  # of the processes before this one
        resume = None
        io_cpu = 0.0  # CPU seconds of this process reading and writing checkpoints
    else:
        _, state = checkpoint
        model = checkpoints.restore_object(state["model_class"], state["model"])
        recorder = checkpoints.restore_object(
            state.get("recorder_class", JobRecorder), state["recorder"], **checkpoints.CALLBACK_REFERENCES
        )
        refits, injections, code, hyperparams = state["refits"], state["injections"], state["code"], state["hyperparams"]
        resumes = [*state["resumes"], {"step": model.num_timesteps, "code": code_version()}]
        earlier = {key: state[key] for key in ("cpu_s", "checkpoint_cpu_s", "wall_s")}
        # set again once SB3's learn() has reset the action noise (checkpoints.Checkpointer)
        resume = {"random": state["random"], "action_noise": copy.deepcopy(model.action_noise)}
        io_cpu = time.process_time() - started_cpu
        if report:
            print(f"{path.stem}: resuming from its checkpoint at step {model.num_timesteps}", flush=True)
    recorder.job = path.stem if report else ""
    parts = {"sac_updates": "train"}
    after: dict[str, Callable] = {}
    if isinstance(model, UAMBRLSAC):
        parts.update(model_fits="fit_model", rollouts="inject_rollouts")

        def after_fit() -> None:
            exact = isinstance(model, ExactModelUAMBRLSAC) and not model.learned_parts  # the simulator has no holdout error
            if not exact and model.last_refit_diagnosed:
                refits.append({"step": model.num_timesteps, **holdout_diagnostics(model)})

        def after_rollouts() -> None:
            last = model.last_rollouts
            if not last:  # MVE-SAC draws its expansion per batch: no injection
                return
            injections.append(
                {
                    "step": model.num_timesteps,
                    "k_star_counts": np.bincount(last["k_star"], minlength=model.k_max + 1).tolist(),
                    "mean_length": float(np.mean(last["lengths"])),
                    "cut_by_uncertainty": int(last["cut_by_uncertainty"]),
                    # stored virtual steps that end an episode (a crash, for the driving termination rule)
                    "terminal": int(last.get("terminal", 0)),
                    "stored": int(np.sum(last["lengths"])),
                    "sigma2": float(np.nanmean(last["start_sigma2"])),
                    **{key: last[key] for key in ("novelty_term_mean", "real_novelty_term_mean") if key in last},
                }
            )

        after = {"model_fits": after_fit, "rollouts": after_rollouts}
        if isinstance(model, ExactModelUAMBRLSAC):
            parts["snapshots"] = "take_snapshot"
    timer = PartTimer(model, parts, after)
    if checkpoint is not None:
        timer.seconds.update(state["part_seconds"])

    def train_cpu() -> float:
        """CPU seconds of the job's work so far, less checkpoint reads and writes and the stopped runs' steps
        after their last checkpoint."""
        return earlier["cpu_s"] + time.process_time() - started_cpu - io_cpu

    def save_checkpoint() -> None:
        nonlocal io_cpu
        started = time.process_time()
        job_state = {
            # the timed wrappers are this call's closures: a resume wraps the methods again
            "model_class": type(model),
            "model": checkpoints.object_state(model, ["_logger", *timer.methods]),
            "recorder_class": type(recorder),
            "recorder": checkpoints.object_state(recorder, checkpoints.CALLBACK_REFERENCES),
            "refits": refits,
            "injections": injections,
            "part_seconds": timer.seconds,
            "code": code,
            "hyperparams": hyperparams,
            "resumes": resumes,
            "cpu_s": train_cpu(),
            "checkpoint_cpu_s": earlier["checkpoint_cpu_s"] + io_cpu,
            "wall_s": earlier["wall_s"] + time.perf_counter() - started_wall,
            "random": checkpoints.random_states(),
        }
        checkpoints.write_checkpoint(folder, settings, model.num_timesteps, job_state, code)
        io_cpu += time.process_time() - started

    checkpointer = checkpoints.Checkpointer(checkpoint_freq, save_checkpoint, resume)
    riding = [] if probe is None else [_resolve(probe)(**(probe_kwargs or {}))]
    model.learn(
        steps - model.num_timesteps,
        callback=[checkpointer, recorder, *riding],
        progress_bar=progress_bar,
        reset_num_timesteps=checkpoint is None,
    )
    train_total = train_cpu()
    if save_agent is not None:
        Path(save_agent).mkdir(parents=True, exist_ok=True)
        # the timer's wrappers are instance attributes that hold the model itself: saved, they pickle its buffers
        model.save(Path(save_agent) / f"{path.stem}.zip", exclude=timer.methods)
    final = final_evaluation(model, final_episodes) if is_driving(env_id) else {}  # a vector task: its last evaluation
    if is_driving(env_id) and isinstance(model, UAMBRLSAC) and isinstance(model.ensemble, ImageEnsembleModel):
        strips = rollout_strips(model, env_id)
    else:
        strips = None
    result = {
        "format": FORMAT_VERSION,
        "job": job,
        "hyperparams": hyperparams,
        "train_freq": repr(cast(SAC, model).train_freq),
        "gradient_steps": cast(SAC, model).gradient_steps,  # ALGORITHMS: SACs
        # library defaults the YAML does not name, as the model ran them
        "uambrl": {key: getattr(model, key) for key in UAMBRL_SETTINGS} if isinstance(model, UAMBRLSAC) else {},
        "episodes": recorder.episodes,
        "evals": recorder.evals,
        "final": final,
        "model": {"refits": refits, "injections": injections, "spawn": recorder.spawn, **({"strips": strips} if strips else {})},
        "cpu_s": {
            "train_total": train_total,
            **timer.seconds,
            "evaluation": recorder.eval_cpu_s,
            "checkpoints": earlier["checkpoint_cpu_s"] + io_cpu,
        },
        "wall_s": earlier["wall_s"] + time.perf_counter() - started_wall,
        "machine": machine_record(model.device),
        "code": code,
        **({"resumes": resumes} if resumes else {}),
        **({"probe": riding[0].result()} if riding else {}),
    }
    write_result_file(path, result)
    checkpoints.remove_checkpoint(folder)
    return path


def machine_record(device: th.device | str) -> dict[str, Any]:
    """What a result file says about where it ran: Python, torch, the device and torch's threads."""
    return {"python": platform.python_version(), "torch": th.__version__, "device": str(device), "threads": th.get_num_threads()}


def code_version() -> dict[str, Any]:
    """The commit of the git checkout this package runs from and whether tracked files differed from it
    (both ``None`` outside a checkout, e.g. a wheel install): a result file says which code made it."""
    root = Path(__file__).resolve().parents[2]

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30, check=True
        ).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != root:  # a repository around an installed copy
            return {"commit": None, "modified": None}
        return {"commit": git("rev-parse", "HEAD"), "modified": bool(git("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified": None}


def write_result_file(path: Path, result: dict[str, Any]) -> Path:
    """Write ``result`` as compact JSON through a temporary file: a cut-off job leaves no half-written result."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as f:
        json.dump(result, f, separators=(",", ":"))
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------- summary
def smoothed(values: list[float], window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` episodes (fewer at the start)."""
    v = np.asarray(values, dtype=float)
    c = np.concatenate([[0.0], np.cumsum(v)])
    idx = np.arange(1, len(v) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def first_reach(curve: np.ndarray, level: float) -> int | None:
    """1-based index of the first value ≥ ``level`` (None if never), up to float round-off of the means."""
    hits = np.flatnonzero(curve >= level - 1e-9 * max(1.0, abs(level)))
    return int(hits[0]) + 1 if len(hits) else None


def load_results(folder: str | os.PathLike) -> list[dict]:
    """Every result file in ``folder``."""
    out = []
    for path in sorted(Path(folder).glob("*.json")):
        with open(path) as f:
            result = json.load(f)
        result["file"] = path.name
        out.append(result)
    return out


def side_name(result: dict) -> str:
    job = result["job"]
    return job["algo"] + (f"-{job['tag']}" if job["tag"] else "")


def runs_by_side(results: list[dict]) -> dict[str, list[dict]]:
    """Result files grouped by :func:`side_name`, each side's runs in seed order."""
    sides: dict[str, list[dict]] = {}
    for r in sorted(results, key=lambda r: r["job"]["seed"]):
        sides.setdefault(side_name(r), []).append(r)
    return sides


#: the efficiency metrics of the summary: name -> field of a training episode
EFFICIENCY_METRICS = {"progress": "progress", "return": "shaped", "success": "success"}


def final_level(runs: list[dict], key: str) -> float:
    """Mean over the last 10% of training episodes of ``key``, averaged over the runs (seeds)."""
    finals = []
    for r in runs:
        values = [float(e[key]) for e in r["episodes"]]
        finals.append(np.mean(values[-max(1, len(values) // 10) :]))
    return float(np.mean(finals))


def episodes_to_level(result: dict, key: str, level: float, window: int = 10) -> tuple[int | None, int | None]:
    """(episode, env step) at which the trailing ``window``-episode mean of ``key`` first reaches ``level``."""
    episodes = result["episodes"]
    k = first_reach(smoothed([float(e[key]) for e in episodes], window), level)
    return k, (episodes[k - 1]["step"] if k else None)


def episodes_to_reach(runs: list[dict], key: str, level: float, window: int = 10) -> list[float]:
    """Per run, the episodes its trailing ``window``-episode mean of ``key`` took to reach ``level`` (inf: never)."""
    return [episodes_to_level(r, key, level, window)[0] or math.inf for r in runs]


def steps_to_reach(runs: list[dict], key: str, level: float, window: int = 10) -> list[float]:
    """Per run, the env steps it took to reach ``level`` as :func:`episodes_to_reach` counts it (inf: never)."""
    return [episodes_to_level(r, key, level, window)[1] or math.inf for r in runs]


def episodes_ratio(
    baseline_runs: list[dict], runs: list[dict], key: str = "progress", window: int = 10, level_scale: float = 1.0
) -> float:
    """Median episodes of the baseline to its final level (times ``level_scale``) / median episodes of
    ``runs`` (> 1: faster; nan if never)."""
    level = level_scale * final_level(baseline_runs, key)
    return median_ratio(*(episodes_to_reach(rs, key, level, window) for rs in (baseline_runs, runs)))


def median_ratio(baseline_episodes: list[float], episodes: list[float]) -> float:
    """Median of ``baseline_episodes`` / median of ``episodes`` (nan where either median never reached the level or a
    side has no runs)."""
    base, side = float(np.median(baseline_episodes)), float(np.median(episodes))
    return base / side if math.isfinite(base) and math.isfinite(side) and side > 0 else math.nan


def update_setting(result: dict) -> str:
    """Budget and SAC update schedule of a job: only jobs with the same one are compared (matched updates)."""
    match = re.search(r"frequency=(\d+), unit=<TrainFrequencyUnit\.(\w+)", str(result.get("train_freq", "")))
    train_freq = f"{match.group(1)} {match.group(2).lower()}" if match else str(result.get("train_freq", "1 step"))
    return f"{result['job']['steps']} env steps, train_freq {train_freq}, gradient_steps {result.get('gradient_steps', 1)}"


def _resampled_seeds(
    baseline_episodes: list[float], episodes: list[float], draws: int, seed: int, seeds: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``draws`` resamplings, with replacement, of each side's seeds: arrays (draws, seeds of that side),
    or (draws, ``seeds``) for both sides: a rerun with that many seeds a side drawn like the observed ones."""
    if seeds is not None and seeds < 1:
        raise ValueError(f"seeds must be a positive number of seeds per side, got {seeds}")
    rng = np.random.default_rng(seed)
    base, side = np.asarray(baseline_episodes, dtype=float), np.asarray(episodes, dtype=float)
    return rng.choice(base, (draws, seeds or len(base))), rng.choice(side, (draws, seeds or len(side)))


def bootstrap_ratio_interval(
    baseline_episodes: list[float], episodes: list[float], draws: int = 10000, seed: int = 0, seeds: int | None = None
) -> tuple[float, float]:
    """95% interval of the median episodes ratio when the seeds of both sides are resampled with
    replacement (a seed that never reached the level counts as infinitely many episodes); ``seeds``
    draws that many a side instead of as many as each has."""
    base_draws, side_draws = _resampled_seeds(baseline_episodes, episodes, draws, seed, seeds)
    base_medians, side_medians = np.median(base_draws, axis=1), np.median(side_draws, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratios = np.where(np.isinf(side_medians), 0.0, base_medians / side_medians)  # never reached: ratio 0
    ratios = np.where(np.isinf(base_medians) & np.isinf(side_medians), 1.0, ratios)  # neither reached: a tie (inf/inf)
    return float(np.quantile(ratios, 0.025, method="nearest")), float(np.quantile(ratios, 0.975, method="nearest"))


def bootstrap_target_pass(
    baseline_episodes: list[float],
    episodes: list[float],
    target: float = PAPER_EPISODES_RATIO,
    draws: int = 10000,
    seed: int = 0,
    seeds: int | None = None,
) -> tuple[float, float, float]:
    """How often a rerun on seeds like these would meet issue 16's two targets: the fractions of
    resamplings (both sides' seeds, with replacement, as :func:`bootstrap_ratio_interval`; ``seeds`` a
    side if given) whose median episodes ratio is >= ``target``, in which no seed of the side needs more
    episodes than the resampled baseline's median ("no seed below 1.0"), and in which both hold. SAC
    against itself shows what seed noise alone allows: about half its seeds are below its own median,
    so the second target's chance falls with every seed added."""
    base_draws, side_draws = _resampled_seeds(baseline_episodes, episodes, draws, seed, seeds)
    base_medians, side_medians = np.median(base_draws, axis=1), np.median(side_draws, axis=1)
    median_met = np.isfinite(side_medians) & (base_medians >= target * side_medians)  # never reached: fails
    no_seed_below = np.all(np.isfinite(side_draws) & (side_draws <= base_medians[:, None]), axis=1)
    return float(median_met.mean()), float(no_seed_below.mean()), float((median_met & no_seed_below).mean())


def same_seed_ratio(baseline_episodes: dict[int, float], episodes: dict[int, float]) -> tuple[float, int]:
    """Median over the seeds both sides ran of baseline episodes / side episodes on the same seed, and
    the number of those seeds. A side that never reached the level scores 0, a baseline that never did
    against a side that did scores inf; seeds where neither did are left out. With common random numbers
    (the model draws from its own streams) a seed's two runs share SAC's draws until virtual data first
    changes an update, so the pairs differ by what the model did more than two unpaired seeds do."""
    ratios = []
    for seed in sorted(set(baseline_episodes) & set(episodes)):
        base, side = baseline_episodes[seed], episodes[seed]
        if math.isinf(base) and math.isinf(side):
            continue
        ratios.append(0.0 if math.isinf(side) else base / side)
    return (float(np.median(ratios)) if ratios else math.nan), len(ratios)


def summarize(
    results: list[dict],
    baseline: str = "sac",
    window: int = 10,
    env_id: str = "uambrl/Urban-v0",
    seed_counts: Sequence[int] | None = None,
) -> str:
    """The learning-efficiency table (Fig. 5's metric) from result files alone, one per update setting.

    Sides (algorithm and tag) are compared only with the ``baseline`` algorithm's runs of the same
    budget, ``train_freq`` and ``gradient_steps`` (:func:`update_setting`; matched updates, DESIGN §5).
    A setting with one baseline side is summarised by :func:`summarize_setting` (by
    :func:`seed_count_table` with ``seed_counts``); the setting of the untagged baseline comes last, so
    the output ends with its line for the shipped driving YAML.
    """
    results = [r for r in results if r["job"]["env_id"] == env_id]
    settings: dict[str, list[dict]] = {}
    for r in results:
        settings.setdefault(update_setting(r), []).append(r)
    blocks, notes = [], []
    for setting, runs in settings.items():
        baselines = sorted({side_name(r) for r in runs if r["job"]["algo"] == baseline})
        others = sorted({side_name(r) for r in runs if r["job"]["algo"] != baseline})
        if len(baselines) != 1:
            problem = f"no {baseline}" if not baselines else f"several {baseline} sides ({', '.join(baselines)})"
            notes += [f"{side}: {problem} at {setting}" for side in others]
            continue
        tag = baselines[0][len(baseline) :]  # "" or "-<tag>"
        table = (
            seed_count_table(runs, baselines[0], window, env_id, setting, seed_counts)
            if seed_counts
            else summarize_setting(runs, baselines[0], window, env_id, setting, baseline.upper())
        )
        blocks.append((tag == "", table))
    if not blocks:
        return "\n".join(notes) if notes else f"no {baseline} results for {env_id}"
    blocks.sort(key=lambda block: block[0])  # the untagged baseline's setting last
    return "\n\n".join([*(["\n".join(notes)] if notes else []), *(text for _, text in blocks)])


def seed_count_table(
    results: list[dict], baseline: str, window: int, env_id: str, setting: str, seed_counts: Sequence[int]
) -> str:
    """What a rerun with more seeds would show: per side and seed count n, drawing n seeds a side from
    the observed ones (:func:`bootstrap_target_pass`), the 95% interval of the median episodes ratio and
    how often it meets issue 16's targets. The interval narrows as 1/sqrt(n) while "no seed below 1.0"
    needs every one of n draws to be no slower than SAC's median, so its chance falls with n. The draws
    come from the observed seeds only (none slower than the slowest observed): with five seeds a side,
    a guide to how many seeds a question needs, not a prediction."""
    sides = runs_by_side(results)
    level = final_level(sides[baseline], "progress")
    episodes = {side: episodes_to_reach(runs, "progress", level, window) for side, runs in sides.items()}
    lines = [
        f"# {env_id}, {setting}: median episodes ratio with n seeds a side drawn from the observed ones "
        f"(progress level {level:.3f}, trailing {window} episodes)",
        "",
        f"| side | observed seeds | n | 95% interval | median ≥ {PAPER_EPISODES_RATIO:.2f} / no seed below 1.0 / both |",
        "|---|---|---|---|---|",
    ]
    for side in sorted(sides):
        for n in seed_counts:
            low, high = bootstrap_ratio_interval(episodes[baseline], episodes[side], seeds=n)
            passes = bootstrap_target_pass(episodes[baseline], episodes[side], seeds=n)
            lines.append(
                f"| {side} | {len(sides[side])} | {n} | {low:.2f}-{high:.2f} | " + " / ".join(f"{p:.2f}" for p in passes) + " |"
            )
    return "\n".join(lines)


def own_cpu_ratio(cpu_s: dict[str, float]) -> float:
    """A job's CPU over the same job less its model fits and rollouts (SAC updates, env and NGU stay):
    its cost against a model-free run under the same load, which another job's figures on shared cores
    are not (SAC's updates per step vary with what runs beside them)."""
    model = cpu_s.get("model_fits", 0.0) + cpu_s.get("rollouts", 0.0)
    return cpu_s["train_total"] / (cpu_s["train_total"] - model)


def summarize_setting(results: list[dict], baseline: str, window: int, env_id: str, setting: str, label: str) -> str:
    """The table of one update setting: every side against the ``baseline`` side (see :func:`summarize`).

    Level = the baseline's final level: the mean over its last 10% of training episodes (averaged
    over its seeds) of progress, training return (eq. 27) and success. Per seed: the episode (and
    env step) at which the trailing ``window``-episode mean first reaches it. Ratio = median
    baseline episodes / median episodes of the side (> 1: the side is faster), and the same in env steps;
    each run's deterministic evaluations (success rate, every ``eval_freq`` steps) are its row's curve. CPU is compared twice: per
    step against the baseline's runs, and against the run itself without its model (:func:`own_cpu_ratio`). The last
    line gives the side that ran the shipped YAML entry (:func:`runs_the_shipped_yaml`), in episodes and in env steps
    with their intervals, whatever else the folder holds.
    """
    sides = runs_by_side(results)
    metrics = EFFICIENCY_METRICS
    levels = {name: final_level(sides[baseline], key) for name, key in metrics.items()}

    def reach(r: dict, name: str) -> tuple[int | None, int | None]:
        return episodes_to_level(r, metrics[name], levels[name], window)

    lines = [
        f"# {env_id}, {setting}: episodes until the trailing {window}-episode mean reaches {baseline}'s final level",
        f"levels ({baseline}, mean of its last 10% of episodes over its seeds): "
        + ", ".join(f"{k} {v:.3f}" for k, v in levels.items()),
        "",
        "| side | seed | steps | episodes | progress: episodes (steps) | return: episodes | success: episodes "
        "| first success (episode) | deterministic eval success by step | final eval success | CPU ms/step (SAC / fit / rollouts) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    medians: dict[str, dict[str, float]] = {}
    episodes_per_seed: dict[str, dict[int, float]] = {}
    steps_per_seed: dict[str, list[float]] = {}
    for side, runs in sorted(sides.items()):
        per_metric: dict[str, list[float]] = {name: [] for name in metrics}
        steps_to_level: list[float] = []
        episodes_per_seed[side] = {}
        for r in runs:
            eps = r["episodes"]
            reached = {name: reach(r, name) for name in metrics}
            for name, (k, _) in reached.items():
                per_metric[name].append(k if k is not None else math.inf)
            episodes_per_seed[side][r["job"]["seed"]] = per_metric["progress"][-1]
            steps_to_level.append(reached["progress"][1] or math.inf)
            eval_curve = " ".join(f"{e['success_rate']:.2f}" for e in r.get("evals", [])) or "–"
            first_success = next((i + 1 for i, e in enumerate(eps) if e["success"]), None)
            final_clean = r["final"].get(f"{env_id}|clean", [])
            final_success = np.mean([d["success"] for d in final_clean]) if final_clean else math.nan
            steps = r["job"]["steps"]
            cpu = r["cpu_s"]
            ms = lambda part: 1000 * cpu.get(part, 0.0) / steps  # noqa: E731, B023 (used in this iteration)
            fmt = lambda k: "never" if k is None else str(k)  # noqa: E731
            lines.append(
                f"| {side} | {r['job']['seed']} | {steps} | {len(eps)} | {fmt(reached['progress'][0])} "
                f"({fmt(reached['progress'][1])}) | {fmt(reached['return'][0])} | {fmt(reached['success'][0])} "
                f"| {fmt(first_success)} | {eval_curve} | {final_success:.2f} | {1000 * cpu['train_total'] / steps:.1f} "
                f"({ms('sac_updates'):.1f} / {ms('model_fits'):.1f} / {ms('rollouts'):.1f}) |"
            )
        medians[side] = {name: float(np.median(v)) for name, v in per_metric.items()}
        medians[side]["steps"] = float(np.median(steps_to_level))
        steps_per_seed[side] = steps_to_level
        medians[side]["cpu"] = float(np.median([r["cpu_s"]["train_total"] / r["job"]["steps"] for r in runs]))
        medians[side]["cpu_own"] = float(np.median([own_cpu_ratio(r["cpu_s"]) for r in runs]))
    lines.append("")
    lines.append(
        "| side | seeds | ratio progress | 95% interval (seed bootstrap) | per seed (vs the median) "
        f"| seed bootstrap: median ≥ {PAPER_EPISODES_RATIO:.2f} / no seed below 1.0 / both "
        "| same-seed ratio, median (seeds) | at 0.95 / 1.05 × the level | ratio env steps (progress) | its 95% interval "
        "| ratio return | ratio success | CPU per step vs " + baseline + " | CPU vs its own run without the model |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    base = medians[baseline]
    ratio = lambda a, b: (a / b) if math.isfinite(a) and math.isfinite(b) and b > 0 else math.nan  # noqa: E731
    # the ratio with the level scaled: how much the first-reach metric hangs on the exact level
    progress_ratio_at = lambda side, scale: episodes_ratio(sides[baseline], sides[side], "progress", window, scale)  # noqa: E731
    for side, m in sorted(medians.items()):
        low, high = bootstrap_ratio_interval(list(episodes_per_seed[baseline].values()), list(episodes_per_seed[side].values()))
        steps_low, steps_high = bootstrap_ratio_interval(steps_per_seed[baseline], steps_per_seed[side])
        paired, pairs = same_seed_ratio(episodes_per_seed[baseline], episodes_per_seed[side])
        # each seed against the baseline's median: the "no seed below 1.0"
        per_seed = ", ".join(
            f"{seed}: " + ("never" if math.isinf(k) else f"{ratio(base['progress'], k):.2f}")
            for seed, k in sorted(episodes_per_seed[side].items())
        )
        passes = bootstrap_target_pass(list(episodes_per_seed[baseline].values()), list(episodes_per_seed[side].values()))
        lines.append(
            f"| {side} | {len(sides[side])} | {ratio(base['progress'], m['progress']):.2f} | {low:.2f}-{high:.2f} "
            f"| {per_seed} | {' / '.join(f'{p:.2f}' for p in passes)} | {paired:.2f} ({pairs}) "
            f"| {progress_ratio_at(side, 0.95):.2f} / {progress_ratio_at(side, 1.05):.2f} "
            f"| {ratio(base['steps'], m['steps']):.2f} | {steps_low:.2f}-{steps_high:.2f} "
            f"| {ratio(base['return'], m['return']):.2f} | {ratio(base['success'], m['success']):.2f} "
            f"| {m['cpu'] / base['cpu']:.2f} | {m['cpu_own']:.2f} |"
        )
    lines.append("")
    for side, m in sorted(medians.items()):
        if side != baseline:
            lines.append(f"median episodes ratio {label}/{side}: {ratio(base['progress'], m['progress']):.2f}")
    # the last line: the setting the shipped YAML runs (every run of the side recorded its entry), both ways
    shipped = [side for side, runs in sides.items() if side != baseline and all(runs_the_shipped_yaml(r) for r in runs)]
    if shipped:
        m, side = medians[shipped[0]], shipped[0]
        low, high = bootstrap_ratio_interval(list(episodes_per_seed[baseline].values()), list(episodes_per_seed[side].values()))
        steps_low, steps_high = bootstrap_ratio_interval(steps_per_seed[baseline], steps_per_seed[side])
        lines.append(
            f"median episodes ratio {label}/UA-MBRL (driving YAML, {len(sides[side])} seeds): "
            f"{ratio(base['progress'], m['progress']):.2f} ({low:.2f}-{high:.2f}); env steps "
            f"{ratio(base['steps'], m['steps']):.2f} ({steps_low:.2f}-{steps_high:.2f})"
        )
    else:
        lines.append(f"median episodes ratio {label}/UA-MBRL (driving YAML): no run of the shipped {env_id} entry here")
    return "\n".join(lines)


def learning_by_step(
    results: list[dict], at_steps: Sequence[int], window: int = 10, env_id: str = "uambrl/Urban-v0", cars: int = 2
) -> str:
    """Per job: the training episodes used by each env step of ``at_steps`` and the trailing
    ``window``-episode progress there, and per bin between them the virtual transitions stored and
    the share of them that end an episode (a virtual crash; files from before that record show "–"), and
    how many of the bin's training episodes passed ``cars`` or more parked cars (scenario (a)'s second
    car is where the agents stall). Fewer episodes by a step means fewer crashes so far, which is where
    the episodes ratio is won."""
    bounds = [0, *at_steps]
    header = " | ".join(f"by {s:,}: episodes / progress" for s in at_steps)
    bins = list(zip(bounds, bounds[1:]))
    virtual = " | ".join(f"{a:,}-{b:,}: virtual / ending" for a, b in bins)
    passed = " | ".join(f"{a:,}-{b:,}: past ≥ {cars} cars" for a, b in bins)
    lines = [
        f"# {env_id}: episodes used and trailing {window}-episode progress by env step; virtual transitions "
        f"and episodes past {cars} parked cars per bin",
        "",
        f"| job | {header} | {virtual} | {passed} |",
        "|---|" + "---|" * (3 * len(at_steps)),
    ]
    for r in sorted((r for r in results if r["job"]["env_id"] == env_id), key=lambda r: (side_name(r), r["job"]["seed"])):
        cells = []
        for step in at_steps:
            used = [e for e in r["episodes"] if e["step"] <= step]
            recent = [e["progress"] for e in used[-window:]]
            cells.append(f"{len(used)} / {np.mean(recent):.2f}" if recent else "0 / –")
        injections = r.get("model", {}).get("injections", [])
        for low, high in bins:
            inside = [i for i in injections if low < i["step"] <= high]
            if not inside:
                cells.append("–")
                continue
            if "stored" in inside[0]:
                stored = sum(i["stored"] for i in inside)
                share = sum(i["terminal"] for i in inside) / stored if stored else math.nan
                cells.append(f"{stored:,} / {share:.3f}")
            else:
                cells.append("– / –")
        for low, high in bins:
            inside = [e for e in r["episodes"] if low < e["step"] <= high]
            cells.append(f"{sum(e['cars_passed'] >= cars for e in inside)} of {len(inside)}")
        lines.append(f"| {side_name(r)} s{r['job']['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sb3_uambrl.experiments.driving_jobs", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run jobs (skips those whose result file exists, resumes those with a checkpoint)")
    run.add_argument("--algo", nargs="+", default=["sac", "uambrl_sac"], choices=sorted(ALGORITHMS))
    run.add_argument("--env", default="uambrl/Urban-v0")
    run.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    run.add_argument("--steps", type=int, default=20000)
    run.add_argument("--tag", default="")
    run.add_argument("--params", type=json.loads, default=None, help="constructor overrides (JSON)")
    run.add_argument(
        "-conf", "--conf", default=None, help="a shipped configuration instead of the YAML (paper: hyperparams/paper/)"
    )
    run.add_argument("--env-config", type=json.loads, default=None, help="scenario config overrides (JSON)")
    run.add_argument("--shaping", type=json.loads, default=None, help="reward-wrapper overrides (JSON)")
    run.add_argument("--eval-freq", type=int, default=2000)
    run.add_argument("--eval-episodes", type=int, default=3)
    run.add_argument("--final-episodes", type=int, default=5)
    run.add_argument("--out", default=str(RESULTS_DIR))
    run.add_argument("--device", default="auto")
    run.add_argument("--save-agent", default=None, help="folder to save each trained agent in (<job name>.zip)")
    run.add_argument(
        "--checkpoint-freq",
        type=int,
        default=10_000,
        help="env steps between checkpoints (<out>/<job name>.checkpoint/, 0: none): a job stopped part-way "
        "resumes from its last one when the same command runs again, with the same result file as "
        "without the stop (timing aside); deleted once the result file is written",
    )
    mujoco = sub.add_parser("mujoco", help="run the MuJoCo comparison's sides (experiments/vector_tasks.py)")
    mujoco.add_argument("--env", default="Hopper-v5", choices=MUJOCO_TASKS)
    mujoco.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    mujoco.add_argument("--steps", type=int, default=100_000)
    mujoco.add_argument("--eval-freq", type=int, default=5000)
    mujoco.add_argument("--eval-episodes", type=int, default=10)
    mujoco.add_argument("--out", default="benchmarks/results/mujoco")
    mujoco.add_argument("--checkpoint-freq", type=int, default=10_000)
    mujoco.add_argument("--sides", nargs="+", choices=MUJOCO_SIDES, default=list(MUJOCO_SIDES), help="run only these sides")
    summary = sub.add_parser("summarize", help="print the efficiency table from result files")
    summary.add_argument("folder", nargs="?", default=str(RESULTS_DIR))
    summary.add_argument("--env", default="uambrl/Urban-v0")
    summary.add_argument("--baseline", default="sac")
    summary.add_argument("--window", type=int, default=10)
    summary.add_argument(
        "--seed-counts",
        type=int,
        nargs="+",
        default=None,
        help="instead of the table: the ratio's interval and targets met with n seeds a side",
    )
    curves = sub.add_parser("curves", help="episodes used and progress by env step, virtual crashes per bin, per job")
    curves.add_argument("folder", nargs="?", default=str(RESULTS_DIR))
    curves.add_argument("--env", default="uambrl/Urban-v0")
    curves.add_argument("--at-steps", type=int, nargs="+", default=[4000, 8000, 12000, 16000, 20000])
    curves.add_argument("--window", type=int, default=10)
    curves.add_argument("--cars", type=int, default=2, help="count the episodes past this many parked cars")
    args = parser.parse_args(argv)
    if args.command == "curves":
        print(learning_by_step(load_results(args.folder), args.at_steps, args.window, args.env, args.cars))
        return
    if args.command == "summarize":
        print(summarize(load_results(args.folder), args.baseline, args.window, args.env, args.seed_counts))
        return
    if args.command == "mujoco":  # the sides --sides names (default all three): zoo SAC, matched SAC, UA-MBRL
        sides, settings = mujoco_sides(args.env, tuple(args.sides)), {}
    else:
        sides = [(algo, args.tag, args.params) for algo in args.algo]
        settings = {"env_config": args.env_config, "shaping": args.shaping, "final_episodes": args.final_episodes,
                    "device": args.device, "save_agent": args.save_agent, "conf": args.conf}  # fmt: skip
    for seed in args.seeds:
        for algo, tag, overrides in sides:
            _run_reported(
                algo,
                args.env,
                seed,
                args.steps,
                args.out,
                tag,
                overrides,
                eval_freq=args.eval_freq,
                eval_episodes=args.eval_episodes,
                checkpoint_freq=args.checkpoint_freq,
                **settings,
            )


def _run_reported(algo: str, env_id: str, seed: int, steps: int, out: str, tag: str, *args: Any, **kwargs: Any) -> None:
    """:func:`run_job` with a line before and after (none where the result file exists)."""
    name = job_name(algo, env_id, seed, steps, tag)
    if (Path(out) / f"{name}.json").exists():
        print(f"{name}: result exists, skipped", flush=True)
        return
    print(f"{name}: running", flush=True)
    path = run_job(
        algo, env_id, seed, steps, out, tag, *args, **{**kwargs, "report": True}
    )  # one dict: mypy lets *args fill report
    print(f"{name}: wrote {path}", flush=True)


if __name__ == "__main__":
    main()
