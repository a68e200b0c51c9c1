"""Does the driving reward rank driving as a driver would? (eqs. (19)-(27), issue "reward ranks").

Drives reference policies through a scenario and returns, per episode, the objective return
(eq. (24), ``b - J``) and the shaped return of eq. (27) without the NGU term (objective +
potential shaping; NGU's novelty depends on what f(·) was trained on, so it is not a property of
one episode), each undiscounted and discounted with γ. Used by ``benchmarks/reward_ranking.py``
and by the tests.

Policies: ``scripted`` (:class:`~sb3_uambrl.envs.scripted_driver.ScriptedDriver`), ``zero``
(no steering), ``left``/``right`` (constant steering of ``CONSTANT_STEER``), ``scripted_noise``
(the scripted driver plus Gaussian noise of 10% of the control range, std 0.2 on [-1, 1]).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np

from sb3_uambrl.envs.scripted_driver import ScriptedDriver
from sb3_uambrl.wrappers.shaped_reward import make_shaped_env

if TYPE_CHECKING:
    from sb3_uambrl.envs.driving_env import UrbanDrivingEnv

POLICIES = ("scripted", "scripted_noise", "zero", "left", "right")
CONSTANT_STEER = 0.2
#: std of the action noise: 10% of the control range [-1, 1]
NOISE_STD = 0.2


@dataclass
class EpisodeReturns:
    """Outcome and returns of one episode."""

    env_id: str
    policy: str
    seed: int
    steps: int
    success: bool
    crashed: bool
    progress: float  # (x_end - x_0) / (x_tar - x_0)
    objective: float
    objective_discounted: float
    shaped: float
    shaped_discounted: float
    max_crash_step_gain: float  # shaped reward of the crash step minus that of the step before
    crash_step_potential_gain: float  # r_potential of the crash step minus that of the step before
    x: np.ndarray = field(repr=False)  # ego x after each step [m]
    objective_rewards: np.ndarray = field(repr=False)
    shaped_rewards: np.ndarray = field(repr=False)


def run_episode(
    env_id: str,
    policy: str,
    seed: int,
    gamma: float = 0.97,
    config: dict[str, Any] | None = None,
    shaping_kwargs: dict[str, Any] | None = None,
) -> EpisodeReturns:
    """Drive one episode of ``policy`` on ``env_id`` and sum its rewards.

    :param env_id: a driving scenario id (``uambrl/...``)
    :param policy: one of :data:`POLICIES`
    :param seed: reset seed (pedestrians) and noise seed
    :param gamma: discount of the discounted returns and of the potential shaping
    :param config: env config overrides (weights of eqs. (19)-(24), ...)
    :param shaping_kwargs: extra :func:`~sb3_uambrl.wrappers.make_shaped_env` arguments
    """
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    kwargs = {"ngu_weight": 0.0, "gamma": gamma, **(shaping_kwargs or {})}
    env = make_shaped_env(gym.make(env_id, config=config or {}), **kwargs)
    _, info = env.reset(seed=seed)
    x0 = cast("UrbanDrivingEnv", env.unwrapped).vehicle.position[0]
    x_tar = cast("UrbanDrivingEnv", env.unwrapped).config["x_tar"]
    rng = np.random.default_rng(seed)
    driver = ScriptedDriver()
    obj_r: Any  # lists of the steps, then arrays
    sh_r: Any
    pot: list[float]
    obj_r, sh_r, xs, pot = [], [], [], []
    gain = potential_gain = -np.inf
    while True:
        if policy.startswith("scripted"):
            action = driver(env)
            if policy == "scripted_noise":
                action = np.clip(action + rng.normal(0.0, NOISE_STD, 1), -1.0, 1.0).astype(np.float32)
        else:
            action = np.array([{"zero": 0.0, "left": -CONSTANT_STEER, "right": CONSTANT_STEER}[policy]], np.float32)
        _, reward, terminated, truncated, info = env.step(action)
        if info["crashed"] and sh_r:
            gain = float(reward) - sh_r[-1]
            potential_gain = info["r_potential"] - pot[-1]
        pot.append(info["r_potential"])
        obj_r.append(info["r_objective"])
        sh_r.append(float(reward))
        xs.append(info["x_ego"])
        if terminated or truncated:
            break
    env.close()
    obj_r, sh_r = np.array(obj_r), np.array(sh_r)
    discounts = gamma ** np.arange(len(obj_r))
    return EpisodeReturns(
        env_id,
        policy,
        seed,
        len(obj_r),
        bool(info["success"]),
        bool(info["crashed"]),
        float((info["x_ego"] - x0) / (x_tar - x0)),
        float(obj_r.sum()),
        float(discounts @ obj_r),
        float(sh_r.sum()),
        float(discounts @ sh_r),
        gain,
        potential_gain,
        np.array(xs),
        obj_r,
        sh_r,
    )


def return_to_go(rewards: np.ndarray, start: int, gamma: float) -> float:
    """Discounted return from step ``start`` on: what a critic values at that state."""
    tail = rewards[start:]
    return float(gamma ** np.arange(len(tail)) @ tail)


def ranking_violations(episodes: list[EpisodeReturns], gamma: float = 0.97) -> list[str]:
    """Check the ranking a driver means, per scenario; return a message per violation.

    * every success of the scripted drivers beats every crash, undiscounted, objective and
      shaped return;
    * discounted: at the road position where a crash is one effective horizon ``1/(1−γ)`` steps
      away (or at the start, for an earlier crash), every success's discounted return from that
      position on beats the crash episode's. (From the start state alone, γ^T makes a crash at
      step T ≥ 150 weigh less than 1% and the ranking of such episodes is the noise of their
      first 100 steps; the critic compares futures where the decision is made.)
    * among crashes of one policy, the one that got further scores more (undiscounted);
    * a smooth drive beats a twitchy one of the same length (scripted vs scripted_noise, same
      seed, same outcome, lengths within 2 steps), objective return;
    * no crash step earns more shaped reward than the step before it.
    """
    bad = []
    for env_id in sorted({e.env_id for e in episodes}):
        eps = [e for e in episodes if e.env_id == env_id]
        wins = [e for e in eps if e.success and e.policy.startswith("scripted")]
        crashes = [e for e in eps if e.crashed]
        horizon = int(round(1.0 / (1.0 - gamma)))
        for key in ("objective", "shaped"):
            if wins and crashes:
                w = min(wins, key=lambda e: getattr(e, key))
                c = max(crashes, key=lambda e: getattr(e, key))
                if getattr(w, key) <= getattr(c, key):
                    bad.append(
                        f"{env_id} {key}: success {w.policy}/{w.seed} {getattr(w, key):.3f} <= "
                        f"crash {c.policy}/{c.seed} {getattr(c, key):.3f}"
                    )
            for c in crashes:
                start = max(0, c.steps - horizon)
                x_start = c.x[start - 1] if start else -np.inf
                crash_value = return_to_go(getattr(c, f"{key}_rewards"), start, gamma)
                for w in wins:
                    w_start = int(np.searchsorted(w.x, x_start)) + 1 if start else 0
                    win_value = return_to_go(getattr(w, f"{key}_rewards"), w_start, gamma)
                    if win_value <= crash_value:
                        bad.append(
                            f"{env_id} {key}_discounted from x={x_start:.0f}: success "
                            f"{w.policy}/{w.seed} {win_value:.3f} <= crash {c.policy}/{c.seed} {crash_value:.3f}"
                        )
        for policy in POLICIES:
            cs = sorted((e for e in crashes if e.policy == policy), key=lambda e: e.progress)
            for a, b in zip(cs, cs[1:]):
                if b.progress > a.progress + 0.02 and b.objective < a.objective:
                    bad.append(
                        f"{env_id} {policy}: crash at progress {b.progress:.2f} ({b.objective:.3f}) "
                        f"scores below one at {a.progress:.2f} ({a.objective:.3f})"
                    )
        for smooth in (e for e in eps if e.policy == "scripted"):
            for twitchy in (e for e in eps if e.policy == "scripted_noise" and e.seed == smooth.seed):
                same = twitchy.success == smooth.success and abs(twitchy.steps - smooth.steps) <= 2
                if same and twitchy.objective >= smooth.objective:
                    bad.append(
                        f"{env_id} seed {smooth.seed}: twitchy drive {twitchy.objective:.3f} >= smooth {smooth.objective:.3f}"
                    )
        for e in crashes:
            if e.max_crash_step_gain > 1e-9:
                bad.append(
                    f"{env_id} {e.policy}/{e.seed}: crash step earns {e.max_crash_step_gain:+.3f} more than the step before"
                )
    return bad


def as_rows(episodes: list[EpisodeReturns]) -> list[dict[str, Any]]:
    """Episodes as plain dicts (for JSON/CSV)."""
    drop = ("x", "objective_rewards", "shaped_rewards")
    return [{k: v for k, v in asdict(e).items() if k not in drop} for e in episodes]
