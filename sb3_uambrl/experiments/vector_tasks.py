"""The job runner on vector tasks (MuJoCo's Hopper-v5 and HalfCheetah-v5, where MBPO set the reference):
what a job records there, and the sides of the comparison.

A driving job records the paper's driving measures (:class:`~sb3_uambrl.experiments.driving_jobs.JobRecorder`);
a vector-task job records its training episodes' returns and, every ``eval_freq`` env steps, the returns of
``eval_episodes`` deterministic episodes on a separate env, episode ``k`` reset with seed ``500 + k`` at every
evaluation, so all sides and seeds are scored on the same starts. There is no final evaluation beyond the last one.

Sides (:data:`MUJOCO_SIDES` names them), each ``(algo, tag, overrides)`` for ``driving_jobs run``:

- ``sac`` with tag ``zoo``: SB3's SAC with rl-baselines3-zoo's settings for the task (MlpPolicy, 10,000 random steps,
  SAC's defaults otherwise): what a user picks;
- ``sac`` with tag ``matched``: SAC with the UA-MBRL entry's SAC settings and updates per env step, the control that
  separates the model from the update count;
- ``uambrl_sac``: the task's entry in ``hyperparams/uambrl_sac.yml``.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

MUJOCO_TASKS = ("Hopper-v5", "HalfCheetah-v5")
#: over sac.yml's MuJoCo entries, rl-baselines3-zoo's SAC settings for the tasks (its "mujoco-defaults": MlpPolicy,
#: 10,000 random steps, SB3's defaults otherwise, one update per env step)
ZOO_SAC = {"learning_starts": 10_000, "gradient_steps": 1}
EVAL_SEED = 500
#: the comparison's sides, by name: rl-zoo3's SAC, SAC at UA-MBRL's updates per env step, UA-MBRL
MUJOCO_SIDES = ("zoo", "matched", "uambrl")


def is_driving(env_id: str) -> bool:
    """Whether ``env_id`` is one of this package's driving scenarios (the ``uambrl/`` ids)."""
    return env_id.startswith("uambrl/")


def mujoco_sides(env_id: str, names: tuple[str, ...] = MUJOCO_SIDES) -> list[tuple[str, str, dict[str, Any]]]:
    """The sides ``names`` (all three by default) of a MuJoCo comparison on ``env_id``, in :data:`MUJOCO_SIDES`'
    order: ``(algo, tag, overrides)`` (module docstring)."""
    from sb3_uambrl.experiments.driving_jobs import yaml_hyperparams

    if env_id not in MUJOCO_TASKS:
        raise ValueError(f"no MuJoCo job spec for {env_id!r}; specs: {MUJOCO_TASKS}")
    unknown = set(names) - set(MUJOCO_SIDES)
    if unknown:
        raise ValueError(f"no MuJoCo side {sorted(unknown)}; sides: {MUJOCO_SIDES}")
    updates = int(yaml_hyperparams("uambrl_sac", env_id).get("gradient_steps", 1))
    sides = {"zoo": ("sac", "zoo", dict(ZOO_SAC)), "matched": ("sac", "matched", {"gradient_steps": updates}),
             "uambrl": ("uambrl_sac", "", {})}  # fmt: skip
    return [sides[name] for name in MUJOCO_SIDES if name in names]


def play(model: BaseAlgorithm, env: gym.Env, seed: int) -> dict[str, Any]:
    """One deterministic episode from ``env.reset(seed=seed)``: its return and length."""
    obs, _ = env.reset(seed=seed)
    total, length, done = 0.0, 0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        total, length, done = total + float(reward), length + 1, terminated or truncated
    return {"return": total, "length": length}


class VectorTaskRecorder(BaseCallback):
    """Training episodes and periodic deterministic evaluations of a vector-task job (module docstring)."""

    #: process CPU seconds of the evaluations (a class default: a recorder restored from an older checkpoint has none)
    eval_cpu_s = 0.0

    def __init__(self, env_id: str, eval_freq: int, eval_episodes: int, eval_env: gym.Env | None = None, job: str = "") -> None:
        super().__init__()
        self.env_id = env_id
        self.job = job  # a job name: print one progress line per evaluation ("": silent)
        self.eval_freq = eval_freq
        self.eval_episodes = eval_episodes
        self.eval_env = gym.make(env_id) if eval_env is None else eval_env  # the training env's observation wrappers
        self.episodes: list[dict] = []
        self.evals: list[dict] = []
        self.spawn: list[dict] = []  # k* at spawn is a driving measure (Fig. 9): none here
        self._return, self._length = 0.0, 0

    def _on_step(self) -> bool:
        self._return += float(self.locals["rewards"][0])
        self._length += 1
        if self.locals["dones"][0]:
            self.episodes.append({"step": self.num_timesteps, "length": self._length, "return": round(self._return, 4)})
            self._return, self._length = 0.0, 0
        if self.eval_freq and self.num_timesteps % self.eval_freq == 0:
            started = time.process_time()
            runs = [play(self.model, self.eval_env, EVAL_SEED + k) for k in range(self.eval_episodes)]
            self.eval_cpu_s += time.process_time() - started
            returns = [run["return"] for run in runs]
            self.evals.append(
                {
                    "step": self.num_timesteps,
                    "return_mean": float(np.mean(returns)),
                    "return_std": float(np.std(returns)),
                    "returns": returns,
                    "length_mean": float(np.mean([run["length"] for run in runs])),
                }
            )
            if self.job:
                print(self.progress_line(), flush=True)
        return True

    def progress_line(self) -> str:
        recent = [e["return"] for e in self.episodes[-10:]]
        return (
            f"{self.job}: step {self.num_timesteps}/{self.model._total_timesteps}, {len(self.episodes)} episodes, "
            f"return (last 10) {np.mean(recent) if recent else float('nan'):.1f}, "
            f"eval return {self.evals[-1]['return_mean']:.1f}"
        )
