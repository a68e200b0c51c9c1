"""The k-step error of the rollouts that truncation keeps, measured on real sub-trajectories of D_E.

A virtual rollout follows the policy, so its real continuation is unknown. Real sub-trajectories of
D_E (consecutive transitions of one episode) give one: starting from their first state, the ensemble
is rolled out open-loop with the recorded actions, following its mean prediction (eq. 15), and each
step is kept or cut as :func:`~sb3_uambrl.uambrl.rollouts.generate_rollouts` would keep it
(k* of eq. 18 at the start state, the per-step threshold, the calibrated scale). The squared error
of step k (in the units of sigma^2, :meth:`prediction_error`) over the sub-trajectories still kept at
step k is what the agent's k-step virtual data is worth; the fraction kept shows how the horizon
follows it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_uambrl.models.ensemble_training import select_rows
from sb3_uambrl.uambrl.rollouts import Truncation, clip_observations


class MultistepError(NamedTuple):
    """Per step k = 1..K: mean squared error over the kept sub-trajectories (NaN where none is
    kept), and the fraction of sub-trajectories kept."""

    error: list[float]
    kept: list[float]


def sample_subtrajectories(buffer: ReplayBuffer, length: int, n: int, rng: np.random.Generator,
                           start_slots: np.ndarray | None = None, tries: int = 8) -> tuple[np.ndarray, np.ndarray] | None:
    """Rows ``(m, length)`` and env columns ``(m,)``, m <= n, of runs of ``length`` consecutive
    transitions of one episode in ``buffer`` (no episode end before the last row, no wrap past the
    write position); ``start_slots`` (flat ``row * n_envs + env``) restricts the first transitions.
    Candidates are drawn at random (``tries`` rounds of ``4 n``), so the cost does not grow with the
    buffer. ``None`` if none was found."""
    n_rows = buffer.buffer_size if buffer.full else buffer.pos
    if n_rows < length:
        return None
    offsets = np.arange(length)
    if start_slots is not None:
        start_slots = start_slots[start_slots < n_rows * buffer.n_envs]  # slots already written
        if len(start_slots) == 0:
            return None
    found_rows, found_envs = [], []
    for _ in range(tries):
        if start_slots is not None:
            slots = rng.choice(start_slots, size=4 * n)
            starts, envs = slots // buffer.n_envs, slots % buffer.n_envs
        else:
            starts, envs = rng.integers(n_rows, size=4 * n), rng.integers(buffer.n_envs, size=4 * n)
        rows = (starts[:, None] + offsets) % buffer.buffer_size
        if buffer.full:  # a run must not cross the write position (newest -> oldest)
            age = (rows - buffer.pos) % buffer.buffer_size
            ok = age[:, -1] >= age[:, 0]
        else:
            ok = starts + length <= n_rows
        ok &= ~(buffer.dones[rows[:, :-1], envs[:, None]] > 0).any(axis=1)  # no episode end inside
        found_rows.append(rows[ok])
        found_envs.append(envs[ok])
        if sum(len(r) for r in found_rows) >= n:
            break
    rows, envs = np.concatenate(found_rows), np.concatenate(found_envs)
    if len(rows) == 0:
        return None
    return rows[:n], envs[:n]


def _gather(array, rows: np.ndarray, envs: np.ndarray, device) -> th.Tensor | dict[str, th.Tensor]:
    if isinstance(array, dict):
        return {key: _gather(value, rows, envs, device) for key, value in array.items()}
    return th.as_tensor(array[rows, envs], device=device)


@th.no_grad()
def multistep_error(model, buffer: ReplayBuffer, truncation: Truncation, noise_std: float, n: int = 64,
                    max_steps: int = 10, rng: np.random.Generator | None = None,
                    start_slots: np.ndarray | None = None, device: th.device | str = "cpu",
                    observation_bounds=None, rewards: np.ndarray | None = None) -> MultistepError | None:
    """The k-step error of kept rollouts (module docstring) on ``n`` real sub-trajectories of ``buffer``.

    :param model: an ensemble model
    :param buffer: D_E (raw observations, as the model sees them)
    :param truncation: the agent's horizon rule, per-step threshold and calibration scale
    :param noise_std: the members' fixed std (the aleatoric term of eq. 16)
    :param n: sub-trajectories
    :param max_steps: K, at most ``truncation.max_steps``
    :param rng: generator of the sample
    :param start_slots: flat slots allowed as first transitions (e.g. the holdout slots)
    :param device: torch device of the model
    :param observation_bounds: ``(low, high)`` that predicted states are clipped to, as in the rollouts
    :param rewards: the reward targets the model is fitted on, shaped like ``buffer.rewards`` (default:
        ``buffer.rewards``; UAMBRLSAC's model leaves out the novelty term, see ``UAMBRLSAC.model_rewards``)
    """
    length = max(1, min(max_steps, truncation.max_steps))
    sample = sample_subtrajectories(buffer, length, n, rng or np.random.default_rng(), start_slots)
    if sample is None:
        return None
    rows, envs = sample
    columns = np.broadcast_to(envs[:, None], rows.shape)
    observations = _gather(buffer.observations, rows[:, 0], envs, device)
    actions = _gather(buffer.actions, rows, columns, device).float()
    next_observations = _gather(buffer.next_observations, rows, columns, device)
    rewards = _gather(buffer.rewards if rewards is None else rewards, rows, columns, device).float()
    terminals = th.as_tensor(buffer.dones[rows, columns] * (1.0 - buffer.timeouts[rows, columns]), device=device)
    alive = th.ones(len(envs), dtype=th.bool, device=device)
    errors, kept = [], []
    for step in range(length):
        prediction = model(observations, actions[:, step])
        sigma2 = truncation.sigma2(model, prediction, noise_std, observations, actions[:, step])
        if step == 0:
            horizons = th.as_tensor(truncation.start_horizons(sigma2), device=device)
        alive &= (step < horizons) & (sigma2 <= truncation.threshold) & th.isfinite(sigma2)
        error = model.prediction_error(prediction, observations, select_rows(next_observations, (slice(None), step)), rewards[:, step],
                                       terminals=terminals[:, step])
        alive &= th.isfinite(error)  # a non-finite prediction is dropped, as in the rollouts
        kept.append(float(alive.float().mean()))
        errors.append(float(error[alive].mean()) if bool(alive.any()) else float("nan"))
        observations, _ = model.decode(observations, prediction.normalized.mean(dim=0))  # eq. (15): the mean
        observations = clip_observations(observations, observation_bounds)
    return MultistepError(errors, kept)
