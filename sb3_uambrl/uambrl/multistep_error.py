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

from typing import NamedTuple, cast

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_uambrl.models.ensemble_training import select_rows
from sb3_uambrl.models.error_model import LOG_FLOOR, ErrorModel
from sb3_uambrl.uambrl import real_rows
from sb3_uambrl.uambrl.calibration import MAX_FACTOR, calibration_factor
from sb3_uambrl.uambrl.horizon import Truncation
from sb3_uambrl.uambrl.rollouts import FrameRule, clip_observations


class MultistepError(NamedTuple):
    """Per step k = 1..K: mean squared error over the kept sub-trajectories (NaN where none is
    kept), and the fraction of sub-trajectories kept."""

    error: list[float]
    kept: list[float]


def run_rows(buffer: ReplayBuffer, starts: np.ndarray, envs: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
    """The buffer rows ``(m, length)`` of the runs that start at rows ``starts`` of env columns ``envs``,
    and which of their steps are real continuations ``(m, length)``: step j is valid while no episode
    ended in steps 0..j-1 and the run has not reached the write position (newest -> oldest)."""
    rows = (np.asarray(starts)[:, None] + np.arange(length)) % buffer.buffer_size
    if buffer.full:
        age = (rows - buffer.pos) % buffer.buffer_size
        valid = age >= age[:, :1]
    else:
        valid = np.asarray(starts)[:, None] + np.arange(length) < buffer.pos
    ended = buffer.dones[rows, np.asarray(envs)[:, None]] > 0
    valid[:, 1:] &= ~np.cumsum(ended[:, :-1], axis=1, dtype=bool)  # nothing after an episode end
    valid &= np.cumprod(valid, axis=1, dtype=bool)
    return rows, valid


def sample_subtrajectories(
    buffer: ReplayBuffer, length: int, n: int, rng: np.random.Generator, start_slots: np.ndarray | None = None, tries: int = 8
) -> tuple[np.ndarray, np.ndarray] | None:
    """Rows ``(m, length)`` and env columns ``(m,)``, m <= n, of runs of ``length`` consecutive
    transitions of one episode in ``buffer`` (no episode end before the last row, no wrap past the
    write position: :func:`run_rows`); ``start_slots`` (flat ``row * n_envs + env``) restricts the first transitions.
    Candidates are drawn at random (``tries`` rounds of ``4 n``), so the cost does not grow with the
    buffer. ``None`` if none was found."""
    n_rows = buffer.buffer_size if buffer.full else buffer.pos
    if n_rows < length:
        return None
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
        rows, valid = run_rows(buffer, starts, envs, length)
        ok = valid[:, -1]
        found_rows.append(rows[ok])
        found_envs.append(envs[ok])
        if sum(len(r) for r in found_rows) >= n:
            break
    rows, envs = np.concatenate(found_rows), np.concatenate(found_envs)
    if len(rows) == 0:
        return None
    return rows[:n], envs[:n]


def gather(array, rows: np.ndarray, envs: np.ndarray, device) -> th.Tensor | dict[str, th.Tensor]:
    """``array[rows, envs]`` of a buffer field (a dict of them for Dict observations) as tensors."""
    if isinstance(array, dict):
        return {key: cast(th.Tensor, gather(value, rows, envs, device)) for key, value in array.items()}  # arrays, one level
    return th.as_tensor(array[rows, envs], device=device)


def weighted_prediction(prediction, weights: th.Tensor):
    """The prediction of the ``weights``-weighted mean member as a one-member prediction: ``weights``
    ``(B, N)`` >= 0 with a positive sum per row; a zero-weight member's value (even a non-finite one)
    does not enter."""
    w = weights.T.float()
    w = w / w.sum(dim=0, keepdim=True)

    def mean(value: th.Tensor) -> th.Tensor:
        shaped = w.reshape(*w.shape, *([1] * (value.dim() - 2)))
        return th.where(shaped > 0, shaped * value, 0.0).sum(dim=0, keepdim=True)

    return prediction._replace(
        **{
            name: mean(value)
            for name, value in prediction._asdict().items()
            if isinstance(value, th.Tensor) and value.shape[:2] == w.shape
        }
    )


class RealRuns(NamedTuple):
    """Runs of real transitions of D_E, ``m`` starts of up to ``K`` steps (:func:`real_runs`)."""

    observations: th.Tensor | dict[str, th.Tensor]  # first states (m, ...)
    actions: th.Tensor  # (m, K, action_dim)
    next_observations: th.Tensor | dict[str, th.Tensor]  # (m, K, ...)
    rewards: th.Tensor  # (m, K)
    terminals: th.Tensor  # (m, K), time-limit ends excluded
    valid: th.Tensor  # (m, K) bool: step k is a real continuation of the start


def real_runs(
    buffer: ReplayBuffer, slots: np.ndarray, length: int, device: th.device | str = "cpu", rewards: np.ndarray | None = None
) -> RealRuns:
    """The runs of ``length`` steps that start at the flat ``slots`` (``row * n_envs + env``) of ``buffer``
    (:func:`run_rows`); ``rewards`` as in :func:`multistep_error`."""
    starts, envs = np.asarray(slots) // buffer.n_envs, np.asarray(slots) % buffer.n_envs
    rows, valid = run_rows(buffer, starts, envs, length)
    columns = np.broadcast_to(envs[:, None], rows.shape)
    kept = real_rows.rows_with_next_observation(buffer)
    if kept is not None:  # optimize_memory_usage: a run stops before a row that lost its next observation
        valid &= np.cumprod(kept[rows, columns], axis=1, dtype=bool)
    terminals = buffer.dones[rows, columns] * (1.0 - buffer.timeouts[rows, columns])
    return RealRuns(
        gather(buffer.observations, starts, envs, device),
        cast(th.Tensor, gather(buffer.actions, rows, columns, device)).float(),
        gather(real_rows.next_observations(buffer), rows, columns, device),
        cast(th.Tensor, gather(buffer.rewards if rewards is None else rewards, rows, columns, device)).float(),
        th.as_tensor(terminals, device=device).float(),
        th.as_tensor(valid, device=device),
    )


@th.no_grad()
def open_loop(model, runs: RealRuns, weights: th.Tensor | None = None, observation_bounds=None, frames: FrameRule | None = None):
    """Step an open-loop rollout along each run's recorded actions; yields, per step, the states it is at,
    the members' prediction there and the squared error of the followed mean (in the units of sigma^2,
    :meth:`prediction_error`; NaN at steps that are not valid).

    :param model: an ensemble model
    :param runs: :func:`real_runs`
    :param weights: ``(m, N)`` which members' mean the rollout follows per run (e.g. the members whose
        bootstrap left the start out); default all, eq. (15)'s mean
    :param observation_bounds: ``(low, high)`` that predicted states are clipped to, as in the rollouts
    :param frames: the virtual frame rule of the agent's rollouts (``virtual_image``); default the decoder's frames
    """
    observations = runs.observations
    for step in range(runs.actions.shape[1]):
        prediction = model(observations, runs.actions[:, step])
        followed = prediction if weights is None else weighted_prediction(prediction, weights)
        error = model.prediction_error(
            followed,
            observations,
            select_rows(runs.next_observations, (slice(None), step)),
            runs.rewards[:, step],
            terminals=runs.terminals[:, step],
        )
        yield observations, prediction, th.where(runs.valid[:, step], error, th.nan)
        decoded, _ = model.decode(observations, followed.normalized.mean(dim=0))
        decoded = clip_observations(decoded, observation_bounds)
        observations = decoded if frames is None else frames(model, runs.observations, observations, decoded, step + 1)


def open_loop_errors(
    model, runs: RealRuns, weights: th.Tensor | None = None, observation_bounds=None, frames: FrameRule | None = None
) -> th.Tensor:
    """The squared error ``(m, K)`` at each step of :func:`open_loop`."""
    return th.stack([error for _, _, error in open_loop(model, runs, weights, observation_bounds, frames)], dim=1)


@th.no_grad()
def multistep_error(
    model,
    buffer: ReplayBuffer,
    truncation: Truncation,
    noise_std: float,
    n: int = 64,
    max_steps: int = 10,
    rng: np.random.Generator | None = None,
    start_slots: np.ndarray | None = None,
    device: th.device | str = "cpu",
    observation_bounds=None,
    rewards: np.ndarray | None = None,
    frames: FrameRule | None = None,
) -> MultistepError | None:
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
    :param frames: the agent's virtual frame rule (:func:`open_loop`), as its rollouts store them
    """
    length = max(1, min(max_steps, truncation.max_steps))
    sample = sample_subtrajectories(buffer, length, n, rng or np.random.default_rng(), start_slots)
    if sample is None:
        return None
    rows, envs = sample
    runs = real_runs(buffer, rows[:, 0] * buffer.n_envs + envs, length, device, rewards)
    alive = th.ones(len(envs), dtype=th.bool, device=device)
    errors, kept = [], []
    for step, (observations, prediction, error) in enumerate(
        open_loop(model, runs, observation_bounds=observation_bounds, frames=frames)
    ):
        actions = runs.actions[:, step]
        if step == 0:
            sigma2, start_horizons = truncation.at_start(model, prediction, noise_std, observations, actions)
            horizons = th.as_tensor(start_horizons, device=device)
        else:
            sigma2 = truncation.sigma2(model, prediction, noise_std, observations, actions)
        alive &= (step < horizons) & (sigma2 <= truncation.threshold) & th.isfinite(sigma2)
        alive &= th.isfinite(error)  # a non-finite prediction is dropped, as in the rollouts
        kept.append(float(alive.float().mean()))
        errors.append(float(error[alive].mean()) if bool(alive.any()) else float("nan"))
    return MultistepError(errors, kept)


@th.no_grad()
def out_of_bag_run_targets(
    ensemble,
    error_model: ErrorModel,
    buffer: ReplayBuffer,
    slots: np.ndarray,
    counts: np.ndarray,
    member_variance: float,
    rewards: np.ndarray | None = None,
    observation_bounds=None,
    chunk_size: int = 256,
    frames: FrameRule | None = None,
) -> tuple[th.Tensor, th.Tensor]:
    """Features and log targets ``(m, horizon)`` of the error model's k-step outputs
    (:mod:`sb3_uambrl.models.error_model`) on the runs of D_E that start at ``slots``:
    the error of each open-loop step of the mean of the members that left the start out; NaN where the
    episode ended before the step.

    :param buffer: D_E (an SB3 replay buffer)
    :param slots: flat slots (``row * n_envs + env``) of continuing training rows
    :param counts: ``(len(slots), N)`` their bootstrap counts
    :param member_variance: the members' fixed variance of eq. (16) (the disagreement feature)
    :param rewards: the model's reward targets shaped like ``buffer.rewards`` (default ``buffer.rewards``)
    :param observation_bounds: ``(low, high)`` predicted states are clipped to, as in the rollouts
    :param frames: the agent's virtual frame rule (:func:`open_loop`), as its rollouts store them
    :return: ``(features, log errors)``, one row per start with a count-0 member and a finite first step
    """
    left_out = np.flatnonzero((counts == 0).any(axis=1))
    device = error_model.normalizer.mean.device
    features, targets = [], []
    for start in range(0, len(left_out), chunk_size):
        chosen = left_out[start : start + chunk_size]
        runs = real_runs(buffer, slots[chosen], error_model.horizon, device, rewards)
        weights = th.as_tensor(counts[chosen] == 0, device=device).float()
        steps = []
        for step, (_, prediction, error) in enumerate(open_loop(ensemble, runs, weights, observation_bounds, frames)):
            if step == 0:  # eq. (16) at the start: the disagreement feature
                disagreement = ensemble.uncertainty(prediction, member_variance)
            steps.append(error)
        errors = th.stack(steps, dim=1)
        row_features = error_model.features(runs.observations, runs.actions[:, 0], disagreement)
        finite = th.isfinite(errors[:, 0]) & th.isfinite(row_features).all(dim=1)
        features.append(row_features[finite])
        targets.append(th.where(th.isfinite(errors[finite]), th.log(errors[finite].clamp_min(LOG_FLOOR)), th.nan))
    if not features:
        return th.zeros((0, error_model.normalizer.mean.shape[0]), device=device), th.zeros(
            (0, error_model.horizon), device=device
        )
    return th.cat(features), th.cat(targets)


@th.no_grad()
def step_calibration(
    ensemble,
    error_model: ErrorModel,
    runs: RealRuns,
    member_variance: float,
    observation_bounds=None,
    frames: FrameRule | None = None,
) -> list[float]:
    """The calibration factor of each of the k-step error model's outputs: over the ``runs`` (held-out
    starts of D_E) that reach step k with finite values, the mean error of eq. (15)'s mean rolled
    open-loop along the real actions / the mean predicted error of step k at the start
    (:func:`~sb3_uambrl.uambrl.calibration.calibrate`, per step); no such run: the largest factor. ``frames``:
    the agent's virtual frame rule (:func:`open_loop`)."""
    steps = []
    for step, (_, prediction, error) in enumerate(
        open_loop(ensemble, runs, observation_bounds=observation_bounds, frames=frames)
    ):
        if step == 0:
            predicted = error_model.step_sigma2(
                runs.observations, runs.actions[:, 0], ensemble.uncertainty(prediction, member_variance)
            )
        steps.append(error)
    errors = th.stack(steps, dim=1)
    factors = []
    for step in range(error_model.horizon):
        finite = th.isfinite(errors[:, step]) & th.isfinite(predicted[:, step])
        if not bool(finite.any()):
            factors.append(MAX_FACTOR)
            continue
        factors.append(calibration_factor(float(errors[finite, step].mean()), float(predicted[finite, step].mean())))
    return factors
